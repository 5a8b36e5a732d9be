"""Plug-in components without packaging: ``--import`` / ``imports:``, through label and selftrain.

``plugin_components`` (beside this file) registers a labeler, a tracker and a refiner the way a
user's module would; these tests run them end to end through the real commands.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from oyster.cli import main
from oyster.config import load_config
from oyster.labelstore import LabelStore
from oyster.registry import import_modules

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "configs" / "smoke.yaml"


@pytest.fixture(autouse=True)
def _forget_the_plugins():
    """Each test imports the plug-in afresh; afterwards its names leave the registries (the
    built-in names are pinned by test_registry)."""
    yield
    from oyster.registry import LABELERS, REFINERS, TRACKERS

    LABELERS.unregister("test_oracle")
    TRACKERS.unregister("test_counting")
    REFINERS.unregister("test_halve_width")
    sys.modules.pop("plugin_components", None)


def test_import_names_the_module_that_fails(capsys):
    assert main(["--import", "no_such_module_here", "label", "--help"]) == 1
    assert "--import: cannot import module 'no_such_module_here'" in capsys.readouterr().err
    with pytest.raises(Exception, match="config key 'imports'"):
        import_modules(["no_such_module_here"], "config key 'imports'")


def test_plugin_labeler_through_oyster_label(tmp_path):
    out = tmp_path / "seeds"
    assert main(["--import", "plugin_components", "label", "--config", str(SMOKE), "--out",
                 str(out), "--labeler", "test_oracle", "--params", '{"grow": 1.0}']) == 0
    from oyster.config import source_spec
    from oyster.data.sources import build_source

    source = build_source(source_spec(SMOKE))
    store = LabelStore(out)
    log = store.logs()[0]
    for i, boxes in enumerate(store.read(log)):
        gt = source.frame(log, i).gt
        np.testing.assert_allclose(boxes.l, gt.l + 1.0, atol=1e-5)
    # A parameter the plug-in does not take is named, with what it does take.
    assert main(["--import", "plugin_components", "label", "--config", str(SMOKE), "--out",
                 str(tmp_path / "x"), "--labeler", "test_oracle", "--params",
                 '{"grwo": 1.0}']) == 1


def test_plugin_labeler_tracker_and_refiner_through_oyster_selftrain(tmp_path):
    import plugin_components as plugins

    cfg = load_config(SMOKE)
    cfg["imports"] = ["plugin_components"]  # the config key form
    path = tmp_path / "with_plugins.yaml"
    path.write_text(yaml.safe_dump(cfg))
    run = tmp_path / "run"
    before = dict(plugins.CALLS)
    assert main(["selftrain", "--config", str(path), "--rounds", "0", "--run_dir", str(run),
                 "--selftrain.labeler", "test_oracle",
                 "--selftrain.tracker", "test_counting",
                 "--selftrain.tracker_params", "{tag: smoke, max_distance: 3.0}",
                 "--selftrain.refiners", "[{name: test_halve_width, params: {factor: 0.5}}]",
                 "--selftrain.short_filter", "false", "--selftrain.bev_pictures", "0",
                 "--trainer.max_epochs", "1"]) == 0
    assert all(plugins.CALLS[k] > before[k] for k in plugins.CALLS), (before, plugins.CALLS)
    labels = LabelStore(run / "round_0" / "labels")
    targets = LabelStore(run / "round_0" / "targets")
    log = labels.logs()[0]
    for seed, target in zip(labels.read(log), targets.read(log), strict=True):
        np.testing.assert_allclose(target.w, seed.w * 0.5, atol=1e-5)
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["selftrain"]["tracker_params"] == {"tag": "smoke", "max_distance": 3.0}
    assert saved["imports"] == ["plugin_components"]


def test_selftrain_refuses_an_unregistered_refiner_before_the_run_directory(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["selftrain", "--config", str(SMOKE), "--rounds", "0", "--run_dir", str(run),
                 "--selftrain.refiners", "[{name: no_such_refiner}]"]) == 1
    assert "not a registered refiner" in capsys.readouterr().err
    assert not run.exists()
