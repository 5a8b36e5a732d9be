"""``oyster export``: pseudo-labels as AV2 annotations or KITTI label files."""

from __future__ import annotations

from typing import Literal


def export(
    labels: str,
    format: Literal["av2", "kitti"],
    out: str,
    config: str | None = None,
    logs: list[str] | None = None,
    default_category: str | None = None,
    default_height: float = 1.6,
    min_score: float = 0.0,
    ignored: Literal["drop", "keep"] = "drop",
    count_points: bool | None = None,
) -> dict[str, int]:
    """Export a label store for other detectors (OpenPCDet, mmdetection3d, the AV2 devkit).

    ``--format av2`` writes ``out/<log>/annotations.feather`` per log, with AV2's columns, in AV2's
    egovehicle frame (for the av2 source: the exact inverse of its origin shift, so the av2 source
    reads the boxes back unchanged). ``--format kitti`` writes ``out/<log>/label_2/<frame>.txt``
    (KITTI's 16 fields, camera convention) and ``calib/<frame>.txt`` per frame. Conventions:
    docs/byod.md. ``out`` is replaced whole (no file of an earlier export survives); it must be
    new, empty or an earlier export's folder, and not the label store itself.

    Args:
        labels: label store folder (e.g. runs/NAME/round_2/labels).
        format: av2 or kitti.
        out: output folder.
        config: experiment config (YAML) whose data source the labels were made on: gives the
            timestamps, AV2's calibration and the points for num_interior_pts. Optional.
        logs: log ids to export (default: every log of the store).
        default_category: class of boxes without a label (REGULAR_VEHICLE for av2, Car for kitti).
        default_height: height (m) of boxes without one; their centre is put at h/2 (on the
            ground).
        min_score: leave out boxes scoring lower, in [0, 1].
        ignored: drop or keep the boxes flagged ignore (short tracklets).
        count_points: count each box's interior points for AV2 (needs --config); default: when
            --config is given.
    """
    from oyster.export import check_export_target, export_store
    from oyster.outputs import check_not_input, check_output_dir

    check_not_input("oyster export", {"--labels": labels}, {"--out": out})
    check_output_dir(out, "--out", "oyster export")
    check_export_target(out)
    source = None
    if config is not None:
        from oyster.config import source_spec
        from oyster.data.sources.base import build_source
        from oyster.selftrain.config import check_config_file

        # The whole config, as `oyster fit` reads it (an unknown or mistyped key is an error).
        check_config_file(config)
        source = build_source(source_spec(config))
    summary = export_store(labels, format, out, source=source, logs=logs,
                           default_category=default_category, default_height=default_height,
                           min_score=min_score, ignored=ignored, count_points=count_points)
    print(f"oyster export: {summary['boxes']} boxes in {summary['frames']} frames of "
          f"{summary['logs']} log(s) written to {out} ({format})")
    return summary
