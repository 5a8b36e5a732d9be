"""How many of the counted ground-truth objects move: the logs of a config's splits, or an AV2 log.

A baseline that keeps moving objects only (MODEST with one traversal, ``docs/labelers.md``) can
find at most the moving share of the objects, so that share of the validation logs bounds its
rows. This prints it per split of a config's source, and for an Argoverse 2 log folder over every
annotated sweep (``annotations.feather`` holds 156 sweeps of the shared sample log, its lidar only
2, so the source, which reads sweeps with lidar, cannot give them).

The rule is ``benchmarks/seed_recall.py``'s (:func:`seed_recall.moving_flags`): a box moves when
its track's world-frame centre moves faster than ``--moving-speed`` (0.5 m/s) between the
track's neighbouring annotated frames (central difference, one-sided at the ends); a track seen
once is left out. Counted: the evaluated classes (vehicle, pedestrian, cyclist), centre in the
config's grid region (ego frame), and for AV2 at least one interior point
(``num_interior_pts``), as ``evaluated_gt.min_points: 1``.

    python benchmarks/moving_share.py                                  # synthetic default
    python benchmarks/moving_share.py --av2 ../shared/data/av2-sample/sensor/val/LOG_ID

Not a test: run by hand.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
ROOT = Path(__file__).resolve().parents[1]


def av2_moving(log_dir: Path, region: Any, speed: float) -> dict[str, tuple[int, float]]:
    """``{class or "all": (counted boxes, moving share)}`` over every annotated sweep of an AV2 log
    folder (``annotations.feather``, ``city_SE3_egovehicle.feather``)."""
    from seed_recall import central_speeds

    from oyster.data.sources.av2 import _POSE_COLS, CLASS_MAP, _columns, _read_feather, _se3_rows

    ann_path, pose_path = log_dir / "annotations.feather", log_dir / "city_SE3_egovehicle.feather"
    ann = _columns(_read_feather(ann_path), ann_path,
                   ("timestamp_ns", "track_uuid", "category", "num_interior_pts",
                    "tx_m", "ty_m", "tz_m"))
    pose_cols = _columns(_read_feather(pose_path), pose_path, ("timestamp_ns", *_POSE_COLS))
    # The project's AV2 pose reading (quaternion order, row checks): city_from_ego per pose row.
    city_from_ego = _se3_rows(pose_cols, pose_path, "pose row")
    pose_at = {int(t): i for i, t in enumerate(pose_cols["timestamp_ns"])}
    ts = np.asarray(ann["timestamp_ns"], np.int64)
    missing = sorted({int(t) for t in ts} - set(pose_at))
    if missing:
        raise SystemExit(f"moving_share: {pose_path}: no pose for annotated timestamp(s) "
                         f"{missing[:3]}")
    rows = np.array([pose_at[int(t)] for t in ts], np.int64)
    ego = np.column_stack([ann[c].astype(np.float64) for c in ("tx_m", "ty_m", "tz_m")])
    world = np.einsum("nij,nj->ni", city_from_ego[rows, :3, :3], ego) + city_from_ego[rows, :3, 3]
    _, track = np.unique(ann["track_uuid"].astype(str), return_inverse=True)
    v = central_speeds(ts * 1e-9, track, world[:, :2])
    cls = np.array([CLASS_MAP.get(str(c), "other") for c in ann["category"]])
    counted = ((cls != "other") & (ann["num_interior_pts"] >= 1)
               & region.contains(ego[:, :2]) & np.isfinite(v))
    out = {"all": counted}
    out.update({c: counted & (cls == c) for c in ("vehicle", "pedestrian", "cyclist")})
    return {k: (int(m.sum()), float((v[m] > speed).mean()) if m.any() else float("nan"))
            for k, m in out.items()}


def log_moving(source: Any, gt_cache: Any, log: str, region: Any,
               speed: float) -> tuple[int, int]:
    """``(counted boxes, moving boxes)`` of one log of ``source``: the evaluation's ground truth
    (``gt_cache``, a :class:`~oyster.selftrain.evaluate.GroundTruthCache`) without its ignored
    boxes, centre in ``region``, speed known (a track seen in two frames or more)."""
    from seed_recall import moving_flags

    gt = gt_cache.log(log)
    n = moving = 0
    for g, flags in zip(gt, moving_flags(source, log, gt, speed), strict=True):
        if g is None or flags is None:
            continue
        keep = ~g.ignore & region.contains(np.column_stack([g.x, g.y])) & (flags >= 0)
        n += int(keep.sum())
        moving += int((flags[keep] == 1).sum())
    return n, moving


def source_moving(cfg: Any, region: Any, speed: float) -> dict[str, tuple[int, float]]:
    """``{split: (counted boxes, moving share)}`` for the config's splits (the evaluation's
    ground truth and ignore rule)."""
    from oyster.config import evaluated_gt, source_spec, splits
    from oyster.data.sources.base import build_source
    from oyster.selftrain.evaluate import GroundTruthCache

    source = build_source(source_spec(cfg))
    gt_cache = GroundTruthCache(source, evaluated_gt(cfg))
    out = {}
    for split, logs in splits(cfg, source).items():
        counts = [log_moving(source, gt_cache, log, region, speed) for log in logs]
        n = sum(c[0] for c in counts)
        if n:
            out[split] = (n, sum(c[1] for c in counts) / n)
    return out


def main(argv: list[str] | None = None) -> int:
    from oyster.commands.evaluate import _region
    from oyster.config import load_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "synthetic.yaml"),
                    help="its source and splits, and the grid region (default: synthetic)")
    ap.add_argument("--av2", type=Path, default=None,
                    help="an AV2 sensor log folder: every annotated sweep instead of the config's "
                         "logs (the config still gives the region)")
    ap.add_argument("--moving-speed", type=float, default=0.5, help="m/s (default 0.5)")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    region = _region(cfg)
    shares = (av2_moving(args.av2, region, args.moving_speed) if args.av2 is not None
              else source_moving(cfg, region, args.moving_speed))
    print(f"| {'class' if args.av2 else 'split'} | counted boxes | moving > "
          f"{args.moving_speed:g} m/s |\n| --- | ---: | ---: |")
    for name, (n, share) in shares.items():
        print(f"| {name} | {n} | {100 * share:.1f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
