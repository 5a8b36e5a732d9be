"""``PredictionWriter``: a Lightning callback that stores ``predict`` outputs in a LabelStore.

``DetectorModule.predict_step`` returns one :class:`oyster.Boxes` (with ``score``) per frame, in
the order of ``batch.meta`` (:class:`oyster.data.batch.SampleMeta` values). The writer keeps the
boxes scoring at least ``score_threshold`` (0.4: the paper's pseudo-label threshold, applied after
NMS), optionally also those scoring in ``[ignore_from, score_threshold)`` flagged ``ignore``
(regions a later training neither rewards nor penalises), and, when prediction ends, writes one
file per log with :meth:`oyster.labelstore.LabelStore.write` (atomic). Under DDP each rank
predicts whole logs (:class:`oyster.data.sharding.LogShardSampler`) and writes their files itself:
no boxes are gathered. In ``teardown`` (which every rank runs, also one that had no frames and so
skipped the predict hooks) the ranks exchange the ids of the logs they wrote: that waits until
every rank's files exist, and refuses a log written by two ranks (a data module that split a log
over ranks).
"""

from __future__ import annotations

import os
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from oyster.errors import ConfigError
from oyster.structures import Boxes


class PredictionWriter(Callback):
    """Write predicted boxes to a :class:`~oyster.labelstore.LabelStore` directory.

    Args:
        output_dir: the store's directory; None → ``<trainer.default_root_dir>/predictions``.
        score_threshold: boxes scoring below are not written as labels (0.4).
        ignore_from: boxes scoring in ``[ignore_from, score_threshold)`` are written too, with
            ``ignore = True``; None (the default, the paper): they are not written.
        round: the self-training round recorded in the store (None: not recorded).
        source: the producer recorded in the store (``"detector"``).
    """

    def __init__(
        self,
        output_dir: str | None = None,
        score_threshold: float = 0.4,
        ignore_from: float | None = None,
        round: int | None = None,
        source: str = "detector",
    ) -> None:
        super().__init__()
        if not 0.0 <= score_threshold <= 1.0:
            raise ConfigError(f"PredictionWriter.score_threshold must be in [0, 1], got "
                              f"{score_threshold}")
        if ignore_from is not None and not 0.0 <= ignore_from <= score_threshold:
            raise ConfigError(f"PredictionWriter.ignore_from must be in [0, score_threshold = "
                              f"{score_threshold:g}] or None, got {ignore_from}")
        self.output_dir = output_dir
        self.score_threshold = float(score_threshold)
        self.ignore_from = None if ignore_from is None else float(ignore_from)
        self.round = round
        self.source = source
        self._frames: dict[str, dict[int, tuple[int, Boxes]]] = {}
        self.written: list[str] = []

    def resolve_dir(self, trainer: L.Trainer) -> str:
        """The directory the store is written to."""
        if self.output_dir is not None:
            return str(self.output_dir)
        return os.path.join(trainer.default_root_dir, "predictions")

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        # Also reset here: a rank without predict batches never runs on_predict_start.
        if stage == "predict":
            self._frames = {}
            self.written = []

    def on_predict_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._frames = {}
        self.written = []

    def on_predict_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        # A SweepBatch, or a PointsBatch (device path) when no transfer hook ran: both have meta.
        meta = batch.meta
        if len(outputs) != len(meta):
            raise RuntimeError(f"predict_step returned {len(outputs)} frames for {len(meta)} metas")
        for m, boxes in zip(meta, outputs, strict=True):
            keep = self.kept(boxes)
            self._frames.setdefault(str(m.log_id), {})[int(m.index)] = (int(m.timestamp_ns), keep)

    def kept(self, boxes: Boxes) -> Boxes:
        """The boxes of one frame that are written: score >= ``score_threshold``, and with
        ``ignore_from`` also the band below it, flagged ``ignore`` (the others ``ignore`` False)."""
        if not len(boxes):
            return boxes
        if self.ignore_from is None:
            return boxes[boxes.score >= self.score_threshold]
        keep = boxes[boxes.score >= self.ignore_from]
        return keep.with_columns(ignore=keep.score < self.score_threshold)

    def on_predict_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        from oyster.labelstore import LabelStore

        frames = self._frames
        store = LabelStore(self.resolve_dir(trainer))
        for log_id in sorted(frames):
            per_frame = frames[log_id]
            indices = np.array(sorted(per_frame), dtype=np.int64)
            store.write(
                log_id,
                [per_frame[i][1] for i in indices],
                timestamps_ns=[per_frame[i][0] for i in indices],
                frame_indices=indices,
                round=self.round,
                source=self.source,
            )
            self.written.append(log_id)
        n_boxes = sum(len(b) for f in frames.values() for _, b in f.values())
        n_frames = sum(len(f) for f in frames.values())
        who = f" (rank {trainer.global_rank})" if trainer.world_size > 1 else ""
        band = ("" if self.ignore_from is None else
                f", those below flagged ignore down to {self.ignore_from:g}")
        print(f"oyster predict{who}: wrote {n_boxes} boxes (score >= {self.score_threshold:g}"
              f"{band}) for {n_frames} frames of {len(frames)} log(s) to {store.root}")

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if stage != "predict" or trainer.world_size < 2 or not (
                torch.distributed.is_available() and torch.distributed.is_initialized()):
            return
        # Log ids only, never boxes. The collective also waits for every rank's writes.
        names: list[Any] = [None] * trainer.world_size
        torch.distributed.all_gather_object(names, sorted(self.written))
        seen: dict[str, int] = {}
        for rank, logs in enumerate(names):
            for log_id in logs:
                if log_id in seen:
                    raise RuntimeError(
                        f"PredictionWriter: ranks {seen[log_id]} and {rank} both predicted log "
                        f"{log_id!r}, so its file in {self.resolve_dir(trainer)} holds one rank's "
                        "frames only; multi-process prediction needs whole logs per rank "
                        "(OysterDataModule's predict loader uses LogShardSampler)"
                    )
                seen[log_id] = rank
