"""oyster.config: YAML loading with located errors, source spec and splits."""

from __future__ import annotations

from pathlib import Path

import pytest

from oyster import ConfigError
from oyster.config import load_config, source_spec, splits
from oyster.data.sources import SourceSpec, SyntheticSource, build_source

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_default_config_parses_and_splits_are_valid():
    cfg = load_config(CONFIGS / "synthetic.yaml")
    spec = source_spec(cfg)
    assert spec == SourceSpec("synthetic", None, {"num_logs": 8, "frames_per_log": 50, "seed": 0,
                                         "cache_dir": "runs/synthetic_cache"})
    sp = splits(cfg)
    assert set(sp) >= {"train", "val"}
    assert not set(sp["train"]) & set(sp["val"])
    assert sorted(sp["train"] + sp["val"]) == build_source(spec).log_ids()


def test_yaml_error_names_file_and_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("data:\n  init_args:\n    source: [unclosed\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml'.*line \d+"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(tmp_path / "list.yaml")


def test_absent_data_defaults_to_synthetic_all_logs():
    assert source_spec({}) == SourceSpec()
    small = SyntheticSource(num_logs=3, frames_per_log=1)
    assert splits({}, source=small) == {"all": ["synth-000", "synth-001", "synth-002"]}


def test_unknown_log_in_split_is_named():
    cfg = {"data": {"init_args": {"source": {"name": "synthetic", "options": {"num_logs": 2}},
                                  "splits": {"train": ["synth-000"], "val": ["synth-007"]}}}}
    with pytest.raises(ConfigError, match=r"splits\.val.*\['synth-007'\].*2 logs"):
        splits(cfg)


def test_bad_split_shapes():
    base = {"source": "synthetic"}
    with pytest.raises(ConfigError, match="must be a list"):
        splits({"data": {"init_args": {**base, "splits": {"train": "synth-000"}}}})
    with pytest.raises(ConfigError, match="listed twice"):
        splits({"data": {"init_args": {**base, "splits": {"t": ["synth-000", "synth-000"]}}}})


def test_source_spec_forms_and_errors():
    assert SourceSpec.coerce("folder") == SourceSpec("folder")
    spec = source_spec({"data": {"init_args": {"source": {"name": "folder", "root": "/x"}}}})
    assert spec == SourceSpec("folder", "/x", {})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['opts'\]"):
        source_spec({"data": {"init_args": {"source": {"name": "synthetic", "opts": {}}}}})
    with pytest.raises(ConfigError, match="not a registered source"):
        build_source("synthetc")
