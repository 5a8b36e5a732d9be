"""The :class:`Source` interface every LiDAR data source implements, and how sources are built.

A source is a set of logs (sequences); a log is a time-ordered list of frames. Sources convert
everything into the ego frame of ``docs/conventions.md`` (x forward, y left, z up, origin on the
ground below the sensor). Build one by name with :func:`build_source`.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oyster.errors import ConfigError, DataError
from oyster.structures import Frame


class Source(abc.ABC):
    """A collection of LiDAR logs, read frame by frame in the ego frame.

    Subclasses implement :meth:`log_ids`, :meth:`num_frames`, :meth:`_frame`, :meth:`poses` and
    :meth:`timestamps`; :meth:`frame` checks the log id and index before calling ``_frame``.
    """

    #: registry name, set by subclasses (used in error messages)
    name: str = "source"

    @abc.abstractmethod
    def log_ids(self) -> list[str]:
        """The log ids, sorted."""

    @abc.abstractmethod
    def num_frames(self, log_id: str) -> int:
        """Number of frames of ``log_id``."""

    @abc.abstractmethod
    def poses(self, log_id: str) -> np.ndarray:
        """``(T, 4, 4) float64`` ``world_from_ego`` of every frame, without loading points."""

    @abc.abstractmethod
    def timestamps(self, log_id: str) -> np.ndarray:
        """``(T,) int64`` nanosecond timestamps, strictly increasing, without loading points."""

    @abc.abstractmethod
    def _frame(self, log_id: str, index: int) -> Frame:
        """Load one frame; ``log_id`` and ``index`` are already checked."""

    def frame(self, log_id: str, index: int) -> Frame:
        """Frame ``index`` (0-based, time order) of ``log_id``.

        Raises ``DataError`` for an unknown log id or an index out of range, naming the valid ones.
        """
        self.check_log(log_id)
        n = self.num_frames(log_id)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise DataError(f"{self.name} source, log {log_id!r}: frame index must be an int, "
                            f"got {index!r}")
        if not 0 <= int(index) < n:
            raise DataError(
                f"{self.name} source, log {log_id!r}: frame index {index} out of range; "
                f"valid indices are 0..{n - 1}" if n else
                f"{self.name} source, log {log_id!r}: frame index {index} out of range; "
                "the log has no frames"
            )
        return self._frame(log_id, int(index))

    def frames(self, log_id: str) -> Iterator[Frame]:
        """The frames of ``log_id`` in time order, loaded lazily (one at a time)."""
        self.check_log(log_id)
        for i in range(self.num_frames(log_id)):
            yield self._frame(log_id, i)

    def missing_log_reason(self, log_id: str) -> str | None:
        """Why ``log_id``, not one of :meth:`log_ids`, is not a log, when the source can tell
        more than "unknown" (e.g. the folder source: the folder is there, its ``poses.parquet``
        is not); None otherwise. The message names the file."""
        return None

    def check_log(self, log_id: str) -> None:
        """Raise ``DataError`` naming the known logs if ``log_id`` is not one of them (or, where
        :meth:`missing_log_reason` knows it, the file that is missing)."""
        ids = self.log_ids()
        if log_id not in ids:
            reason = self.missing_log_reason(log_id)
            if reason is not None:
                raise DataError(reason)
            shown = ", ".join(ids[:20]) + (f", … ({len(ids)} logs)" if len(ids) > 20 else "")
            raise DataError(
                f"{self.name} source has no log {log_id!r}; known logs: {shown or '(none)'}"
            )

    def __repr__(self) -> str:
        return f"{type(self).__name__}({len(self.log_ids())} logs)"


class IndexedLogSource(Source):
    """A :class:`Source` whose logs are indexed once into timestamps, poses and per-frame files.

    Subclasses implement :meth:`_log`, returning ``(timestamps (T,) int64, poses (T, 4, 4)
    float64, files)`` for a log (read once and cached by the subclass); ``num_frames``,
    ``timestamps`` and ``poses`` are derived from it.
    """

    @abc.abstractmethod
    def _log(self, log_id: str) -> tuple[np.ndarray, np.ndarray, list[Any]]:
        """The log's timestamps, poses and per-frame files."""

    def num_frames(self, log_id: str) -> int:
        return len(self._log(log_id)[0])

    def timestamps(self, log_id: str) -> np.ndarray:
        return self._log(log_id)[0].copy()

    def poses(self, log_id: str) -> np.ndarray:
        return self._log(log_id)[1].copy()


@dataclass
class SourceSpec:
    """Which source to read: a registered ``name``, its ``root`` folder and extra ``options``.

    This is the value of ``data.init_args.source`` in every experiment config.
    """

    name: str = "synthetic"
    root: str | None = None
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def coerce(cls, spec: SourceSpec | Mapping[str, Any] | str) -> SourceSpec:
        """Accept a SourceSpec, a mapping with keys ``name``/``root``/``options``, or a name."""
        if isinstance(spec, SourceSpec):
            return spec
        if isinstance(spec, str):
            return cls(name=spec)
        if isinstance(spec, Mapping):
            unknown = sorted(set(spec) - {"name", "root", "options"})
            if unknown:
                raise ConfigError(
                    f"source spec: unknown key(s) {unknown}; expected name, root, options"
                )
            options = spec.get("options") or {}
            if not isinstance(options, Mapping):
                raise ConfigError(f"source spec: 'options' must be a mapping, got {options!r}")
            root = spec.get("root")
            return cls(name=str(spec.get("name", "synthetic")),
                       root=None if root is None else str(root), options=dict(options))
        raise ConfigError(f"source spec must be a name, a mapping or a SourceSpec, got {spec!r}")


def build_source(spec: SourceSpec | Mapping[str, Any] | str) -> Source:
    """Build the source described by ``spec``: ``SOURCES.build(name, root=root, **options)``."""
    from oyster.registry import SOURCES

    spec = SourceSpec.coerce(spec)
    try:
        return SOURCES.build(spec.name, root=spec.root, **spec.options)
    except TypeError as exc:
        # A misspelt option: name the source and the option instead of a bare TypeError.
        raise ConfigError(f"source {spec.name!r}: bad options {spec.options!r}: {exc}") from exc


def check_poses(poses: np.ndarray, where: str) -> np.ndarray:
    """Validate ``(T, 4, 4)`` rigid poses; raise ``DataError`` naming ``where`` and the frame."""
    from oyster.geometry.transforms import is_rigid

    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise DataError(f"{where}: poses must have shape (T, 4, 4), got {poses.shape}")
    for i, p in enumerate(poses):
        if not is_rigid(p):
            raise DataError(f"{where}, frame {i}: pose is not a rigid transform:\n{p}")
    return poses


def check_timestamps(ts: np.ndarray, where: str) -> np.ndarray:
    """Validate ``(T,)`` int64 timestamps: strictly increasing (no duplicates)."""
    ts = np.asarray(ts)
    if ts.ndim != 1:
        raise DataError(f"{where}: timestamps must be 1-D, got shape {ts.shape}")
    ts = ts.astype(np.int64)
    step = np.diff(ts)
    if np.any(step <= 0):
        i = int(np.flatnonzero(step <= 0)[0])
        kind = "duplicated" if step[i] == 0 else "not sorted"
        raise DataError(
            f"{where}: timestamps {kind} at frames {i} and {i + 1} ({ts[i]} then {ts[i + 1]})"
        )
    return ts


def stable_track_ids(uuids: Any) -> np.ndarray:
    """``(M,) int64`` track ids from string uuids: a hash, so equal on every frame of a log.

    (The first 63 bits of BLAKE2b: collisions are negligible for the thousands of tracks of a log.)
    """
    import hashlib

    return np.array(
        [int.from_bytes(hashlib.blake2b(str(u).encode(), digest_size=8).digest(), "little")
         & 0x7FFF_FFFF_FFFF_FFFF for u in uuids], dtype=np.int64).reshape(-1)


def count_points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """``(M,) int64`` number of ``(N, 3)`` points inside each upright box ``(M, 7)``.

    Boxes are ``[x, y, z, l, w, h, yaw]`` with ``z`` the centre height. Vectorised over boxes and
    points, with each box tested only against the points in its bounding circle's x-range.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(boxes), np.int64)
    if len(boxes) == 0 or len(pts) == 0:
        return out
    order = np.argsort(pts[:, 0], kind="stable")
    xs = pts[order, 0]
    radius = np.hypot(boxes[:, 3], boxes[:, 4]) / 2
    lo = np.searchsorted(xs, boxes[:, 0] - radius, side="left")
    hi = np.searchsorted(xs, boxes[:, 0] + radius, side="right")
    n = hi - lo
    total = int(n.sum())
    if total == 0:
        return out
    owner = np.repeat(np.arange(len(boxes)), n)
    idx = order[np.repeat(lo, n) + (np.arange(total) - np.repeat(np.cumsum(n) - n, n))]
    b = boxes[owner]
    p = pts[idx]
    dx, dy = p[:, 0] - b[:, 0], p[:, 1] - b[:, 1]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    inside = ((np.abs(c * dx + s * dy) <= b[:, 3] / 2) & (np.abs(-s * dx + c * dy) <= b[:, 4] / 2)
              & (np.abs(p[:, 2] - b[:, 2]) <= b[:, 5] / 2))
    return np.bincount(owner[inside], minlength=len(boxes)).astype(np.int64)
