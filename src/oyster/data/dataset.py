"""The detector's samples: :class:`SweepDataset` (one frame of a log) and :class:`EpochSampler`.

One sample is one frame of a log: its sweep and the previous ``grid.num_sweeps - 1`` sweeps, ray
dropped (training only) each in its own ego frame, moved into the current ego frame, voxelised into
sparse occupied-voxel indices; plus the pseudo-label targets of that frame from a
:class:`~oyster.labelstore.LabelStore`, cropped to the grid's region. A sample is a typed
:class:`~oyster.data.batch.Sample` (or :class:`~oyster.data.batch.PointsSample`), which
:func:`~oyster.data.batch.collate` batches (the contract with :mod:`oyster.models`, documented in
``docs/pipeline.md`` and in :mod:`oyster.data.batch`).

Two data paths give the same batches: by default the loader workers do all of the above with numpy
(the reference); with ``device_transforms=True`` the workers only read (points, beams, poses,
targets, and the ray-drop draws of the seeded generator) and the stacking, ray dropping and
voxelising run as torch ops on the batch's device
(:meth:`~oyster.data.datamodule.OysterDataModule.on_after_batch_transfer`,
:mod:`oyster.data.device`).

Determinism: the random generator of a training sample is seeded with ``(seed, epoch, crc32(log_id),
frame index)`` (:func:`sample_rng`); the epoch travels with the index from the sampler
(:class:`EpochSampler`), so the same seed gives the same batches whatever the number of workers and
whether they persist.
"""

from __future__ import annotations

import os
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from oyster._arrays import take_rows
from oyster.data.batch import PointsSample, Sample, SampleMeta
from oyster.data.raydrop import RayDrop, RayDropParams
from oyster.data.sources import Source, SourceSpec, build_source
from oyster.data.sweeps import ego_from_past, preimage_bounds, stack_sweeps, sweep_indices
from oyster.data.voxelize import VoxelGrid, voxelize
from oyster.errors import DataError
from oyster.groundtruth import PAPER_GROUND_TRUTH, EvaluatedGroundTruth
from oyster.structures import Boxes, Frame

# (log id, frame index)
SampleKey = tuple[str, int]


def sample_rng(seed: int, epoch: int, log_id: str, index: int) -> np.random.Generator:
    """The generator of one training sample's augmentation: a function of its arguments only."""
    return np.random.default_rng([int(seed), int(epoch), zlib.crc32(log_id.encode()), int(index)])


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

    def target_sizes(self) -> np.ndarray:
        """``(K, 2) float64``: length and width (metres, length the longer side) of every target
        box the samples train on (in the grid's region, ``ignore`` boxes left out), read from
        the label store without loading a sweep. Empty without labels."""
        sizes = [np.zeros((0, 2))]
        for log_id, index in self.samples:
            boxes = self._targets(log_id, index)
            if boxes is None or len(boxes) == 0:
                continue
            boxes = boxes.crop(self.grid.region)
            if "ignore" in boxes:
                boxes = boxes[~boxes.ignore]
            sizes.append(boxes.canonical().bev[:, 2:4].astype(np.float64))
        return np.concatenate(sizes)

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
                keep = drop.keep_mask(take_rows(f.points, idx), f.beam[idx], draws[k],
                                      f.meta.get("sensor_height"))
                sweeps[k] = take_rows(sweeps[k], idx[keep])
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
            points.append(take_rows(pts, keep))
            beams.append(take_rows(np.asarray(f.beam, dtype=np.int16), keep))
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


__all__ = ["EpochSampler", "SampleKey", "SweepDataset", "sample_rng"]
