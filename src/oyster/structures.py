"""Core values passed between stages: :class:`Region`, :class:`Boxes` and :class:`Frame`.

Conventions (``docs/conventions.md``): the ego frame is right-handed, x forward, y left, z up,
metres, with the origin on the ground below the sensor. A BEV box is ``(x, y, l, w, yaw)``:
centre, length along the heading, width across it, heading counter-clockwise from +x in radians,
wrapped to ``[-pi, pi)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oyster.errors import DataError
from oyster.geometry.transforms import is_rigid, se2_from_se3, wrap_angle

# --------------------------------------------------------------------------------------- regions


@dataclass(frozen=True)
class Region:
    """An axis-aligned BEV rectangle in the ego frame, metres. A box belongs to it by its centre.

    Bounds are inclusive on both ends (``x_min <= x <= x_max``), so the far edge (x = 80 m) belongs
    to the full range, as in the paper's ``[0, 80]`` m region.
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def __post_init__(self) -> None:
        if not (self.x_max > self.x_min and self.y_max > self.y_min):
            raise DataError(f"Region needs x_min < x_max and y_min < y_max, got {self}")

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """``(N,) bool``: which of the ``(N, >=2)`` points (x, y first) lie inside."""
        xy = np.asarray(xy)
        x, y = xy[:, 0], xy[:, 1]
        return (x >= self.x_min) & (x <= self.x_max) & (y >= self.y_min) & (y <= self.y_max)

    @property
    def size(self) -> tuple[float, float]:
        """``(length in x, width in y)`` in metres."""
        return (self.x_max - self.x_min, self.y_max - self.y_min)

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.x_min, self.x_max, self.y_min, self.y_max)

    @classmethod
    def coerce(cls, value: Region | Sequence[float] | Mapping[str, float]) -> Region:
        """Accept a Region, ``(x_min, x_max, y_min, y_max)`` or a mapping with those keys."""
        if isinstance(value, Region):
            return value
        if isinstance(value, Mapping):
            return cls(**{k: float(v) for k, v in value.items()})
        vals = [float(v) for v in value]
        if len(vals) != 4:
            raise DataError(f"a region is (x_min, x_max, y_min, y_max), got {value!r}")
        return cls(*vals)


FULL_RANGE = Region(0.0, 80.0, -40.0, 40.0)
NEAR_RANGE = Region(0.0, 40.0, -20.0, 20.0)

# ----------------------------------------------------------------------------------------- boxes

BEV_COLUMNS = ("x", "y", "l", "w", "yaw")
# Optional columns and their dtypes. ``label`` holds class names (object dtype, strings).
OPTIONAL_COLUMNS: dict[str, Any] = {
    "z": np.float32,
    "h": np.float32,
    "score": np.float32,
    "label": object,
    "track_id": np.int64,
    "consistency": np.float32,
    "ignore": np.bool_,
}
ALL_COLUMNS = BEV_COLUMNS + tuple(OPTIONAL_COLUMNS)


class Boxes:
    """A set of N BEV boxes with optional per-box columns, stored as numpy arrays.

    Required columns ``x, y, l, w, yaw`` are ``(N,) float32`` (metres, radians; ``yaw`` wrapped
    to ``[-pi, pi)``, ``l`` and ``w`` > 0). Optional columns: ``z`` (centre height, m), ``h``
    (height, m), ``score`` in [0, 1], ``label`` (class name), ``track_id`` (int64, -1 = none),
    ``consistency`` (temporal consistency m̃, float32) and ``ignore`` (bool: neither positive nor
    negative in training).

    Construction validates shapes, finiteness and positive sizes and raises :class:`DataError` with
    ``context`` (e.g. ``"log 12, frame 3"``) in the message.

    Example::

        boxes = Boxes.from_bev(np.array([[10.0, 2.0, 4.5, 1.9, 0.1]]), score=[0.8])
        boxes.bev   # (1, 5) float32
    """

    __slots__ = ("_cols",)

    def __init__(self, columns: Mapping[str, Any], context: str = "") -> None:
        where = f" ({context})" if context else ""
        missing = [c for c in BEV_COLUMNS if columns.get(c) is None]
        if missing:
            raise DataError(f"Boxes{where}: missing required column(s) {missing}")
        cols = _checked_columns(columns, where)
        # Wrapped in float32 arithmetic: a float32 -pi (slightly below the real -pi) then stays -pi
        # instead of wrapping to just under +pi.
        cols["yaw"] = wrap_angle(cols["yaw"]).astype(np.float32)
        self._cols = cols

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_bev(cls, bev: Any, score: Any = None, context: str = "", **columns: Any) -> Boxes:
        """Boxes from an ``(N, 5)`` array/tensor ``[x, y, l, w, yaw]`` plus optional columns."""
        arr = _as_array(bev, np.float32)
        if arr.ndim == 1 and arr.size == 0:
            arr = arr.reshape(0, 5)
        if arr.ndim != 2 or arr.shape[1] != 5:
            where = f" ({context})" if context else ""
            raise DataError(f"Boxes.from_bev{where}: expected shape (N, 5), got {arr.shape}")
        cols = {name: arr[:, i] for i, name in enumerate(BEV_COLUMNS)}
        if score is not None:
            cols["score"] = score
        cols.update(columns)
        return cls(cols, context=context)

    @classmethod
    def empty(cls, columns: Iterable[str] = ()) -> Boxes:
        """Zero boxes, with the given optional columns present (empty)."""
        cols = {c: np.zeros(0, np.float32) for c in BEV_COLUMNS}
        for c in columns:
            cols[c] = np.zeros(0, OPTIONAL_COLUMNS[c])
        return cls(cols)

    @classmethod
    def concatenate(cls, parts: Sequence[Boxes]) -> Boxes:
        """Stack boxes.

        An optional column missing from some non-empty parts is filled with its default where it
        has one (``score`` 1, ``track_id`` -1, ``ignore`` False, ``label`` "", ``consistency`` 0);
        ``z`` and ``h`` have no meaningful default, so they are kept only when every non-empty part
        has them.
        """
        parts = list(parts)
        if not parts:
            return cls.empty()
        full = [p for p in parts if len(p)] or parts[:1]
        names = [
            c for c in ALL_COLUMNS
            if (c in _FILL and any(c in p for p in parts)) or all(c in p for p in full)
        ]
        parts = [p for p in parts if len(p)] or parts[:1]
        cols = {}
        for c in names:
            chunks = [p[c] if c in p else _default_column(c, len(p)) for p in parts]
            cols[c] = np.concatenate(chunks)
        return cls(cols)

    # -- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._cols["x"])

    def __contains__(self, column: object) -> bool:
        return column in self._cols

    @property
    def columns(self) -> list[str]:
        """Names of the columns present, in canonical order."""
        return [c for c in ALL_COLUMNS if c in self._cols]

    def __getattr__(self, name: str) -> np.ndarray | None:
        # Columns read as attributes: ``boxes.score`` is the array, None when the column is absent.
        if name in ALL_COLUMNS:
            return self._cols.get(name)
        raise AttributeError(name)

    def column(self, name: str) -> np.ndarray:
        """A column by name; raises ``DataError`` if absent."""
        if name not in self._cols:
            raise DataError(f"Boxes have no column {name!r}; present: {self.columns}")
        return self._cols[name]

    def get(self, name: str, default: Any = None) -> Any:
        """A column by name or ``default``."""
        return self._cols.get(name, default)

    def __getitem__(self, key: Any) -> Any:
        """``boxes["score"]`` → a column; ``boxes[mask]`` / ``boxes[indices]`` → a subset."""
        if isinstance(key, str):
            return self.column(key)
        if isinstance(key, (int, np.integer)):
            key = np.array([key])
        key = np.asarray(key)
        return Boxes({c: v[key] for c, v in self._cols.items()})

    @property
    def bev(self) -> np.ndarray:
        """``(N, 5) float32`` ``[x, y, l, w, yaw]``."""
        return np.stack([self._cols[c] for c in BEV_COLUMNS], axis=1).reshape(-1, 5)

    @property
    def centers(self) -> np.ndarray:
        """``(N, 2) float32`` BEV centres ``[x, y]``."""
        return np.stack([self._cols["x"], self._cols["y"]], axis=1).reshape(-1, 2)

    def to_dict(self) -> dict[str, np.ndarray]:
        """A shallow copy of the columns."""
        return dict(self._cols)

    def to_torch(self, device: Any = None) -> dict[str, Any]:
        """Numeric columns as torch tensors (``label`` is left out): ``{"boxes": (N, 5), ...}``."""
        import torch

        out: dict[str, Any] = {"boxes": torch.as_tensor(self.bev, device=device)}
        for c, v in self._cols.items():
            if c in BEV_COLUMNS or c == "label":
                continue
            key = "scores" if c == "score" else c
            out[key] = torch.as_tensor(v, device=device)
        return out

    def with_columns(self, **columns: Any) -> Boxes:
        """A copy with columns added or replaced (``None`` removes an optional column).

        Only the given columns are checked (the others are this set's own, checked already):
        the tracker attaches ``track_id`` and ``consistency`` to every frame this way.
        """
        cols = dict(self._cols)
        new: dict[str, Any] = {}
        for c, v in columns.items():
            if v is None:
                if c in BEV_COLUMNS:
                    raise DataError(f"cannot remove required column {c!r}")
                cols.pop(c, None)
            else:
                new[c] = v
        if any(c in BEV_COLUMNS for c in new):
            cols.update(new)
            return Boxes(cols)
        cols.update(_checked_columns(new, "", n=len(self)))
        out = object.__new__(Boxes)
        out._cols = {c: cols[c] for c in ALL_COLUMNS if c in cols}  # the constructor's order
        return out

    def with_bev(self, bev: Any) -> Boxes:
        """A copy with the five BEV columns replaced by an ``(N, 5)`` array."""
        arr = _as_array(bev, np.float32).reshape(-1, 5)
        return self.with_columns(**{c: arr[:, i] for i, c in enumerate(BEV_COLUMNS)})

    # -- geometry ------------------------------------------------------------------------------
    def canonical(self) -> Boxes:
        """The same rectangles with ``l >= w``: where ``l < w`` the sides swap and ``yaw`` turns by
        +90° (wrapped to ``[-pi, pi)``). Other columns are kept."""
        if not len(self):
            return self
        bev = self.bev.astype(np.float64)
        swap = bev[:, 2] < bev[:, 3]
        if not swap.any():
            return self
        bev[swap, 2], bev[swap, 3] = bev[swap, 3], bev[swap, 2].copy()
        bev[swap, 4] += np.pi / 2
        return self.with_bev(bev)

    def crop(self, region: Region | Sequence[float]) -> Boxes:
        """The boxes whose centre lies in ``region``."""
        return self[Region.coerce(region).contains(self.centers)]

    def transform(self, pose: np.ndarray) -> Boxes:
        """Boxes moved by a rigid ``pose`` (SE(3) ``(4, 4)`` or SE(2) ``(3, 3)``).

        An SE(3) pose moves ``z`` too, but only its yaw (rotation about z) is applied to the
        heading: BEV boxes stay upright. ``pose`` maps the boxes' current frame to the new frame
        (e.g. ``world_from_ego`` moves ego-frame boxes to world frame).
        """
        pose = np.asarray(pose, dtype=np.float64)
        if not is_rigid(pose):
            raise DataError(f"Boxes.transform needs a rigid SE(2)/SE(3) pose, got\n{pose}")
        se2 = se2_from_se3(pose) if pose.shape == (4, 4) else pose
        xy = self.centers.astype(np.float64) @ se2[:2, :2].T + se2[:2, 2]
        yaw = self._cols["yaw"].astype(np.float64) + math.atan2(se2[1, 0], se2[0, 0])
        cols = dict(self._cols)
        cols["x"], cols["y"], cols["yaw"] = xy[:, 0], xy[:, 1], wrap_angle(yaw)
        if pose.shape == (4, 4) and "z" in cols:
            # The centre's new height (exact for upright boxes under a yaw-only rotation).
            x0, y0 = self._cols["x"].astype(np.float64), self._cols["y"].astype(np.float64)
            z0 = cols["z"].astype(np.float64)
            cols["z"] = (pose[2, 0] * x0 + pose[2, 1] * y0 + pose[2, 2] * z0 + pose[2, 3]).astype(
                np.float32
            )
        return Boxes(cols)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Boxes) or self.columns != other.columns:
            return False
        return all(np.array_equal(self._cols[c], other._cols[c]) for c in self.columns)

    def __repr__(self) -> str:
        return f"Boxes(n={len(self)}, columns={self.columns})"


# Fill values of optional columns missing from some parts of a concatenation.
_FILL: dict[str, Any] = {
    "score": 1.0, "track_id": -1, "ignore": False, "label": "", "consistency": 0.0
}


def _default_column(name: str, n: int) -> np.ndarray:
    """``(n,)`` fill values of an optional column missing from one part of a concatenation."""
    return np.full(n, _FILL[name], dtype=OPTIONAL_COLUMNS[name])


def _checked_columns(columns: Mapping[str, Any], where: str,
                     n: int | None = None) -> dict[str, np.ndarray]:
    """``columns`` as 1-D arrays of their dtypes (in :data:`ALL_COLUMNS` order), all of ``n`` rows
    (None: the first column's), with finite values, positive sizes and scores in [0, 1]; a
    :class:`DataError` naming ``where`` and the row otherwise. A scalar optional column is
    broadcast to ``n`` rows."""
    unknown = [c for c in columns if c not in ALL_COLUMNS]
    if unknown:
        raise DataError(
            f"Boxes{where}: unknown column(s) {unknown}; known columns are {list(ALL_COLUMNS)}"
        )
    cols: dict[str, np.ndarray] = {}
    for name in ALL_COLUMNS:
        if name not in columns or columns[name] is None:
            continue
        dtype = np.float32 if name in BEV_COLUMNS else OPTIONAL_COLUMNS[name]
        arr = _as_array(columns[name], dtype)
        if arr.ndim == 0:
            if n is None and name in BEV_COLUMNS:
                arr = arr.reshape(1)
            else:
                arr = np.full(n if n is not None else 1, arr.item(), dtype=dtype)
        if arr.ndim != 1:
            raise DataError(f"Boxes{where}: column {name!r} must be 1-D, got shape {arr.shape}")
        if n is None:
            n = len(arr)
        elif len(arr) != n:
            raise DataError(
                f"Boxes{where}: column {name!r} has {len(arr)} rows, expected {n}"
            )
        cols[name] = arr
    for name in ("x", "y", "l", "w", "yaw", "z", "h", "score", "consistency"):
        if name in cols and not np.all(np.isfinite(cols[name])):
            bad = int(np.flatnonzero(~np.isfinite(cols[name]))[0])
            raise DataError(
                f"Boxes{where}: column {name!r} has a non-finite value at row {bad}"
            )
    for name in ("l", "w", "h"):
        if name in cols and np.any(cols[name] <= 0):
            bad = int(np.flatnonzero(cols[name] <= 0)[0])
            raise DataError(
                f"Boxes{where}: column {name!r} must be > 0 (metres), got "
                f"{cols[name][bad]} at row {bad}"
            )
    if "score" in cols and np.any((cols["score"] < 0) | (cols["score"] > 1)):
        bad = int(np.flatnonzero((cols["score"] < 0) | (cols["score"] > 1))[0])
        raise DataError(
            f"Boxes{where}: column 'score' must be in [0, 1], got {cols['score'][bad]} "
            f"at row {bad}"
        )
    return cols


def _as_array(value: Any, dtype: Any) -> np.ndarray:
    """numpy array of ``dtype`` from a list, numpy array or torch tensor (detached, on CPU)."""
    if hasattr(value, "detach") and hasattr(value, "cpu"):
        value = value.detach().cpu().numpy()
    if dtype is object:
        return np.asarray(value, dtype=object)
    return np.asarray(value, dtype=dtype)


# ----------------------------------------------------------------------------------------- frame


@dataclass(eq=False)
class Frame:
    """One LiDAR sweep in the ego frame.

    Attributes:
        points: ``(N, 3) float32`` x, y, z in the ego frame, metres.
        beam: ``(N,) int16`` laser id (0-based) per point, -1 where unknown.
        timestamp_ns: sweep time, int nanoseconds.
        pose: ``(4, 4) float64`` ``world_from_ego`` SE(3).
        log_id: the sequence this frame belongs to.
        index: the frame's position in its log, 0-based, time order.
        gt: ground-truth ``Boxes`` (with ``z``, ``h``, ``label``, ``track_id`` where known) or None.
    """

    points: np.ndarray
    beam: np.ndarray
    timestamp_ns: int
    pose: np.ndarray
    log_id: str
    index: int
    gt: Boxes | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"log {self.log_id!r}, frame {self.index}"
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            if pts.size == 0:
                pts = pts.reshape(0, 3)
            else:
                raise DataError(f"{where}: points must have shape (N, 3), got {pts.shape}")
        if not np.issubdtype(pts.dtype, np.floating):
            raise DataError(f"{where}: points must be floating point, got dtype {pts.dtype}")
        pts = pts.astype(np.float32, copy=False)
        if not np.all(np.isfinite(pts)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(pts), axis=1))[0])
            raise DataError(f"{where}: point {bad} has a non-finite coordinate {pts[bad].tolist()}")
        self.points = pts
        beam = np.asarray(self.beam if self.beam is not None else np.full(len(pts), -1))
        if beam.shape != (len(pts),):
            raise DataError(f"{where}: beam must have shape ({len(pts)},), got {beam.shape}")
        self.beam = beam.astype(np.int16, copy=False)
        pose = np.asarray(self.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not is_rigid(pose):
            raise DataError(
                f"{where}: pose must be a rigid (4, 4) world_from_ego matrix, got\n{pose}"
            )
        self.pose = pose
        self.timestamp_ns = int(self.timestamp_ns)
        self.index = int(self.index)
        self.log_id = str(self.log_id)
        if self.gt is not None and not isinstance(self.gt, Boxes):
            raise DataError(f"{where}: gt must be Boxes or None, got {type(self.gt).__name__}")

    def __len__(self) -> int:
        return len(self.points)

    @property
    def where(self) -> str:
        """``"log 'x', frame 3"``: how error messages name this frame."""
        return f"log {self.log_id!r}, frame {self.index}"

    def crop(self, region: Region | Sequence[float]) -> Frame:
        """A copy keeping the points (and ground-truth boxes) inside ``region`` (by x, y)."""
        region = Region.coerce(region)
        keep = region.contains(self.points)
        gt = self.gt.crop(region) if self.gt is not None else None
        return Frame(self.points[keep], self.beam[keep], self.timestamp_ns, self.pose,
                     self.log_id, self.index, gt, dict(self.meta))

    def points_in(self, pose_target_from_ego: np.ndarray) -> np.ndarray:
        """``(N, 3) float32`` points moved by ``pose_target_from_ego`` (e.g. into another ego
        frame)."""
        from oyster.geometry.transforms import transform_points

        return transform_points(pose_target_from_ego, self.points)
