"""Seed-labeler speed: our ``dbscan`` labeler against a reference built from scikit-learn.

Run by hand: ``python benchmarks/bench_labeler.py [--logs 3] [--frames 2] [--repeat 3]``;
``--quality`` instead prints the seed labels' quality on the synthetic validation logs (recall and
AP at IoU 0.3/0.5, 0-40 m and 40-80 m, ``oyster.metrics.DetectionMetrics``) for both labelers.

Two frame sets, each labelled by both pipelines with the same recipe and parameters:

* **real**: the Argoverse 2 sample sweeps in ``shared/data/av2-sample/sensor/val`` (~99k points
  each, ~48k in the front region x in [0, 80] m, y in [-40, 40] m; ground percentile 30, the AV2
  preset); ``shared`` is ``$OYSTER_SHARED_DIR`` or the ``shared`` folder beside the checkout.
  Skipped, with a note, when it is absent (the data's licence keeps it out of the repository);
* **synthetic**: the default synthetic world (~100k points per frame, ~50k in the region;
  ground percentile 50).

The pipelines:

* **reference**: ``sklearn.cluster.DBSCAN(eps=0.4, min_samples=8)`` for the non-outlier pass;
  ``sklearn.linear_model.RANSACRegressor`` (3-point hypotheses, 200 trials, residual threshold
  0.1 m) for both ground rounds; ``DBSCAN`` again on the non-ground points; one
  :func:`oyster.labelers.boxfit.fit_lshape` call per cluster in a Python loop; the same filters;
* **ours**: ``LABELERS.build("dbscan")`` (grid bounds + few k-NN queries DBSCAN, batched RANSAC,
  batched L-shape).

Printed per set: frames/s of each (median over ``--repeat`` runs of every frame), the speed ratio,
and the DBSCAN passes alone. Checked on every frame: our first-pass noise mask equals sklearn's,
and on the same non-ground points our clusters (the labeler's and standalone ``dbscan``) have
identical noise labels and adjusted Rand index >= 0.999 against sklearn's. Single-threaded on both
sides (scikit-learn's default ``n_jobs=None``; our k-D tree queries use one worker). Timings are
wall-clock and CPU time; the machine may be shared, so the ratio (both measured in the same run,
frame by frame, interleaved) is the number to read.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

# One thread everywhere (BLAS included), like scikit-learn's default n_jobs=None.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from sklearn.cluster import DBSCAN  # noqa: E402
from sklearn.linear_model import LinearRegression, RANSACRegressor  # noqa: E402
from sklearn.metrics import adjusted_rand_score  # noqa: E402

from oyster.data.sources import build_source  # noqa: E402
from oyster.labelers.boxfit import fit_lshape  # noqa: E402
from oyster.labelers.cluster import cluster_labels, dbscan  # noqa: E402
from oyster.labelers.neighbourhood import non_noise_mask  # noqa: E402
from oyster.registry import LABELERS  # noqa: E402
from oyster.structures import FULL_RANGE  # noqa: E402


def _ransac(pts: np.ndarray, seed: int) -> np.ndarray:
    model = RANSACRegressor(
        LinearRegression(), min_samples=3, residual_threshold=0.1, max_trials=200,
        random_state=seed,
    ).fit(pts[:, :2], pts[:, 2])
    est = model.estimator_
    return np.array([est.coef_[0], est.coef_[1], est.intercept_])


def reference_label(points: np.ndarray, percentile: float = 50.0, min_points: int = 1000,
                    offset: float = -0.05, margin: float = 0.3) -> np.ndarray:
    """The straightforward pipeline; returns ``(K, 5)`` boxes."""
    pts = points[FULL_RANGE.contains(points)].astype(np.float64)
    first = DBSCAN(eps=0.4, min_samples=8).fit_predict(pts)
    base = pts[first != -1]
    base = base[np.argsort(base[:, 2], kind="stable")]
    ceiling = np.percentile(base[:, 2], percentile)
    cand = base[: max(int(np.searchsorted(base[:, 2], ceiling, side="right")), min_points)]
    plane = _ransac(cand, 0)
    below = cand[cand[:, 2] <= cand[:, 0] * plane[0] + cand[:, 1] * plane[1] + plane[2]]
    plane = _ransac(below, 1)
    plane[2] += offset
    kept = pts[pts[:, 2] > pts[:, 0] * plane[0] + pts[:, 1] * plane[1] + plane[2] + margin]
    labels = DBSCAN(eps=0.4, min_samples=8).fit_predict(kept)
    boxes = []
    for k in range(labels.max() + 1):
        box = fit_lshape(kept[labels == k, :2])
        if box[2] * box[3] >= 0.4 and box[2] <= 15 and box[3] <= 15 and box[3] > 0:
            boxes.append(box)
    return np.asarray(boxes).reshape(-1, 5)


def _median(fn, repeat: int):
    """``((wall s, cpu s), result)``: medians over ``repeat`` calls."""
    wall, cpu, out = [], [], None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return np.array([np.median(wall), np.median(cpu)]), out


def shared_dir() -> Path:
    """The shared data folder: ``$OYSTER_SHARED_DIR`` or ``shared`` beside the checkout."""
    env = os.environ.get("OYSTER_SHARED_DIR")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared"


def real_frames(max_frames: int) -> list:
    """The AV2 sample sweeps (at most ``max_frames``), or ``[]`` when the data is absent."""
    root = shared_dir() / "data" / "av2-sample" / "sensor" / "val"
    if not root.is_dir():
        return []
    source = build_source({"name": "av2", "root": str(root)})
    frames = [source.frame(log, i) for log in source.log_ids()
              for i in range(source.num_frames(log))]
    return frames[:max_frames]


def quality(num_logs: int, frames_per_log: int) -> None:
    """Seed-label recall/AP against the synthetic ground truth (logs 006, 007: the val split)."""
    from oyster.metrics.detection import DetectionMetrics

    source = build_source({"name": "synthetic",
                           "options": {"num_logs": 6 + num_logs,
                                       "frames_per_log": frames_per_log}})
    logs = source.log_ids()[6:]
    for name in ("dbscan", "pp_score"):
        labeler = LABELERS.build(name)
        metric = DetectionMetrics(iou_thresholds=(0.3, 0.5))
        n_frames = n_boxes = 0
        t = time.perf_counter()
        for log in logs:
            if hasattr(labeler, "label_log"):
                preds = labeler.label_log(source, log)
            else:
                preds = [labeler(source.frame(log, i)) for i in range(source.num_frames(log))]
            gts = [source.frame(log, i).gt for i in range(source.num_frames(log))]
            metric.update(preds, gts)
            n_frames += len(preds)
            n_boxes += sum(len(b) for b in preds)
        res = {k: float(v) for k, v in metric.compute().items()}
        print(f"{name}: {n_frames} frames, {n_boxes / n_frames:.1f} boxes/frame, "
              f"{(time.perf_counter() - t) / n_frames:.2f} s/frame")
        for key in ("recall@iou0.3", "recall@iou0.5", "ap@iou0.3", "ap@iou0.5"):
            parts = [f"{rng}: {res.get(f'{key}/{rng}', float('nan')):.3f}"
                     for rng in ("0-40m", "40-80m")]
            print(f"  {key:14s} all: {res.get(key, float('nan')):.3f}  " + "  ".join(parts))


def compare(name: str, frames: list, percentile: float, repeat: int) -> None:
    """Label ``frames`` with both pipelines, check exactness, print speeds and ratios."""
    labeler = LABELERS.build("dbscan", ground_percentile=percentile)
    # Warm-up (lazy imports, allocator, lookup tables) so no timed frame is penalised.
    labeler(frames[0])
    reference_label(frames[0].points, percentile=percentile)
    t_ours, t_ref, t_db_ours, t_db_reuse, t_db_ref = (np.zeros(2) for _ in range(5))
    n_points, aris = [], []
    n_boxes_ours = n_boxes_ref = 0
    for f in frames:
        pts = f.points[FULL_RANGE.contains(f.points)].astype(np.float64)
        n_points.append(len(pts))
        ours_t, ref_t = [], []
        for _ in range(repeat):  # interleaved, so both see the same machine load
            dt, boxes = _median(lambda f=f: labeler(f), 1)
            ours_t.append(dt)
            dt, ref_boxes = _median(
                lambda f=f: reference_label(f.points, percentile=percentile), 1)
            ref_t.append(dt)
        t_ours += np.median(ours_t, axis=0)
        t_ref += np.median(ref_t, axis=0)
        n_boxes_ours += len(boxes)
        n_boxes_ref += len(ref_boxes)

        # Exactness checks (untimed), and the DBSCAN passes alone (timed separately).
        sk_first = DBSCAN(eps=0.4, min_samples=8).fit_predict(pts)
        assert np.array_equal(non_noise_mask(pts), sk_first != -1), f"{f.where}: pass-1 noise"
        kept, labels, ground = labeler.cluster_points(f.points)  # the labeler's own clusters
        d_ours, ours = _median(lambda kept=kept: dbscan(kept), repeat)
        d_reuse, _ = _median(
            lambda g=ground: cluster_labels(g.first_pass.subset(g.non_ground)), repeat
        )
        d_ref, ref = _median(lambda kept=kept: DBSCAN(eps=0.4, min_samples=8).fit_predict(kept),
                             repeat)
        t_db_ours += d_ours
        t_db_reuse += d_reuse
        t_db_ref += d_ref
        for what, lab in (("labeler", labels), ("dbscan()", ours)):
            assert np.array_equal(lab == -1, ref == -1), f"{f.where}: {what} pass-2 noise differs"
            ari = adjusted_rand_score(ref, lab)
            assert ari >= 0.999, f"{f.where}: {what} ARI {ari}"
            aris.append(ari)

    n = len(frames)

    def rate(t: np.ndarray) -> str:
        return (f"{n / t[0]:6.2f} frames/s ({1000 * t[0] / n:7.1f} ms/frame wall, "
                f"{1000 * t[1] / n:7.1f} ms/frame CPU)")

    print(f"[{name}] {n} frames, {np.mean(n_points):.0f} points per frame in the 0-80 m region, "
          f"ground percentile {percentile:g}, median of {repeat} runs")
    print(f"  reference (sklearn DBSCAN + RANSACRegressor + per-cluster loop): {rate(t_ref)}, "
          f"{n_boxes_ref / n:.1f} boxes/frame")
    print(f"  ours (LABELERS.build('dbscan')):                                 {rate(t_ours)}, "
          f"{n_boxes_ours / n:.1f} boxes/frame")
    print(f"  speed-up: {t_ref[0] / t_ours[0]:.1f}x wall, {t_ref[1] / t_ours[1]:.1f}x CPU")
    print(f"  second-pass DBSCAN alone (same non-ground points): sklearn "
          f"{1000 * t_db_ref[0] / n:.1f} ms/frame; ours standalone dbscan() "
          f"{1000 * t_db_ours[0] / n:.1f} ms/frame ({t_db_ref[0] / t_db_ours[0]:.1f}x wall, "
          f"{t_db_ref[1] / t_db_ours[1]:.1f}x CPU); ours reusing the first pass "
          f"{1000 * t_db_reuse[0] / n:.1f} ms/frame ({t_db_ref[0] / t_db_reuse[0]:.1f}x wall, "
          f"{t_db_ref[1] / t_db_reuse[1]:.1f}x CPU)")
    print(f"  exactness: pass-1 noise identical on {n}/{n} frames; pass-2 (the labeler's clusters "
          f"and standalone dbscan()) noise identical, ARI min {min(aris):.6f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", type=int, default=3, help="synthetic logs")
    ap.add_argument("--frames", type=int, default=2, help="synthetic frames per log")
    ap.add_argument("--real-frames", type=int, default=2, help="AV2 sweeps (at most)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quality", action="store_true", help="seed-label quality instead of speed")
    args = ap.parse_args()
    if args.quality:
        quality(args.logs, args.frames)
        return

    real = real_frames(args.real_frames)
    if real:
        compare("real: AV2 sample", real, 30.0, args.repeat)
    else:
        print(f"[real] skipped: no AV2 sample under {shared_dir()} (set OYSTER_SHARED_DIR)")
    source = build_source({"name": "synthetic", "options": {"num_logs": args.logs}})
    frames = [source.frame(log, 10 * j) for log in source.log_ids() for j in range(args.frames)]
    compare("synthetic", frames, 50.0, args.repeat)


if __name__ == "__main__":
    main()
