"""The shape of cars as the LiDAR sees it: points in each annotated car's own box frame.

For every ground-truth vehicle of passenger-car size (length 3.5-5.5 m, height <= 2 m) within
``--max-range`` (35 m) of the sensor with at least ``--min-points`` (60) returns inside its box, the
points are written in the box frame as fractions of the box: ``u = x/l`` along the heading (front
at +0.5), ``v = y/w`` across, ``t = z/h + 0.5`` up from the box bottom. Printed (medians over the
cars, n = cars that have points there):

* the **plan-view end outline**: per ``|v|`` band (0-0.1 … 0.4-0.5 of the width), the 95th
  percentile of ``|u|`` of the points in the car's outer ends (``|u| > 0.25``): how far the ends
  reach at each distance from the centre line. A box-shaped car reaches 0.5 at every band; a
  rounded one falls off in the outer band;
* the **side profile**: per height band, the 95th percentile of the front points' ``u``, of the
  rear points' ``-u`` and of the middle points' ``|v|``;
* the median returns per car by range, for the record (they depend on the sensor).

Used to give the synthetic world's cars a real outline (``docs/data.md``, issue 17): run it on an
Argoverse 2 config and on the synthetic one, e.g.::

    python benchmarks/vehicle_outline.py --config my_av2.yaml --frames 2
    python benchmarks/vehicle_outline.py --config configs/synthetic.yaml --frames 3 \\
        --source-option vehicle_shape=cuboid
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field

import numpy as np

V_BANDS = np.linspace(0.0, 0.5, 6)
T_BANDS = np.array([0.05, 0.30, 0.50, 0.65, 0.80, 1.00])


@dataclass
class OutlineStats:
    """Per-car percentiles, one list per band (see the module doc), and the returns per car by
    range (10 m bins)."""

    end: list[list[float]] = field(default_factory=lambda: [[] for _ in range(5)])
    front: list[list[float]] = field(default_factory=lambda: [[] for _ in range(5)])
    rear: list[list[float]] = field(default_factory=lambda: [[] for _ in range(5)])
    side: list[list[float]] = field(default_factory=lambda: [[] for _ in range(5)])
    points_by_range: dict[int, list[int]] = field(default_factory=dict)
    cars: int = 0

    def medians(self, name: str) -> np.ndarray:
        """``(5,)`` medians of one profile over the cars (NaN for a band no car reaches)."""
        return np.array([np.median(b) if b else np.nan for b in getattr(self, name)])


def box_frame(points: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points as fractions of a box: ``(u, v, t)``, each ``(N,) float64``.

    Args:
        points: ``(N, >=3)`` x, y, z in the frame of ``box`` (metres).
        box: ``(7,)`` ``x, y, z (centre), l, w, h, yaw`` (metres, radians).
    """
    x, y, z, l, w, h, yaw = (float(a) for a in box)
    dx, dy = points[:, 0] - x, points[:, 1] - y
    c, s = np.cos(yaw), np.sin(yaw)
    return (c * dx + s * dy) / l, (-s * dx + c * dy) / w, (points[:, 2] - z) / h + 0.5


def add_car(stats: OutlineStats, u: np.ndarray, v: np.ndarray, t: np.ndarray,
            min_band: int = 3) -> None:
    """Add one car's in-box points (fractions, see :func:`box_frame`) to ``stats``.

    A band's percentile is kept when at least ``min_band`` points fall in it (5 for the side
    profile's, which cover a wider slice).
    """
    stats.cars += 1
    av = np.abs(v)
    for sign in (1.0, -1.0):
        e = u * sign
        end = e > 0.25
        if end.sum() < 20:
            continue
        for j in range(5):
            q = end & (av >= V_BANDS[j]) & (av < V_BANDS[j + 1])
            if q.sum() >= min_band:
                stats.end[j].append(float(np.percentile(e[q], 95)))
    for j in range(5):
        band = (t >= T_BANDS[j]) & (t < T_BANDS[j + 1])
        for name, sel, values in (("front", band & (u > 0.2), u), ("rear", band & (u < -0.2), -u),
                                  ("side", band & (np.abs(u) < 0.2), av)):
            if sel.sum() >= 5:
                getattr(stats, name)[j].append(float(np.percentile(values[sel], 95)))


def is_car(label: str, l: float, h: float) -> bool:
    """A passenger car: a vehicle class (any spelling containing "vehicle") of car size."""
    return "vehicle" in str(label).lower() and 3.5 <= l <= 5.5 and h <= 2.0


def measure(source, logs, frames: int | None = None, max_range: float = 35.0,
            min_points: int = 60) -> OutlineStats:
    """Outline statistics of the cars in the first ``frames`` frames of each log."""
    stats = OutlineStats()
    for log in logs:
        n = source.num_frames(log) if frames is None else min(frames, source.num_frames(log))
        for i in range(n):
            frame = source.frame(log, i)
            gt = frame.gt
            if gt is None or len(gt) == 0:
                continue
            boxes = np.column_stack([gt.bev[:, 0], gt.bev[:, 1], gt.z, gt.bev[:, 2], gt.bev[:, 3],
                                     gt.h, gt.bev[:, 4]])
            labels = np.asarray(gt.label).astype(str)
            for box, label in zip(boxes, labels, strict=True):
                dist = float(np.hypot(box[0], box[1]))
                if dist > max_range or not is_car(label, box[3], box[5]):
                    continue
                near = np.hypot(frame.points[:, 0] - box[0], frame.points[:, 1] - box[1]) < box[3]
                u, v, t = box_frame(frame.points[near], box)
                inside = (np.abs(u) <= 0.55) & (np.abs(v) <= 0.55) & (t >= 0.05) & (t <= 1.0)
                stats.points_by_range.setdefault(int(dist // 10), []).append(int(inside.sum()))
                if inside.sum() >= min_points:
                    add_car(stats, u[inside], v[inside], t[inside])
    return stats


def report(stats: OutlineStats, title: str) -> str:
    """The two tables and the point counts, as Markdown."""
    lines = [f"{title}: {stats.cars} cars", "",
             "| \\|v\\| band (of w) | " + " | ".join(
                 f"{V_BANDS[j]:.1f}-{V_BANDS[j + 1]:.1f}" for j in range(5)) + " |",
             "|---" * 6 + "|",
             "| end reach \\|u\\| (of l) | " + " | ".join(
                 f"{m:.3f} ({len(b)})" for m, b in zip(stats.medians("end"), stats.end,
                                                        strict=True)) + " |", "",
             "| height band (of h) | front u | rear -u | side \\|v\\| |", "|---|---|---|---|"]
    med = {k: stats.medians(k) for k in ("front", "rear", "side")}
    for j in range(5):
        cells = [f"{med[k][j]:.3f} ({len(getattr(stats, k)[j])})"
                 for k in ("front", "rear", "side")]
        lines.append(f"| {T_BANDS[j]:.2f}-{T_BANDS[j + 1]:.2f} | " + " | ".join(cells) + " |")
    counts = ", ".join(f"{10 * b}-{10 * b + 10} m: {int(np.median(c))} (n={len(c)})"
                       for b, c in sorted(stats.points_by_range.items()))
    lines += ["", f"median returns per car: {counts}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import yaml

    from oyster.config import load_config, source_spec
    from oyster.data.sources.base import build_source

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, help="experiment config (its data source)")
    ap.add_argument("--logs", nargs="+", help="log ids (default: the source's first 6)")
    ap.add_argument("--frames", type=int, default=None, help="first N frames of each log")
    ap.add_argument("--max-range", type=float, default=35.0)
    ap.add_argument("--min-points", type=int, default=60)
    ap.add_argument("--source-option", action="append", default=[], metavar="KEY=VALUE",
                    help="override a source option (value read as YAML), e.g. vehicle_shape=cuboid")
    args = ap.parse_args(argv)
    spec = source_spec(load_config(args.config))
    for item in args.source_option:
        key, _, value = item.partition("=")
        spec.options[key] = yaml.safe_load(value)
    source = build_source(spec)
    logs = args.logs or source.log_ids()[:6]
    stats = measure(source, logs, args.frames, args.max_range, args.min_points)
    extra = f" ({', '.join(args.source_option)})" if args.source_option else ""
    print(report(stats, f"{args.config}{extra}, logs {', '.join(logs)}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
