"""OysterDataModule, SweepDataset, collate: the batch contract on hand-built and synthetic logs."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
import torch

from oyster import Boxes, ConfigError, DataError, Frame
from oyster.data.batch import Sample, SampleMeta, SweepBatch, collate
from oyster.data.datamodule import OysterDataModule
from oyster.data.dataset import EpochSampler, SweepDataset, sample_rng
from oyster.data.raydrop import RayDrop
from oyster.data.sources import Source, SourceSpec
from oyster.data.sweeps import stack_sweeps
from oyster.data.voxelize import VoxelGrid, densify, voxelize
from oyster.geometry.transforms import invert_rigid, se3_from_xyz_yaw, transform_points
from oyster.labelstore import LabelStore
from oyster.structures import FULL_RANGE, NEAR_RANGE, Region

NUM_FRAMES = 7


class MemorySource(Source):
    """Two small hand-made logs: random static world points seen from a moving ego."""

    name = "memory"

    def __init__(self, num_frames: int = NUM_FRAMES, points: int = 3000) -> None:
        self._n = num_frames
        self._logs = {}
        for li, log in enumerate(("log_a", "log_b")):
            rng = np.random.default_rng(li)
            world = rng.uniform([-10, -50, -1.0], [100, 50, 4.0], size=(points, 3))
            poses = np.stack([se3_from_xyz_yaw(1.5 * t, 0.1 * t, 0.0, 0.02 * t)
                              for t in range(num_frames)])
            frames = []
            for t in range(num_frames):
                pts = transform_points(invert_rigid(poses[t]), world).astype(np.float32)
                beam = rng.integers(0, 64, size=len(pts)).astype(np.int16)
                gt = Boxes.from_bev([[20.0 + t, 1.0, 4.0, 2.0, 0.0], [70.0, -35.0, 4.0, 2.0, 1.0]])
                frames.append(Frame(pts, beam, 10**8 * t, poses[t], log, t, gt,
                                    {"sensor_height": 1.8}))
            self._logs[log] = (poses, frames)

    def log_ids(self):
        return sorted(self._logs)

    def num_frames(self, log_id):
        return self._n

    def poses(self, log_id):
        return self._logs[log_id][0]

    def timestamps(self, log_id):
        return np.arange(self._n, dtype=np.int64) * 10**8

    def _frame(self, log_id, index):
        return self._logs[log_id][1][index]


def label_boxes(t: int) -> Boxes:
    """Frame t's pseudo-labels: none on frame 2; a near, a far and an ignored box otherwise."""
    if t == 2:
        return Boxes.empty(["ignore", "score"])
    return Boxes.from_bev(
        [[10.0 + t, 2.0, 4.0, 1.8, 0.1], [60.0, 30.0, 4.2, 1.9, -0.5], [15.0, -5.0, 1.0, 0.8, 0.0]],
        score=[0.9, 0.8, 0.5], ignore=[False, False, True],
    )


@pytest.fixture(scope="module")
def source():
    return MemorySource()


@pytest.fixture(scope="module")
def labels(tmp_path_factory):
    root = tmp_path_factory.mktemp("labels")
    store = LabelStore(root)
    for log in ("log_a", "log_b"):
        store.write(log, [label_boxes(t) for t in range(NUM_FRAMES)], round=0, source="test")
    return str(root)


SMALL_GRID = VoxelGrid(Region(0.0, 80.0, -40.0, 40.0), bev_step=0.625, num_sweeps=5)


def make_dm(source, labels, **kw):
    splits = {"train": ["log_a", "log_b"], "val": ["log_b"]}
    args = dict(source=source, labels=labels, splits=splits, grid=SMALL_GRID, batch_size=3,
                num_workers=0)
    args.update(kw)
    return OysterDataModule(**args)


def check_contract(batch, grid, batch_size):
    assert isinstance(batch, SweepBatch)
    assert {f.name for f in dataclasses.fields(batch)} == {"voxels", "grid", "boxes", "ignore",
                                                            "gt", "meta", "bev"}
    assert batch.bev is None  # densified by the model, on its device
    assert batch.batch_size == batch_size and batch.grid == grid
    v = batch.voxels
    assert v.dtype == torch.int64 and v.ndim == 2 and v.shape[1] == 4 and len(v) > 0
    c, h, w = grid.shape
    assert v[:, 0].min() >= 0 and v[:, 0].max() < batch_size
    assert v[:, 1].min() >= 0 and v[:, 1].max() < c
    assert v[:, 2].min() >= 0 and v[:, 2].max() < h
    assert v[:, 3].min() >= 0 and v[:, 3].max() < w
    assert len(torch.unique(v, dim=0)) == len(v)
    for key in ("boxes", "ignore", "gt", "meta"):
        assert len(getattr(batch, key)) == batch_size
    for boxes, ignore in zip(batch.boxes, batch.ignore, strict=True):
        assert boxes.dtype == torch.float32 and boxes.ndim == 2 and boxes.shape[1] == 5
        assert ignore.dtype == torch.bool and ignore.shape == (len(boxes),)
        if len(boxes):
            assert grid.region.contains(boxes[:, :2].numpy()).all()
    for meta in batch.meta:
        assert isinstance(meta, SampleMeta)
        assert isinstance(meta.log_id, str) and isinstance(meta.index, int)
        assert isinstance(meta.timestamp_ns, int)


def test_no_file_io_in_init(tmp_path):
    dm = OysterDataModule(SourceSpec("no-such-source", str(tmp_path / "missing")),
                          labels=str(tmp_path / "nothing"))
    assert dm.datasets == {}
    with pytest.raises(ConfigError):
        dm.setup("fit")


def test_train_batches_obey_the_contract(source, labels):
    dm = make_dm(source, labels, train_region=NEAR_RANGE)
    dm.setup("fit")
    near = SMALL_GRID.with_region(NEAR_RANGE)
    assert dm.datasets["train"].grid == near and dm.datasets["val"].grid == SMALL_GRID
    batches = list(dm.train_dataloader())
    assert [b.batch_size for b in batches] == [3, 3, 3, 3, 2]  # 14 samples, no resampling
    seen = []
    for b in batches:
        check_contract(b, near, b.batch_size)
        assert b.gt == [None] * b.batch_size  # ground truth never reaches training
        for boxes, ignore, meta in zip(b.boxes, b.ignore, b.meta, strict=True):
            t = meta.index
            seen.append((meta.log_id, t))
            if t == 2:
                assert boxes.shape == (0, 5)  # an empty label set is a legal target
            else:
                # The far box (60, 30) is outside the near range; the ignored one stays, flagged.
                assert torch.allclose(boxes, torch.tensor([[10.0 + t, 2, 4, 1.8, 0.1],
                                                           [15.0, -5, 1, 0.8, 0]]))
                assert ignore.tolist() == [False, True]
    assert sorted(seen) == [(log, t) for log in ("log_a", "log_b") for t in range(NUM_FRAMES)]


def test_val_batches_full_range_with_ground_truth(source, labels):
    dm = make_dm(source, labels, frame_stride=3)
    dm.setup("validate")
    batches = list(dm.val_dataloader())
    metas = [m for b in batches for m in b.meta]
    assert [(m.log_id, m.index) for m in metas] == [("log_b", 0), ("log_b", 3), ("log_b", 6)]
    b = batches[0]
    check_contract(b, SMALL_GRID, 3)
    assert len(b.boxes[0]) == 3  # full range keeps the far box
    assert all(isinstance(g, Boxes) and len(g) == 2 for g in b.gt)


def test_predict_covers_every_frame_without_targets(source, labels):
    dm = make_dm(source, None, frame_stride=3, predict_split="val")
    dm.setup("predict")
    metas = [m for b in dm.predict_dataloader() for m in b.meta]
    assert [m.index for m in metas] == list(range(NUM_FRAMES))
    assert all(not m.has_labels for m in metas)


def test_batch_densifies_to_the_hand_stacked_sweeps(source, labels):
    # End-to-end cross-check without augmentation: dataset → collate → densify equals
    # hand stacking → voxelize → dense.
    ds = SweepDataset(source, [("log_a", 5), ("log_a", 1)], SMALL_GRID, labels=labels)
    batch = collate([ds[0], ds[1]])
    dense = densify(batch.voxels, 2, SMALL_GRID)
    for b, t in enumerate((5, 1)):
        frames = [source.frame("log_a", i) if i >= 0 else None for i in range(t, t - 5, -1)]
        ref = torch.from_numpy(voxelize(stack_sweeps(frames), SMALL_GRID))
        expected = torch.zeros(SMALL_GRID.shape)
        expected[ref[:, 0], ref[:, 1], ref[:, 2]] = 1
        assert torch.equal(dense[b], expected)
    # Frame 1 has only one past sweep: channel groups 2..4 are empty.
    assert dense[1, 2 * 35:].sum() == 0 and dense[1, 35:70].sum() > 0


@pytest.mark.parametrize("per_sweep", [False, True])
def test_ray_dropped_sample_equals_dropping_whole_sweeps(source, labels, per_sweep):
    # The dataset drops rays only on the points inside the grid; that must equal dropping whole
    # sweeps (each in its own frame) with the same draws, then stacking and voxelising.
    drop = RayDrop(per_sweep=per_sweep)
    ds = SweepDataset(source, [("log_b", 6)], SMALL_GRID, labels=labels, ray_drop=drop, seed=9)
    for epoch in range(6):
        got = ds[(epoch, 0)].voxels.numpy()
        rng = sample_rng(9, epoch, "log_b", 6)
        params = drop.sample(rng)
        frames = [source.frame("log_b", i) for i in range(6, 1, -1)]
        keep = []
        for k, f in enumerate(frames):
            if per_sweep and k > 0:
                params = drop.sample(rng)
            keep.append(drop.keep_mask(f.points, f.beam, params, 1.8))
        expected = voxelize(stack_sweeps(frames, keep), SMALL_GRID)
        assert np.array_equal(got, expected)


def test_collate_shapes():
    grid = VoxelGrid()
    samples = [
        Sample(voxels=torch.tensor([[0, 1, 2], [3, 4, 5]]), boxes=torch.zeros(0, 5),
               ignore=torch.zeros(0, dtype=torch.bool), gt=None, grid=grid,
               meta=SampleMeta("log", 0)),
        Sample(voxels=torch.zeros(0, 3, dtype=torch.int64), boxes=torch.ones(2, 5),
               ignore=torch.tensor([True, False]), gt=None, grid=grid, meta=SampleMeta("log", 1)),
        Sample(voxels=torch.tensor([[7, 8, 9]]), boxes=torch.ones(1, 5),
               ignore=torch.tensor([False]), gt=Boxes.empty(), grid=grid,
               meta=SampleMeta("log", 2)),
    ]
    batch = collate(samples)
    assert batch.voxels.tolist() == [[0, 0, 1, 2], [0, 3, 4, 5], [2, 7, 8, 9]]
    assert batch.batch_size == 3 and batch.grid is grid
    assert [tuple(b.shape) for b in batch.boxes] == [(0, 5), (2, 5), (1, 5)]
    assert [m.index for m in batch.meta] == [0, 1, 2]
    other = dataclasses.replace(samples[0], grid=grid.with_region(NEAR_RANGE))
    with pytest.raises(DataError, match="grids"):
        collate([samples[0], other])


def test_batch_survives_lightning_transfer(source, labels):
    from lightning.fabric.utilities.apply_func import move_data_to_device

    dm = make_dm(source, labels)
    dm.setup("fit")
    batch = next(iter(dm.val_dataloader()))
    moved = move_data_to_device(batch, torch.device("cpu"))
    assert moved.grid == batch.grid and torch.equal(moved.voxels, batch.voxels)
    assert isinstance(moved.gt[0], Boxes)


def test_ray_drop_only_in_training_and_seeded(source, labels):
    ds = SweepDataset(source, [("log_a", 4)], SMALL_GRID, labels=labels, ray_drop=RayDrop(),
                      seed=3)
    plain = SweepDataset(source, [("log_a", 4)], SMALL_GRID, labels=labels)
    full = len(plain[0].voxels)
    sizes = {len(ds[(epoch, 0)].voxels) for epoch in range(12)}
    assert max(sizes) <= full and min(sizes) < full and len(sizes) > 2
    # Same (seed, epoch, sample) → the same voxels; a fresh dataset agrees.
    again = SweepDataset(source, [("log_a", 4)], SMALL_GRID, labels=labels, ray_drop=RayDrop(),
                         seed=3)
    assert torch.equal(ds[(5, 0)].voxels, again[(5, 0)].voxels)


def test_deterministic_across_worker_counts_and_epochs(source, labels):
    def epochs(workers, n=2):
        dm = make_dm(source, labels, num_workers=workers, seed=11)
        dm.setup("fit")
        loader = dm.train_dataloader()
        out = []
        for _ in range(n):
            out.append([(tuple((m.log_id, m.index) for m in b.meta), b.voxels)
                        for b in loader])
        return out

    a, b = epochs(0), epochs(2)
    for ea, eb in zip(a, b, strict=True):
        for (ma, va), (mb, vb) in zip(ea, eb, strict=True):
            assert ma == mb and torch.equal(va, vb)
    # Epochs differ (new order and new augmentation draws).
    assert [m for m, _ in a[0]] != [m for m, _ in a[1]]


def _niceness_after_worker_init(niceness, queue):
    from oyster.data.datamodule import worker_init

    worker_init(0, niceness=niceness)
    queue.put(os.nice(0))


@pytest.mark.skipif(not hasattr(os, "nice"), reason="POSIX only")
def test_loader_workers_are_niced(source, labels):
    import multiprocessing as mp

    dm = make_dm(source, labels, num_workers=1, worker_niceness=7)
    dm.setup("fit")
    init = dm.train_dataloader().worker_init_fn
    assert init.keywords == {"niceness": 7}
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_niceness_after_worker_init, args=(7, queue))
    proc.start()
    got = queue.get(timeout=60)
    proc.join(timeout=60)
    assert got == min(os.nice(0) + 7, 19)  # the worker's niceness, not this process's
    assert make_dm(source, labels, num_workers=0).train_dataloader().worker_init_fn is None
    with pytest.raises(ConfigError, match="worker_niceness"):
        make_dm(source, labels, worker_niceness=25)


def test_epoch_sampler():
    s = EpochSampler(5, shuffle=True, seed=0)
    first, second = list(s), list(s)
    assert {e for e, _ in first} == {0} and {e for e, _ in second} == {1}
    assert sorted(i for _, i in first) == list(range(5))
    s.set_epoch(0)
    assert list(s) == first
    assert list(EpochSampler(3, shuffle=False)) == [(0, 0), (0, 1), (0, 2)]


def test_user_mistakes_name_the_problem(source, labels, tmp_path):
    dm = make_dm(source, labels, splits={"train": ["log_a", "log_zzz"]}, val_split=None)
    with pytest.raises(DataError, match="log_zzz"):
        dm.setup("fit")
    dm = make_dm(source, labels, splits={"training": ["log_a"]})
    with pytest.raises(ConfigError, match="'train'"):
        dm.setup("fit")
    dm = make_dm(source, None)
    dm.setup("fit")  # no labels yet: legal until training starts (a callback may set them)
    with pytest.raises(ConfigError, match="data.labels is required"):
        dm.train_dataloader()
    partial = LabelStore(tmp_path / "partial")
    partial.write("log_a", [label_boxes(t) for t in range(3)])
    dm = make_dm(source, str(tmp_path / "partial"), val_split=None)
    with pytest.raises(DataError, match=r"log 'log_a'.*\[3, 4, 5, 6\]"):
        dm.setup("fit")
    partial.write("log_a", [label_boxes(t) for t in range(NUM_FRAMES)])
    dm = make_dm(source, str(tmp_path / "partial"), val_split=None)
    with pytest.raises(DataError, match="'log_b'"):
        dm.setup("fit")
    # Labels of every 3rd frame suffice for training with frame_stride=3.
    partial.write("log_b", [label_boxes(t) for t in (0, 3, 6)], frame_indices=[0, 3, 6])
    dm = make_dm(source, str(tmp_path / "partial"), val_split=None, frame_stride=3)
    dm.setup("fit")
    assert len(list(dm.train_dataloader())) == 2
    ds = SweepDataset(source, [("log_b", 5)], SMALL_GRID, labels=str(tmp_path / "partial"),
                      labels_required=True)
    with pytest.raises(DataError, match="frame 5"):
        ds[0]
    with pytest.raises(ConfigError):
        OysterDataModule(SourceSpec(), batch_size=0)


def test_all_logs_when_no_splits(source, labels):
    dm = make_dm(source, labels, splits=None)
    dm.setup()
    assert set(dm.datasets) == {"train", "val", "test", "predict"}
    assert len(dm.datasets["train"]) == 2 * NUM_FRAMES


def test_full_range_default_grid_shape(source, labels):
    dm = OysterDataModule(source, labels=labels, splits={"train": ["log_a"]}, val_split=None,
                          batch_size=2, num_workers=0, ray_drop=RayDrop(enabled=False))
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    check_contract(batch, VoxelGrid(), 2)
    assert batch.grid.shape == (175, 512, 512) and batch.grid.region == FULL_RANGE


# ------------------------------------------------------------------------- the synthetic source

TINY_SYNTHETIC = SourceSpec("synthetic", None, {"num_logs": 2, "frames_per_log": 3, "seed": 5,
                                                "azimuth_step_deg": 1.0})


def test_synthetic_source_batches_obey_the_contract(tmp_path):
    from oyster.data.sources import build_source

    src = build_source(TINY_SYNTHETIC)
    logs = src.log_ids()
    store = LabelStore(tmp_path / "round_0")
    for log in logs:
        # Ground truth as stand-in pseudo-labels, one flagged ignore per frame.
        boxes = []
        for f in src.frames(log):
            ign = np.zeros(len(f.gt), bool)
            ign[:1] = True
            boxes.append(Boxes.from_bev(f.gt.bev, ignore=ign))
        store.write(log, boxes)
    dm = OysterDataModule(TINY_SYNTHETIC, labels=str(store.root),
                          splits={"train": logs[:1], "val": logs[1:]}, train_region=NEAR_RANGE,
                          batch_size=2, num_workers=1)
    dm.setup("fit")
    train = list(dm.train_dataloader())
    assert [b.batch_size for b in train] == [2, 1]
    near = VoxelGrid().with_region(NEAR_RANGE)
    for b in train:
        check_contract(b, near, b.batch_size)
        assert sum(int(i.sum()) for i in b.ignore) <= b.batch_size
    val = list(dm.val_dataloader())
    check_contract(val[0], VoxelGrid(), 2)
    assert all(isinstance(g, Boxes) for g in val[0].gt)
    dense = densify(val[0].voxels, 2, VoxelGrid())
    assert dense.shape == (2, 175, 512, 512)
    # The ground (z ≈ 0 → height bin 7) is the most occupied bin of the current sweep.
    per_bin = dense[:, :35].sum(dim=(0, 2, 3))
    assert int(per_bin.argmax()) == 7


def test_datamodule_from_a_lightning_style_config():
    from jsonargparse import ArgumentParser

    parser = ArgumentParser()
    parser.add_argument("--data", type=OysterDataModule)
    cfg = parser.parse_string("""
data:
  class_path: oyster.data.OysterDataModule
  init_args:
    source: {name: synthetic, options: {num_logs: 2}}
    labels: /does/not/exist/round_0
    splits: {train: [synth-000], val: [synth-001]}
    train_region: {x_min: 0, x_max: 40, y_min: -20, y_max: 20}
    grid: {bev_step: 0.3125, num_sweeps: 3}
    ray_drop: {beam_ratios: [1, 2], enabled: true}
    batch_size: 4
    frame_stride: 2
""")
    dm = parser.instantiate(cfg).data
    assert isinstance(dm, OysterDataModule) and dm.datasets == {}
    assert dm.grid.shape == (105, 256, 256) and dm.train_grid.shape == (105, 128, 128)
    assert dm.ray_drop.beam_ratios == (1, 2) and dm.frame_stride == 2
    assert dm.source_spec.options == {"num_logs": 2}


def test_target_sizes_are_the_trained_boxes_longer_side_first(source, labels, tmp_path):
    dm = make_dm(source, labels)
    dm.setup("fit")
    sizes = dm.datasets["train"].target_sizes()
    # Two logs x 6 frames with boxes (frame 2 has none), each a 4.0 x 1.8 and a 4.2 x 1.9 box;
    # the ignored one left out.
    with_boxes = 2 * (NUM_FRAMES - 1)
    assert sizes.shape == (with_boxes * 2, 2)
    assert sorted(map(tuple, np.round(sizes, 3))) == sorted([(4.0, 1.8), (4.2, 1.9)] * with_boxes)
    # Round-0 training on the near range: the box at x = 60 m is not trained on.
    dm.set_training_labels(labels, Region(0.0, 40.0, -40.0, 40.0))
    dm.setup("fit")
    near = dm.datasets["train"].target_sizes()
    assert np.allclose(near, [[4.0, 1.8]] * with_boxes)
    # A box stored with l < w (another yaw convention) counts by its longer side.
    swapped = LabelStore(tmp_path / "swapped")
    for log in ("log_a", "log_b"):
        swapped.write(log, [Boxes.from_bev([[10.0, 2.0, 1.7, 4.4, 1.6]])] * NUM_FRAMES)
    dm.set_training_labels(tmp_path / "swapped")
    dm.setup("fit")
    assert np.allclose(dm.datasets["train"].target_sizes(), [[4.4, 1.7]] * (2 * NUM_FRAMES))
    # No labels at all: nothing (the module then keeps its zero bias).
    empty = SweepDataset(source, [("log_a", 0)], SMALL_GRID)
    assert empty.target_sizes().shape == (0, 2)
