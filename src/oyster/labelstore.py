"""Pseudo-labels on disk: :class:`LabelStore`, one Parquet file per log.

A store is a directory (typically one per self-training round, e.g. ``runs/NAME/round_0``) holding
``{log_id}.parquet`` files. Each file has one row per box and these columns (the schema is
documented in ``docs/formats.md``)::

    log_id str, frame int64, timestamp_ns int64?, x y z l w h yaw float32 (z, h nullable),
    score float32?, track_id int64?, consistency float32?, ignore bool?, label str?,
    round int32?, source str?

``?`` marks nullable columns: a ``Boxes`` column absent at write time is stored as nulls and is
absent again when read back. Frames without boxes have no rows, so the file's key-value metadata
(``oyster.labelstore``, a JSON object) records the schema version, the frame indices and timestamps
of every frame, which optional ``Boxes`` columns were present and, optionally, the producer's
``params``. Any Parquet reader (pandas,
polars, pyarrow) reads the rows; :meth:`LabelStore.read` also restores the empty frames.

Writes are atomic: the table goes to a temporary file in the same directory, then ``os.replace``
moves it into place, so a crash never leaves a half-written file that a resumed run would trust.

Example::

    store = LabelStore("runs/demo/round_0")
    store.write("log_000", [boxes_f0, Boxes.empty(), boxes_f2], round=0, source="dbscan")
    frames = store.read("log_000")   # [Boxes, Boxes(n=0), Boxes], one per frame
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from oyster.atomic import atomic_write
from oyster.errors import DataError
from oyster.structures import OPTIONAL_COLUMNS, Boxes

SCHEMA_VERSION = 1
METADATA_KEY = b"oyster.labelstore"
SUFFIX = ".parquet"

# Box columns stored in the file, in file order (the BEV columns with z and h interleaved, as in the
# usual x, y, z, l, w, h, yaw layout), with their Arrow types.
_BOX_FIELDS: tuple[tuple[str, pa.DataType], ...] = (
    ("x", pa.float32()),
    ("y", pa.float32()),
    ("z", pa.float32()),
    ("l", pa.float32()),
    ("w", pa.float32()),
    ("h", pa.float32()),
    ("yaw", pa.float32()),
    ("score", pa.float32()),
    ("track_id", pa.int64()),
    ("consistency", pa.float32()),
    ("ignore", pa.bool_()),
    ("label", pa.string()),
)
_REQUIRED = ("x", "y", "l", "w", "yaw")

SCHEMA = pa.schema(
    [
        pa.field("log_id", pa.string(), nullable=False),
        pa.field("frame", pa.int64(), nullable=False),
        pa.field("timestamp_ns", pa.int64()),
        *[pa.field(name, typ, nullable=name not in _REQUIRED) for name, typ in _BOX_FIELDS],
        pa.field("round", pa.int32()),
        pa.field("source", pa.string()),
    ]
)


@dataclass(frozen=True)
class LogInfo:
    """What a label file records about its log, besides the boxes.

    Attributes:
        log_id: the log.
        num_frames: frames in the file (with or without boxes).
        frame_indices: ``(F,) int64`` the frames' indices in the source's log, sorted.
        timestamps_ns: ``(F,) int64`` their timestamps, or None where the writer gave none.
        columns: the optional ``Boxes`` columns present.
        round: the self-training round that produced the labels, or None.
        source: what produced them (``"dbscan"``, ``"detector"``, ``"dbscan+refine"``…), or None.
        params: the producer's parameters as written (a JSON object, e.g. the labeler's
            constructor arguments), or None where the writer gave none (and in files written
            before the field existed).
    """

    log_id: str
    num_frames: int
    frame_indices: np.ndarray
    timestamps_ns: np.ndarray | None
    columns: tuple[str, ...]
    round: int | None
    source: str | None
    params: dict[str, Any] | None = None


class LabelStore:
    """A directory of per-log pseudo-label files.

    Args:
        root: the directory; created on the first write.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"LabelStore({str(self.root)!r})"

    # -- paths ---------------------------------------------------------------------------------
    def path(self, log_id: str) -> Path:
        """The file of ``log_id`` (``root/{log_id}.parquet``)."""
        _check_log_id(log_id)
        return self.root / f"{log_id}{SUFFIX}"

    def has(self, log_id: str) -> bool:
        """True if ``log_id`` has a label file."""
        return self.path(log_id).is_file()

    def __contains__(self, log_id: object) -> bool:
        return isinstance(log_id, str) and self.has(log_id)

    def logs(self) -> list[str]:
        """Sorted log ids with a label file (temporary files of unfinished writes are ignored)."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name[: -len(SUFFIX)]
            for p in self.root.iterdir()
            if p.is_file() and p.name.endswith(SUFFIX) and not p.name.startswith(".")
        )

    # -- write ---------------------------------------------------------------------------------
    def write(
        self,
        log_id: str,
        frames_boxes: Sequence[Boxes],
        timestamps_ns: Sequence[int] | np.ndarray | None = None,
        frame_indices: Sequence[int] | np.ndarray | None = None,
        round: int | None = None,
        source: str | None = None,
        params: Mapping[str, Any] | None = None,
    ) -> Path:
        """Write the boxes of every frame of ``log_id`` (replacing any earlier file), atomically.

        Args:
            log_id: the log; also the file name, so it must not contain path separators.
            frames_boxes: one ``Boxes`` per frame (empty ones for frames without boxes).
            timestamps_ns: ``(F,)`` int nanoseconds per frame, or None (stored as nulls).
            frame_indices: ``(F,)`` distinct frame indices, or None for ``0 .. F-1``.
            round: the self-training round that produced the labels (0 = seed labels), or None.
            source: what produced them (``"dbscan"``, ``"detector"``…), or None.
            params: the producer's parameters (JSON-serialisable: numbers, strings, lists,
                mappings), recorded in the metadata so that a later run can tell whether the
                labels were made the same way (:meth:`info`), or None.

        Returns:
            The path written.
        """
        path = self.path(log_id)
        frames_boxes = list(frames_boxes)
        n_frames = len(frames_boxes)
        where = f"LabelStore.write({str(path)!r}, log {log_id!r})"
        for i, b in enumerate(frames_boxes):
            if not isinstance(b, Boxes):
                raise DataError(f"{where}: frames_boxes[{i}] is {type(b).__name__}, expected Boxes")
        frames = _int_array(frame_indices, n_frames, "frame_indices", where)
        if frames is None:
            frames = np.arange(n_frames, dtype=np.int64)
        if len(np.unique(frames)) != n_frames:
            raise DataError(f"{where}: frame_indices must be distinct, got {frames.tolist()}")
        stamps = _int_array(timestamps_ns, n_frames, "timestamps_ns", where)
        params_json = _json_params(params, where)

        present = [c for c in OPTIONAL_COLUMNS if any(c in b for b in frames_boxes)]
        counts = np.array([len(b) for b in frames_boxes], dtype=np.int64)
        merged = Boxes.concatenate(frames_boxes) if counts.sum() else Boxes.empty(present)
        n_rows = int(counts.sum())
        row_frame = np.repeat(frames, counts)

        arrays: dict[str, pa.Array] = {
            "log_id": pa.array([log_id] * n_rows, pa.string()),
            "frame": pa.array(row_frame, pa.int64()),
            "timestamp_ns": (
                pa.array(np.repeat(stamps, counts), pa.int64())
                if stamps is not None
                else pa.nulls(n_rows, pa.int64())
            ),
        }
        for name, typ in _BOX_FIELDS:
            if name in merged:
                values = merged[name]
                if name == "label":
                    values = [str(v) for v in values]
                arrays[name] = pa.array(values, typ)
            else:
                arrays[name] = pa.nulls(n_rows, typ)
        arrays["round"] = (
            pa.array(np.full(n_rows, round, np.int32)) if round is not None
            else pa.nulls(n_rows, pa.int32())
        )
        arrays["source"] = (
            pa.array([source] * n_rows, pa.string()) if source is not None
            else pa.nulls(n_rows, pa.string())
        )
        # Rows in frame order, so that pandas/polars users see them sorted without effort.
        order = np.argsort(row_frame, kind="stable")
        table = pa.Table.from_arrays([arrays[f.name] for f in SCHEMA], schema=SCHEMA).take(order)

        frame_order = np.argsort(frames, kind="stable")
        meta = {
            "schema_version": SCHEMA_VERSION,
            "log_id": log_id,
            "num_frames": n_frames,
            "frame_indices": frames[frame_order].tolist(),
            "timestamps_ns": stamps[frame_order].tolist() if stamps is not None else None,
            "columns": present,
            "round": round,
            "source": source,
        }
        if params_json is not None:
            meta["params"] = params_json
        table = table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()})
        return atomic_write(path, lambda f: pq.write_table(table, f))

    # -- read ----------------------------------------------------------------------------------
    def info(self, log_id: str) -> LogInfo:
        """The file's metadata as typed fields (:class:`LogInfo`); ``DataError`` if the file is
        missing, corrupt or of a newer schema."""
        meta = self.metadata(log_id)
        stamps = meta.get("timestamps_ns")
        return LogInfo(
            log_id=log_id,
            num_frames=int(meta["num_frames"]),
            frame_indices=np.asarray(meta["frame_indices"], dtype=np.int64),
            timestamps_ns=None if stamps is None else np.asarray(stamps, dtype=np.int64),
            columns=tuple(meta["columns"]),
            round=None if meta.get("round") is None else int(meta["round"]),
            source=meta.get("source"),
            params=meta.get("params"),
        )

    def check_source(self, log_id: str, source: Any, complete: bool = True) -> LogInfo:
        """Check that the file of ``log_id`` was made on this ``source``'s log; return its info.

        Its frame indices must be frames of the source's log and its recorded timestamps the
        source's timestamps of those frames; with ``complete``, it must also cover every frame.
        A mismatch (labels made on another source, config or version of the data) is a
        ``DataError`` naming the store, the log, the frame and both values.
        """
        info = self.info(log_id)
        where = f"label store {str(self.root)!r}, log {log_id!r}"
        n = int(source.num_frames(log_id))
        if complete and info.num_frames != n:
            raise DataError(f"{where}: {info.num_frames} frames, but the source's log has {n} "
                            "(labels made on another source or config?)")
        if len(info.frame_indices) and int(info.frame_indices.max()) >= n:
            raise DataError(f"{where}: frame {int(info.frame_indices.max())}, but the source's "
                            f"log has {n} frames (labels made on another source or config?)")
        if info.timestamps_ns is not None and len(info.frame_indices):
            ts = np.asarray(source.timestamps(log_id), dtype=np.int64)[info.frame_indices]
            bad = np.flatnonzero(info.timestamps_ns != ts)
            if len(bad):
                i = int(bad[0])
                raise DataError(f"{where}, frame {int(info.frame_indices[i])}: timestamp "
                                f"{int(info.timestamps_ns[i])} ns, but the source's frame is at "
                                f"{int(ts[i])} ns (labels made on another source?)")
        return info

    def metadata(self, log_id: str) -> dict[str, Any]:
        """The file's metadata: ``schema_version``, ``num_frames``, ``frame_indices`` (sorted),
        ``timestamps_ns`` (or None), ``columns`` (optional Boxes columns present), ``round``,
        ``source``. Raises ``DataError`` if the file is missing, corrupt or of a newer schema."""
        path = self.path(log_id)
        try:
            schema = pq.read_schema(path)
        except FileNotFoundError:
            raise DataError(
                f"no labels for log {log_id!r}: {str(path)!r} does not exist "
                f"(logs in {str(self.root)!r}: {self.logs()[:10]})"
            ) from None
        except (pa.ArrowException, OSError) as exc:
            raise DataError(f"{str(path)!r} is not a readable Parquet file: {exc}") from exc
        return _parse_metadata(schema, path)

    def read_table(self, log_id: str) -> pa.Table:
        """The raw rows of ``log_id`` as a ``pyarrow.Table`` (``.to_pandas()`` for a DataFrame)."""
        path = self.path(log_id)
        self.metadata(log_id)  # existence and schema checks with clear errors
        try:
            return pq.read_table(path)
        except (pa.ArrowException, OSError) as exc:
            raise DataError(f"{str(path)!r} is corrupt: {exc}") from exc

    def read(self, log_id: str) -> list[Boxes]:
        """One ``Boxes`` per frame of ``log_id``, in frame order (empty ``Boxes`` where none).

        The optional columns present are those that were present when the file was written.
        """
        path = self.path(log_id)
        meta = self.metadata(log_id)
        table = self.read_table(log_id)
        missing = [n for n in SCHEMA.names if n not in table.column_names]
        if missing:
            raise DataError(f"{str(path)!r}: missing column(s) {missing}")
        frames = np.asarray(meta["frame_indices"], dtype=np.int64)
        present = list(meta["columns"])
        row_frame = table.column("frame").to_numpy()
        slot = np.searchsorted(frames, row_frame)
        slot_c = np.minimum(slot, max(len(frames) - 1, 0))
        wrong = (
            np.ones(len(row_frame), bool) if len(frames) == 0 else frames[slot_c] != row_frame
        )
        if wrong.any():
            bad = int(row_frame[np.flatnonzero(wrong)[0]])
            raise DataError(f"{str(path)!r}: row with frame {bad} not among the file's frames")
        cols: dict[str, np.ndarray] = {}
        for name in ("x", "y", "l", "w", "yaw", *present):
            col = table.column(name)
            if col.null_count:
                raise DataError(f"{str(path)!r}: column {name!r} has null values")
            if name == "label":
                cols[name] = np.asarray(col.to_pylist(), dtype=object)
            else:
                dtype = np.float32 if name in _REQUIRED else OPTIONAL_COLUMNS[name]
                cols[name] = col.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
        order = np.argsort(slot, kind="stable")
        bounds = np.searchsorted(slot[order], np.arange(len(frames) + 1))
        out = []
        for i in range(len(frames)):
            idx = order[bounds[i] : bounds[i + 1]]
            try:
                out.append(Boxes({c: v[idx] for c, v in cols.items()},
                                 context=f"{path}, frame {int(frames[i])}"))
            except DataError as exc:
                raise DataError(f"{str(path)!r} holds invalid boxes: {exc}") from exc
        return out


def _parse_metadata(schema: pa.Schema, path: Path) -> dict[str, Any]:
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise DataError(
            f"{str(path)!r} is not an oyster label file: its Parquet metadata has no "
            f"{METADATA_KEY.decode()!r} entry"
        )
    try:
        meta = json.loads(raw)
        version = int(meta["schema_version"])
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{str(path)!r}: unreadable {METADATA_KEY.decode()!r} metadata") from exc
    if version > SCHEMA_VERSION:
        raise DataError(
            f"{str(path)!r} has label-store schema version {version}, newer than the version "
            f"{SCHEMA_VERSION} this oyster reads; upgrade oyster"
        )
    if version < 1:
        raise DataError(f"{str(path)!r}: invalid label-store schema version {version}")
    needed = ("num_frames", "frame_indices", "columns")
    if any(k not in meta for k in needed):
        raise DataError(f"{str(path)!r}: metadata lacks one of {needed}")
    unknown = [c for c in meta["columns"] if c not in OPTIONAL_COLUMNS]
    if unknown or len(meta["frame_indices"]) != meta["num_frames"]:
        raise DataError(f"{str(path)!r}: inconsistent metadata {meta}")
    return meta


def _json_params(params: Mapping[str, Any] | None, where: str) -> dict[str, Any] | None:
    """``params`` as the plain JSON object stored (keys sorted; numpy scalars as numbers)."""
    if params is None:
        return None
    if not isinstance(params, Mapping):
        raise DataError(f"{where}: params must be a mapping, got {type(params).__name__}")

    def plain(value: Any) -> Any:
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
        raise TypeError(type(value).__name__)

    try:
        return json.loads(json.dumps(dict(params), sort_keys=True, default=plain))
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}: params must be JSON-serialisable (numbers, strings, lists, "
                        f"mappings): {exc}") from exc


def _int_array(values: Any, n: int, name: str, where: str) -> np.ndarray | None:
    if values is None:
        return None
    arr = np.asarray(values)
    if arr.shape != (n,) or (n and not np.issubdtype(arr.dtype, np.integer)):
        raise DataError(
            f"{where}: {name} must be {n} integers (one per frame), got shape {arr.shape} "
            f"dtype {arr.dtype}"
        )
    return arr.astype(np.int64)


def _check_log_id(log_id: Any) -> None:
    if not isinstance(log_id, str) or not log_id or "/" in log_id or "\\" in log_id \
            or log_id.startswith("."):
        raise DataError(
            f"invalid log id {log_id!r}: a non-empty string without path separators, not starting "
            f"with '.' (it names the label file)"
        )


__all__ = ["LabelStore", "LogInfo", "SCHEMA", "SCHEMA_VERSION"]
