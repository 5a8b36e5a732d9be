"""The detector's data: :class:`OysterDataModule`, the LightningDataModule.

It turns a source, its splits and a label store into the loaders of training, validation, testing
and prediction: one :class:`~oyster.data.dataset.SweepDataset` per stage (training on the
pseudo-labels of the current round, in its region, with ray dropping; the others on the whole grid,
with ground truth), batched by :func:`~oyster.data.batch.collate` into the typed
:class:`~oyster.data.batch.SweepBatch` (the contract with :mod:`oyster.models`, documented in
``docs/pipeline.md`` and in :mod:`oyster.data.batch`).

Two data paths give the same batches: by default the loader workers do all the per-point work with
numpy (the reference); with ``device_transforms=True`` the workers only read, and the stacking, ray
dropping and voxelising run as torch ops on the batch's device in
:meth:`OysterDataModule.on_after_batch_transfer` (:mod:`oyster.data.device`).

Determinism: the training loader's :class:`~oyster.data.dataset.EpochSampler` carries the epoch to
the workers with each index (:mod:`oyster.data.dataset`), so the same seed gives the same batches
whatever the number of workers and whether they persist.

The dataset, sampler and batch names (``SweepDataset``, ``EpochSampler``, ``sample_rng``,
``collate``, the batch types) are re-exported here from their modules, :mod:`oyster.data.dataset`
and :mod:`oyster.data.batch`.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader, Sampler

from oyster.data.batch import (
    PointsBatch,
    PointsSample,
    Sample,
    SampleMeta,
    SweepBatch,
    collate,
)
from oyster.data.dataset import EpochSampler, SampleKey, SweepDataset, sample_rng
from oyster.data.raydrop import RayDrop
from oyster.data.sources import Source, SourceSpec, build_source
from oyster.data.voxelize import VoxelGrid
from oyster.errors import ConfigError, DataError
from oyster.groundtruth import PAPER_GROUND_TRUTH, EvaluatedGroundTruth
from oyster.structures import Region


def worker_init(worker_id: int, niceness: int = 0) -> None:
    """Loader-worker start-up: one BLAS thread per worker, and the worker's niceness raised by
    ``niceness`` (POSIX; see ``OysterDataModule(worker_niceness)``).

    torch already runs one thread per worker; numpy's BLAS pool does not, and W workers each
    spinning a pool of all cores make small matmuls (point transforms in sources) 10-40x slower.
    """
    if niceness > 0 and hasattr(os, "nice"):
        os.nice(niceness)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: scikit-learn brings it
        return
    threadpool_limits(limits=1)


def _default_workers() -> int:
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return min(8, cpus)


class OysterDataModule(L.LightningDataModule):
    """Multi-sweep BEV batches for training, validation, testing and prediction.

    Args:
        source: which source to read (``name``, ``root``, ``options``).
        labels: LabelStore directory of the training targets (pseudo-labels of the current round);
            None gives no targets (prediction, or validation on ground truth only).
        splits: split name → log ids; None puts every log of the source in every split.
        train_split, val_split, test_split: split names (None: no such loader).
        predict_split: split to predict on; None → ``train_split`` (the next round's labels are for
            the training logs). Prediction covers every frame (the tracker needs all of them).
        train_region: BEV region of training (near range in the bootstrapping round); None → the
            grid's region. Validation, test and prediction always use ``grid.region``.
        grid: the voxel grid (linked to the model by the CLI).
        ray_drop: the training augmentation (``enabled: false`` to switch it off).
        batch_size: samples per batch (8 per GPU in the paper).
        num_workers: loader processes; None → min(8, available CPUs).
        frame_stride: use every ``frame_stride``-th frame of each log for training and validation
            (10 on AV2); past sweeps are still the adjacent frames.
        shuffle: shuffle the training samples each epoch.
        seed: seed of the shuffling and the augmentation.
        evaluated_gt: which ground truth the validation/test metrics count (``classes``,
            ``min_points``); the rest is ignored. Default: the paper's rule, vehicle, pedestrian
            and cyclist boxes with at least one point (``docs/metrics.md``).
        device_transforms: the device data path (default off: the numpy CPU path). Workers only
            read and decode; sweep stacking, ray dropping and voxelising run as torch ops on the
            batch's device in :meth:`on_after_batch_transfer`, with the ray-drop draws of the CPU
            path's seeded generator, so the batches are the same voxel for voxel.
        worker_niceness: added to the niceness of each loader worker (POSIX ``nice``; 0: none).
            On a CPU the training process's intra-op threads use every core, and a worker that
            preempts one of them stalls the others at the next barrier; niced workers take the
            cores when the training leaves them idle instead (measured on 2 cores: short fits
            1.11-1.24x faster, ``docs/pipeline.md``). The batches are the same either way.

    No file is read in ``__init__``: the source is built and the logs counted in :meth:`setup`.
    """

    def __init__(
        self,
        source: SourceSpec,
        labels: str | None = None,
        splits: dict[str, list[str]] | None = None,
        train_split: str | None = "train",
        val_split: str | None = "val",
        test_split: str | None = "test",
        predict_split: str | None = None,
        train_region: Region | None = None,
        grid: VoxelGrid = VoxelGrid(),  # noqa: B008 - frozen, so a shared default is safe
        ray_drop: RayDrop = RayDrop(),  # noqa: B008
        batch_size: int = 8,
        num_workers: int | None = None,
        frame_stride: int = 1,
        shuffle: bool = True,
        seed: int = 0,
        evaluated_gt: EvaluatedGroundTruth = PAPER_GROUND_TRUTH,
        device_transforms: bool = False,
        worker_niceness: int = 10,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise ConfigError(f"data.batch_size must be >= 1, got {batch_size}")
        if frame_stride < 1:
            raise ConfigError(f"data.frame_stride must be >= 1, got {frame_stride}")
        if num_workers is not None and num_workers < 0:
            raise ConfigError(f"data.num_workers must be >= 0, got {num_workers}")
        self.source_spec = source if isinstance(source, Source) else SourceSpec.coerce(source)
        self.labels = None if labels is None else str(labels)
        self.splits = None if splits is None else {str(k): list(v) for k, v in splits.items()}
        self.train_split = train_split
        self.val_split = val_split
        self.test_split = test_split
        self.predict_split = predict_split
        self.grid = grid
        self.train_grid = grid if train_region is None else grid.with_region(train_region)
        self.ray_drop = ray_drop
        self.batch_size = int(batch_size)
        self.num_workers = _default_workers() if num_workers is None else int(num_workers)
        self.frame_stride = int(frame_stride)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.evaluated_gt = EvaluatedGroundTruth.coerce(evaluated_gt)
        self.device_transforms = bool(device_transforms)
        if not 0 <= worker_niceness <= 19:
            raise ConfigError(f"data.worker_niceness must be in 0..19, got {worker_niceness}")
        self.worker_niceness = int(worker_niceness)
        self._source: Source | None = None
        self.datasets: dict[str, SweepDataset] = {}

    # -- setup -----------------------------------------------------------------------------------
    @property
    def source(self) -> Source:
        if self._source is None:
            spec = self.source_spec
            self._source = spec if isinstance(spec, Source) else build_source(spec)
        return self._source

    def split_logs(self, split: str) -> list[str]:
        """The log ids of ``split`` (checked against the source)."""
        known = self.source.log_ids()
        if self.splits is None:
            return list(known)
        if split not in self.splits:
            raise ConfigError(
                f"data.splits has no split {split!r}; splits are {sorted(self.splits)} "
                f"(set the split name to null to skip it)"
            )
        logs = self.splits[split]
        missing = [log for log in logs if log not in set(known)]
        if missing:
            raise DataError(
                f"data.splits[{split!r}]: log(s) {missing} are not in the "
                f"{self.source.name!r} source (root {getattr(self.source_spec, 'root', None)})"
            )
        return logs

    def _samples(self, split: str, stride: int) -> list[SampleKey]:
        out: list[SampleKey] = []
        for log in self.split_logs(split):
            out.extend((log, i) for i in range(0, self.source.num_frames(log), stride))
        return out

    def _check_labels(self, samples: Sequence[SampleKey]) -> None:
        """Fail in ``setup`` (not mid-epoch) when a training frame has no label entry."""
        from oyster.labelstore import LabelStore

        store = LabelStore(self.labels)
        by_log: dict[str, list[int]] = {}
        for log, i in samples:
            by_log.setdefault(log, []).append(i)
        for log, frames in by_log.items():
            if not store.has(log):
                raise DataError(
                    f"label store {self.labels}: no labels for training log {log!r} "
                    f"(expected file {store.path(log)}; logs present: {store.logs()[:10]})"
                )
            have = set(store.check_source(log, self.source, complete=False)
                       .frame_indices.tolist())
            missing = [i for i in frames if i not in have]
            if missing:
                raise DataError(
                    f"label store {self.labels}, log {log!r}: no entry for training frame(s) "
                    f"{missing[:10]} (a frame without boxes must still be written, as an empty "
                    f"Boxes)"
                )

    def _dataset(self, split: str, stage: str) -> SweepDataset:
        spec = self.source_spec if isinstance(self.source_spec, SourceSpec) else None
        if stage == "train":
            if self.labels is None:
                raise ConfigError("data.labels is required for training (a LabelStore directory)")
            samples = self._samples(split, self.frame_stride)
            self._check_labels(samples)
            return SweepDataset(
                self.source, samples, self.train_grid,
                labels=self.labels, labels_required=True, ray_drop=self.ray_drop,
                with_gt=False, seed=self.seed, spec=spec,
                device_transforms=self.device_transforms,
            )
        stride = 1 if stage == "predict" else self.frame_stride
        return SweepDataset(
            self.source, self._samples(split, stride), self.grid,
            labels=self.labels if stage != "predict" else None, labels_required=False,
            ray_drop=None, with_gt=True, seed=self.seed, spec=spec,
            evaluated_gt=self.evaluated_gt, device_transforms=self.device_transforms,
        )

    def set_training_labels(self, labels: str | os.PathLike[str],
                            train_region: Region | None = None) -> None:
        """Train on another label store (and region; None → the whole grid) from the next
        training loader on: the callback form of self-training swaps each round's targets in
        between epochs (:class:`oyster.selftrain.SelfTrainingCallback`)."""
        self.labels = str(labels)
        self.train_grid = self.grid if train_region is None else self.grid.with_region(
            train_region)
        self.datasets.pop("train", None)

    def setup(self, stage: str | None = None) -> None:
        """Build the source and the datasets the ``stage`` needs (fit, validate, test, predict).

        ``stage=None`` builds every dataset whose split the config has.
        """
        needs = {
            "fit": [("train", self.train_split), ("val", self.val_split)],
            "validate": [("val", self.val_split)],
            "test": [("test", self.test_split)],
            "predict": [("predict", self.predict_split or self.train_split)],
        }
        if stage is not None and stage not in needs:
            raise ConfigError(f"OysterDataModule.setup: unknown stage {stage!r}")
        wanted = needs[stage] if stage is not None else [p for v in needs.values() for p in v]
        for kind, split in wanted:
            if split is None or kind in self.datasets:
                continue
            if stage is None and self.splits is not None and split not in self.splits:
                continue
            if kind == "train" and self.labels is None:
                # An error only when training starts (train_dataloader): until then a callback
                # may still set the labels (set_training_labels).
                continue
            self.datasets[kind] = self._dataset(split, kind)

    # -- loaders ---------------------------------------------------------------------------------
    def _loader(self, kind: str, sampler: Sampler | None = None) -> DataLoader:
        ds = self.datasets[kind]
        workers = self.num_workers
        return DataLoader(
            ds,
            batch_size=self.batch_size,
            sampler=sampler,
            shuffle=False,
            num_workers=workers,
            collate_fn=collate,
            worker_init_fn=(functools.partial(worker_init, niceness=self.worker_niceness)
                            if workers > 0 else None),
            pin_memory=torch.cuda.is_available(),
            persistent_workers=workers > 0 and kind == "train",
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        if "train" not in self.datasets:
            self.setup("fit")
        if "train" not in self.datasets:  # no labels or no split: say which
            if self.train_split is None:
                raise ConfigError("data.train_split is null: no logs to train on")
            self.datasets["train"] = self._dataset(self.train_split, "train")
        ds = self.datasets["train"]
        return self._loader("train", EpochSampler(len(ds), shuffle=self.shuffle, seed=self.seed))

    def val_dataloader(self) -> DataLoader | list:
        if self.val_split is None:
            return []
        if "val" not in self.datasets:
            self.setup("validate")
        return self._loader("val")

    def test_dataloader(self) -> DataLoader | list:
        if self.test_split is None:
            return []
        if "test" not in self.datasets:
            self.setup("test")
        return self._loader("test")

    def predict_dataloader(self) -> DataLoader:
        if "predict" not in self.datasets:
            self.setup("predict")
        # Under DDP each rank predicts whole logs and writes their label files itself
        # (oyster.data.sharding); Lightning keeps a DistributedSampler it is given.
        trainer = self.trainer
        sampler = None
        if trainer is not None and trainer.world_size > 1:
            from oyster.data.sharding import LogShardSampler

            sampler = LogShardSampler(self.datasets["predict"].samples, trainer.world_size,
                                      trainer.global_rank)
            # With fewer logs than ranks some ranks have nothing to predict: legal here.
            self.allow_zero_length_dataloader_with_multiple_devices = True
        return self._loader("predict", sampler)

    # -- the device path -------------------------------------------------------------------------
    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """Stack, ray drop and voxelise a :class:`PointsBatch` on its device (device path); a
        :class:`SweepBatch` (CPU path) passes through."""
        if isinstance(batch, PointsBatch):
            return batch.voxelize()
        return batch


__all__ = [
    "EpochSampler",
    "OysterDataModule",
    "PointsBatch",
    "PointsSample",
    "Sample",
    "SampleMeta",
    "SweepBatch",
    "SweepDataset",
    "collate",
    "sample_rng",
]
