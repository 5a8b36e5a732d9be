"""Tracking speed: frames per second of bidirectional tracking, idle and under a competing load.

Run by hand: ``python benchmarks/bench_tracking.py [--frames 400] [--objects 10 100] [--repeat 5]
[--no-load]``.

The scene: ``--objects`` objects in lanes of a 200 m ring road (one speed per lane, up to
1.5 m per frame, so they never overlap), each detected with probability 0.95 and centre noise
sigma = 0.1 m, plus 5 false positives per frame, seen from an ego driving 1 m per frame (poses
applied); ``--objects 10`` gives ~14.5 boxes per frame. Printed: frames/s (frames of the log
divided by the wall time of ``temporal_consistency``, both directions) for the greedy and
Hungarian trackers, without NMS, for the full refinement, and for 8 such logs (other seeds)
tracked together by ``oyster.tracking.track_logs`` (frames of all 8 logs per second: what the
refine step does with its logs); and, as the reference timed in the
same run (interleaved, median of ``--repeat``), the same tracker with a plain
one-tracklet-at-a-time Python loop as the greedy matcher: each row's ratio to it is the median
of the per-repeat ratios. All of it idle and with one busy process per core
(``bench_iou.competing_load``). Target: >= 2000 frames/s for the greedy tracker at ~10 boxes per
frame.

``--quality`` instead measures what filtering and refinement do to seed labels: the ``dbscan``
labeler on ``--logs`` logs of the synthetic default world (``configs/synthetic.yaml``), then
precision, recall and AP under IoU and ΔDTC matching (``oyster.metrics.DetectionMetrics``), near
(0-40 m) and far (40-80 m), for the seeds, the seeds with short tracklets removed (q = 6), the
seeds with long tracklets refined (r = 100) and both. Seeds are cached in ``--cache``.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np

from oyster.geometry import invert_rigid, se3_from_xyz_yaw
from oyster.refine import refine_log
from oyster.structures import Boxes
from oyster.tracking import OnlineTracker, temporal_consistency, track_logs

#: Logs tracked together in the lock-step row.
MANY = 8


def make_log(frames: int, objects: int, seed: int = 0) -> tuple[list[Boxes], np.ndarray]:
    """Objects in 10 lanes, 4 m apart, 10 per lane 20 m apart, one speed per lane (so they never
    overlap), in a 200 m wide area; 5 % missed detections, 5 false positives per frame."""
    rng = np.random.default_rng(seed)
    lanes = max(objects // 10, 1)
    lane = np.arange(objects) % lanes
    slot = np.arange(objects) // lanes
    start = np.column_stack([-100.0 + 20.0 * slot + rng.uniform(0, 5, objects),
                             -20.0 + 4.0 * lane])
    speed = rng.uniform(-1.5, 1.5, lanes)[lane]  # metres per frame
    vel = np.column_stack([speed, np.zeros(objects)])
    size = np.column_stack([rng.uniform(3.5, 5.0, objects), rng.uniform(1.6, 2.1, objects)])
    yaw = np.where(speed >= 0, 0.0, np.pi)
    poses = np.stack([se3_from_xyz_yaw(1.0 * k, 0.0, 0.0, 0.002 * k) for k in range(frames)])
    out = []
    for k in range(frames):
        xy = start + k * vel + rng.normal(0, 0.1, (objects, 2))
        xy[:, 0] = (xy[:, 0] + 100.0) % 200.0 - 100.0  # a ring road: objects stay in the area
        seen = rng.random(objects) < 0.95
        bev = np.column_stack([xy, size, yaw])[seen]
        fp = np.column_stack([rng.uniform(-100, 100, (5, 2)), np.ones((5, 2)), np.zeros(5)])
        world = Boxes.from_bev(np.concatenate([bev, fp]))
        out.append(world.transform(invert_rigid(poses[k])))
    return out, poses


def loop_greedy(rows, cols, dist, shape, priority) -> np.ndarray:
    """Reference: the greedy matcher on a dense matrix, a plain loop over tracklets (one argmin
    each)."""
    dense = np.full(shape, np.inf)
    dense[rows, cols] = dist
    out = np.full(shape[0], -1, dtype=np.int64)
    free = np.ones(shape[1], bool)
    for j in priority:
        row = np.where(free, dense[j], np.inf)
        if row.size and np.isfinite(row.min()):
            best = int(np.argmin(row))
            out[j], free[best] = best, False
    return out


def count_nms_calls(frames: list[Boxes], poses: np.ndarray) -> tuple[int, float]:
    """How many steps of one ``temporal_consistency`` need an exact IoU for their NMS (both
    directions share the call), and their mean number of candidate pairs. The other steps are
    settled by the tracker's exact upper bound
    (``oyster.tracking.candidates.overlap_candidates``)."""
    import oyster.geometry as geometry

    sizes: list[int] = []
    original = geometry.bev_iou_paired

    def counting(a, b):
        sizes.append(len(a))
        return original(a, b)

    geometry.bev_iou_paired = counting
    try:
        temporal_consistency(frames, poses)
    finally:
        geometry.bev_iou_paired = original
    return len(sizes), float(np.mean(sizes)) if sizes else 0.0


def timed_against(runs: dict, reference: str, repeat: int) -> dict[str, tuple[float, float]]:
    """Per run, (median seconds, median of per-repeat ``t_reference / t_run``), interleaved."""
    for fn in runs.values():  # warm up
        fn()
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeat):
        for name, fn in runs.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    ref = np.asarray(times[reference])
    return {name: (float(np.median(t)), float(np.median(ref / np.asarray(t))))
            for name, t in times.items()}


def seed_labels(log_ids: list[str], cache: str) -> tuple[object, object]:
    """The ``dbscan`` seeds of ``log_ids`` (a LabelStore under ``cache``) and the source."""
    from tqdm import tqdm

    from oyster.config import source_spec
    from oyster.data.sources.base import build_source
    from oyster.labelers.dbscan import DBSCANLabeler
    from oyster.labelstore import LabelStore

    spec = source_spec("configs/synthetic.yaml")
    spec.options = {**spec.options, "cache_dir": f"{cache}/frames"}
    source = build_source(spec)
    store = LabelStore(f"{cache}/seeds")
    labeler = DBSCANLabeler()
    for log_id in log_ids:
        if store.has(log_id):
            continue
        boxes = [labeler(f) for f in tqdm(source.frames(log_id), desc=f"dbscan {log_id}",
                                          total=source.num_frames(log_id))]
        store.write(log_id, boxes, timestamps_ns=source.timestamps(log_id), round=0,
                    source="dbscan")
    return store, source


def evaluate(preds_per_log: dict[str, list[Boxes]], gts_per_log: dict[str, list[Boxes]],
             drop_ignored: bool) -> dict[str, float]:
    """Precision, recall and AP (IoU 0.3/0.5, ΔDTC 1.0/0.5 m), all, near and far."""
    from oyster.metrics import DetectionMetrics
    from oyster.metrics.matching import IGNORED, TP, in_bucket

    metric = DetectionMetrics(iou_thresholds=(0.3, 0.5), dtc_thresholds=(1.0, 0.5),
                              max_detections=1000)
    for log_id, preds in preds_per_log.items():
        kept = []
        for b in preds:
            if drop_ignored and b.get("ignore") is not None:
                b = b[~b.ignore]
            kept.append({"boxes": b.bev, "scores": b.get("score", np.ones(len(b), np.float32))})
        metric.update(kept, [{"boxes": g.bev} for g in gts_per_log[log_id]])
    res = {k: float(v) for k, v in metric.compute().items()}
    for crit, ts in metric.thresholds.items():
        _, outcome, bucket = metric.records(crit)
        outcome, bucket = outcome.numpy(), bucket.numpy()
        for i, t in enumerate(ts):
            counted = outcome[:, i] != IGNORED
            tp = outcome[:, i] == TP
            res[f"precision@{crit}{t:g}"] = tp[counted].mean() if counted.any() else float("nan")
            for b, name in enumerate(("0-40m", "40-80m")):
                sel = counted & in_bucket(bucket[:, i], b)
                res[f"precision@{crit}{t:g}/{name}"] = tp[sel].mean() if sel.any() else np.nan
    return res


def quality(args: argparse.Namespace) -> None:
    from oyster.refine import refine_log

    log_ids = [f"synth-{i:03d}" for i in range(8)][-args.logs:]
    store, source = seed_labels(log_ids, args.cache)
    seeds = {log: store.read(log) for log in log_ids}
    gts = {log: [source.frame(log, i).gt for i in range(source.num_frames(log))]
           for log in log_ids}
    variants = {}
    settings = (
        ("seeds", {"short_filter": False, "long_refine": False}),
        ("+ short filter (q=6)", {"long_refine": False}),
        ("+ long refine (r=100)", {"short_filter": False}),
        ("+ both", {}),
        ("+ both, r=95", {"percentile": 95}),
        ("+ both, hungarian", {"tracker": "hungarian"}),
        ("+ both, n counts detections only",
         {"tracker_params": {"count_extrapolated": False}}),
    )
    for name, kw in settings:
        variants[name] = {log: refine_log(seeds[log], source.poses(log), **kw) for log in log_ids}
    n_boxes = sum(len(b) for b in seeds[log_ids[0]])
    print(f"{len(log_ids)} logs ({', '.join(log_ids)}), {n_boxes} seed boxes in the first; "
          "ignored boxes are removed before evaluation; every seed has score 1.0")
    keys = ["precision@iou0.5", "recall@iou0.5", "ap@iou0.5", "precision@iou0.3", "ap@iou0.3",
            "precision@dtc1", "recall@dtc1", "ap@dtc1", "ap@dtc0.5"]
    for region in ("", "/0-40m", "/40-80m"):
        print(f"\n| variant ({region.strip('/') or 'all 0-80m'}) | " + " | ".join(keys) + " |")
        print("| --- " * (len(keys) + 1) + "|")
        for name, preds in variants.items():
            res = evaluate(preds, gts, drop_ignored=True)
            print(f"| {name} | " + " | ".join(f"{100 * res[k + region]:.1f}" for k in keys)
                  + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--objects", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-load", action="store_true", help="idle measurements only")
    ap.add_argument("--load-seconds", type=float, default=300.0,
                    help="upper bound on the competing load's life")
    ap.add_argument("--quality", action="store_true", help="seed-label quality, not speed")
    ap.add_argument("--logs", type=int, default=3, help="--quality: number of synthetic logs")
    ap.add_argument("--cache", default="/tmp/oyster_bench_tracking",
                    help="--quality: cache folder for frames and seeds")
    args = ap.parse_args()
    if args.quality:
        quality(args)
        return
    from bench_iou import competing_load

    for objects in args.objects:
        frames, poses = make_log(args.frames, objects)
        many = [(frames, poses)] + [make_log(args.frames, objects, seed=k) for k in range(1, MANY)]
        n_boxes = np.mean([len(b) for b in frames])
        calls, mean_pairs = count_nms_calls(frames, poses)
        print(f"\n{args.frames} frames, {objects} objects: {n_boxes:.1f} boxes per frame; "
              f"NMS steps needing an exact IoU: {calls} of {args.frames}, {mean_pairs:.1f} "
              f"pairs each; median of {args.repeat}")
        reference = "reference: loop greedy matcher"
        runs = {
            reference: lambda f=frames, p=poses: temporal_consistency(
                f, p, tracker=OnlineTracker(matcher=loop_greedy)),
            "greedy (paper), both directions": lambda f=frames, p=poses: temporal_consistency(f, p),
            "hungarian, both directions": lambda f=frames, p=poses: temporal_consistency(
                f, p, "hungarian"),
            "greedy without NMS (nms_iou=None)": lambda f=frames, p=poses: temporal_consistency(
                f, p, tracker=OnlineTracker(nms_iou=None)),
            "refine_log (track + filter + refine)": lambda f=frames, p=poses: refine_log(f, p),
        }
        # Frames/s over all logs: MANY logs of the same kind (other seeds), one lock-step run.
        lockstep = f"greedy, {MANY} logs in lock-step (track_logs)"
        runs[lockstep] = lambda m=many: track_logs(m)
        per_run = {name: args.frames for name in runs} | {lockstep: args.frames * MANY}
        conditions = [("idle", contextlib.nullcontext(0))]
        if not args.no_load:
            conditions.append(("load", competing_load(args.load_seconds)))
        for label, ctx in conditions:
            with ctx as n:
                tag = label if not n else f"{label}{n}"
                for name, (sec, ratio) in timed_against(runs, reference, args.repeat).items():
                    n_frames = per_run[name]
                    # ratio: frames per second against the reference's
                    ratio *= n_frames / args.frames
                    print(f"  {tag:<6} {name:40s} {n_frames / sec:8.0f} frames/s  "
                          f"({1e3 * sec / n_frames:.3f} ms/frame, x{ratio:.2f} vs reference)")
    print("target: >= 2000 frames/s for the greedy tracker at ~10 boxes per frame. The gap "
          "between 'greedy' and 'greedy without NMS' is the per-step NMS: the candidate search "
          "over all tracklets, the IoU bound and the exact IoU of the few candidate pairs.")


if __name__ == "__main__":
    main()
