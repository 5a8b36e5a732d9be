"""The callback form of self-training (``SelfTrainingLoop.as_callback``) on configs/smoke.yaml."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import Callback

from oyster.config import load_config
from oyster.errors import ConfigError
from oyster.labelstore import LabelStore
from oyster.selftrain.config import instantiate_cli, set_path
from oyster.selftrain.loop import SelfTrainingLoop

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"


class Recorder(Callback):
    """What each epoch trains on, and the weights at the end of each epoch."""

    def __init__(self) -> None:
        self.labels: list[str] = []
        self.regions: list = []
        self.weights: list[dict] = []

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        dm = trainer.datamodule
        self.labels.append(dm.datasets["train"].labels)
        self.regions.append(dm.datasets["train"].grid.region)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self.weights.append(copy.deepcopy(pl_module.state_dict()))


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("callback") / "run"
    config = load_config(SMOKE)
    # rounds=1: round 0 for epoch 0, round 1 (labels predicted after epoch 0) for epoch 1
    loop = SelfTrainingLoop(config, run_dir, settings={"rounds": 1, "score_threshold": 0.0,
                                                        "initial_range": 10.0})
    cfg = loop.round_config(0, "fit")
    set_path(cfg, "trainer.max_epochs", 2)
    set_path(cfg, "trainer.limit_val_batches", 0)
    set_path(cfg, "trainer.num_sanity_val_steps", 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cli = instantiate_cli(cfg)
        recorder = Recorder()
        cli.trainer.callbacks[:0] = [recorder, loop.as_callback(epochs_per_round=1)]
        cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    return loop, cli, recorder


def test_callback_trains_each_round_on_its_own_targets(fitted):
    loop, cli, rec = fitted
    rd = loop.run_dir
    assert rec.labels == [str(rd.targets(0)), str(rd.targets(1))]
    grid = loop.grid_region
    near, full = rec.regions
    assert (near.x_max, near.y_min, near.y_max) == (10.0, -5.0, 5.0)  # round 0: initial range
    assert full == grid  # later rounds: the whole grid
    for k in (0, 1):
        assert LabelStore(rd.targets(k)).logs() == ["synth-000"]


def test_callback_labels_are_the_detections_of_the_weights_after_the_round(fitted, tmp_path):
    # Predict with the weights at the end of epoch 0 through the ordinary Trainer.predict path:
    # the callback's in-fit prediction must give the same boxes.
    loop, cli, rec = fitted
    cfg = loop.round_config(0, "predict")
    set_path(cfg, "data.init_args.labels", None)
    set_path(cfg, "prediction.output_dir", str(tmp_path / "ref"))
    set_path(cfg, "prediction.score_threshold", 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = instantiate_cli(cfg)
        ref.model.load_state_dict(rec.weights[0])
        ref.trainer.predict(ref.model, datamodule=ref.datamodule, return_predictions=False)
    got, want = LabelStore(loop.run_dir.labels(1)), LabelStore(tmp_path / "ref")
    assert got.metadata("synth-000")["round"] == 1
    a, b = got.read("synth-000"), want.read("synth-000")
    assert len(a) == 4 and sum(map(len, a)) > 0
    for x, y in zip(a, b, strict=True):
        assert len(x) == len(y)
        np.testing.assert_allclose(x.bev, y.bev, atol=1e-5)
        np.testing.assert_allclose(x.score, y.score, atol=1e-6)
    # and the model went back to training mode with gradients
    assert cli.model.training and all(p.requires_grad for p in cli.model.parameters())


def test_callback_refuses_bad_input(tmp_path):
    loop = SelfTrainingLoop(load_config(SMOKE), tmp_path / "run")
    with pytest.raises(ConfigError, match="epochs_per_round must be >= 1"):
        loop.as_callback(0)

    class Fake:
        world_size = 2

    with pytest.raises(ConfigError, match="runs in one process"):
        loop.as_callback(1).setup(Fake(), torch.nn.Linear(1, 1), "fit")
