"""``oyster label``: splits, shards, resumption, both labelers, through the real CLI."""

from __future__ import annotations

import numpy as np
import pytest

from oyster.cli import main
from oyster.commands.label import label, parse_shard
from oyster.errors import ConfigError
from oyster.labelstore import LabelStore

CONFIG = """\
data:
  class_path: oyster.data.OysterDataModule
  init_args:
    source:
      name: synthetic
      options: {num_logs: 3, frames_per_log: 2, azimuth_step_deg: 0.4}
    splits:
      train: [synth-000, synth-001]
      val: [synth-002]
"""


@pytest.fixture
def config(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text(CONFIG)
    return str(path)


def test_label_train_split_then_resume(config, tmp_path, capsys):
    out = tmp_path / "round_0"
    assert main(["label", "--config", config, "--out", str(out)]) == 0
    store = LabelStore(out)
    assert store.logs() == ["synth-000", "synth-001"]
    frames = store.read("synth-000")
    assert len(frames) == 2 and all(b.columns == ["x", "y", "l", "w", "yaw", "z", "h", "score"]
                                    for b in frames)
    assert sum(len(b) for b in frames) > 0
    meta = store.metadata("synth-000")
    assert meta["source"] == "dbscan" and meta["round"] == 0 and len(meta["timestamps_ns"]) == 2
    df = store.read_table("synth-000").to_pandas()
    assert (df["source"] == "dbscan").all() and (df["round"] == 0).all()
    # Second run: everything is skipped; a corrupt file is labelled again.
    summary = label(config, str(out))
    assert summary == {"logs": 2, "labelled": 0, "skipped": 2, "boxes": 0}
    store.path("synth-001").write_bytes(b"not parquet")
    summary = label(config, str(out))
    assert summary["labelled"] == 1 and summary["skipped"] == 1
    assert len(store.read("synth-001")) == 2


def test_shards_partition_the_split_and_pp_score_works(config, tmp_path):
    out = tmp_path / "pp"
    a = label(config, str(out), labeler="pp_score", split="train", shard="0/2")
    b = label(config, str(out), labeler="pp_score", split="train", shard="1/2")
    assert a["logs"] == b["logs"] == 1
    store = LabelStore(out)
    assert store.logs() == ["synth-000", "synth-001"]
    assert store.metadata("synth-001")["source"] == "pp_score"
    assert all(len(f) == 2 for f in map(store.read, store.logs()))


def test_params_reach_the_labeler(config, tmp_path):
    # A region without points gives empty label sets, not errors.
    label(config, str(tmp_path / "far"), split="val",
          params={"region": [500.0, 600.0, -10.0, 10.0]})
    frames = LabelStore(tmp_path / "far").read("synth-002")
    assert [len(f) for f in frames] == [0, 0]


def test_errors(config, tmp_path, capsys):
    assert main(["label", "--config", config, "--out", str(tmp_path), "--split", "bogus"]) == 1
    assert "no split 'bogus'" in capsys.readouterr().err
    assert main(["label", "--config", config, "--out", str(tmp_path), "--labeler", "dbscn"]) == 1
    assert "Did you mean 'dbscan'" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="shard"):
        parse_shard("2/2")
    assert parse_shard("1/3") == (1, 3) and parse_shard(None) == (0, 1)


@pytest.mark.slow
def test_workers_give_the_same_files(config, tmp_path):
    label(config, str(tmp_path / "one"), split=None)
    label(config, str(tmp_path / "two"), split=None, workers=2)
    one, two = LabelStore(tmp_path / "one"), LabelStore(tmp_path / "two")
    assert one.logs() == two.logs() == ["synth-000", "synth-001", "synth-002"]
    for log in one.logs():
        for a, b in zip(one.read(log), two.read(log), strict=True):
            np.testing.assert_array_equal(a.bev, b.bev)


# ----------------------------------------------------- labeler parameters: one rule, two commands

AV2_CONFIG = {"data": {"init_args": {"source": {"name": "av2", "root": "nowhere"}}}}


def test_labeler_params_for_av2_preset_then_config_then_command():
    from oyster.selftrain.settings import labeler_params_for

    assert labeler_params_for(AV2_CONFIG, "dbscan") == {"ground_percentile": 30.0}
    assert labeler_params_for(AV2_CONFIG, "pp_score") == {"ground_percentile": 30.0}
    # the config's own selftrain.labeler_params (for its labeler), then the command's, key by key
    cfg = {**AV2_CONFIG, "selftrain": {"labeler_params": {"ground_percentile": 40.0, "eps": 0.5}}}
    assert labeler_params_for(cfg, "dbscan") == {"ground_percentile": 40.0, "eps": 0.5}
    assert labeler_params_for(cfg, "dbscan", {"eps": 0.3}) == {"ground_percentile": 40.0,
                                                               "eps": 0.3}
    # ...but not for another labeler (dbscan's eps is not pp_score's)
    assert labeler_params_for(cfg, "pp_score") == {"ground_percentile": 30.0}
    # sources without a labeler preset: nothing added
    synth = {"data": {"init_args": {"source": {"name": "synthetic"}}}}
    assert labeler_params_for(synth, "dbscan") == {}
    assert labeler_params_for({}, "dbscan", {"eps": 0.2}) == {"eps": 0.2}
    with pytest.raises(ConfigError, match="labeler_params"):
        labeler_params_for({"selftrain": {"labeler_params": [30]}}, "dbscan")


def test_labeler_params_for_skips_preset_arguments_a_labeler_does_not_take():
    from oyster.registry import LABELERS
    from oyster.selftrain.settings import labeler_params_for

    class Plain:
        def __init__(self, eps: float = 0.4) -> None:
            self.eps = eps

    LABELERS.register("test_plain_labeler", Plain)
    try:
        assert labeler_params_for(AV2_CONFIG, "test_plain_labeler") == {}
    finally:
        LABELERS.unregister("test_plain_labeler")


@pytest.mark.filterwarnings("ignore:av2 log")
def test_label_builds_the_av2_labeler_with_ground_percentile_30(tmp_path, monkeypatch):
    """Regression: `oyster label --config configs/av2.yaml` labelled with the ground percentile
    50 while `oyster selftrain` used the AV2 preset's 30."""
    import yaml

    from oyster.data.sources import SyntheticSource
    from oyster.registry import LABELERS
    from oyster.structures import Boxes
    from test_sources_av2 import write_log

    s = SyntheticSource(num_logs=1, frames_per_log=2, seed=9, azimuth_step_deg=2.0)
    write_log(tmp_path / "av2", [s.frame("synth-000", i) for i in range(2)])
    cfg = tmp_path / "av2.yaml"
    cfg.write_text(yaml.safe_dump({"data": {"init_args": {"source": {
        "name": "av2", "root": str(tmp_path / "av2")}}}}))
    built = []

    def spy(name, /, **kwargs):
        built.append((name, kwargs))
        return lambda frame: Boxes.empty(["score"])

    monkeypatch.setattr(LABELERS, "build", spy)
    summary = label(str(cfg), str(tmp_path / "out"), split=None)
    assert summary["labelled"] == 1
    assert built == [("dbscan", {"ground_percentile": 30.0})]
    built.clear()
    label(str(cfg), str(tmp_path / "out2"), split=None, params={"ground_percentile": 20})
    assert built == [("dbscan", {"ground_percentile": 20})]


def test_selftrain_resolves_the_same_labeler_params_as_label():
    from pathlib import Path

    from oyster.config import load_config
    from oyster.selftrain.config import resolve_config
    from oyster.selftrain.settings import labeler_params_for

    path = Path(__file__).resolve().parents[1] / "configs" / "av2.yaml"
    cfg = load_config(path)
    _, settings = resolve_config(cfg)
    assert settings.labeler_params == {"ground_percentile": 30.0} == labeler_params_for(path)
    cfg["selftrain"] = {"labeler_params": {"eps": 0.5}}
    _, settings = resolve_config(cfg)
    assert settings.labeler_params == {"ground_percentile": 30.0, "eps": 0.5}


def test_bad_labeler_params_are_a_config_error(config, tmp_path, capsys):
    assert main(["label", "--config", config, "--out", str(tmp_path / "o"),
                 "--params", '{"epss": 0.3}']) == 1
    assert "epss" in capsys.readouterr().err
