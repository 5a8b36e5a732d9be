"""Multi-process ``oyster fit`` / ``predict`` under Lightning's DDP on CPU (gloo).

Two real processes started by Lightning's launcher (``python -m oyster.cli ... --trainer.strategy
ddp --trainer.devices 2 --trainer.accelerator cpu``): fit runs a few distributed steps; predict
writes one label file per log from the rank that predicted it, and the union equals a
one-process prediction bit for bit.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from oyster.cli import main
from oyster.data.sharding import LogShardSampler, assign_logs
from oyster.data.sources import build_source
from oyster.labelstore import LabelStore

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"
LOGS = ["synth-000", "synth-001", "synth-002"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def oyster(*args: str, cwd: Path) -> str:
    """Run ``python -m oyster.cli ARGS`` in a fresh process; returns stdout + stderr."""
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port()),
           "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run([sys.executable, "-m", "oyster.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=240)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    return out


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """The smoke config with 3 logs (all trained on and predicted), and a label store holding
    their ground truth (stand-in for seed labels)."""
    tmp = tmp_path_factory.mktemp("ddp")
    cfg = yaml.safe_load(SMOKE.read_text())
    args = cfg["data"]["init_args"]
    args["source"]["options"]["num_logs"] = 3
    args["splits"] = {"train": LOGS, "val": ["synth-002"]}
    config = tmp / "ddp.yaml"
    config.write_text(yaml.safe_dump(cfg))
    source = build_source(args["source"])
    store = LabelStore(tmp / "labels")
    for log in LOGS:
        frames = list(source.frames(log))
        store.write(log, [f.gt for f in frames], [f.timestamp_ns for f in frames], round=0)
    return {"tmp": tmp, "config": config, "labels": store.root}


DDP = ("--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu")


@pytest.fixture(scope="module")
def ddp_checkpoint(setup) -> Path:
    run = setup["tmp"] / "fit"
    out = oyster("fit", "--config", str(setup["config"]), "--data.init_args.labels",
                 str(setup["labels"]), "--trainer.default_root_dir", str(run),
                 "--trainer.max_epochs", "1", *DDP, cwd=setup["tmp"])
    assert "GLOBAL_RANK: 1" in out or "MEMBER: 2/2" in out  # Lightning started two processes
    ckpts = sorted(run.rglob("*.ckpt"))
    assert len(ckpts) == 1
    return ckpts[0]


def test_ddp_fit_splits_the_epoch_over_two_processes(ddp_checkpoint):
    ckpt = torch.load(ddp_checkpoint, weights_only=False, map_location="cpu")
    # 12 training frames, batch 2: one process takes 6 steps per epoch, two take 3 each (the
    # distributed sampler gives each rank half of the samples).
    assert ckpt["global_step"] == 3 and ckpt["epoch"] == 0
    weights = [v for v in ckpt["state_dict"].values() if v.is_floating_point()]
    assert all(torch.isfinite(v).all() for v in weights)


def test_ddp_predict_union_of_rank_shards_equals_one_process(setup, ddp_checkpoint, tmp_path):
    common = ["--config", str(setup["config"]), "--ckpt_path", str(ddp_checkpoint),
              "--prediction.score_threshold", "0.0"]
    two = tmp_path / "two"
    out = oyster("predict", *common, "--trainer.default_root_dir", str(tmp_path / "r2"),
                 "--prediction.output_dir", str(two), *DDP, cwd=tmp_path)
    # each rank wrote its own whole logs (balanced by frames: 2 + 1), nothing gathered
    assert "(rank 0): wrote" in out and "(rank 1): wrote" in out
    one = tmp_path / "one"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            assert main(["predict", *common, "--trainer.default_root_dir", str(tmp_path / "r1"),
                         "--prediction.output_dir", str(one)]) == 0
        finally:
            torch.set_num_threads(threads)
    a, b = LabelStore(two), LabelStore(one)
    assert a.logs() == b.logs() == LOGS
    for log in LOGS:
        assert a.metadata(log) == b.metadata(log)
        fa, fb = a.read(log), b.read(log)
        assert len(fa) == 4 and all(len(x) > 0 for x in fa)
        for x, y in zip(fa, fb, strict=True):
            assert len(x) == len(y)
            np.testing.assert_allclose(x.bev, y.bev, atol=1e-5)
            np.testing.assert_allclose(x.score, y.score, atol=1e-6)


def test_ddp_predict_with_more_ranks_than_logs(setup, ddp_checkpoint, tmp_path):
    # One log for two ranks: rank 1 gets no frames, so Lightning skips its predict hooks; the
    # writer's exchange happens in teardown, which every rank runs (no hang).
    out_dir = tmp_path / "val"
    out = oyster("predict", "--config", str(setup["config"]), "--ckpt_path", str(ddp_checkpoint),
                 "--data.init_args.predict_split", "val", "--trainer.default_root_dir",
                 str(tmp_path / "r"), "--prediction.output_dir", str(out_dir), *DDP, cwd=tmp_path)
    assert "(rank 0): wrote" in out and "(rank 1): wrote" not in out
    store = LabelStore(out_dir)
    assert store.logs() == ["synth-002"] and store.metadata("synth-002")["num_frames"] == 4


def _writer_teardown(rank: int, port: int, logs: list[list[str]], out: str) -> None:
    import types

    import torch.distributed as dist

    from oyster.models.prediction_writer import PredictionWriter

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                            world_size=2)
    writer = PredictionWriter(output_dir=out)
    writer.written = logs[rank]
    trainer = types.SimpleNamespace(world_size=2, global_rank=rank, default_root_dir=out)
    try:
        writer.teardown(trainer, None, "predict")
        result = "ok"
    except RuntimeError as exc:
        result = str(exc)
    finally:
        dist.destroy_process_group()
    Path(out, f"rank{rank}.txt").write_text(result)


@pytest.mark.slow  # two spawned processes (~5-10 s); the disjoint case runs in the tests above
def test_writer_refuses_a_log_written_by_two_ranks(tmp_path):
    import torch.multiprocessing as mp

    logs = [["a", "b"], ["b"]]
    mp.spawn(_writer_teardown, args=(free_port(), logs, str(tmp_path)), nprocs=2, join=True)
    results = [(tmp_path / f"rank{r}.txt").read_text() for r in range(2)]
    # every rank raises the same error (no rank is left waiting)
    assert results[0] == results[1]
    assert "ranks 0 and 1 both predicted log 'b'" in results[0]


# ------------------------------------------------------------------- in-process unit checks


def test_assign_logs_balances_frames_deterministically():
    samples = [("a", i) for i in range(10)] + [("b", i) for i in range(6)] + \
              [("c", i) for i in range(5)] + [("d", i) for i in range(1)]
    owner = assign_logs(samples, 2)
    assert owner == {"a": 0, "b": 1, "c": 1, "d": 0}  # loads 11 and 11
    assert assign_logs(samples[::-1], 2) == owner  # independent of sample order
    assert set(assign_logs(samples, 8).values()) == {0, 1, 2, 3}  # more ranks than logs


def test_log_shard_sampler_partitions_whole_logs():
    samples = [(f"log{k}", i) for k in range(5) for i in range(k + 1)]
    parts = [list(LogShardSampler(samples, 3, r)) for r in range(3)]
    flat = sorted(i for p in parts for i in p)
    assert flat == list(range(len(samples)))  # every sample exactly once, no padding
    for p in parts:
        assert p == sorted(p)  # frames in time order within the rank
        logs = {samples[i][0] for i in p}
        for log in logs:  # whole logs only
            assert sum(s[0] == log for s in samples) == sum(samples[i][0] == log for i in p)
    assert isinstance(LogShardSampler(samples, 2, 0), torch.utils.data.DistributedSampler)


def test_training_sampler_under_ddp_partitions_each_epoch(setup):
    # What Lightning injects around the data module's (epoch, index) sampler under DDP.
    from lightning.pytorch.trainer.connectors.data_connector import _get_distributed_sampler
    from lightning.pytorch.trainer.states import RunningStage

    from oyster.data.datamodule import OysterDataModule
    from oyster.data.voxelize import VoxelGrid
    from oyster.structures import Region

    args = yaml.safe_load(setup["config"].read_text())["data"]["init_args"]
    grid = {**args["grid"], "region": Region.coerce(args["grid"]["region"])}
    dm = OysterDataModule(source=args["source"], labels=str(setup["labels"]),
                          splits=args["splits"], grid=VoxelGrid(**grid), batch_size=2,
                          num_workers=0)
    dm.setup("fit")
    loader = dm.train_dataloader()
    seen = []
    for rank in range(2):
        s = _get_distributed_sampler(loader, shuffle=True, overfit_batches=0,
                                     mode=RunningStage.TRAINING, num_replicas=2, rank=rank)
        s.set_epoch(0)
        seen.append(list(s))
    assert all(isinstance(k, tuple) and len(k) == 2 for part in seen for k in part)
    idx = sorted(int(i) for part in seen for _, i in part)
    assert idx == list(range(12)) and len(seen[0]) == len(seen[1]) == 6


def test_sync_batchnorm_converts_every_batchnorm():
    # Trainer(sync_batchnorm=True) applies this under DDP. PyTorch's SyncBatchNorm runs on GPUs
    # only, so the CPU tests above train with plain BatchNorm (docs/scaling.md).
    from lightning.pytorch.plugins import TorchSyncBatchNorm

    from oyster.models.network import Detector

    net = Detector(in_channels=70, stem_channels=16, stem_layers=1, stage_blocks=[1, 1, 1],
                   stage_widths=[8, 16, 16], fpn_channels=32, cls_channels=16, reg_channels=32,
                   head_layers=2)
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    synced = TorchSyncBatchNorm().apply(net)
    assert n_bn > 0
    assert sum(isinstance(m, torch.nn.SyncBatchNorm) for m in synced.modules()) == n_bn


def two_train_logs_config(tmp_path: Path) -> Path:
    """The smoke config with two training logs (one per rank when predicting) and one
    validation log (rank 1 gets no frames there)."""
    cfg = yaml.safe_load(SMOKE.read_text())
    args = cfg["data"]["init_args"]
    args["source"]["options"]["num_logs"] = 3
    args["splits"] = {"train": ["synth-000", "synth-001"], "val": ["synth-002"]}
    config = tmp_path / "ddp.yaml"
    config.write_text(yaml.safe_dump(cfg))
    return config


def test_ddp_selftrain_rank_zero_writes_the_run_every_rank_trains_and_predicts(tmp_path):
    # Two logs to train on (one per rank when predicting) and one to validate on (rank 1 gets no
    # frames there). Rank 1 is started by Lightning at rank 0's first fit and re-runs the
    # driver: it skips the finished seed/refine steps, joins every fit/predict/eval, and waits
    # for rank 0 to record each step.
    config = two_train_logs_config(tmp_path)
    run = tmp_path / "run"
    out = oyster("selftrain", "--config", str(config), "--rounds", "1", "--run_dir", str(run),
                 "--selftrain.score_threshold", "0", *DDP, cwd=tmp_path)
    state = json.loads((run / "state.json").read_text())
    steps = ["round_0/seed", "round_0/refine", "round_0/fit", "round_0/predict", "round_0/eval",
             "round_1/refine", "round_1/fit", "round_1/predict", "round_1/eval", "round_2/eval"]
    assert state["completed"] == steps
    # the Trainer stages ran in two processes; seeding, refinement and scoring in one
    collective = [s for s in steps if s.split("/")[1] in ("fit", "predict")
                  or s in ("round_0/eval", "round_1/eval")]
    assert state["processes"] == {s: 2 for s in collective}
    # each rank wrote the labels of its own training log, in every round
    assert out.count("oyster predict (rank 1): wrote") == 2
    assert out.count("oyster selftrain: round_0/seed") == 1
    for k in (1, 2):
        labels = LabelStore(run / f"round_{k}" / "labels")
        assert labels.logs() == ["synth-000", "synth-001"]
        assert all(len(b) > 0 for log in labels.logs() for b in labels.read(log))
    report = (run / "report.md").read_text()
    assert "round 1 (self-training)" in report
    assert not list(run.rglob(".tmp")) and not (run / "failed.json").exists()


def test_sync_batchnorm_on_cpu_is_refused_with_a_message_naming_the_option():
    from lightning.pytorch.plugins import TorchSyncBatchNorm

    from oyster.errors import ConfigError
    from oyster.models import DetectorModule

    module = DetectorModule(network={"stem_channels": 8, "stem_layers": 1,
                                     "stage_blocks": [1, 1, 1], "stage_widths": [8, 8, 8],
                                     "fpn_channels": 8, "cls_channels": 8, "reg_channels": 8,
                                     "head_layers": 1})
    module.on_fit_start()  # plain BatchNorm: fine on CPU
    TorchSyncBatchNorm().apply(module)
    with pytest.raises(ConfigError, match="--trainer.sync_batchnorm false"):
        module.on_fit_start()


def test_ddp_experiments_rank_zero_writes_the_comparison(tmp_path):
    config = two_train_logs_config(tmp_path)
    out = oyster("experiments", "--suite", "baselines", "--config", str(config), "--out",
                 str(tmp_path / "exp"), "--only", "DBSCAN + init-train", "--trainer.strategy",
                 "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu", cwd=tmp_path)
    assert out.count("oyster experiments: run dbscan_st") == 1  # rank 0 speaks
    assert out.count("rows -> ") == 1
    state = json.loads((tmp_path / "exp" / "dbscan_st" / "state.json").read_text())
    assert state["processes"] == {"round_0/fit": 2, "round_0/predict": 2, "round_0/eval": 2}
    assert "| DBSCAN + init-train |" in (tmp_path / "exp" / "comparison.md").read_text()
