"""Seed-label recall of several labelers side by side, on the logs of a config's source.

Every labeler labels the same logs (``oyster.labelers.base.label_log``, with the parameters that
``oyster label`` would use: :func:`oyster.selftrain.settings.labeler_params_for`); the boxes are
scored as ``oyster evaluate`` scores a label store
(:func:`oyster.selftrain.evaluate.evaluate_store`: the config's evaluation rule
``oyster.groundtruth.EvaluatedGroundTruth``, the grid's region, 100 boxes per frame, every seed
box scoring 1.0; the script checks that its overall numbers equal ``evaluate_store``'s).
Printed, in percent: recall at BEV IoU 0.3 / 0.5 / 0.7 and at ΔDTC 1.5 m, over all counted
ground truth and, when the ground truth has track ids, over its moving and its static boxes (the
other kind ignored: a box on it is neither a hit nor a false positive), plus boxes per frame and
*clutter*: the share of the seed boxes in the region whose BEV IoU is below 0.1 with every
annotated box of any class (counted or not), i.e. boxes on background. A second table gives the
box size errors of each labeler's boxes matched to vehicles at BEV IoU >= 0.3 within 40 m of the
sensor (the part of the region with |x| <= 40 m), over all, moving and static vehicles
(:class:`oyster.metrics.box_error.BoxErrors`: medians of |Δl|, |Δw|, |Δyaw| after writing both
boxes with l >= w, and the share off by > 45°).

A ground-truth box is *moving* when its track's world-frame centre moves faster than
``--moving-speed`` (0.5 m/s) between the neighbouring frames where the track is annotated
(central difference; one-sided at the ends); a track annotated in one frame only is in neither
subset. ``--cluster-stats`` also prints, for ``pp_score`` labelers, the score-graph clusters per
frame before and after the box filters (size quantiles, the largest cluster's BEV extent,
persistent clusters). ``--filter-gt`` applies MODEST's persistence filter
(:func:`oyster.labelers.persistence.persistence_filter`, the ``pp_score`` labeler's window, radius
and ground removal) to the counted ground-truth boxes themselves and prints the share it keeps, per
subset and cut: what MODEST's self-training rounds would keep of perfect pseudo-labels.

Examples::

    python benchmarks/seed_recall.py                        # synthetic val logs, 3 labelers
    python benchmarks/seed_recall.py --config configs/synthetic.yaml --logs synth-006 \\
        --labelers dbscan pp_score pp_score:keep=ephemeral --frames 20 --cluster-stats
    python benchmarks/seed_recall.py --labelers --filter-gt --frames 20   # the filter on the GT

A labeler is ``NAME`` or ``NAME:KEY=VALUE[,KEY=VALUE...]`` (values read as YAML: numbers,
strings, lists), e.g. ``pp_score:keep=ephemeral,persistence_percentile=50``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from oyster.structures import Boxes

DEFAULT_LABELERS = ("dbscan", "pp_score", "pp_score:keep=ephemeral")
SUBSETS = ("all", "moving", "static")
KEYS = (("R@IoU0.3", "recall@iou0.3"), ("R@IoU0.5", "recall@iou0.5"),
        ("R@IoU0.7", "recall@iou0.7"), ("R@dDTC1.5", "recall@dtc1.5"))


def parse_labeler(spec: str) -> tuple[str, dict[str, Any]]:
    """``"pp_score:keep=ephemeral,region=[-80,80,-40,40]"`` -> ``("pp_score", {...})``.

    Items are split at the commas outside brackets, so list values keep theirs.
    """
    import yaml

    name, _, rest = spec.partition(":")
    items, depth, start = [], 0, 0
    for i, ch in enumerate(rest):
        depth += {"[": 1, "{": 1, "]": -1, "}": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            items.append(rest[start:i])
            start = i + 1
    items.append(rest[start:])
    params: dict[str, Any] = {}
    for item in filter(None, items):
        key, eq, value = item.partition("=")
        if not eq:
            raise SystemExit(f"--labelers {spec!r}: expected KEY=VALUE, got {item!r}")
        params[key.strip()] = yaml.safe_load(value)
    return name, params


class FirstFrames:
    """A source restricted to the first ``n`` frames of every log (for quick runs)."""

    def __init__(self, source: Any, n: int | None) -> None:
        self.source, self.n = source, n

    def num_frames(self, log_id: str) -> int:
        total = self.source.num_frames(log_id)
        return total if self.n is None else min(total, self.n)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.source, name)


def central_speeds(times_s: np.ndarray, track: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Per observation, the speed (m/s) of its track between the track's neighbouring
    observations in time (central difference; one-sided at the ends).

    Args:
        times_s: ``(N,) float64`` observation times, seconds.
        track: ``(N,)`` track ids.
        xy: ``(N, 2) float64`` world-frame centres, metres.
    Returns:
        ``(N,) float64`` in the input order; NaN for a track observed once.
    """
    order = np.lexsort((times_s, track))
    t, k, p = times_s[order], np.asarray(track)[order], np.asarray(xy, np.float64)[order]
    idx = np.arange(len(order))
    new_track = np.r_[True, k[1:] != k[:-1]] if len(order) else np.zeros(0, bool)
    ends_track = np.r_[k[1:] != k[:-1], True] if len(order) else np.zeros(0, bool)
    lo = np.where(new_track, idx, idx - 1)
    hi = np.where(ends_track, idx, idx + 1)
    speed = np.full(len(order), np.nan)
    seen_twice = lo != hi
    dt = np.maximum(t[hi] - t[lo], 1e-9)
    speed[seen_twice] = (np.linalg.norm(p[hi] - p[lo], axis=1) / dt)[seen_twice]
    out = np.empty(len(order))
    out[order] = speed
    return out


def moving_flags(source: Any, log_id: str, gt: list[Boxes | None],
                 speed: float) -> list[np.ndarray | None]:
    """Per frame, ``(M,)`` int8 per ground-truth box: 1 moving, 0 static, -1 unknown.

    Speeds (:func:`central_speeds`) from the world-frame centres of the track (``track_id``) in
    its neighbouring annotated frames, with the source's poses and timestamps; None for frames
    without ground truth or track ids.
    """
    times = np.asarray(source.timestamps(log_id), dtype=np.float64)[: len(gt)] * 1e-9
    frames, tracks, centres = [], [], []
    for i, g in enumerate(gt):
        if g is None or g.track_id is None or not len(g):
            continue
        pose = source.frame(log_id, i).pose
        xy1 = np.column_stack([g.x, g.y, np.zeros(len(g)), np.ones(len(g))]) @ pose.T
        frames.append(np.full(len(g), i))
        tracks.append(np.asarray(g.track_id, np.int64))
        centres.append(xy1[:, :2])
    flags = np.zeros(0, np.int8)
    if frames:
        frame = np.concatenate(frames)
        v = central_speeds(times[frame], np.concatenate(tracks), np.concatenate(centres))
        flags = np.where(np.isnan(v), -1, v > speed).astype(np.int8)
    out: list[np.ndarray | None] = []
    at = 0
    for g in gt:
        if g is None or g.track_id is None:
            out.append(None)
            continue
        out.append(flags[at:at + len(g)])
        at += len(g)
    return out


def clutter_share(preds: dict[str, list[Boxes]], gt: dict[str, list[Boxes | None]],
                  region: Any) -> float:
    """% of the boxes in ``region`` with BEV IoU < 0.1 against every GT box (any class)."""
    from oyster.geometry import bev_iou

    total = background = 0
    for b, g in frame_pairs(preds, gt):
        b = b[region.contains(np.column_stack([b.x, b.y]))]
        if not len(b):
            continue
        best = bev_iou(b.bev, g.bev).max(axis=1) if len(g) else np.zeros(len(b))
        total += len(b)
        background += int((best < 0.1).sum())
    return 100.0 * background / total if total else float("nan")


def subset_mask(flags: np.ndarray | None, subset: str, n: int) -> np.ndarray:
    """``(n,) bool``: the boxes in ``subset`` ("all", "moving", "static") by their motion flags
    (:func:`moving_flags`: 1, 0, -1 unknown); without flags only "all" holds any."""
    if subset == "all":
        return np.ones(n, bool)
    if flags is None:
        return np.zeros(n, bool)
    return flags == (1 if subset == "moving" else 0)


def subset_gt(g: Boxes, flags: np.ndarray | None, subset: str) -> Boxes | None:
    """``g`` with the boxes outside ``subset`` ("all", "moving", "static") flagged ``ignore``
    (neither a hit nor a false positive); None when a subset is asked and ``flags`` is None."""
    if subset == "all":
        return g
    if flags is None:
        return None
    ignore = g.ignore if g.ignore is not None else np.zeros(len(g), bool)
    return g.with_columns(ignore=ignore | ~subset_mask(flags, subset, len(g)))


def frame_pairs(preds: dict[str, list[Boxes]], gt: dict[str, list[Boxes | None]],
                motion: dict[str, list[np.ndarray | None]] | None = None,
                subset: str = "all") -> list[tuple[Boxes, Boxes]] | None:
    """``(boxes, ground truth)`` of every frame with ground truth, the ground truth restricted to
    ``subset`` (:func:`subset_gt`); None when a subset is asked and a frame has no motion flags."""
    out = []
    for log_id, frames in preds.items():
        for i, g in enumerate(gt[log_id]):
            if g is None:
                continue
            g = subset_gt(g, None if motion is None else motion[log_id][i], subset)
            if g is None:
                return None
            out.append((frames[i], g))
    return out


def near_box_errors(preds: dict[str, list[Boxes]], gt: dict[str, list[Boxes | None]],
                    motion: dict[str, list[np.ndarray | None]], subset: str,
                    region: Any) -> dict[str, float] | None:
    """``BoxErrors`` (vehicles, IoU 0.3, every box) over the part of ``region`` with |x| <= 40 m.

    ``subset``: "all", or "moving" / "static" (:func:`subset_gt`); None when the ground truth
    has no motion flags.
    """
    from oyster.metrics.box_error import BoxErrors
    from oyster.structures import Region

    near = Region(max(region.x_min, -40.0), min(region.x_max, 40.0), region.y_min, region.y_max)
    errors = BoxErrors(iou=0.3, region=near)
    pairs = frame_pairs(preds, gt, motion, subset)
    if pairs is None:
        return None
    for b, g in pairs:
        errors.update(b, g)
    return errors.compute()


def score(preds: dict[str, list[Boxes]], gt: dict[str, list[Boxes | None]],
          motion: dict[str, list[np.ndarray | None]], subset: str, region: Any,
          max_detections: int) -> dict[str, float] | None:
    """``DetectionMetrics`` results of ``preds`` on the ``subset`` of the ground truth."""
    from oyster.metrics import DetectionMetrics

    metric = DetectionMetrics(region=region, max_detections=max_detections, sync_on_compute=False)
    pairs = frame_pairs(preds, gt, motion, subset)
    if not pairs:
        return None
    scored = [b if "score" in b else b.with_columns(score=np.ones(len(b), np.float32))
              for b, _ in pairs]
    metric.update(scored, [g for _, g in pairs])
    return {k: float(v) for k, v in metric.compute().items()}


def cluster_stats(labeler: Any, source: Any, log_id: str) -> dict[str, float]:
    """Score-graph clusters of a ``pp_score`` labeler on every frame of ``log_id``."""
    n = source.num_frames(log_id)
    prepared: dict[int, tuple] = {}
    sizes, extents, n_clusters, n_persistent, n_boxes = [], [], [], [], []
    for i in range(n):
        window = labeler.window_indices(i, list(range(n)))
        for j in window:
            if j not in prepared:
                f = source.frame(log_id, j)
                prepared[j] = (*labeler.non_ground(f), f.pose)
        for j in [j for j in prepared if j < min(window)]:
            del prepared[j]
        pts, fit, _ = prepared[i]
        _, labels, persistent = labeler.cluster_window(prepared[i],
                                                       [prepared[j] for j in window if j != i])
        k = len(persistent)
        n_clusters.append(k)
        n_persistent.append(int(persistent.sum()))
        if k:
            size = np.bincount(labels[labels >= 0], minlength=k)
            sizes.append(size)
            big = int(np.argmax(size))
            xy = pts[labels == big, :2]
            extents.append(float(np.max(xy.max(0) - xy.min(0))))
        n_boxes.append(len(labeler.cluster_boxes(pts, labels, fit)))
    all_sizes = np.concatenate(sizes) if sizes else np.zeros(1)
    return {
        "clusters/frame": float(np.mean(n_clusters)),
        "persistent/frame": float(np.mean(n_persistent)),
        "boxes (all clusters)/frame": float(np.mean(n_boxes)),
        "size p50": float(np.percentile(all_sizes, 50)),
        "size p90": float(np.percentile(all_sizes, 90)),
        "size max": float(all_sizes.max()),
        "largest cluster extent p50 (m)": float(np.median(extents)) if extents else float("nan"),
        "largest cluster extent max (m)": float(np.max(extents)) if extents else float("nan"),
    }


def filter_gt_shares(cfg: Any, source: Any, logs: list[str], gt: dict[str, list[Boxes | None]],
                     motion: dict[str, list[np.ndarray | None]], counted: Any,
                     given: dict[str, Any], cuts: tuple[float, ...]) -> list[str]:
    """Markdown rows: the share (%) of counted GT boxes that MODEST's filter keeps, per cut.

    ``counted(g)`` is the ``(M,)`` bool mask of the boxes the metrics count (the evaluation rule
    already ignores boxes without points); a box without non-ground points is kept, as the
    filter keeps it. The filter's PP scores are computed once per frame (a temporary score
    cache) and every cut reuses them.
    """
    from oyster.labelers.persistence import persistence_filter
    from oyster.labelers.score_cache import ScoreCache
    from oyster.selftrain.settings import labeler_params_for

    params = labeler_params_for(cfg, "pp_score", given)
    kept: dict[float, dict[str, list[int]]] = {c: {s: [0, 0] for s in SUBSETS} for c in cuts}
    with tempfile.TemporaryDirectory() as tmp:
        cache = ScoreCache(tmp)
        for log in logs:
            frames = [i for i, g in enumerate(gt[log]) if g is not None]
            boxes, flags_of = [], []
            for i in frames:
                g = gt[log][i]
                if g.track_id is None:
                    raise SystemExit(f"--filter-gt: log {log} frame {i}: ground truth without "
                                     "track_id (needed to tell the kept boxes)")
                mask = counted(g)
                boxes.append(g[mask])
                flags_of.append(None if motion[log][i] is None else motion[log][i][mask])
            for cut in cuts:
                out = persistence_filter(source, log, np.asarray(frames), boxes, params,
                                         threshold=cut, score_cache=cache)
                for b, flags, k in zip(boxes, flags_of, out, strict=True):
                    was_kept = np.isin(b.track_id, k.track_id)
                    for subset in SUBSETS:
                        mask = subset_mask(flags, subset, len(b))
                        kept[cut][subset][0] += int((was_kept & mask).sum())
                        kept[cut][subset][1] += int(mask.sum())
    rows = []
    for cut in cuts:
        cells = [f"{100 * k / n:.1f} ({k}/{n})" if n else "-"
                 for k, n in (kept[cut][s] for s in SUBSETS)]
        rows.append(f"| {cut:g} | " + " | ".join(cells) + " |")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/synthetic.yaml", help="experiment config")
    ap.add_argument("--logs", nargs="+", default=None,
                    help="log ids (default: the config's 'val' split, else every log)")
    ap.add_argument("--labelers", nargs="*", default=list(DEFAULT_LABELERS),
                    help="NAME or NAME:KEY=VALUE,... (default: %(default)s)")
    ap.add_argument("--frames", type=int, default=None, help="first N frames of each log only")
    ap.add_argument("--max-detections", type=int, default=100)
    ap.add_argument("--moving-speed", type=float, default=0.5,
                    help="m/s above which a ground-truth box is moving (default 0.5)")
    ap.add_argument("--cluster-stats", action="store_true",
                    help="also print pp_score cluster statistics (clusters, sizes, extents)")
    ap.add_argument("--filter-gt", nargs="?", const="", default=None, metavar="KEY=VALUE,...",
                    help="also apply MODEST's persistence filter to the ground truth (pp_score "
                         "parameters, e.g. window=2) and print the share it keeps")
    ap.add_argument("--cuts", nargs="+", type=float, default=[0.7],
                    help="persistence cuts for --filter-gt (default 0.7, MODEST's)")
    args = ap.parse_args(argv)

    from oyster.commands.evaluate import _region
    from oyster.config import evaluated_gt, load_config, source_spec, splits
    from oyster.data.sources.base import build_source
    from oyster.labelers.base import label_log
    from oyster.labelstore import LabelStore
    from oyster.registry import LABELERS
    from oyster.selftrain.evaluate import GroundTruthCache, evaluate_store
    from oyster.selftrain.settings import labeler_params_for

    cfg = load_config(args.config)
    full = build_source(source_spec(cfg))
    by_split = splits(cfg, full)
    logs = args.logs or by_split.get("val") or full.log_ids()
    source = FirstFrames(full, args.frames)
    region = _region(cfg)
    gt_cache = GroundTruthCache(source, evaluated_gt(cfg))
    gt = {log: gt_cache.log(log) for log in logs}
    motion = {log: moving_flags(source, log, gt[log], args.moving_speed) for log in logs}
    n_frames = sum(sum(g is not None for g in gt[log]) for log in logs)
    def counted(g: Boxes) -> np.ndarray:
        return ~g.ignore & region.contains(np.column_stack([g.x, g.y]))

    counts = {}
    for subset in SUBSETS:
        c = 0
        for log in logs:
            for i, g in enumerate(gt[log]):
                if g is None:
                    continue
                keep = counted(g)
                if motion[log][i] is not None:
                    keep &= subset_mask(motion[log][i], subset, len(g))
                c += int(keep.sum())
        counts[subset] = c
    print(f"{args.config}: logs {', '.join(logs)}; {n_frames} frames with ground truth; counted "
          f"GT boxes: " + ", ".join(f"{s} {counts[s]}" for s in SUBSETS))

    rows, sizes = [], []
    for spec in args.labelers:
        name, given = parse_labeler(spec)
        params = labeler_params_for(cfg, name, given)
        labeler = LABELERS.build(name, **params)
        t = time.perf_counter()
        preds = {log: label_log(labeler, source, log) for log in logs}
        dt = (time.perf_counter() - t) / max(n_frames, 1)
        n_boxes = sum(len(b) for log in logs for b in preds[log]) / max(n_frames, 1)
        results = {s: score(preds, gt, motion, s, region, args.max_detections) for s in SUBSETS}
        # The "all" numbers must be oyster evaluate's: score a label store the same way.
        with tempfile.TemporaryDirectory() as tmp:
            store = LabelStore(Path(tmp))
            for log in logs:
                store.write(log, preds[log], source=name)
            ref = evaluate_store(tmp, logs, gt_cache, region, args.max_detections)
        for _, key in KEYS:
            a, b = results["all"][key], ref[key]
            assert abs(a - b) < 1e-6 or (np.isnan(a) and np.isnan(b)), (spec, key, a, b)
        rows.append((spec, n_boxes, clutter_share(preds, gt, region), dt, results))
        sizes += [(spec, subset, near_box_errors(preds, gt, motion, subset, region))
                  for subset in SUBSETS]
        if args.cluster_stats and hasattr(labeler, "cluster_window"):
            for log in logs:
                stats = cluster_stats(labeler, source, log)
                print(f"{spec} clusters on {log}: "
                      + ", ".join(f"{k} {v:.1f}" for k, v in stats.items()))

    head = ["labeler", "GT subset", *[k for k, _ in KEYS], "R@IoU0.3 0-40m", "R@IoU0.3 40-80m",
            "boxes/frame", "clutter %", "s/frame"]
    print()
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for spec, n_boxes, clutter, dt, results in rows:
        for subset in SUBSETS:
            res = results[subset]
            if res is None:
                continue
            vals = [f"{100 * res[key]:.1f}" for _, key in KEYS]
            for bucket in ("0-40m", "40-80m"):
                vals.append(f"{100 * res.get(f'recall@iou0.3/{bucket}', float('nan')):.1f}")
            print(f"| {spec} | {subset} | " + " | ".join(vals)
                  + f" | {n_boxes:.1f} | {clutter:.1f} | {dt:.2f} |")
    if sizes:
        print("\nBox sizes of the boxes matched to vehicles at IoU >= 0.3 within 40 m (medians)")
        print("\n| labeler | GT subset | matched | \\|Δl\\| m | \\|Δw\\| m | \\|Δyaw\\| ° "
              "| \\|Δyaw\\| > 45° % | l m | GT l m |"
              "\n|---|---|---|---|---|---|---|---|---|")
        for spec, subset, e in sizes:
            if e is None:
                continue
            print(f"| {spec} | {subset} | {e['box/matched']:.0f} | {e['box/abs_dl']:.2f} | "
                  f"{e['box/abs_dw']:.2f} | {e['box/abs_dyaw_deg']:.1f} | "
                  f"{100 * e['box/dyaw_over_45']:.1f} | {e['box/l']:.2f} | {e['box/gt_l']:.2f} |")
    if args.filter_gt is not None:
        _, given = parse_labeler(f"pp_score:{args.filter_gt}")
        print(f"\nMODEST's persistence filter on the counted GT boxes "
              f"(pp_score {given or 'defaults'}): share kept, %")
        print("\n| cut | " + " | ".join(SUBSETS) + " |\n|---|" + "---|" * len(SUBSETS))
        for row in filter_gt_shares(cfg, source, logs, gt, motion, counted, given,
                                    tuple(args.cuts)):
            print(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
