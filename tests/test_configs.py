"""Every experiment config parses through the real CLI; typos are errors, not silent defaults."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import yaml

from oyster.errors import ConfigError
from oyster.lightning_cli import cli
from oyster.models.network import Detector

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
PAPER = Detector().num_parameters()


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=".*(litlogger|LeafSpec|args parameter is intended).*"
        )
        yield


def test_the_presets_exist() -> None:
    names = {p.name for p in CONFIGS}
    assert {"synthetic.yaml", "smoke.yaml", "pandaset.yaml", "av2.yaml"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_parses_and_links_the_grid(path: Path, tmp_path: Path) -> None:
    app = cli(["--config", str(path), "--trainer.default_root_dir", str(tmp_path)], run=False)
    grid = app.datamodule.grid
    assert app.model.grid == grid
    assert app.model.network.in_channels == grid.channels
    raw = yaml.safe_load(path.read_text())
    assert set(raw) <= {"seed_everything", "model", "data", "trainer", "prediction"}


@pytest.mark.parametrize("name", ["pandaset.yaml", "av2.yaml"])
def test_paper_presets_use_the_paper_settings(name: str, tmp_path: Path) -> None:
    path = next(p for p in CONFIGS if p.name == name)
    app = cli(["--config", str(path), "--trainer.default_root_dir", str(tmp_path)], run=False)
    model, data = app.model, app.datamodule
    assert model.network.num_parameters() == PAPER and model.network.in_channels == 175
    assert data.grid.shape == (175, 512, 512)
    assert (model.lr, model.weight_decay, model.pre_max, model.nms_iou, model.post_max) == (
        0.004, 1e-4, 1000, 0.1, 100)
    assert (model.focal_alpha, model.focal_gamma) == (0.5, 2.0)
    assert data.batch_size == 8 and data.ray_drop.enabled
    if name == "av2.yaml":
        assert model.lr_decay_epochs == [20] and model.lr_decay_factor == 0.1
        assert data.frame_stride == 10 and app.trainer.max_epochs == 40
    else:
        assert model.lr_decay_epochs is None and app.trainer.max_epochs == 20


def test_unknown_keys_are_errors(tmp_path: Path) -> None:
    cfg = yaml.safe_load(next(p for p in CONFIGS if p.name == "smoke.yaml").read_text())
    cfg["model"]["init_args"]["learning_rate"] = 0.1  # a typo of lr
    bad = tmp_path / "typo.yaml"
    bad.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ConfigError, match="learning_rate"):
        cli(["--config", str(bad)], run=False)
