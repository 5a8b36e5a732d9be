"""Pseudo-labels as Argoverse 2 Sensor ``annotations.feather`` files, one per log.

Written to ``out/<log_id>/annotations.feather`` with AV2's columns and dtypes::

    timestamp_ns int64        the lidar sweep's timestamp
    track_uuid string         uuid5 of (log, track id); an untracked box gets its own uuid
    category string           AV2 category (REGULAR_VEHICLE, PEDESTRIAN, BICYCLIST, …)
    length_m width_m height_m float32
    qw qx qy qz float32       egovehicle_from_box rotation (a yaw-only quaternion)
    tx_m ty_m tz_m float32    box centre in AV2's egovehicle frame
    num_interior_pts uint32   points of the sweep inside the box (0 without a data source)

Frame: the exact inverse of :class:`oyster.data.sources.av2.AV2Source`. That source moves AV2's
egovehicle origin (the rear-axle centre, about 0.3 m above the road) by a pure translation
``(tx, ty, road_z)``: the up_lidar's x, y (from ``calibration/egovehicle_SE3_sensor.feather``) and
the road's height below it (from the log's ground map, or fitted); the exporter adds the same
translation back, so that reading the exported file with the ``av2``
source gives the store's boxes again. For labels of any other source there is no AV2 calibration
and oyster's ego frame is written as the egovehicle frame (origin on the ground below the sensor).
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import numpy as np

from oyster.atomic import atomic_write
from oyster.export.common import (
    AV2_CATEGORIES,
    DEFAULT_HEIGHT,
    LogLabels,
    heights,
    map_labels,
    resolve_timestamps,
    select,
)
from oyster.structures import Boxes

#: Namespace of the uuid5 track ids (any fixed uuid: the same store always gives the same uuids).
TRACK_NAMESPACE = uuid.UUID("5d3c6a52-0f6b-4b1e-9a35-6f79c0a3e0d1")

ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m",
                      "height_m", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m",
                      "num_interior_pts")


def av2_offset(source: Any, log_id: str) -> np.ndarray:
    """``(3,) float64`` the AV2 egovehicle position of oyster's ego origin for ``log_id``.

    Non-zero only for the ``av2`` source (the up_lidar's ``(tx, ty)`` and the road height below
    it, ``(tx, ty, road_z)`` with ``road_z`` < 0; x, y zero with its
    ``origin_below_sensor=False``); zero for every other source and without one.
    """
    from oyster.data.sources.av2 import AV2Source

    if isinstance(source, AV2Source):
        # The source's own calibration reader, so that the inverse can never drift from it.
        return np.asarray(source._calibration(log_id)[0], dtype=np.float64)
    return np.zeros(3)


def track_uuids(log_id: str, track_id: np.ndarray | None, frame: int) -> list[str]:
    """One uuid string per box: uuid5 of ``log/track`` for ``track_id >= 0``, else of
    ``log/frame/row`` (a box of no track is its own one-frame track)."""
    n = 0 if track_id is None else len(track_id)
    if track_id is None:
        return []
    return [str(uuid.uuid5(TRACK_NAMESPACE, f"{log_id}/{int(t)}" if t >= 0
                           else f"{log_id}/frame{frame}/box{i}"))
            for i, t in zip(range(n), track_id, strict=True)]


def annotations_table(log: LogLabels, timestamps_ns: np.ndarray, offset: np.ndarray,
                      default_category: str = "REGULAR_VEHICLE",
                      default_height: float = DEFAULT_HEIGHT,
                      num_points: list[np.ndarray] | None = None) -> Any:
    """The ``pyarrow.Table`` of one log's ``annotations.feather`` (rows in frame order).

    Args:
        log: the log's boxes, one ``Boxes`` per frame (already filtered), ego frame.
        timestamps_ns: ``(F,) int64`` sweep timestamp per frame.
        offset: ``(3,)`` AV2 egovehicle position of oyster's ego origin (:func:`av2_offset`).
        default_category: category of boxes without a label.
        default_height: ``h`` of boxes without one (m); their ``z`` is ``h / 2``.
        num_points: per frame, ``(N_f,)`` points inside each box; None writes zeros.
    """
    import pyarrow as pa

    counts = np.array([len(b) for b in log.boxes], dtype=np.int64)
    merged = Boxes.concatenate(log.boxes) if counts.sum() else Boxes.empty()
    n = len(merged)
    z, h = heights(merged, default_height)
    yaw = merged.yaw.astype(np.float64)
    uuids: list[str] = []
    for f, b in zip(log.frames, log.boxes, strict=True):
        tid = b.track_id if b.track_id is not None else np.full(len(b), -1, np.int64)
        uuids += track_uuids(log.log_id, tid, int(f))
    npts = (np.concatenate(num_points) if num_points is not None and n
            else np.zeros(n, np.int64))
    f32 = np.float32
    cols = {
        "timestamp_ns": pa.array(np.repeat(timestamps_ns, counts), pa.int64()),
        "track_uuid": pa.array(uuids, pa.string()),
        "category": pa.array(map_labels(merged.label, n, AV2_CATEGORIES, default_category)
                             .tolist(), pa.string()),
        "length_m": pa.array(merged.l.astype(f32)),
        "width_m": pa.array(merged.w.astype(f32)),
        "height_m": pa.array(h.astype(f32)),
        # Yaw-only rotation about +z: q = (cos(yaw/2), 0, 0, sin(yaw/2)).
        "qw": pa.array(np.cos(yaw / 2).astype(f32)),
        "qx": pa.array(np.zeros(n, f32)),
        "qy": pa.array(np.zeros(n, f32)),
        "qz": pa.array(np.sin(yaw / 2).astype(f32)),
        "tx_m": pa.array((merged.x.astype(np.float64) + offset[0]).astype(f32)),
        "ty_m": pa.array((merged.y.astype(np.float64) + offset[1]).astype(f32)),
        "tz_m": pa.array((z + offset[2]).astype(f32)),
        "num_interior_pts": pa.array(np.asarray(npts, np.int64).astype(np.uint32)),
    }
    return pa.table([cols[c] for c in ANNOTATION_COLUMNS], names=list(ANNOTATION_COLUMNS))


def count_interior_points(source: Any, log: LogLabels, default_height: float
                          ) -> list[np.ndarray]:
    """Per frame, ``(N_f,) int64`` points of the source's sweep inside each box (3D, upright)."""
    from oyster.data.sources.base import count_points_in_boxes

    out = []
    for f, b in zip(log.frames, log.boxes, strict=True):
        if len(b) == 0:
            out.append(np.zeros(0, np.int64))
            continue
        z, h = heights(b, default_height)
        boxes7 = np.stack([b.x, b.y, z, b.l, b.w, h, b.yaw], axis=1)
        out.append(count_points_in_boxes(source.frame(log.log_id, int(f)).points, boxes7))
    return out


def export_av2_log(log: LogLabels, out: str | Path, source: Any = None,
                   default_category: str = "REGULAR_VEHICLE",
                   default_height: float = DEFAULT_HEIGHT, min_score: float = 0.0,
                   ignored: str = "drop", count_points: bool = True) -> Path:
    """Write ``out/<log_id>/annotations.feather`` for one log; returns the path.

    ``source`` (optional) gives authoritative timestamps, the AV2 calibration offset and the
    points for ``num_interior_pts`` (``count_points``).
    """
    import pyarrow.feather as feather

    where = f"export av2 {str(out)!r}"
    log = LogLabels(log.log_id, log.frames, log.timestamps_ns,
                    [select(b, min_score, ignored) for b in log.boxes])
    ts = resolve_timestamps(log, source, where)
    npts = (count_interior_points(source, log, default_height)
            if source is not None and count_points else None)
    table = annotations_table(log, ts, av2_offset(source, log.log_id), default_category,
                              default_height, npts)
    path = Path(out) / log.log_id / "annotations.feather"
    # Uncompressed Feather v2, as the AV2 release ships (readable by its devkit and by pandas).
    atomic_write(path, lambda f: feather.write_feather(table, f, compression="uncompressed"))
    return path
