"""``folder``: oyster's own on-disk format for any LiDAR log.

Layout (``root`` holds one sub-folder per log; the folder name is the log id)::

    root/
      <log_id>/
        poses.parquet      one row per frame, time order: timestamp_ns (int64) and
                           p00, p01, …, p33 (float64): the 4×4 world_from_ego, row-major
        points/
          000000.npz       frame 0: arrays "points" (N, 3) float32 and optional "beam" (N,) int16
          000001.npy       or a (N, 3) / (N, 4) array (4th column = beam id)
          000002.parquet   or a table with columns x, y, z and optional beam
        gt.parquet         optional ground truth, one row per box: frame (int64), x, y, l, w,
                           yaw (float32; ego frame, box centre, metres/radians), optional z, h
                           (float32, both or neither), label (string: vehicle, pedestrian,
                           cyclist or other), track_id (int64, -1 = none) and optional
                           num_points (int64, -1 = unknown)

Point files are named by frame index (any zero padding); frame ``i`` is row ``i`` of
``poses.parquet``. Points are in the ego frame of ``docs/conventions.md``. A frame file with zero
points is a legal, empty frame. Ground-truth point counts (``frame.meta["gt_num_points"]``) are
``num_points`` where the file gives them, else counted in the frame's points (the upright 3D box
when z and h are given, the BEV rectangle otherwise). :func:`write_log` writes this format
(``oyster simulate`` uses it) and :func:`write_gt` writes a ``gt.parquet`` alone; reading a
written log back gives identical arrays.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from oyster.atomic import atomic_write
from oyster.data.sources.base import IndexedLogSource, check_poses, check_timestamps
from oyster.errors import ConfigError, DataError
from oyster.groundtruth import CLASS_NAMES, gt_point_counts
from oyster.registry import SOURCES
from oyster.structures import Boxes, Frame

POSE_COLUMNS = tuple(f"p{r}{c}" for r in range(4) for c in range(4))
#: Every column :func:`write_gt` writes (``num_points`` is optional: see :data:`GT_REQUIRED`).
GT_COLUMNS = ("frame", "x", "y", "z", "l", "w", "h", "yaw", "label", "track_id")
#: Columns a ``gt.parquet`` must have; ``z`` and ``h`` are optional (both or neither).
GT_REQUIRED = ("frame", "x", "y", "l", "w", "yaw", "label", "track_id")
#: The class names a ``gt.parquet`` label may hold: oyster's classes (the paper evaluates the
#: first three; ``other`` boxes are ignored in evaluation).
GT_LABELS: tuple[str, ...] = CLASS_NAMES
POINT_SUFFIXES = (".npz", ".npy", ".parquet")


@SOURCES.register("folder")
class FolderSource(IndexedLogSource):
    """Logs stored in oyster's folder format (see the module docstring).

    Args:
        root: the folder holding one sub-folder per log.
        logs: optional list of log ids to expose (default: every sub-folder with a poses.parquet).
    """

    name = "folder"

    def __init__(self, root: str | None = None, logs: Iterable[str] | None = None) -> None:
        if root is None:
            raise ConfigError("folder source needs root: the folder holding one sub-folder per log")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"folder source: root {str(self.root)!r} is not a folder")
        # hidden folders are staging folders of unfinished writes (write_log), never logs
        found = sorted(p.name for p in self.root.iterdir()
                       if not p.name.startswith(".") and (p / "poses.parquet").is_file())
        if logs is not None:
            logs = list(logs)
            missing = [x for x in logs if x not in found]
            for x in missing:
                reason = self.missing_log_reason(x)
                if reason is not None:
                    raise DataError(reason)
            if missing:
                raise DataError(f"folder source {str(self.root)!r}: no log folder(s) {missing} "
                                f"with a poses.parquet; found: {found}")
            found = logs
        self._ids = found
        self._index: dict[str, tuple[np.ndarray, np.ndarray, list[Path]]] = {}
        self._gt: dict[str, dict[int, Any] | None] = {}

    def log_ids(self) -> list[str]:
        return list(self._ids)

    def missing_log_reason(self, log_id: str) -> str | None:
        """Names ``<root>/<log_id>/poses.parquet`` when the log folder exists without it (the
        file that makes a folder a log)."""
        folder = self.root / str(log_id)
        if str(log_id).startswith(".") or not folder.is_dir() \
                or (folder / "poses.parquet").is_file():
            return None
        return (f"{folder / 'poses.parquet'}: file not found (log {log_id!r} of the folder source "
                f"{str(self.root)!r}): a log folder needs its poses.parquet (timestamp_ns, "
                "p00..p33), see docs/data.md")

    def _log(self, log_id: str) -> tuple[np.ndarray, np.ndarray, list[Path]]:
        """Timestamps, poses and point files of a log (read once)."""
        if log_id not in self._index:
            self.check_log(log_id)
            folder = self.root / log_id
            path = folder / "poses.parquet"
            table = _read_parquet(path)
            missing = [c for c in ("timestamp_ns", *POSE_COLUMNS) if c not in table.column_names]
            if missing:
                raise DataError(f"{path}: missing column(s) {missing}; expected timestamp_ns and "
                                f"p00..p33 (the row-major 4x4 world_from_ego)")
            ts = check_timestamps(table.column("timestamp_ns").to_numpy(), str(path))
            poses = np.stack([table.column(c).to_numpy().astype(np.float64)
                              for c in POSE_COLUMNS], axis=1).reshape(-1, 4, 4)
            if not np.all(np.isfinite(poses)):
                bad = int(np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))[0])
                raise DataError(f"{path}, frame {bad}: pose has a non-finite value (missing pose?)")
            poses = check_poses(poses, str(path))
            files = _point_files(folder / "points", len(ts))
            self._index[log_id] = (ts, poses, files)
        return self._index[log_id]

    def _frame(self, log_id: str, index: int) -> Frame:
        ts, poses, files = self._log(log_id)
        points, beam = read_points(files[index])
        where = f"{files[index]} (log {log_id!r}, frame {index})"
        if not np.all(np.isfinite(points)):
            bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
            raise DataError(f"{where}: point {bad} has a non-finite coordinate "
                            f"{points[bad].tolist()}")
        gt, meta = self._frame_gt(log_id, index, points)
        try:
            return Frame(points, beam, int(ts[index]), poses[index], log_id, index, gt, meta)
        except DataError as exc:
            raise DataError(f"{where}: {exc}") from exc

    def _frame_gt(self, log_id: str, index: int,
                  points: np.ndarray) -> tuple[Boxes | None, dict[str, Any]]:
        """The ground truth of one frame and its ``gt_num_points`` (``(M,) int64``): the file's
        ``num_points`` where given (>= 0), else counted in ``points`` ``(N, 3)``: in the upright
        3D box with ``z``/``h``, in the BEV rectangle without
        (:func:`oyster.groundtruth.gt_point_counts`, the evaluation rule's own count)."""
        if log_id not in self._gt:
            self._gt[log_id] = _read_gt(self.root / log_id / "gt.parquet", self.num_frames(log_id))
        per_frame = self._gt[log_id]
        if per_frame is None:
            return None, {}
        cols = per_frame["frames"].get(index)
        if cols is None:
            boxes = Boxes.empty(per_frame["columns"])
            return boxes, {"gt_num_points": np.zeros(0, np.int64)}
        boxes = Boxes({k: v for k, v in cols.items() if k != "num_points"},
                      context=f"{self.root / log_id / 'gt.parquet'}, frame {index}")
        counts = cols.get("num_points")
        if counts is None or (counts < 0).any():
            counted = gt_point_counts(points, boxes)
            counts = counted if counts is None else np.where(counts < 0, counted, counts)
        return boxes, {"gt_num_points": counts}


def read_points(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``(points (N, 3) float32, beam (N,) int16 or None)`` from one frame file."""
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "points" not in z:
                    raise DataError(f"{path}: no array 'points' (found {list(z.keys())})")
                pts = z["points"]
                beam = z["beam"] if "beam" in z else None
        elif path.suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
            if arr.ndim != 2 or arr.shape[1] not in (3, 4):
                raise DataError(f"{path}: expected an (N, 3) or (N, 4) array, got {arr.shape}")
            pts, beam = arr[:, :3], (arr[:, 3] if arr.shape[1] == 4 else None)
        else:
            table = _read_parquet(path)
            missing = [c for c in "xyz" if c not in table.column_names]
            if missing:
                raise DataError(f"{path}: missing column(s) {missing}; expected x, y, z "
                                "and optional beam")
            pts = np.stack([table.column(c).to_numpy() for c in "xyz"], axis=1)
            beam = table.column("beam").to_numpy() if "beam" in table.column_names else None
    except DataError:
        raise
    except Exception as exc:  # noqa: BLE001 - truncated/corrupt files raise many kinds
        raise DataError(f"{path}: cannot read points ({type(exc).__name__}: {exc})") from exc
    pts = np.asarray(pts)
    if pts.size == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
        raise DataError(f"{path}: points must be a numeric (N, 3) array, got {pts.shape} "
                        f"{pts.dtype}")
    if beam is not None:
        beam = np.asarray(beam)
        if beam.shape != (len(pts),):
            raise DataError(f"{path}: beam must have shape ({len(pts)},), got {beam.shape}")
        if beam.dtype.kind == "f" and not np.all(np.isfinite(beam)):
            raise DataError(f"{path}: beam ids must be finite")
        beam = beam.astype(np.int16)
    return pts.astype(np.float32, copy=False), beam


def _point_files(folder: Path, n: int) -> list[Path]:
    """The ``n`` point files of a log, in frame order; errors name what is missing."""
    if not folder.is_dir():
        raise DataError(f"{folder}: missing points folder (expected one file per frame)")
    by_index: dict[int, Path] = {}
    for p in folder.iterdir():
        if p.suffix not in POINT_SUFFIXES or p.name.startswith("."):
            continue
        try:
            i = int(p.stem)
        except ValueError:
            raise DataError(f"{p}: point files must be named by frame index, e.g. 000012"
                            f"{p.suffix}") from None
        if i in by_index:
            raise DataError(f"{folder}: two files for frame {i}: {by_index[i].name} and {p.name}")
        by_index[i] = p
    missing = [i for i in range(n) if i not in by_index]
    if missing:
        raise DataError(f"{folder}: missing point file(s) for frame(s) {missing[:10]} "
                        f"(poses.parquet lists {n} frames)")
    extra = sorted(set(by_index) - set(range(n)))
    if extra:
        raise DataError(f"{folder}: point files for frame(s) {extra[:10]} have no row in "
                        f"poses.parquet ({n} frames)")
    return [by_index[i] for i in range(n)]


def _read_parquet(path: Path) -> Any:
    import pyarrow.parquet as pq

    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        return pq.read_table(path)
    except Exception as exc:  # noqa: BLE001
        raise DataError(f"{path}: cannot read Parquet ({type(exc).__name__}: {exc})") from exc


def _read_gt(path: Path, num_frames: int) -> dict[str, Any] | None:
    """Ground truth of a log, or None when it has no gt.parquet.

    Returns ``{"columns": the optional Boxes columns, "frames": {frame: {column: (M,) array}}}``
    (``num_points`` among the arrays when the file has it). Errors name the file, the row and the
    column.
    """
    if not path.exists():
        return None
    table = _read_parquet(path)
    names = table.column_names
    missing = [c for c in GT_REQUIRED if c not in names]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; expected {list(GT_REQUIRED)}, "
                        "optional z and h (both or neither) and num_points")
    if ("z" in names) != ("h" in names):
        have, lack = ("z", "h") if "z" in names else ("h", "z")
        raise DataError(f"{path}: column {have!r} without {lack!r}; give both box centre height "
                        "z and height h (metres), or neither")
    wanted = [c for c in (*GT_COLUMNS, "num_points") if c in names]
    cols: dict[str, np.ndarray] = {}
    for c in wanted:
        col = table.column(c)
        if col.null_count:
            row = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
            raise DataError(f"{path}: row {row}: column {c!r} is null")
        arr = col.to_numpy(zero_copy_only=False)
        if c != "label" and not np.issubdtype(arr.dtype, np.number):
            raise DataError(f"{path}: column {c!r} must be numeric, got {col.type}")
        if c in ("frame", "track_id", "num_points") and not np.issubdtype(arr.dtype, np.integer):
            raise DataError(f"{path}: column {c!r} must be an integer column, got {col.type}")
        cols[c] = arr
    label = cols["label"].astype(object)
    known = np.array([isinstance(v, str) and v in GT_LABELS for v in label], bool)
    if not known.all():
        row = int(np.flatnonzero(~known)[0])
        raise DataError(f"{path}: row {row}: label {label[row]!r} is not a class name; expected "
                        f"one of {list(GT_LABELS)} (map your dataset's categories to them)")
    cols["label"] = label
    frame = cols.pop("frame").astype(np.int64)
    bad = (frame < 0) | (frame >= num_frames)
    if bad.any():
        raise DataError(f"{path}: row {int(np.flatnonzero(bad)[0])} names frame "
                        f"{int(frame[bad][0])}, but the log has frames 0..{num_frames - 1}")
    if "num_points" in cols:
        cols["num_points"] = cols["num_points"].astype(np.int64)
    order = np.argsort(frame, kind="stable")
    frame = frame[order]
    out: dict[int, dict[str, np.ndarray]] = {}
    if len(frame):  # a legal, empty gt.parquet (a world without actors) has no row at all
        starts = np.flatnonzero(np.r_[True, frame[1:] != frame[:-1]])  # each frame's first row
        ends = np.r_[starts[1:], len(frame)]
        for a, b in zip(starts, ends, strict=True):
            out[int(frame[a])] = {k: v[order[a:b]] for k, v in cols.items()}
    columns = tuple(c for c in ("z", "h", "label", "track_id") if c in cols)
    return {"columns": columns, "frames": out}


# ----------------------------------------------------------------------------------- writing


def write_gt(
    root: str | os.PathLike,
    log_id: str,
    boxes_per_frame: Sequence[Boxes | None],
    num_points: Sequence[Sequence[int] | np.ndarray | None] | None = None,
) -> Path:
    """Write a log's ground truth, one ``Boxes`` per frame, as ``root/log_id/gt.parquet``.

    The companion of the ``points/`` files and ``poses.parquet`` of the folder format: frame ``i``
    is ``boxes_per_frame[i]`` (an empty ``Boxes`` or None: no box in that frame). Columns and
    dtypes: ``frame`` int64, ``x y l w yaw`` float32 (ego frame, box centre, metres / radians),
    ``z h`` float32 when the boxes have both (else left out: point counts then use the BEV
    rectangle), ``label`` string, ``track_id`` int64 (-1 where the boxes have none), and
    ``num_points`` int64 when ``num_points`` is given (-1 = unknown: counted when read). The file
    is written atomically.

    Args:
        root: the folder holding the log folders.
        log_id: the log (its folder ``root/log_id`` is created if needed).
        boxes_per_frame: ``T`` ``Boxes`` with a ``label`` column of oyster's class names
            (``vehicle``, ``pedestrian``, ``cyclist``, ``other``).
        num_points: optional, per frame, ``(M_t,)`` points inside each box (None for a frame:
            unknown).

    Returns:
        the path of ``gt.parquet``.

    Raises:
        DataError: naming the log, frame and box for a missing or unknown label, boxes with only
            one of ``z``/``h``, or point counts of the wrong length.
    """
    folder = Path(root) / log_id
    return _write_gt(folder, boxes_per_frame, num_points,
                     where=f"write_gt {str(folder / 'gt.parquet')!r}")


def _write_gt(folder: Path, boxes_per_frame: Sequence[Boxes | None],
              num_points: Sequence[Sequence[int] | np.ndarray | None] | None,
              where: str) -> Path:
    """:func:`write_gt` into ``folder`` (created if needed); errors start with ``where``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    frames = [Boxes.empty() if b is None else b for b in boxes_per_frame]
    if num_points is not None and len(num_points) != len(frames):
        raise DataError(f"{where}: num_points has {len(num_points)} frames, boxes_per_frame "
                        f"{len(frames)}")
    for i, b in enumerate(frames):
        if not isinstance(b, Boxes):
            raise DataError(f"{where}: frame {i} is {type(b).__name__}, expected Boxes")
    full = [(i, b) for i, b in enumerate(frames) if len(b)]
    with_h = [b.z is not None and b.h is not None for _, b in full]
    for i, b in full:
        if (b.z is None) != (b.h is None):
            raise DataError(f"{where}, frame {i}: boxes have {'z' if b.h is None else 'h'} "
                            "without the other; give both z and h, or neither")
        if b.label is None:
            raise DataError(f"{where}, frame {i}: boxes have no label column; label every box "
                            f"with one of {list(GT_LABELS)}")
        bad = np.flatnonzero(~np.isin(b.label.astype(str), GT_LABELS))
        if len(bad):
            raise DataError(f"{where}, frame {i}, box {int(bad[0])}: label {b.label[bad[0]]!r} "
                            f"is not one of {list(GT_LABELS)}")
    if any(with_h) and not all(with_h):
        i = full[with_h.index(False)][0]
        raise DataError(f"{where}, frame {i}: boxes without z and h while other frames have them; "
                        "give heights in every frame or in none")
    # heights when every box has them (and some frame, maybe an empty one, carries the columns)
    heights = all(with_h) and any(b.z is not None and b.h is not None for b in frames)
    counts = np.array([len(b) for b in frames], np.int64)

    def column(name: str, dtype: Any, fill: Any) -> np.ndarray:
        parts = [np.asarray(b.get(name, np.full(len(b), fill)), dtype) for _, b in full]
        return np.concatenate(parts) if parts else np.zeros(0, dtype)

    table: dict[str, Any] = {"frame": pa.array(np.repeat(np.arange(len(frames)), counts),
                                               pa.int64())}
    for name in ("x", "y", "z", "l", "w", "h", "yaw"):
        if name in ("z", "h") and not heights:
            continue
        table[name] = pa.array(column(name, np.float32, 0.0), pa.float32())
    table["label"] = pa.array([str(v) for _, b in full for v in b.label], pa.string())
    table["track_id"] = pa.array(column("track_id", np.int64, -1), pa.int64())
    if num_points is not None:
        parts = []
        for i, (b, c) in enumerate(zip(frames, num_points, strict=True)):
            c = np.full(len(b), -1, np.int64) if c is None else np.asarray(c, np.int64).ravel()
            if len(c) != len(b):
                raise DataError(f"{where}, frame {i}: {len(c)} point counts for {len(b)} boxes")
            parts.append(c)
        table["num_points"] = pa.array(np.concatenate(parts) if parts else np.zeros(0, np.int64),
                                       pa.int64())
    folder.mkdir(parents=True, exist_ok=True)
    out = pa.table(table)
    return atomic_write(folder / "gt.parquet", lambda f: pq.write_table(out, f))


def write_log(root: str | os.PathLike, log_id: str, frames: Iterable[Frame],
              with_gt: bool = True) -> Path:
    """Write ``frames`` (time order) as log ``log_id`` under ``root`` in the folder format.

    The log is written whole or not at all: its files go into a hidden sibling folder
    (``root/.<log_id>.tmp-*``, which readers skip), and only when every frame is written does that
    folder replace ``root/<log_id>`` (:func:`oyster.atomic.replacing_dir`; one atomic exchange on
    Linux). An interrupted write (an error, ``kill -9``) leaves an existing log exactly as it was,
    never a mix of new frames with the old ``poses.parquet`` and ``gt.parquet``; the leftover
    folder is removed by the next write of the log. The ground truth (when a frame has some and
    ``with_gt``) goes through :func:`write_gt`'s checks, with the frames'
    ``meta["gt_num_points"]`` as point counts. Returns the log folder.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from oyster.atomic import replacing_dir

    final = Path(root) / log_id
    with replacing_dir(final) as folder:
        (folder / "points").mkdir()
        ts, poses, gts, counts = [], [], [], []
        for i, frame in enumerate(frames):
            if frame.index != i:
                raise DataError(f"write_log {log_id!r}: frames must come in order 0, 1, …; got "
                                f"frame {frame.index} at position {i}")
            atomic_write(folder / "points" / f"{i:06d}.npz",
                         lambda f, fr=frame: np.savez(f, points=fr.points, beam=fr.beam))
            ts.append(frame.timestamp_ns)
            poses.append(frame.pose.reshape(16))
            gts.append(frame.gt)
            npts = frame.meta.get("gt_num_points")
            counts.append(None if npts is None or frame.gt is None or len(npts) != len(frame.gt)
                          else np.asarray(npts, np.int64))
        if with_gt and any(g is not None for g in gts):
            _write_gt(folder, gts, counts, where=f"write_gt {str(final / 'gt.parquet')!r}")
        pose_arr = np.asarray(poses, dtype=np.float64).reshape(-1, 16)
        table = pa.table({"timestamp_ns": pa.array(np.asarray(ts, np.int64)),
                          **{c: pa.array(pose_arr[:, j]) for j, c in enumerate(POSE_COLUMNS)}})
        atomic_write(folder / "poses.parquet", lambda f: pq.write_table(table, f))
    return final
