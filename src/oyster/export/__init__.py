"""Pseudo-labels for other detectors: Argoverse 2 ``annotations.feather`` and KITTI label files.

:func:`export_store` converts a whole :class:`~oyster.labelstore.LabelStore` (``oyster export``);
``oyster.export.av2`` and ``oyster.export.kitti`` hold the per-log writers, the frame conventions
(module docstrings, ``docs/byod.md``) and a KITTI reader for round trips.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from oyster.export.common import DEFAULT_HEIGHT, check_choice, read_log

FORMATS = ("av2", "kitti")
#: The file that marks a folder as written by :func:`export_store` (so that exporting again
#: may replace it whole, and a folder of other files is never deleted).
MARKER = ".oyster-export.json"


def check_export_target(out: str | os.PathLike[str]) -> Path:
    """``out`` as a Path, if an export may replace it: absent, an empty folder, or a folder an
    earlier export filled (it holds :data:`MARKER`).

    Raises:
        OutputError: naming ``out``, when it is a file or a folder of other files.
    """
    from oyster.errors import OutputError

    out = Path(out)
    if out.is_dir() and not (out / MARKER).is_file():
        others = sorted(p.name for p in out.iterdir())
        if others:
            raise OutputError(
                f"export: --out {str(out)!r} already holds files that no oyster export wrote "
                f"(no {MARKER}; found {others[:5]}{' …' if len(others) > 5 else ''}); an export "
                "replaces its --out whole: give a new or empty folder")
    elif out.exists() and not out.is_dir():
        raise OutputError(f"export: --out {str(out)!r} exists and is a file, not a folder")
    return out


def export_store(labels: str | Path, format: str, out: str | Path, source: Any = None,
                 logs: list[str] | None = None, default_category: str | None = None,
                 default_height: float = DEFAULT_HEIGHT, min_score: float = 0.0,
                 ignored: str = "drop", count_points: bool | None = None,
                 progress: bool = True) -> dict[str, int]:
    """Export every log of the store ``labels`` (or ``logs``) to ``out`` in ``format``.

    The export is written into a hidden sibling folder and replaces ``out`` whole when it is
    complete (:func:`oyster.atomic.replacing_dir`): no file of an earlier export survives, and an
    interrupted export leaves the earlier one as it was. ``out`` must be absent, empty, or an
    earlier export (it holds :data:`MARKER`): a folder of other files is refused, never deleted.

    Args:
        labels: LabelStore directory.
        format: ``"av2"`` (``out/<log>/annotations.feather``) or ``"kitti"``
            (``out/<log>/label_2/<frame>.txt`` + ``calib/``).
        out: output folder (replaced whole).
        source: the data source the labels were made on (optional): timestamps, the AV2
            calibration offset, the points counted for ``num_interior_pts``.
        logs: log ids to export (default: all of the store).
        default_category: class name of boxes without a label (``REGULAR_VEHICLE`` / ``Car``).
        default_height: ``h`` (m) of boxes without one; their ``z`` is ``h / 2``.
        min_score: boxes scoring lower are left out; in [0, 1] (scores are).
        ignored: ``"drop"`` leaves out boxes flagged ``ignore``; ``"keep"`` exports them.
        count_points: count the points inside each box for AV2; None (default): when a
            ``source`` is given. True without a ``source`` is an error (the counts would be 0).

    Returns:
        ``{"logs": logs written, "frames": frames, "boxes": boxes written}``.
    """
    from tqdm import tqdm

    from oyster import __version__
    from oyster.atomic import atomic_write_text, replacing_dir
    from oyster.errors import ConfigError, DataError
    from oyster.export.av2 import export_av2_log
    from oyster.export.common import select
    from oyster.export.kitti import export_kitti_log
    from oyster.labelstore import LabelStore

    check_choice(format, FORMATS, "format")
    check_choice(ignored, ("drop", "keep"), "ignored")
    if isinstance(min_score, bool) or not 0.0 <= float(min_score) <= 1.0:
        raise ConfigError(f"--min_score must be in [0, 1] (box scores are), got {min_score!r}")
    if count_points is None:
        count_points = source is not None
    elif count_points and source is None and format == "av2":
        raise ConfigError("--count_points true needs --config: the points counted for "
                          "num_interior_pts come from the config's data source (without it every "
                          "count would be 0); give --config, or --count_points false")
    out = check_export_target(out)
    store = LabelStore(labels)
    present = store.logs()
    if not present:
        raise DataError(f"export: {str(labels)!r} holds no label files (*.parquet)")
    wanted = list(present if logs is None else logs)
    missing = [x for x in wanted if x not in present]
    if missing:
        raise DataError(f"export: no labels for log(s) {missing} in {str(labels)!r}; "
                        f"logs present: {present[:10]}")
    summary = {"logs": 0, "frames": 0, "boxes": 0}
    with replacing_dir(out) as staged:
        for log_id in tqdm(wanted, desc=f"export ({format})", unit="log", disable=not progress):
            log = read_log(store, log_id)
            if format == "av2":
                export_av2_log(log, staged, source, default_category or "REGULAR_VEHICLE",
                               default_height, min_score, ignored, count_points)
            else:
                export_kitti_log(log, staged, default_category or "Car", default_height,
                                 min_score, ignored)
            summary["logs"] += 1
            summary["frames"] += len(log.frames)
            summary["boxes"] += sum(len(select(b, min_score, ignored)) for b in log.boxes)
        marker = {"format": format, "labels": str(labels), "oyster": __version__, **summary,
                  "log_ids": wanted}
        atomic_write_text(staged / MARKER, json.dumps(marker, indent=2) + "\n")
    return summary


__all__ = ["FORMATS", "DEFAULT_HEIGHT", "MARKER", "check_export_target", "export_store"]
