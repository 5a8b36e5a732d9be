"""``oyster refine``: track pseudo-labels, ignore short tracklets and refine long ones."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from oyster.errors import ConfigError, DataError


def _log_poses(source: Any, log_id: str, frames: np.ndarray, labels: str) -> np.ndarray:
    """``(F, 4, 4)`` poses of the label file's frames (its frame indices into the source's log)."""
    try:
        poses = np.asarray(source.poses(log_id), dtype=np.float64)
    except DataError as exc:
        raise DataError(f"labels {labels!r}, log {log_id!r}: no poses in the config's source: "
                        f"{exc}") from exc
    if len(frames) and (frames.min() < 0 or frames.max() >= len(poses)):
        raise DataError(
            f"labels {labels!r}, log {log_id!r}: frame indices {int(frames.min())}.."
            f"{int(frames.max())} but the source has {len(poses)} poses for this log"
        )
    return poses[frames]


def min_frames_for_kept(q: float) -> int:
    """The fewest frames a log needs for any of its boxes to reach m̃ >= ``q``.

    A box's consistency is the length of its tracklet *before* it joined (in the longer of the
    two directions), so a log of ``T`` frames gives at most m̃ = T - 1: with fewer than
    ``ceil(q) + 1`` frames the short-tracklet filter ignores every box.
    """
    return max(int(math.ceil(q)), 0) + 1


def refine(
    labels: str,
    out: str | None = None,
    config: str | None = None,
    short_filter: bool = True,
    long_refine: bool = True,
    q: float = 6.0,
    percentile: float = 100.0,
    tracker: str = "greedy",
    logs: list[str] | None = None,
    picture: str | None = None,
    log: str | None = None,
    every: int = 1,
    picture_gt: bool = False,
) -> dict[str, dict[str, float]]:
    """Track pseudo-labels in both directions, ignore short tracklets, refine long ones.

    Reads the label store ``labels`` (one Parquet file per log), tracks each log in world
    coordinates (poses from the experiment ``config``'s source), marks boxes with temporal
    consistency m̃ < q as ignored (``--no-short-filter`` to skip; a log with at most q frames
    cannot reach m̃ >= q, so all its boxes are ignored, with a warning), gives the boxes of long
    tracklets their tracklet's percentile size, anchored at the corner nearest the ego
    (``--no-long-refine`` to skip), and writes the store ``out`` with ``track_id``,
    ``consistency`` and ``ignore`` filled. ``--picture P.png --log L`` also draws log L's
    tracklets over time in BEV (``--out`` may then be left out).

    Args:
        labels: input label store folder (e.g. runs/NAME/round_0).
        out: output label store folder (e.g. runs/NAME/round_0_refined).
        config: experiment config (YAML) whose data source gives each log's poses.
        short_filter: mark boxes with m̃ < q as ignored.
        long_refine: resize long-tracklet boxes to the tracklet's percentile size.
        q: temporal consistency threshold (paper: 6).
        percentile: size percentile r of long tracklets (paper: 100 PandaSet, 95 AV2).
        tracker: registered tracker (greedy, hungarian).
        logs: only these logs (default: every log in the store).
        picture: write a PNG of one log's tracklets here.
        log: the log to draw (default: the first one processed).
        every: draw every n-th frame only.
        picture_gt: also draw the ground truth (loads the log's frames from the source).

    Returns:
        per log: ``boxes``, ``ignored`` (fraction), ``tracklets``.
    """
    from tqdm import tqdm

    from oyster.config import source_spec
    from oyster.data.sources.base import build_source
    from oyster.labelstore import LabelStore
    from oyster.refine import apply_refinement
    from oyster.tracking import attach_tracks, track_log

    if out is None and picture is None:
        raise ConfigError("oyster refine: give --out (refined labels) and/or --picture (a PNG)")
    if config is None:
        raise ConfigError(
            "oyster refine: --config is required: tracking runs in world coordinates and the "
            "poses of each log come from the config's data source"
        )
    store = LabelStore(labels)
    available = store.logs()
    if not available:
        raise DataError(f"oyster refine: no label files (*.parquet) in {labels!r}")
    chosen = available if logs is None else list(logs)
    unknown = [x for x in chosen if x not in available]
    if unknown:
        raise DataError(f"oyster refine: logs {unknown} have no labels in {labels!r} "
                        f"(it has {available[:10]})")
    if picture is not None:
        log = log or chosen[0]
        if log not in available:
            raise DataError(f"oyster refine: --log {log!r} has no labels in {labels!r}")
        if out is None:
            chosen = [log]
    source = build_source(source_spec(config))
    dest = LabelStore(out) if out is not None else None
    summary: dict[str, dict[str, float]] = {}
    for log_id in tqdm(chosen, desc="refine", unit="log"):
        meta = store.metadata(log_id)
        boxes = store.read(log_id)
        frames = np.asarray(meta["frame_indices"], dtype=np.int64)
        poses = _log_poses(source, log_id, frames, labels)
        tracks = track_log(boxes, poses, tracker, log_id=log_id)
        refined = apply_refinement(attach_tracks(boxes, tracks), short_filter=short_filter,
                                   long_refine=long_refine, q=q, percentile=percentile)
        if short_filter and len(boxes) < min_frames_for_kept(q) and any(len(b) for b in boxes):
            tqdm.write(f"oyster refine: warning: log {log_id!r} has {len(boxes)} labelled "
                       f"frame(s), fewer than the {min_frames_for_kept(q)} a tracklet needs to "
                       f"reach m̃ >= q = {q:g}: every box of this log is marked ignored (label "
                       f"more frames, lower --q or pass --no-short-filter)", file=sys.stderr)
        if dest is not None:
            src = meta.get("source")
            dest.write(log_id, refined, timestamps_ns=meta.get("timestamps_ns"),
                       frame_indices=frames, round=meta.get("round"),
                       source=f"{src}+refine" if src else "refine")
        n = sum(len(b) for b in refined)
        ign = sum(int(b.get("ignore", np.zeros(0, bool)).sum()) for b in refined)
        ids = {int(i) for b in refined for i in b.get("track_id", [])}
        summary[log_id] = {"boxes": float(n), "ignored": ign / n if n else 0.0,
                           "tracklets": float(len(ids))}
        if picture is not None and log_id == log:
            from oyster.tracking.figure import save_tracklet_png

            gt = None
            if picture_gt:
                gt = [source.frame(log_id, int(i)).gt for i in frames]
            save_tracklet_png(picture, refined, poses, tracks=tracks, gt_per_frame=gt,
                              every=every, title=f"{log_id}: {len(ids)} tracklets, "
                              f"{ign}/{n} boxes ignored (m̃ < {q:g})")
    total = sum(s["boxes"] for s in summary.values())
    ignored = sum(s["boxes"] * s["ignored"] for s in summary.values())
    where = f" -> {str(Path(out))!r}" if out is not None else ""
    print(f"oyster refine: {len(summary)} logs, {int(total)} boxes, "
          f"{int(ignored)} ignored{where}" + (f"; picture {picture!r}" if picture else ""))
    return summary
