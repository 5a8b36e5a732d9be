"""``oyster refine``: track pseudo-labels, ignore short tracklets and refine long ones."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from oyster.errors import ConfigError, DataError

if TYPE_CHECKING:
    from oyster.selftrain.steps import RefinedLog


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
    from oyster.config import source_spec
    from oyster.data.sources.base import build_source
    from oyster.labelstore import LabelStore
    from oyster.outputs import check_not_input, check_output_dir, check_output_file
    from oyster.selftrain.steps import RefineOptions, refine_labels

    if out is None and picture is None:
        raise ConfigError("oyster refine: give --out (refined labels) and/or --picture (a PNG)")
    check_not_input("oyster refine", {"--labels": labels}, {"--out": out, "--picture": picture})
    if out is not None:
        check_output_dir(out, "--out", "oyster refine")
    if picture is not None:
        check_output_file(picture, "--picture", "oyster refine")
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
    # The whole config, as `oyster fit` reads it (an unknown or mistyped key is an error).
    from oyster.selftrain.config import check_config_file

    check_config_file(config)
    source = build_source(source_spec(config))
    options = RefineOptions(tracker=tracker, short_filter=short_filter, long_refine=long_refine,
                            q=q, percentile=percentile)
    summary: dict[str, dict[str, float]] = {}

    def report(log_id: str, result: RefinedLog) -> None:
        refined = result.boxes
        n = sum(len(b) for b in refined)
        ign = sum(int(b.get("ignore", np.zeros(0, bool)).sum()) for b in refined)
        ids = {int(i) for b in refined for i in b.get("track_id", [])}
        summary[log_id] = {"boxes": float(n), "ignored": ign / n if n else 0.0,
                           "tracklets": float(len(ids))}
        if picture is not None and log_id == log:
            from oyster.tracking.figure import save_tracklet_png

            gt = None
            if picture_gt:
                gt = [source.frame(log_id, int(i)).gt for i in result.frames]
            save_tracklet_png(picture, refined, result.poses, tracks=result.tracks,
                              gt_per_frame=gt, every=every,
                              title=f"{log_id}: {len(ids)} tracklets, {ign}/{n} boxes ignored "
                              f"(m̃ < {q:g})")

    refine_labels(source, labels, out, chosen, options, on_log=report, progress=True)
    total = sum(s["boxes"] for s in summary.values())
    ignored = sum(s["boxes"] * s["ignored"] for s in summary.values())
    where = f" -> {str(Path(out))!r}" if out is not None else ""
    print(f"oyster refine: {len(summary)} logs, {int(total)} boxes, "
          f"{int(ignored)} ignored{where}" + (f"; picture {picture!r}" if picture else ""))
    return summary
