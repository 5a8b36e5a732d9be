"""What the AV2 and KITTI exporters share: class names, default heights, atomic writes, the
per-log view of a label store.

Box heights: pseudo-labels from the BEV detector have no ``z`` / ``h``. Exported boxes then get
``h = default_height`` (1.6 m) and ``z = h / 2``: the box stands on the ground, which is the plane
``z = 0`` of oyster's ego frame (origin on the ground below the sensor).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from oyster.errors import DataError
from oyster.structures import Boxes

#: Height given to boxes without ``h`` (m): a car's, the class the paper's labels mostly are.
DEFAULT_HEIGHT = 1.6

#: oyster's classes → AV2 Sensor categories.
AV2_CATEGORIES: dict[str, str] = {
    "vehicle": "REGULAR_VEHICLE",
    "pedestrian": "PEDESTRIAN",
    "cyclist": "BICYCLIST",
}
#: oyster's classes → KITTI object types.
KITTI_TYPES: dict[str, str] = {
    "vehicle": "Car",
    "pedestrian": "Pedestrian",
    "cyclist": "Cyclist",
}


def map_labels(labels: np.ndarray | None, n: int, table: Mapping[str, str], default: str,
               ) -> np.ndarray:
    """``(n,) object`` class names for another format.

    A label is first reduced to oyster's class (AV2 category names such as ``BOX_TRUCK`` go to
    ``vehicle`` through the AV2 source's class map), then looked up in ``table``; a name neither
    table knows passes through unchanged. Missing or empty labels get ``default``.
    """
    from oyster.data.sources.av2 import CLASS_MAP

    if labels is None:
        return np.full(n, default, dtype=object)
    uniq, inverse = np.unique(np.asarray(labels, dtype=str), return_inverse=True)
    mapped = []
    for name in uniq:  # one lookup per distinct name, not per box
        if not name:
            mapped.append(default)
            continue
        cls = CLASS_MAP.get(name, name)
        mapped.append(table.get(cls, table.get(name, name)))
    return np.asarray(mapped, dtype=object)[inverse.reshape(-1)]


def heights(boxes: Boxes, default_height: float) -> tuple[np.ndarray, np.ndarray]:
    """``(z, h)`` ``(N,) float64``: the boxes' own, else ``h = default_height``, ``z = h / 2``."""
    n = len(boxes)
    h = (boxes.h.astype(np.float64) if boxes.h is not None
         else np.full(n, float(default_height)))
    z = boxes.z.astype(np.float64) if boxes.z is not None else h / 2.0
    return z, h


def select(boxes: Boxes, min_score: float, ignored: str) -> Boxes:
    """The boxes to export: score >= ``min_score`` (boxes without scores pass) and, with
    ``ignored="drop"``, not flagged ``ignore``."""
    keep = np.ones(len(boxes), dtype=bool)
    if boxes.score is not None:
        keep &= boxes.score >= min_score
    if ignored == "drop" and boxes.ignore is not None:
        keep &= ~boxes.ignore
    return boxes if keep.all() else boxes[keep]


@dataclass
class LogLabels:
    """The frames of one log of a label store.

    Attributes:
        log_id: the log.
        frames: ``(F,) int64`` frame indices, ascending.
        timestamps_ns: ``(F,) int64`` per frame, or None when the store did not record them.
        boxes: ``F`` Boxes (ego frame), one per frame.
    """

    log_id: str
    frames: np.ndarray
    timestamps_ns: np.ndarray | None
    boxes: list[Boxes]


def read_log(store: Any, log_id: str) -> LogLabels:
    """:class:`LogLabels` of ``log_id`` from a :class:`~oyster.labelstore.LabelStore`."""
    info = store.info(log_id)
    return LogLabels(log_id, info.frame_indices, info.timestamps_ns, store.read(log_id))


def resolve_timestamps(log: LogLabels, source: Any, where: str) -> np.ndarray:
    """``(F,) int64`` sweep timestamps of the log's frames.

    With a ``source``, its timestamps are authoritative and the store's (if any) must agree with
    them; without one the store must have recorded them.
    """
    if source is None:
        if log.timestamps_ns is None:
            raise DataError(f"{where}: the label store has no timestamps for log {log.log_id!r}; "
                            "pass --config so they are read from the data source")
        return log.timestamps_ns
    try:
        ts = np.asarray(source.timestamps(log.log_id), dtype=np.int64)
    except DataError as exc:
        raise DataError(f"{where}: log {log.log_id!r} is not in the config's source: {exc}"
                        ) from exc
    if len(log.frames) and (log.frames.min() < 0 or log.frames.max() >= len(ts)):
        raise DataError(f"{where}, log {log.log_id!r}: frame indices up to "
                        f"{int(log.frames.max())} but the source has {len(ts)} frames")
    out = ts[log.frames]
    if log.timestamps_ns is not None and not np.array_equal(out, log.timestamps_ns):
        bad = int(np.flatnonzero(out != log.timestamps_ns)[0])
        raise DataError(f"{where}, log {log.log_id!r}, frame {int(log.frames[bad])}: the store's "
                        f"timestamp {int(log.timestamps_ns[bad])} differs from the source's "
                        f"{int(out[bad])} (labels of another data set?)")
    return out


def check_choice(value: str, choices: Sequence[str], name: str) -> str:
    from oyster.errors import ConfigError

    if value not in choices:
        raise ConfigError(f"--{name} must be one of {list(choices)}, got {value!r}")
    return value
