"""Does a vehicle come out of DBSCAN whole? Its best seed box, and the cluster holding its points.

For every counted ground-truth vehicle within ``--max-range`` (40 m) that has at least
``--min-points`` (30) of the labeler's non-ground points inside its box (grown by 0.2 m a side):

* the best BEV IoU of the ``dbscan`` labeler's boxes with it, binned ``>= 0.5``, ``0.3-0.5``,
  ``< 0.3``;
* the cluster that holds most of those points: its *coverage* (the share of the vehicle's points
  it holds: below 0.6, the vehicle is broken into fragments) and its *purity* (the share of its
  points inside the vehicle: below 0.7, merged with something else);
* the vehicle's *view*: the extent of its points along its heading, as a fraction of its length
  (below 0.6: one short face seen);
* the heading error of the best box, when it matches at IoU >= 0.3.

Printed per log, for the boxes below IoU 0.5 and those at or above, so that the causes of a bad
seed box can be compared between a real log and the simulator's (``docs/labelers.md``)::

    python benchmarks/vehicle_clusters.py --config my_av2.yaml --region=-80,80,-40,40
    python benchmarks/vehicle_clusters.py --config configs/synthetic.yaml --frames 25
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

FRAGMENT_COVERAGE = 0.6
MERGED_PURITY = 0.7
SHORT_VIEW = 0.6
GROW_M = 0.2


@dataclass(frozen=True)
class VehicleCluster:
    """One vehicle: best seed-box IoU, its cluster's coverage and purity, view, heading error."""

    iou: float
    coverage: float
    purity: float
    view: float
    dyaw_deg: float


def heading_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``|yaw_a - yaw_b|`` modulo 180°, in [0, 90] degrees (a box's heading is a line):
    :func:`oyster.metrics.box_error.yaw_error`, the box-error metric's, in degrees."""
    from oyster.metrics.box_error import yaw_error

    return np.degrees(yaw_error(a, b))


def frame_vehicles(labeler, frame, rule, max_range: float, min_points: int
                   ) -> list[VehicleCluster]:
    """The :class:`VehicleCluster` of each counted vehicle of ``frame`` (see the module doc)."""
    import torch

    from oyster.geometry import bev_iou, points_in_boxes

    gt = rule.targets(frame)
    if gt is None or not len(gt) or gt.label is None:
        return []
    kept, labels, ground = labeler.cluster_points(frame.points)
    boxes = labeler.cluster_boxes(kept, labels, ground)
    vehicle = (~gt.ignore) & (np.asarray(gt.label, str) == "vehicle")
    vehicle &= np.hypot(gt.bev[:, 0], gt.bev[:, 1]) <= max_range
    idx = np.nonzero(vehicle)[0]
    if not len(idx) or not len(kept):
        return []
    grown = gt.bev[idx].copy()
    grown[:, 2:4] += 2 * GROW_M
    inside = points_in_boxes(torch.as_tensor(kept[:, :2], dtype=torch.float32),
                             torch.as_tensor(grown, dtype=torch.float32)).numpy()
    iou = (bev_iou(boxes.bev, gt.bev[idx]) if len(boxes)
           else np.zeros((0, len(idx)), np.float32))
    out = []
    for c, j in enumerate(idx):
        mine = inside[:, c]
        if mine.sum() < min_points:
            continue
        ids = labels[mine]
        ids = ids[ids >= 0]
        if len(ids):
            big = labels == np.bincount(ids).argmax()
            coverage = float((big & mine).sum() / mine.sum())
            purity = float((big & mine).sum() / big.sum())
        else:
            coverage = purity = 0.0
        g = gt.bev[j]
        along = (kept[mine, :2] - g[:2]) @ np.array([np.cos(g[4]), np.sin(g[4])])
        best = int(iou[:, c].argmax()) if len(boxes) else -1
        best_iou = float(iou[best, c]) if best >= 0 else 0.0
        dyaw = float(heading_error_deg(boxes.bev[best, 4], g[4])) if best >= 0 else float("nan")
        out.append(VehicleCluster(best_iou, coverage, purity, float(np.ptp(along) / g[2]), dyaw))
    return out


def summary(vehicles: list[VehicleCluster]) -> dict[str, float]:
    """Shares in percent: IoU bins; per ``below``/``above`` IoU 0.5 the fragment, merged and
    short-view shares; and the share of boxes matched at IoU >= 0.3 turned by more than 45°."""
    a = np.array([[v.iou, v.coverage, v.purity, v.view, v.dyaw_deg] for v in vehicles], float)
    if not len(a):
        return {"vehicles": 0.0}
    out = {"vehicles": float(len(a)),
           "IoU >= 0.5": 100 * float(np.mean(a[:, 0] >= 0.5)),
           "IoU 0.3-0.5": 100 * float(np.mean((a[:, 0] >= 0.3) & (a[:, 0] < 0.5))),
           "IoU < 0.3": 100 * float(np.mean(a[:, 0] < 0.3))}
    for name, sel in (("below", a[:, 0] < 0.5), ("above", a[:, 0] >= 0.5)):
        s = a[sel]
        out[f"{name}: n"] = float(len(s))
        if len(s):
            out[f"{name}: fragments"] = 100 * float(np.mean(s[:, 1] < FRAGMENT_COVERAGE))
            out[f"{name}: merged"] = 100 * float(np.mean(s[:, 2] < MERGED_PURITY))
            out[f"{name}: short view"] = 100 * float(np.mean(s[:, 3] < SHORT_VIEW))
    matched = a[a[:, 0] >= 0.3]
    if len(matched):
        out["matched >= 0.3: turned > 45 deg"] = 100 * float(np.mean(matched[:, 4] > 45))
    return out


def main(argv: list[str] | None = None) -> int:
    from oyster.config import evaluated_gt, load_config, source_spec
    from oyster.data.sources.base import build_source
    from oyster.registry import LABELERS
    from oyster.selftrain.settings import labeler_params_for

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/synthetic.yaml")
    ap.add_argument("--logs", nargs="+", default=None, help="default: every log of the source")
    ap.add_argument("--frames", type=int, default=None, help="evenly spaced frames per log")
    ap.add_argument("--region", default=None,
                    help="x0,x1,y0,y1 for the labeler (default: its own, the forward region)")
    ap.add_argument("--max-range", type=float, default=40.0)
    ap.add_argument("--min-points", type=int, default=30)
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    source = build_source(source_spec(cfg))
    rule = evaluated_gt(cfg)
    params = dict(labeler_params_for(cfg, "dbscan", {}))
    if args.region:
        params["region"] = [float(v) for v in args.region.split(",")]
    labeler = LABELERS.build("dbscan", **params)
    logs = args.logs or source.log_ids()
    pooled: list[VehicleCluster] = []
    for log in logs:
        n = source.num_frames(log)
        frames = (np.unique(np.linspace(0, n - 1, min(args.frames, n)).astype(int))
                  if args.frames else np.arange(n))
        found = [v for i in frames for v in frame_vehicles(
            labeler, source.frame(log, int(i)), rule, args.max_range, args.min_points)]
        pooled += found
        print(f"{log} ({len(frames)} frames): {cells(summary(found))}")
    if len(logs) > 1:
        print(f"all {len(logs)} logs: {cells(summary(pooled))}")
    return 0


def cells(stats: dict[str, float]) -> str:
    """``summary`` as one line: counts plain, shares with a per cent sign."""
    return ", ".join(f"{k} {v:.0f}" + ("" if k == "vehicles" or k.endswith(": n") else " %")
                     for k, v in stats.items())


if __name__ == "__main__":
    raise SystemExit(main())
