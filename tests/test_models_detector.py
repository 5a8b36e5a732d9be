"""DetectorModule: overfitting two frames, checkpoints, evaluation metrics, prediction writer."""

from __future__ import annotations

import warnings

import lightning as L
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from oyster.data.batch import Sample, SampleMeta, collate
from oyster.data.voxelize import VoxelGrid, voxelize
from oyster.errors import ConfigError
from oyster.geometry import bev_iou
from oyster.labelstore import LabelStore
from oyster.models import DetectorModule, PredictionWriter, load_detector
from oyster.models.occupancy_conv import SparseOccupancy
from oyster.structures import Boxes, Region

GRID = VoxelGrid(region=Region(0.0, 20.0, -10.0, 10.0), bev_step=0.3125, num_sweeps=1)
TINY = {"stem_channels": 16, "stem_layers": 1, "stage_blocks": [1, 1, 1],
        "stage_widths": [8, 16, 16], "fpn_channels": 32, "cls_channels": 16, "reg_channels": 32,
        "head_layers": 2}
# Car-sized boxes centred on output-pixel centres (1.25 m pixels), short enough that exactly one
# pixel has aligned IoU > 0.5 and no pixel is ignored: the targets are deterministic, so the
# overfit test checks learning and decoding, not the luck of the random positive.
FRAMES = [
    np.array([[5.625, 1.875, 3.6, 1.8, 0.3], [14.375, -4.375, 3.5, 1.7, -1.2]], np.float32),
    np.array([[10.625, 5.625, 3.7, 1.9, 1.2], [5.625, -6.875, 3.4, 1.7, 0.0],
              [15.625, 0.625, 3.6, 1.8, 2.5]], np.float32),
]


def box_points(boxes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points filling each box up to 1.5 m, plus a flat ground: a synthetic-like frame."""
    parts = []
    for x, y, l, w, yaw in boxes:
        u, v = rng.uniform(-l / 2, l / 2, 300), rng.uniform(-w / 2, w / 2, 300)
        c, s = np.cos(yaw), np.sin(yaw)
        parts.append(np.stack([x + c * u - s * v, y + s * u + c * v, rng.uniform(0, 1.5, 300)], 1))
    parts.append(rng.uniform([0, -10, -0.1], [20, 10, 0.0], (2000, 3)))
    return np.concatenate(parts).astype(np.float32)


def make_samples(frames=FRAMES, grid=GRID, log_id="log-a") -> list[Sample]:
    rng = np.random.default_rng(0)
    return [
        Sample(
            voxels=torch.from_numpy(voxelize([box_points(f, rng)], grid)),
            boxes=torch.from_numpy(f),
            ignore=torch.zeros(len(f), dtype=torch.bool),
            gt=Boxes.from_bev(f),
            grid=grid,
            meta=SampleMeta(log_id=log_id, index=i, timestamp_ns=1000 * i),
        )
        for i, f in enumerate(frames)
    ]


def loader(samples: list[Sample], batch_size: int = 2) -> DataLoader:
    return DataLoader(samples, batch_size=batch_size, collate_fn=collate)


def trainer(tmp_path, **kwargs) -> L.Trainer:
    opts = dict(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                enable_model_summary=False, default_root_dir=str(tmp_path),
                enable_checkpointing=False)
    opts.update(kwargs)
    return L.Trainer(**opts)


@pytest.fixture(autouse=True)
def _one_thread_and_quiet():
    # Tiny convolutions run ~20x faster on one thread than on two contended ones (CI: 2 cores).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(does not have many workers|"
                                "LeafSpec|litlogger).*")
        yield
    torch.set_num_threads(threads)


def test_densify_on_the_device_and_plain_hparams() -> None:
    model = DetectorModule(network=TINY, grid=GRID, sparse_input=False)
    assert model.network.in_channels == 35
    batch = collate(make_samples())
    moved = model.transfer_batch_to_device(batch, torch.device("cpu"), 0)
    assert moved.grid is GRID and moved.gt is batch.gt
    out = model.prepare_batch(moved)
    assert out.bev.shape == (2, 35, 64, 64) and out.bev.dtype == torch.float32
    v = batch.voxels
    assert out.bev[v[:, 0], v[:, 1], v[:, 2], v[:, 3]].eq(1).all()
    assert int(out.bev.sum()) == len(v)
    hp = dict(model.hparams)
    assert hp["grid"]["region"] == [0.0, 20.0, -10.0, 10.0] and hp["network"]["in_channels"] == 35
    other = VoxelGrid(region=GRID.region, bev_step=0.3125, num_sweeps=2)
    with pytest.raises(ConfigError, match="70 channels"):
        model.prepare_batch(collate(make_samples(grid=other)))
    # The CPU default: the occupied voxels themselves, the same image.
    sparse = DetectorModule(network=TINY, grid=GRID).prepare_batch(moved)
    assert isinstance(sparse.bev, SparseOccupancy)
    assert torch.equal(sparse.bev.dense(), out.bev)


def test_constructor_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match="in_channels=10"):
        DetectorModule(network={**TINY, "in_channels": 10}, grid=GRID)
    with pytest.raises(ConfigError, match="model.network"):
        DetectorModule(network={"stage_depths": [1, 1, 1]}, grid=GRID)
    with pytest.raises(ConfigError, match="ignore_iou"):
        DetectorModule(network=TINY, grid=GRID, pos_iou=0.2, ignore_iou=0.3)


def test_overfits_two_frames_and_detects_their_boxes() -> None:
    torch.manual_seed(0)
    model = DetectorModule(network=TINY, grid=GRID, lr=0.02)
    batch = model.prepare_batch(collate(make_samples()))
    optimizer = model.configure_optimizers()
    first = None
    for _ in range(150):
        cls, reg = model(batch.bev)
        losses, targets = model.compute_losses(cls, reg, batch)
        if first is None:
            first = {k: float(v.detach()) for k, v in losses.items()}
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
    assert targets.num_positives == 5
    model.eval()
    with torch.no_grad():
        cls, reg = model(batch.bev)
        losses, _ = model.compute_losses(cls, reg, batch)
        detections = model.detect(cls, reg, GRID)
    assert first["loss"] > 2.0
    assert float(losses["focal_pos"]) < 0.02 and float(losses["focal_neg"]) < 0.02
    assert float(losses["rgiou"]) < 0.4
    for dets, boxes in zip(detections, FRAMES, strict=True):
        confident = dets[dets.score > 0.5]
        assert len(confident) == len(boxes)  # exactly the objects, no false positives
        iou = bev_iou(confident.bev, boxes)
        assert (iou.max(axis=0) > 0.5).all()


def test_fit_checkpoint_weights_only_and_wrong_architecture(tmp_path) -> None:
    torch.manual_seed(0)
    model = DetectorModule(network=TINY, grid=GRID, lr_decay_epochs=[1])
    t = trainer(tmp_path, max_steps=2)
    t.fit(model, loader(make_samples()))
    path = tmp_path / "tiny.ckpt"
    t.save_checkpoint(path)
    raw = torch.load(path, weights_only=True)  # plain values only: no pickled objects
    assert raw["hyper_parameters"]["network"]["stage_blocks"] == [1, 1, 1]
    assert "oyster_target_generator" in raw
    loaded = load_detector(str(path))
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    assert loaded.lr_decay_epochs == [1] and loaded.grid == GRID

    wider = DetectorModule(network={**TINY, "fpn_channels": 24}, grid=GRID)
    with pytest.raises(ConfigError, match=r"tiny.ckpt.*another detector architecture.*fpn"):
        trainer(tmp_path).predict(wider, loader(make_samples()), ckpt_path=str(path))
    with pytest.raises(ConfigError, match="does not exist"):
        load_detector(str(tmp_path / "missing.ckpt"))


def test_validation_reports_detection_metrics(tmp_path) -> None:
    model = DetectorModule(network=TINY, grid=GRID)
    (results,) = trainer(tmp_path).validate(model, loader(make_samples()))
    for key in ("val/ap@iou0.5", "val/recall@iou0.3", "val/ap@dtc1", "val/recall@dtc0.5",
                "val/loss", "val/num_pos"):
        assert key in results, sorted(results)
    assert 0.0 <= results["val/recall@iou0.3"] <= 1.0
    assert results["val/num_pos"] == 5.0  # one batch of two frames with 2 + 3 boxes
    assert np.isnan(results["val/ap@iou0.5/40-80m"])  # no ground truth beyond 20 m here


def test_prediction_writer_writes_a_label_store(tmp_path) -> None:
    torch.manual_seed(0)
    model = DetectorModule(network=TINY, grid=GRID, post_max=7)
    samples = make_samples() + make_samples(log_id="log-b")[:1]
    writer = PredictionWriter(output_dir=str(tmp_path / "round_1"), score_threshold=0.0, round=1)
    out = trainer(tmp_path, callbacks=[writer]).predict(model, loader(samples))
    assert [len(b) for batch in out for b in batch] == [7, 7, 7]
    assert all(isinstance(b, Boxes) and b.score is not None for batch in out for b in batch)
    store = LabelStore(tmp_path / "round_1")
    assert store.logs() == ["log-a", "log-b"]
    frames = store.read("log-a")
    assert [len(b) for b in frames] == [7, 7]
    assert np.allclose(frames[0].bev, out[0][0].bev, atol=1e-6)
    meta = store.metadata("log-a")
    assert meta["timestamps_ns"] == [0, 1000] and meta["round"] == 1
    assert meta["source"] == "detector"
    # The default threshold (0.4) drops the untrained model's low scores: empty frames are kept.
    writer = PredictionWriter(output_dir=str(tmp_path / "thr"))
    trainer(tmp_path, callbacks=[writer]).predict(model, loader(samples))
    assert [len(b) for b in LabelStore(tmp_path / "thr").read("log-a")] == [0, 0]


def test_prediction_writer_ignore_band_keeps_the_band_flagged_ignore() -> None:
    boxes = Boxes.from_bev(np.tile([10.0, 0.0, 4.0, 2.0, 0.0], (5, 1)),
                           score=np.array([0.1, 0.2, 0.39, 0.4, 0.9]))
    plain = PredictionWriter(score_threshold=0.4).kept(boxes)
    assert plain.score.tolist() == pytest.approx([0.4, 0.9]) and "ignore" not in plain
    band = PredictionWriter(score_threshold=0.4, ignore_from=0.2).kept(boxes)
    assert band.score.tolist() == pytest.approx([0.2, 0.39, 0.4, 0.9])  # 0.2 itself is in
    assert band.ignore.tolist() == [True, True, False, False]
    assert len(PredictionWriter(ignore_from=0.2).kept(Boxes.empty())) == 0
    for bad in (0.5, -0.1):
        with pytest.raises(ConfigError, match="ignore_from"):
            PredictionWriter(score_threshold=0.4, ignore_from=bad)


def test_optimizer_and_step_decay() -> None:
    model = DetectorModule(network=TINY, grid=GRID, lr=0.004, weight_decay=1e-4)
    opt = model.configure_optimizers()
    assert isinstance(opt, torch.optim.AdamW)
    assert opt.defaults["lr"] == 0.004 and opt.defaults["weight_decay"] == 1e-4
    model = DetectorModule(network=TINY, grid=GRID, lr_decay_epochs=[20], lr_decay_factor=0.1)
    conf = model.configure_optimizers()
    sched = conf["lr_scheduler"]["scheduler"]
    assert conf["lr_scheduler"]["interval"] == "epoch"
    lrs = []
    for _ in range(22):
        lrs.append(conf["optimizer"].param_groups[0]["lr"])
        conf["optimizer"].step()
        sched.step()
    assert lrs[19] == pytest.approx(0.004) and lrs[20] == pytest.approx(0.0004)


def test_same_seed_same_losses() -> None:
    batch = collate(make_samples())
    out = []
    for _ in range(2):
        torch.manual_seed(1)
        model = DetectorModule(network=TINY, grid=GRID, target_seed=3)
        b = model.prepare_batch(batch)
        cls, reg = model(b.bev)
        losses, targets = model.compute_losses(cls, reg, b)
        out.append((float(losses["loss"].detach()), targets.pos_index.clone()))
    assert out[0][0] == out[1][0] and torch.equal(out[0][1], out[1][1])


class _TwoLogs(L.LightningDataModule):
    """Predict loader giving each rank whole logs, as OysterDataModule's does under DDP."""

    def __init__(self, samples: list[Sample]) -> None:
        super().__init__()
        self.samples = samples

    def predict_dataloader(self) -> DataLoader:
        from oyster.data.sharding import LogShardSampler

        keys = [(s.meta.log_id, s.meta.index) for s in self.samples]
        sampler = LogShardSampler(keys, self.trainer.world_size, self.trainer.global_rank)
        return DataLoader(self.samples, batch_size=1, collate_fn=collate, sampler=sampler)


@pytest.mark.slow
def test_prediction_writer_each_rank_writes_its_own_logs_under_ddp(tmp_path) -> None:
    torch.manual_seed(0)
    model = DetectorModule(network=TINY, grid=GRID, post_max=5)
    samples = make_samples() + make_samples(log_id="log-b")
    out_dir = tmp_path / "ddp"
    writer = PredictionWriter(output_dir=str(out_dir), score_threshold=0.0)
    t = trainer(tmp_path, devices=2, strategy="ddp_spawn", callbacks=[writer])
    t.predict(model, datamodule=_TwoLogs(samples), return_predictions=False)
    store = LabelStore(out_dir)
    assert store.logs() == ["log-a", "log-b"]
    assert [len(b) for b in store.read("log-a")] == [5, 5]
    assert [len(b) for b in store.read("log-b")] == [5, 5]


def test_channels_last_gives_the_same_outputs_and_losses() -> None:
    batch = collate(make_samples())
    out = {}
    for cl in (False, True):
        for sparse in (False, True):  # the dense input, and the occupied voxels (CPU default)
            torch.manual_seed(4)
            model = DetectorModule(network=TINY, grid=GRID, channels_last=cl, target_seed=1,
                                   sparse_input=sparse)
            b = model.prepare_batch(batch)
            if not sparse:
                assert b.bev.is_contiguous(memory_format=torch.channels_last) == cl
            cls, reg = model(b.bev)
            assert reg.is_contiguous(memory_format=torch.channels_last) == cl  # 6 channels
            losses, _ = model.compute_losses(cls, reg, b)
            out[cl, sparse] = (cls.detach(), reg.detach(), float(losses["loss"].detach()))
    assert model.hparams["channels_last"] is True
    ref = out[False, False]
    for key, (cls, reg, loss) in out.items():
        assert torch.allclose(ref[0], cls, atol=1e-5), key
        assert torch.allclose(ref[1], reg, atol=1e-5), key
        assert ref[2] == pytest.approx(loss, rel=1e-5), key


def test_bf16_mixed_precision_fit_and_predict(tmp_path) -> None:
    # trainer.precision="bf16-mixed": the network under bf16 autocast, losses and boxes float32.
    torch.manual_seed(0)
    model = DetectorModule(network=TINY, grid=GRID, channels_last=True)
    t = trainer(tmp_path, max_steps=3, precision="bf16-mixed")
    t.fit(model, loader(make_samples()))
    assert torch.isfinite(t.callback_metrics["train/loss"])
    out = trainer(tmp_path, precision="bf16-mixed").predict(model, loader(make_samples()))
    assert all(b.bev.dtype == np.float32 and len(b) > 0 for batch in out for b in batch)


def test_network_class_path_is_a_registered_name_or_a_module_class_never_silently_replaced():
    from oyster.errors import ConfigError
    from oyster.models.build import _build_network
    from oyster.models.network import Detector

    small = {"stem_channels": 8, "stem_layers": 1, "stage_blocks": [1, 1, 1],
             "stage_widths": [8, 8, 8], "fpn_channels": 8, "cls_channels": 8,
             "reg_channels": 8, "head_layers": 1}
    net = _build_network({"class_path": "pixor", "init_args": small}, channels=6)
    assert isinstance(net, Detector) and net.in_channels == 6
    assert isinstance(_build_network(small, channels=6), Detector)  # no class_path: pixor
    with pytest.raises(ConfigError, match="not a registered detector"):
        _build_network({"class_path": "pixr", "init_args": small}, channels=6)
    with pytest.raises(ConfigError, match="is not a torch.nn.Module class"):
        _build_network({"class_path": "collections.OrderedDict"}, channels=6)
    with pytest.raises(ConfigError, match=r"unknown parameter.*'in_channels'"):
        _build_network({"class_path": "torch.nn.ReLU"}, channels=6)
    with pytest.raises(ConfigError, match=r"unknown parameter.*'stem_chanels'.*stem_channels"):
        _build_network({**small, "stem_chanels": 4}, channels=6)


class _SizedSamples(list):
    """A list of samples whose training boxes' sizes the module can ask for (as SweepDataset)."""

    def target_sizes(self) -> np.ndarray:
        lw = np.concatenate([f[:, 2:4] for f in FRAMES]).astype(np.float64)
        return np.sort(lw, axis=1)[:, ::-1]


def test_size_prior_is_the_median_training_box_and_set_only_on_fresh_weights(tmp_path) -> None:
    torch.manual_seed(0)
    samples = _SizedSamples(make_samples())
    model = DetectorModule(network=TINY, grid=GRID)
    head = model.network.head
    assert not head.has_size_prior and float(head.reg[-1].bias.detach()[2:4].abs().max()) == 0.0
    trainer(tmp_path, max_steps=1).fit(model, DataLoader(samples, batch_size=2,
                                                         collate_fn=collate))
    # The five boxes' lengths 3.6 3.5 3.7 3.4 3.6 and widths 1.8 1.7 1.9 1.7 1.8: medians 3.6, 1.8.
    assert torch.allclose(head.size_prior, torch.tensor([np.log(3.6), np.log(1.8)]).float())
    # One AdamW step (lr 0.004) away from the prior.
    assert torch.allclose(head.reg[-1].bias[2:4], head.size_prior, atol=0.005)
    # The untrained network's boxes are those of the prior: 3.6 m x 1.8 m everywhere (weights
    # of std 0.01 move them by little).
    fresh = DetectorModule(network=TINY, grid=GRID)
    fresh.network.head.set_size_prior(3.6, 1.8)
    fresh.eval()
    with torch.no_grad():
        _, reg = fresh(fresh.prepare_batch(collate(make_samples())).bev)
    sizes = reg[:, 2:4].exp()
    assert torch.allclose(sizes[:, 0], torch.tensor(3.6), rtol=0.1)
    assert torch.allclose(sizes[:, 1], torch.tensor(1.8), rtol=0.1)

    # Fine-tuning (the state dict loaded into a new module) keeps the trained biases.
    with torch.no_grad():
        head.reg[-1].bias[2] = 2.0
    tuned = DetectorModule(network=TINY, grid=GRID)
    tuned.load_state_dict(model.state_dict())
    trainer(tmp_path, max_steps=1).fit(tuned, DataLoader(samples, batch_size=2,
                                                         collate_fn=collate))
    assert abs(float(tuned.network.head.reg[-1].bias.detach()[2]) - 2.0) < 0.005

    # size_prior none: the zero bias (1 m) stays.
    plain = DetectorModule(network=TINY, grid=GRID, size_prior="none")
    trainer(tmp_path, max_steps=1).fit(plain, DataLoader(samples, batch_size=2,
                                                         collate_fn=collate))
    # Recorded as its prior, so that a later fit with size_prior labels leaves it alone too.
    assert torch.equal(plain.network.head.size_prior, torch.zeros(2))
    assert float(plain.network.head.reg[-1].bias.detach()[2:4].abs().max()) < 0.005
    # A dataset that cannot give sizes (a plain list): the same.
    unsized = DetectorModule(network=TINY, grid=GRID)
    trainer(tmp_path, max_steps=1).fit(unsized, loader(make_samples()))
    assert torch.equal(unsized.network.head.size_prior, torch.zeros(2))
    with pytest.raises(ConfigError, match="size_prior"):
        DetectorModule(network=TINY, grid=GRID, size_prior="median")
    with pytest.raises(ValueError, match="positive"):
        head.set_size_prior(0.0, 1.8)


def test_checkpoint_from_before_the_size_prior_loads_as_a_1_m_prior(tmp_path) -> None:
    model = DetectorModule(network=TINY, grid=GRID)
    t = trainer(tmp_path, max_steps=1)
    t.fit(model, loader(make_samples()))
    path = tmp_path / "old.ckpt"
    t.save_checkpoint(path)
    raw = torch.load(path, weights_only=True)
    del raw["state_dict"]["network.head.size_prior"]  # as written before 2026-12-24
    torch.save(raw, path)
    loaded = load_detector(str(path))
    assert torch.equal(loaded.network.head.size_prior, torch.zeros(2))
    assert loaded.network.head.has_size_prior  # so a fine-tune does not overwrite its biases
    assert torch.equal(loaded.network.head.reg[-1].bias, model.network.head.reg[-1].bias)
    state = {k: v for k, v in model.state_dict().items() if "size_prior" not in k}
    other = DetectorModule(network=TINY, grid=GRID)
    other.load_state_dict(state)
    assert other.network.head.has_size_prior
