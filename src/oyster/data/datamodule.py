"""The detector's data: :class:`SweepDataset`, :func:`collate` and :class:`OysterDataModule`.

One sample is one frame of a log: its sweep and the previous ``grid.num_sweeps - 1`` sweeps, ray
dropped (training only) each in its own ego frame, moved into the current ego frame, voxelised into
sparse occupied-voxel indices; plus the pseudo-label targets of that frame from a
:class:`~oyster.labelstore.LabelStore`, cropped to the grid's region. The batch is a typed
:class:`~oyster.data.batch.SweepBatch` (the contract with :mod:`oyster.models`, documented in
``docs/pipeline.md`` and in :mod:`oyster.data.batch`).

Two data paths give the same batches: by default the loader workers do all of the above with numpy
(the reference); with ``device_transforms=True`` the workers only read (points, beams, poses,
targets, and the ray-drop draws of the seeded generator) and the stacking, ray dropping and
voxelising run as torch ops on the batch's device in
:meth:`OysterDataModule.on_after_batch_transfer` (:mod:`oyster.data.device`).

Determinism: the random generator of a training sample is seeded with ``(seed, epoch, crc32(log_id),
frame index)``; the epoch travels with the index from the sampler (:class:`EpochSampler`), so the
same seed gives the same batches whatever the number of workers and whether they persist.
"""

from __future__ import annotations

import os
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from oyster.data.batch import (
    PointsBatch,
    PointsSample,
    Sample,
    SampleMeta,
    SweepBatch,
    collate,
)
from oyster.data.raydrop import RayDrop, RayDropParams
from oyster.data.sources import Source, SourceSpec, build_source
from oyster.data.sweeps import ego_from_past, preimage_bounds, stack_sweeps, sweep_indices
from oyster.data.voxelize import VoxelGrid, voxelize
from oyster.errors import ConfigError, DataError
from oyster.groundtruth import PAPER_GROUND_TRUTH, EvaluatedGroundTruth
from oyster.structures import Boxes, Frame, Region

# (log id, frame index)
SampleKey = tuple[str, int]


def sample_rng(seed: int, epoch: int, log_id: str, index: int) -> np.random.Generator:
    """The generator of one training sample's augmentation: a function of its arguments only."""
    return np.random.default_rng([int(seed), int(epoch), zlib.crc32(log_id.encode()), int(index)])


def worker_init(worker_id: int) -> None:
    """Loader-worker start-up: one BLAS thread per worker.

    torch already runs one thread per worker; numpy's BLAS pool does not, and W workers each
    spinning a pool of all cores make small matmuls (point transforms in sources) 10-40x slower.
    """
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


class SweepDataset(Dataset):
    """Samples ``(log_id, frame)`` of a source as voxelised multi-sweep stacks with their targets.

    Args:
        source: a :class:`Source`, or a :class:`SourceSpec` (built on first use).
        samples: the ``(log_id, frame index)`` pairs, in dataset order.
        grid: the voxel grid (its region is the one cropped to: near range in round-0 training).
        labels: LabelStore directory, or None (no targets: ``boxes`` empty).
        labels_required: raise ``DataError`` when a log is missing from the store (training); else
            such samples get empty targets and ``meta.has_labels = False``.
        ray_drop: augmentation settings, or None for none (evaluation, prediction).
        with_gt: put the source's ground truth in the sample (validation only, never training),
            with ``ignore`` set by ``evaluated_gt`` on the boxes that do not count.
        evaluated_gt: which ground truth counts (default the paper's: vehicle, pedestrian and
            cyclist boxes holding a point; :mod:`oyster.metrics.groundtruth`).
        seed: base seed of the augmentation.
        cache_frames: frames kept in a per-worker LRU cache (sequential access re-reads each frame
            for ``num_sweeps`` consecutive samples).
        spec: the spec ``source`` was built from, if any: when the dataset is pickled (spawned
            workers) the source is left out and rebuilt from it.
        device_transforms: give :class:`PointsSample` s (raw sweeps and ray-drop draws, stacked
            and voxelised later on the batch's device) instead of voxelised :class:`Sample` s.

    ``dataset[i]`` takes an int or an ``(epoch, i)`` pair (from :class:`EpochSampler`).
    """

    def __init__(
        self,
        source: Source | SourceSpec,
        samples: Sequence[SampleKey],
        grid: VoxelGrid,
        labels: str | os.PathLike[str] | None = None,
        labels_required: bool = False,
        ray_drop: RayDrop | None = None,
        with_gt: bool = False,
        seed: int = 0,
        cache_frames: int = 16,
        spec: SourceSpec | None = None,
        evaluated_gt: EvaluatedGroundTruth = PAPER_GROUND_TRUTH,
        device_transforms: bool = False,
    ) -> None:
        self.samples = [(str(log), int(i)) for log, i in samples]
        self.device_transforms = bool(device_transforms)
        self.grid = grid
        self.labels = None if labels is None else str(labels)
        self.labels_required = labels_required
        self.ray_drop = ray_drop if ray_drop is not None and ray_drop.enabled else None
        self.with_gt = with_gt
        self.evaluated_gt = evaluated_gt
        self.seed = int(seed)
        self.cache_frames = int(cache_frames)
        self._spec = source if isinstance(source, SourceSpec) else spec
        self._source = None if isinstance(source, SourceSpec) else source
        self._reset_caches()

    def _reset_caches(self) -> None:
        self._frame_cache: OrderedDict[SampleKey, Frame] = OrderedDict()
        self._label_cache: dict[str, dict[int, Boxes] | None] = {}
        self._store = None

    def __getstate__(self) -> dict[str, Any]:
        # Workers rebuild the source from its spec and start with empty caches.
        state = dict(self.__dict__)
        if self._spec is not None:
            state["_source"] = None
        state["_frame_cache"] = OrderedDict()
        state["_label_cache"] = {}
        state["_store"] = None
        return state

    @property
    def source(self) -> Source:
        if self._source is None:
            assert self._spec is not None
            self._source = build_source(self._spec)
        return self._source

    def __len__(self) -> int:
        return len(self.samples)

    # -- loading ---------------------------------------------------------------------------------
    def _frame(self, log_id: str, index: int) -> Frame:
        key = (log_id, index)
        frame = self._frame_cache.get(key)
        if frame is None:
            frame = self.source.frame(log_id, index)
            self._frame_cache[key] = frame
            while len(self._frame_cache) > self.cache_frames:
                self._frame_cache.popitem(last=False)
        else:
            self._frame_cache.move_to_end(key)
        return frame

    def _labels(self, log_id: str) -> dict[int, Boxes] | None:
        """Frame index → boxes of ``log_id`` from the store, or None without labels for it."""
        if self.labels is None:
            return None
        if log_id not in self._label_cache:
            from oyster.labelstore import LabelStore

            if self._store is None:
                self._store = LabelStore(self.labels)
            if not self._store.has(log_id):
                if self.labels_required:
                    raise DataError(
                        f"label store {self.labels}: no labels for log {log_id!r} "
                        f"(expected file {self._store.path(log_id)})"
                    )
                self._label_cache[log_id] = None
            else:
                indices = self._store.info(log_id).frame_indices
                per_frame = self._store.read(log_id)
                self._label_cache[log_id] = {int(i): b for i, b in zip(indices, per_frame,
                                                                       strict=True)}
        return self._label_cache[log_id]

    def _targets(self, log_id: str, index: int) -> Boxes | None:
        labels = self._labels(log_id)
        if labels is None:
            return None
        boxes = labels.get(index)
        if boxes is None:
            if self.labels_required:
                raise DataError(
                    f"label store {self.labels}, log {log_id!r}: no entry for frame {index} "
                    f"(a frame without boxes must still be written, as an empty Boxes)"
                )
            return None
        return boxes

    # -- one sample ------------------------------------------------------------------------------
    def __getitem__(self, key: int | tuple[int, int]) -> Sample | PointsSample:
        epoch, idx = (0, key) if isinstance(key, (int, np.integer)) else key
        log_id, index = self.samples[int(idx)]
        frames = [None if i is None else self._frame(log_id, i)
                  for i in sweep_indices(index, self.grid.num_sweeps)]
        current = frames[0]
        assert current is not None
        draws = self._draws(frames, epoch, log_id, index)

        region = self.grid.region
        labels = self._targets(log_id, index)
        targets = Boxes.empty() if labels is None else labels.crop(region)
        ignore = targets.ignore if "ignore" in targets else np.zeros(len(targets), dtype=bool)
        gt = None
        if self.with_gt and current.gt is not None:
            gt = self.evaluated_gt.targets(current).crop(region)
        common = {
            "boxes": torch.from_numpy(np.ascontiguousarray(targets.bev, dtype=np.float32)),
            "ignore": torch.from_numpy(np.ascontiguousarray(ignore, dtype=bool)),
            "gt": gt,
            "grid": self.grid,
            "meta": SampleMeta(log_id=log_id, index=int(index),
                               timestamp_ns=int(current.timestamp_ns),
                               has_labels=labels is not None),
        }
        if self.device_transforms:
            return self._points_sample(frames, draws, common)
        return Sample(voxels=torch.from_numpy(self._voxelize(frames, draws)), **common)

    def _draws(self, frames: Sequence[Frame | None], epoch: int, log_id: str,
               index: int) -> list[RayDropParams | None] | None:
        """The ray-drop parameters of each sweep (None: missing sweep), or None without ray
        dropping. Drawn from the sample's generator in sweep order, missing sweeps drawing
        nothing: both data paths use these very draws."""
        if self.ray_drop is None:
            return None
        drop = self.ray_drop
        rng = sample_rng(self.seed, epoch, log_id, index)
        params = drop.sample(rng)
        out: list[RayDropParams | None] = []
        for k, f in enumerate(frames):
            if f is None:
                out.append(None)
                continue
            if drop.per_sweep and k > 0:
                params = drop.sample(rng)
            out.append(params)
        return out

    def _sensor_height(self, frame: Frame) -> float:
        h = frame.meta.get("sensor_height")
        if h is None:
            h = self.ray_drop.sensor_height if self.ray_drop is not None else 0.0
        return float(h)

    def _voxelize(self, frames: Sequence[Frame | None],
                  draws: Sequence[RayDropParams | None] | None) -> np.ndarray:
        """The CPU path: stack, ray drop and voxelise one sample → ``(K, 3) int64``."""
        sweeps = stack_sweeps(frames)
        if draws is not None:
            # Ray dropping is per point, so dropping only the points that land in the grid gives
            # the same voxels as dropping whole sweeps, for about half the work. Each sweep is
            # dropped in its own ego frame (the sensor's angles).
            drop = self.ray_drop
            assert drop is not None
            for k, f in enumerate(frames):
                if f is None:
                    continue
                idx = np.flatnonzero(self.grid.contains(sweeps[k]))
                keep = drop.keep_mask(f.points[idx], f.beam[idx], draws[k],
                                      f.meta.get("sensor_height"))
                sweeps[k] = sweeps[k][idx[keep]]
        return voxelize(sweeps, self.grid)

    def _points_sample(self, frames: Sequence[Frame | None],
                       draws: Sequence[RayDropParams | None] | None,
                       common: dict[str, Any]) -> PointsSample:
        """The device path: the raw sweeps (less the points that cannot reach the grid), their
        transforms, sensor heights and ray-drop draws; no stacking, dropping or voxelising."""
        current = frames[0]
        assert current is not None
        s = len(frames)
        grid, r = self.grid, self.grid.region
        lo, hi = (r.x_min, r.y_min, grid.z_min), (r.x_max, r.y_max, grid.z_max)
        transforms = np.tile(np.eye(4), (s, 1, 1))
        heights = np.zeros(s, dtype=np.float64)
        counts = np.zeros(s, dtype=np.int64)
        points, beams = [], []
        for k, f in enumerate(frames):
            if f is None:
                continue
            if k > 0:
                transforms[k] = ego_from_past(current.pose, f.pose)
            heights[k] = self._sensor_height(f)
            # Leave out the points that cannot land in the grid (exact: a box holding the
            # grid's preimage), which roughly halves what goes to the device. Six float32
            # comparisons per point: the only per-point work of this path's workers.
            pts = np.asarray(f.points, dtype=np.float32)[:, :3]
            b_lo, b_hi = preimage_bounds(transforms[k], lo, hi)
            keep = np.ones(len(pts), dtype=bool)
            for c in range(3):  # per column: 8x faster than np.all over a 3-wide axis
                col = pts[:, c]
                keep &= col >= np.float32(b_lo[c])
                keep &= col <= np.float32(b_hi[c])
            points.append(pts[keep])
            beams.append(np.asarray(f.beam, dtype=np.int16)[keep])
            counts[k] = len(points[-1])
        points = np.concatenate(points)
        beam = np.concatenate(beams)
        drop = None
        if draws is not None:
            identity = RayDropParams().as_tuple()
            drop = torch.tensor([identity if d is None else d.as_tuple() for d in draws],
                                dtype=torch.int64)
        return PointsSample(
            points=torch.from_numpy(np.ascontiguousarray(points)),
            beam=torch.from_numpy(np.ascontiguousarray(beam)),
            counts=torch.from_numpy(counts),
            transforms=torch.from_numpy(transforms),
            sensor_height=torch.from_numpy(heights),
            drop=drop,
            min_norm=self.ray_drop.min_norm if self.ray_drop is not None else 0.1,
            **common,
        )


class EpochSampler(Sampler):
    """Yields ``(epoch, index)`` so workers know the epoch of each sample (see module docstring).

    Shuffles with ``default_rng((seed, epoch))``. Lightning calls :meth:`set_epoch` before each
    epoch; without it the epoch advances by one per iteration.
    """

    def __init__(self, num_samples: int, shuffle: bool = True, seed: int = 0) -> None:
        self.num_samples = int(num_samples)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self):
        epoch = self.epoch
        self.epoch += 1
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)
        else:
            order = np.arange(self.num_samples)
        return iter([(epoch, int(i)) for i in order])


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
            have = set(store.info(log).frame_indices.tolist())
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
            worker_init_fn=worker_init if workers > 0 else None,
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
