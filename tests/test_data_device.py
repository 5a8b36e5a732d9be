"""The device data path (``device_transforms=True``) against the numpy CPU path; the typed batch.

One spec for every implementation: the same seed must give the same voxels on the CPU path
(numpy, in the workers) and the device path (torch, after the transfer), on CPU here and on CUDA
when present.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch
from lightning.fabric.utilities.apply_func import move_data_to_device

from oyster import Boxes, Frame
from oyster.data.batch import PointsBatch, PointsSample, Sample, SampleMeta, SweepBatch, collate
from oyster.data.datamodule import OysterDataModule
from oyster.data.dataset import SweepDataset, sample_rng
from oyster.data.device import _passes, voxelize_points_batch
from oyster.data.raydrop import RayDrop, RayDropParams, keep_mask_torch
from oyster.data.sources import Source
from oyster.data.sweeps import apply_poses_torch, preimage_bounds
from oyster.data.voxelize import VoxelGrid, densify, voxelize, voxelize_torch
from oyster.errors import DataError
from oyster.geometry.transforms import invert_rigid, transform_points
from oyster.labelstore import LabelStore
from oyster.structures import NEAR_RANGE, Region

DEVICES = ["cpu", pytest.param("cuda", marks=[
    pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")])]
NUM_FRAMES = 6
GRID = VoxelGrid(Region(0.0, 80.0, -40.0, 40.0), bev_step=0.625, num_sweeps=4)


def rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def pose(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation(roll, pitch, yaw)
    out[:3, 3] = (x, y, z)
    return out


class TiltedSource(Source):
    """Two logs of static world points seen from an ego that rolls, pitches and turns; beams in
    [-1, 63] (some unknown), a per-log sensor height (one log leaves it to ``RayDrop``), frames
    of different sizes, and one frame without points."""

    name = "tilted"

    def __init__(self) -> None:
        self._logs = {}
        for li, log in enumerate(("log_a", "log_b")):
            rng = np.random.default_rng(10 + li)
            world = rng.uniform([-20, -60, -1.5], [110, 60, 5.0], size=(6000, 3))
            poses = np.stack([pose(2.0 * t, 0.3 * t, 0.05 * t, 0.01 * t, -0.02 * t, 0.03 * t)
                              for t in range(NUM_FRAMES)])
            frames = []
            for t in range(NUM_FRAMES):
                sub = world[rng.random(len(world)) < 0.7 + 0.05 * t]
                if li == 1 and t == 3:
                    sub = sub[:0]
                pts = transform_points(invert_rigid(poses[t]), sub).astype(np.float32)
                # A few points right at the sensor (no angles) and on the theta = pi seam.
                extra = np.array([[0.0, 0.0, 1.7], [-5.0, 0.0, 1.0], [0.0, 0.0, 0.0]], np.float32)
                pts = np.concatenate([pts, extra]) if len(pts) else pts
                beam = rng.integers(-1, 64, size=len(pts)).astype(np.int16)
                meta = {"sensor_height": 1.7} if li == 0 else {}
                gt = Boxes.from_bev([[20.0 + t, 1.0, 4.0, 2.0, 0.0], [60.0, -30.0, 4.0, 2.0, 1.0]])
                frames.append(Frame(pts, beam, 10**8 * t, poses[t], log, t, gt, meta))
            self._logs[log] = (poses, frames)

    def log_ids(self):
        return sorted(self._logs)

    def num_frames(self, log_id):
        return NUM_FRAMES

    def poses(self, log_id):
        return self._logs[log_id][0]

    def timestamps(self, log_id):
        return np.arange(NUM_FRAMES, dtype=np.int64) * 10**8

    def _frame(self, log_id, index):
        return self._logs[log_id][1][index]


@pytest.fixture(scope="module")
def source():
    return TiltedSource()


@pytest.fixture(scope="module")
def labels(tmp_path_factory):
    root = tmp_path_factory.mktemp("labels")
    store = LabelStore(root)
    for log in ("log_a", "log_b"):
        store.write(log, [Boxes.from_bev([[10.0 + t, 2.0, 4.0, 1.8, 0.1],
                                          [15.0, -5.0, 1.0, 0.8, 0.0]], ignore=[False, True])
                          for t in range(NUM_FRAMES)])
    return str(root)


def assert_same_batch(a: SweepBatch, b: SweepBatch) -> None:
    assert a.grid == b.grid and a.meta == b.meta and a.batch_size == b.batch_size
    assert a.voxels.dtype == b.voxels.dtype == torch.int64
    assert torch.equal(a.voxels.cpu(), b.voxels.cpu())
    for x, y in zip(a.boxes + a.ignore, b.boxes + b.ignore, strict=True):
        assert torch.equal(x.cpu(), y.cpu())
    assert len(a.gt) == len(b.gt)
    for x, y in zip(a.gt, b.gt, strict=True):
        assert (x is None and y is None) or np.array_equal(x.bev, y.bev)


# ------------------------------------------------------------------- the pieces, one by one
@pytest.mark.parametrize("device", DEVICES)
def test_apply_poses_torch_equals_transform_points(device):
    rng = np.random.default_rng(0)
    poses = np.stack([pose(*rng.uniform(-50, 50, 3), *rng.uniform(-0.3, 0.3, 2),
                           rng.uniform(-3, 3)) for _ in range(4)])
    poses[0] = np.eye(4)
    pts = rng.uniform(-80, 80, (5000, 3)).astype(np.float32)
    cloud = np.sort(rng.integers(0, 4, len(pts)))
    got = apply_poses_torch(torch.from_numpy(poses).to(device), torch.from_numpy(pts).to(device),
                            torch.from_numpy(cloud).to(device))
    assert got.dtype == torch.float32 and got.shape == (5000, 3)
    expected = np.concatenate([transform_points(poses[c], pts[cloud == c]) for c in range(4)])
    assert np.array_equal(got.cpu().numpy(), expected)  # bit for bit
    assert np.array_equal(got.cpu().numpy()[cloud == 0], pts[cloud == 0])  # identity is exact


def test_preimage_bounds_hold_every_point_that_lands_in_the_box():
    rng = np.random.default_rng(5)
    lo, hi = np.array([0.0, -40.0, -1.5]), np.array([80.0, 40.0, 5.5])
    for _ in range(20):
        t = pose(*rng.uniform(-5, 5, 3), *rng.uniform(-0.2, 0.2, 2), rng.uniform(-3.2, 3.2))
        b_lo, b_hi = preimage_bounds(t, lo, hi)
        pts = rng.uniform(b_lo - 20, b_hi + 20, (20000, 3))
        moved = transform_points(t, pts)
        lands = np.all((moved >= lo) & (moved <= hi), axis=1)
        assert lands.any()
        assert np.all((pts[lands] >= b_lo) & (pts[lands] <= b_hi))
    b_lo, b_hi = preimage_bounds(np.eye(4), lo, hi, margin=0.0)
    assert np.array_equal(b_lo, lo) and np.array_equal(b_hi, hi)


@pytest.mark.parametrize("device", DEVICES)
def test_keep_mask_torch_equals_ray_drop(device):
    rng = np.random.default_rng(1)
    drop = RayDrop(beam_ratios=(1, 2, 3), spherical_ratios=(1, 2, 3))
    params = [drop.sample(rng) for _ in range(24)]
    assert sum(p.is_identity for p in params) < 24
    params[0] = RayDropParams()  # identity row
    heights = rng.uniform(0.0, 2.0, len(params))
    pts = rng.uniform(-60, 60, (30000, 3)).astype(np.float32)
    pts[:40] = 0.0  # at the ego origin, some at the sensor below
    pts[40:80, 1] = 0.0  # y = 0, x < 0: theta = pi, the seam
    pts[40:80, 0] = -np.abs(pts[40:80, 0])
    pts[80:120, :2] = 0.0  # straight down / up: phi = 0 or pi
    beam = rng.integers(-1, 64, len(pts)).astype(np.int16)
    cloud = rng.integers(0, len(params), len(pts))
    table = torch.tensor([p.as_tuple() for p in params], dtype=torch.int64, device=device)
    got = keep_mask_torch(torch.from_numpy(pts).to(device), torch.from_numpy(beam).to(device),
                          torch.from_numpy(cloud).to(device), table,
                          torch.from_numpy(heights).to(device), drop.min_norm).cpu().numpy()
    expected = np.zeros(len(pts), bool)
    for c, p in enumerate(params):
        m = cloud == c
        expected[m] = drop.keep_mask(pts[m], beam[m], p, float(heights[c]))
    assert np.array_equal(got, expected)
    assert 0 < got.sum() < len(got)
    assert got[cloud == 0].all()


@pytest.mark.parametrize("device", DEVICES)
def test_voxelize_torch_equals_voxelize(device):
    grid = VoxelGrid(Region(0.0, 20.0, -10.0, 10.0), bev_step=0.3125, num_sweeps=3)
    rng = np.random.default_rng(2)
    clouds = []
    for _ in range(2 * 3):
        pts = rng.uniform([-2, -12, -2], [22, 12, 6], (3000, 3)).astype(np.float32)
        pts[:5] = [[20.0, 0, 0], [0.0, 0, 0], [0.3125, -10.0, -1.5], [19.99, 9.99, 5.49],
                   [5.0, 10.0, 0.0]]  # far edges are outside, near edges inside
        clouds.append(pts)
    expected = []
    for b in range(2):
        v = voxelize(clouds[3 * b: 3 * b + 3], grid)
        expected.append(np.concatenate([np.full((len(v), 1), b), v], axis=1))
    cloud = np.concatenate([np.full(len(p), c) for c, p in enumerate(clouds)])
    got = voxelize_torch(torch.from_numpy(np.concatenate(clouds)).to(device),
                         torch.from_numpy(cloud).to(device), grid)
    assert got.device.type == device and got.dtype == torch.int64
    assert np.array_equal(got.cpu().numpy(), np.concatenate(expected))


# -------------------------------------------------------------------- whole samples and batches
def datasets(source, labels, ray_drop, seed=7, keys=None):
    keys = keys or [("log_a", 5), ("log_b", 1), ("log_b", 4), ("log_a", 0)]
    kw = dict(labels=labels, ray_drop=ray_drop, seed=seed, with_gt=True)
    return (SweepDataset(source, keys, GRID, **kw),
            SweepDataset(source, keys, GRID, device_transforms=True, **kw))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(("per_sweep", "max_points"), [(False, None), (True, None),
                                                       (True, 5000), (False, 10**9)])
def test_device_path_gives_the_cpu_voxels_for_the_same_seed(source, labels, per_sweep,
                                                            max_points, device):
    # max_points: one pass over the whole batch (per-point gathers of the draws and poses), or
    # passes of a few sweeps (the CPU default), or of single sweeps.
    drop = RayDrop(per_sweep=per_sweep)
    cpu, dev = datasets(source, labels, drop)
    full = None
    for epoch in range(5):
        keys = [(epoch, i) for i in range(len(cpu))]
        ref = collate([cpu[k] for k in keys])
        raw = collate([dev[k] for k in keys])
        assert isinstance(ref, SweepBatch) and isinstance(raw, PointsBatch)
        assert raw.drop is not None and raw.drop.shape == (4, 4, 7)
        got = voxelize_points_batch(raw.to(device), max_points=max_points)
        assert got.voxels.device.type == device
        assert_same_batch(got, ref)
        if full is None:
            plain, _ = datasets(source, labels, None)
            full = len(collate([plain[k] for k in keys]).voxels)
        assert len(ref.voxels) <= full
    # The draws did drop rays (else this would test nothing).
    sizes = {len(collate([cpu[(e, 0)]]).voxels) for e in range(8)}
    assert len(sizes) > 2


def test_passes_split_the_batch_between_sweeps():
    counts = torch.tensor([[5, 3, 0], [9, 2, 2]])
    assert _passes(counts, 8) == [(0, 3, 0, 8), (3, 4, 8, 17), (4, 6, 17, 21)]  # 9 > 8: alone
    assert _passes(counts, 100) == [(0, 6, 0, 21)]
    assert _passes(torch.zeros(2, 3, dtype=torch.int64), 8) == [(0, 6, 0, 0)]


def test_device_path_draws_come_from_the_sample_generator(source, labels):
    drop = RayDrop(per_sweep=True)
    _, dev = datasets(source, labels, drop, seed=3)
    s = dev[(2, 1)]  # ("log_b", 1): sweeps 2 and 3 are before the start of the log
    assert isinstance(s, PointsSample)
    rng = sample_rng(3, 2, "log_b", 1)
    expected = [drop.sample(rng).as_tuple(), drop.sample(rng).as_tuple()]
    expected += [RayDropParams().as_tuple()] * 2
    assert [tuple(row) for row in s.drop.tolist()] == expected
    assert s.counts.tolist()[2:] == [0, 0] and int(s.counts.sum()) == len(s.points)
    assert torch.equal(s.transforms[0], torch.eye(4, dtype=torch.float64))
    assert s.sensor_height.tolist() == [0.0, 0.0, 0.0, 0.0]  # log_b: RayDrop.sensor_height
    assert s.points.dtype == torch.float32 and s.beam.dtype == torch.int16
    # The worker left out the points that cannot reach the grid (behind the ego, say).
    assert 0 < int(s.counts[0]) < len(source.frame("log_b", 1).points)
    assert s.meta == SampleMeta("log_b", 1, 10**8, True)


def test_no_ray_drop_and_empty_frames(source, labels):
    # Validation-style samples (no draws), a frame without points, the start of a log.
    cpu, dev = datasets(source, labels, None, keys=[("log_b", 3), ("log_b", 0), ("log_b", 4)])
    raw = collate([dev[i] for i in range(3)])
    assert raw.drop is None
    assert_same_batch(voxelize_points_batch(raw), collate([cpu[i] for i in range(3)]))
    empty = voxelize_points_batch(dataclasses.replace(
        raw, points=raw.points[:0], beam=raw.beam[:0], counts=torch.zeros_like(raw.counts)))
    assert empty.voxels.shape == (0, 4)


def test_collate_refuses_mixed_batches(source, labels):
    cpu, dev = datasets(source, labels, RayDrop())
    with pytest.raises(DataError, match="Sample or PointsSample"):
        collate([cpu[0], dev[0]])
    _, plain = datasets(source, labels, None)
    with pytest.raises(DataError, match="ray-dropped and plain"):
        collate([dev[0], plain[0]])
    other = dataclasses.replace(dev[1], grid=GRID.with_region(NEAR_RANGE))
    with pytest.raises(DataError, match="grids"):
        collate([dev[0], other])


# ----------------------------------------------------------------------------- the data module
def make_dm(source, labels, **kw):
    args = dict(source=source, labels=labels, splits={"train": ["log_a", "log_b"],
                                                       "val": ["log_b"]},
                grid=GRID, batch_size=3, num_workers=0, seed=5, train_region=NEAR_RANGE)
    args.update(kw)
    return OysterDataModule(**args)


@pytest.mark.parametrize("device", DEVICES)
def test_datamodule_device_path_equals_cpu_path(source, labels, device):
    cpu_dm, dev_dm = make_dm(source, labels), make_dm(source, labels, device_transforms=True)
    for dm in (cpu_dm, dev_dm):
        dm.setup("fit")
    for epoch in range(2):
        for loader in ("train_dataloader", "val_dataloader"):
            ref = list(getattr(cpu_dm, loader)())
            raw = list(getattr(dev_dm, loader)())
            assert len(ref) == len(raw) > 0
            for r, b in zip(ref, raw, strict=True):
                assert isinstance(b, PointsBatch)
                got = dev_dm.on_after_batch_transfer(move_data_to_device(b, device), 0)
                assert_same_batch(got, r)
                assert cpu_dm.on_after_batch_transfer(r, 0) is r  # the CPU path passes through
        del epoch


def test_device_path_with_workers_is_deterministic(source, labels):
    def run(workers):
        dm = make_dm(source, labels, device_transforms=True, num_workers=workers)
        dm.setup("fit")
        return [dm.on_after_batch_transfer(b, 0) for b in dm.train_dataloader()]

    for a, b in zip(run(0), run(2), strict=True):
        assert_same_batch(a, b)


def test_device_path_on_synthetic_sweeps(tmp_path):
    # Real Pandar64-like beams and sensor height: ray dropping the synthetic source's sweeps.
    from oyster.data.sources import SourceSpec, build_source

    spec = SourceSpec("synthetic", None, {"num_logs": 1, "frames_per_log": 3, "seed": 2,
                                          "azimuth_step_deg": 1.0})
    src = build_source(spec)
    log = src.log_ids()[0]
    store = LabelStore(tmp_path / "labels")
    store.write(log, [Boxes.from_bev(f.gt.bev) for f in src.frames(log)])
    kw = dict(labels=str(store.root), ray_drop=RayDrop(), seed=1)
    keys = [(log, 2), (log, 1)]
    grid = VoxelGrid(num_sweeps=3)
    cpu = SweepDataset(src, keys, grid, **kw)
    dev = SweepDataset(src, keys, grid, device_transforms=True, **kw)
    for epoch in range(3):
        ref = collate([cpu[(epoch, 0)], cpu[(epoch, 1)]])
        got = collate([dev[(epoch, 0)], dev[(epoch, 1)]]).voxelize()
        assert_same_batch(got, ref)
        assert len(ref.voxels) > 1000


# ------------------------------------------------------------------------------ the typed batch
def test_batches_move_with_lightning_and_keep_their_values(source, labels):
    cpu, dev = datasets(source, labels, RayDrop())
    for batch in (collate([cpu[0], cpu[1]]), collate([dev[0], dev[1]])):
        moved = move_data_to_device(batch, torch.device("cpu"))
        assert type(moved) is type(batch) and moved is not batch
        assert moved.grid is batch.grid and moved.gt is batch.gt and moved.meta is batch.meta
        for f in dataclasses.fields(batch):
            a, b = getattr(batch, f.name), getattr(moved, f.name)
            if isinstance(a, torch.Tensor):
                assert torch.equal(a, b)
        assert batch.batch_size == moved.batch_size == 2


def test_batches_pin_their_tensors(source, labels, monkeypatch):
    from torch.utils.data._utils.pin_memory import pin_memory

    pinned = []

    def fake_pin(self, *args, **kwargs):  # no CUDA here: record the calls instead
        pinned.append(tuple(self.shape))
        return self.clone()

    monkeypatch.setattr(torch.Tensor, "pin_memory", fake_pin)
    cpu, dev = datasets(source, labels, RayDrop())
    batch = collate([cpu[0], cpu[1]])
    out = pin_memory(batch)
    assert isinstance(out, SweepBatch) and torch.equal(out.voxels, batch.voxels)
    assert len(pinned) == 1 + 2 + 2  # voxels, boxes, ignore
    pinned.clear()
    raw = pin_memory(collate([dev[0], dev[1]]))
    assert isinstance(raw, PointsBatch) and len(pinned) == 6 + 2 + 2


def test_densify_channels_last_same_values():
    grid = VoxelGrid(Region(0, 4, -2, 2), bev_step=0.5, z_min=0.0, z_max=1.0, z_step=0.5,
                     num_sweeps=2)
    vox = torch.tensor([[0, 0, 0, 0], [0, 3, 7, 1], [2, 1, 4, 5], [2, 1, 4, 5]])
    a = densify(vox, 3, grid)
    b = densify(vox, 3, grid, channels_last=True)
    assert b.shape == a.shape and torch.equal(a, b)
    assert b.is_contiguous(memory_format=torch.channels_last)


def test_sample_is_typed(source, labels):
    cpu, _ = datasets(source, labels, None)
    s = cpu[0]
    assert isinstance(s, Sample) and s.voxels.shape[1] == 3
    assert s.meta == SampleMeta("log_a", 5, 5 * 10**8, True)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.meta.index = 3  # type: ignore[misc]


def test_no_transfer_hook_warning_in_a_fit(source, labels, tmp_path):
    # Lightning moves the batch by its `.to`; the data module's on_after_batch_transfer runs the
    # device path; the model overrides no batch hook, so Lightning has nothing to warn about.
    import lightning as L

    from oyster.models import DetectorModule

    tiny = {"stem_channels": 8, "stem_layers": 1, "stage_blocks": [1, 1, 1],
            "stage_widths": [8, 8, 8], "fpn_channels": 8, "cls_channels": 8, "reg_channels": 8,
            "head_layers": 1}
    grid = VoxelGrid(Region(0.0, 40.0, -20.0, 20.0), bev_step=0.625, num_sweeps=2)
    results = {}
    for device_transforms in (False, True):
        torch.manual_seed(0)
        dm = make_dm(source, labels, grid=grid, train_region=None, val_split=None,
                     device_transforms=device_transforms, ray_drop=RayDrop())
        model = DetectorModule(network=tiny, grid=grid)
        trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=2, logger=False,
                            enable_progress_bar=False, enable_model_summary=False,
                            enable_checkpointing=False, default_root_dir=str(tmp_path))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            trainer.fit(model, datamodule=dm)
        assert not [w for w in caught if "overridden" in str(w.message)]
        results[device_transforms] = {k: v.clone() for k, v in model.state_dict().items()}
    for k, v in results[False].items():  # the same batches → the same training
        assert torch.equal(v, results[True][k]), k


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fit_on_cuda_with_the_device_path_bf16_and_channels_last(source, labels, tmp_path):
    import lightning as L

    from oyster.models import DetectorModule

    tiny = {"stem_channels": 8, "stem_layers": 1, "stage_blocks": [1, 1, 1],
            "stage_widths": [8, 8, 8], "fpn_channels": 8, "cls_channels": 8, "reg_channels": 8,
            "head_layers": 1}
    grid = VoxelGrid(Region(0.0, 40.0, -20.0, 20.0), bev_step=0.625, num_sweeps=2)
    dm = make_dm(source, labels, grid=grid, train_region=None, device_transforms=True,
                 ray_drop=RayDrop())
    model = DetectorModule(network=tiny, grid=grid, channels_last=True)
    seen = []

    class Spy(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            seen.append((type(batch).__name__, batch.voxels.device.type))

    trainer = L.Trainer(accelerator="cuda", devices=1, max_steps=2, logger=False,
                        precision="bf16-mixed", enable_progress_bar=False, callbacks=[Spy()],
                        enable_model_summary=False, enable_checkpointing=False,
                        default_root_dir=str(tmp_path))
    trainer.fit(model, datamodule=dm)
    assert seen == [("SweepBatch", "cuda")] * 2
    assert torch.isfinite(trainer.callback_metrics["train/loss"])
