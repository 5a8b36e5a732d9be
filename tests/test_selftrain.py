"""Unit tests of the self-training pieces: settings, schedules, run state, reports, suites."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from oyster import Boxes, ConfigError, Region
from oyster.geometry import points_in_boxes
from oyster.selftrain.baselines import ABLATION_ROWS, BASELINE_ROWS, FINAL, SEED
from oyster.selftrain.experiments import plan
from oyster.selftrain.report import csv_text, markdown_tables
from oyster.selftrain.settings import PRESETS, SelfTrainSettings, coerce_settings
from oyster.selftrain.state import RunDir, changed_keys, fingerprint, flatten
from oyster.selftrain.steps import initial_region, step_seed


# -- settings and schedules -----------------------------------------------------------------
def test_unknown_setting_is_an_error_with_a_suggestion():
    with pytest.raises(ConfigError, match=r"'roundz' \(did you mean 'rounds'\?\)"):
        coerce_settings({"roundz": 2})


@pytest.mark.parametrize("key,value", [("rounds", "3"), ("rounds", True), ("ray_drop", 1),
                                       ("q", "six"), ("labeler_params", [1])])
def test_wrong_types_are_errors_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=f"selftrain.{key}"):
        coerce_settings({key: value})


def test_bad_values_are_errors():
    for bad in ({"rounds": -1}, {"long_refine": "sometimes"}, {"init": "warm"},
                {"score_threshold": 1.5}, {"initial_range": 0.0}, {"ignore_from": 0.5},
                {"ignore_from": -0.1}):
        with pytest.raises(ConfigError):
            coerce_settings(bad)


def test_pandaset_schedule_refines_only_in_the_last_round():
    s = coerce_settings(PRESETS["pandaset"])
    assert s.rounds == 3 and s.percentile == 100.0
    assert [s.refine_long(k) for k in range(4)] == [False, False, False, True]


def test_av2_schedule_refines_every_self_training_round():
    s = coerce_settings(PRESETS["av2"])
    assert s.rounds == 2 and s.percentile == 95.0
    # Round 0 trains on the clustering boxes: never refined.
    assert [s.refine_long(k) for k in range(3)] == [False, True, True]


def test_no_tracking_means_no_refinement():
    s = SelfTrainSettings(tracking=False, long_refine="every")
    assert not any(s.refine_long(k) for k in range(4))


def test_initial_region_is_the_papers_near_range_within_the_grid():
    full = Region(0.0, 80.0, -40.0, 40.0)
    assert initial_region(full, 40.0) == Region(0.0, 40.0, -20.0, 20.0)
    assert initial_region(full, None) == full
    small = Region(0.0, 20.0, -10.0, 10.0)
    assert initial_region(small, 40.0) == small  # clipped to the grid
    assert initial_region(small, 10.0) == Region(0.0, 10.0, -5.0, 5.0)


def test_step_seeds_depend_on_round_and_step_only():
    assert step_seed(0, 1, "fit") == step_seed(0, 1, "fit")
    seeds = {step_seed(0, k, s) for k in range(4) for s in ("fit", "predict", "eval")}
    assert len(seeds) == 12
    assert step_seed(1, 0, "fit") != step_seed(0, 0, "fit")
    assert all(0 <= s < 2**31 for s in seeds)


def test_points_in_boxes_against_a_hand_rotated_box():
    # A 4 x 2 box at (10, 0) turned by 90°: it spans x in [9, 11], y in [-2, 2].
    bev = np.array([[10.0, 0.0, 4.0, 2.0, np.pi / 2]])
    xy = np.array([[10.0, 1.9], [10.9, 0.0], [11.1, 0.0], [10.0, 2.1], [12.0, 0.0]])
    assert points_in_boxes(xy, bev)[:, 0].tolist() == [True, True, False, False, False]


# -- state ------------------------------------------------------------------------------------
def test_changed_keys_names_nested_additions_and_removals():
    old = {"a": {"b": 1, "c": [1, 2]}, "d": 1}
    new = {"a": {"b": 2, "c": [1, 2]}, "e": 1}
    assert changed_keys(old, new) == ["a.b", "d", "e"]
    assert flatten({"a": {"b": {"c": 1}}}) == {"a.b.c": 1}
    assert fingerprint({"x": 1, "y": 2}) == fingerprint({"y": 2, "x": 1})


def test_state_refuses_a_changed_config_and_force_records_it(tmp_path):
    rd = RunDir(tmp_path / "run")
    cfg = {"selftrain": {"q": 6.0}, "model": {"lr": 0.004}}
    rd.initialise(cfg, "q: 6\n")
    rd.mark_done("round_0/seed")
    again = RunDir(tmp_path / "run")
    assert again.check_config(cfg, "", force=False, first_incomplete="round_0/refine") == []
    new = {"selftrain": {"q": 4.0}, "model": {"lr": 0.004}}
    with pytest.raises(ConfigError, match=r"changed key\(s\): selftrain\.q.*round_0/refine"):
        again.check_config(new, "", force=False, first_incomplete="round_0/refine")
    assert again.check_config(new, "q: 4\n", force=True, first_incomplete="round_0/refine") \
        == ["selftrain.q"]
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert state["config"] == new and state["completed"] == ["round_0/seed"]
    assert state["history"][0]["changed"] == ["selftrain.q"]
    assert (tmp_path / "run" / "config.yaml").read_text() == "q: 4\n"


def test_state_accepts_a_change_of_loading_settings_only(tmp_path):
    rd = RunDir(tmp_path / "run")
    cfg = {"data": {"init_args": {"num_workers": 2, "batch_size": 8}},
           "trainer": {"max_epochs": 10}}
    rd.initialise(cfg, "")
    moved = {"data": {"init_args": {"num_workers": 16, "batch_size": 8}},
             "trainer": {"max_epochs": 10, "enable_progress_bar": False}}
    assert rd.check_config(moved, "moved\n", force=False, first_incomplete="round_0/fit") == []
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert state["config"] == moved and state["history"][-1]["neutral"] is True
    assert state["history"][-1]["changed"] == ["data.init_args.num_workers",
                                               "trainer.enable_progress_bar"]
    # a change that can alter the numbers is still refused, and named alone
    bigger = {"data": {"init_args": {"num_workers": 4, "batch_size": 16}},
              "trainer": {"max_epochs": 10}}
    with pytest.raises(ConfigError, match=r"changed key\(s\): data\.init_args\.batch_size\. "):
        rd.check_config(bigger, "", force=False, first_incomplete="round_0/fit")


def test_state_accepts_a_new_switch_left_off_but_not_on(tmp_path):
    """A run started before a settings key existed resumes when the key is False (the old
    behaviour), and needs --force-new-round when it is switched on."""
    rd = RunDir(tmp_path / "run")
    rd.initialise({"selftrain": {"q": 6.0}}, "")
    off = {"selftrain": {"q": 6.0, "fill_missed": False}}
    assert rd.check_config(off, "", force=False, first_incomplete="round_0/fit") == []
    rd2 = RunDir(tmp_path / "run2")
    rd2.initialise({"selftrain": {"q": 6.0}}, "")
    with pytest.raises(ConfigError, match=r"selftrain\.fill_missed"):
        rd2.check_config({"selftrain": {"q": 6.0, "fill_missed": True}}, "", force=False,
                         first_incomplete="round_0/fit")


def test_staged_outputs_appear_only_when_complete(tmp_path):
    rd = RunDir(tmp_path)
    final = rd.labels(0)
    with pytest.raises(RuntimeError), rd.staged(0, final) as tmp:
        (tmp / "a.parquet").write_text("half")
        raise RuntimeError("killed")
    assert not final.exists()
    with rd.staged(0, final) as tmp:
        (tmp / "a.parquet").write_text("whole")
        assert not final.exists()
    assert (final / "a.parquet").read_text() == "whole"
    rd.clean_unfinished(0)
    assert not rd.tmp_root(0).exists()


# -- reports and suites ----------------------------------------------------------------------
def _metrics(value: float) -> dict[str, float]:
    from oyster.metrics import DetectionMetrics

    # The real key set, every value `value` (NaN in the far bucket).
    m = DetectionMetrics(region=Region(0.0, 80.0, -40.0, 40.0))
    m.update([Boxes.from_bev(np.array([[10.0, 0.0, 4.0, 2.0, 0.0]]), score=np.array([1.0]))],
             [Boxes.from_bev(np.array([[10.0, 0.0, 4.0, 2.0, 0.0]]))])
    return {k: (float("nan") if k.endswith("40-80m") else value) for k in m.compute()}


def test_markdown_tables_and_csv_have_one_row_per_entry():
    rows = [{"name": "round 0", "metrics": _metrics(0.5), "table": "detector", "round": 0},
            {"name": "round 1", "metrics": _metrics(0.25), "table": "detector", "round": 1}]
    md = markdown_tables(rows)
    assert md.count("| round 0 | 50.0 |") == 2  # all ranges and 0-40 m
    assert "| round 1 | n/a |" in md  # the far bucket has no ground truth
    lines = csv_text(rows).splitlines()
    assert len(lines) == 3 and lines[1].startswith("round 0,detector,0,50.0000")


def test_suite_rows_follow_the_paper():
    assert [r.label for r in ABLATION_ROWS] == ["M1", "M2", "M3", "M4", "M5", "M6"]
    assert [r.round for r in ABLATION_ROWS if r.run == "m4_m6"] == [0, 2, 3]
    assert [r.label for r in BASELINE_ROWS][:3] == ["DBSCAN", "DBSCAN + init-train",
                                                    "DBSCAN + self-train"]
    assert BASELINE_ROWS[0].round == SEED and BASELINE_ROWS[-1].round == FINAL


def test_plan_cuts_runs_to_the_rounds_their_rows_need():
    runs, rows = plan("baselines", ["DBSCAN", "dbscan + init-train"], base_rounds=3)
    assert [r.name for r in runs] == ["dbscan_st"] and runs[0].settings["rounds"] == 0
    runs, _ = plan("baselines", ["oyster"], base_rounds=3)
    assert runs[0].settings["rounds"] == 3
    runs, rows = plan("ablation", None, base_rounds=3)
    assert {r.name: r.settings["rounds"] for r in runs} == {"m1": 0, "m2": 0, "m3": 0,
                                                            "m4_m6": 3}
    with pytest.raises(ConfigError, match="matches no row"):
        plan("ablation", ["M9"], base_rounds=3)
    with pytest.raises(ConfigError, match="unknown suite"):
        plan("nope", None, base_rounds=3)


def test_persistence_filter_keeps_a_subset_and_boxes_without_points():
    from oyster.data.sources import SourceSpec, build_source
    from oyster.labelers.persistence import persistence_filter

    src = build_source(SourceSpec.coerce({"name": "synthetic", "options": {
        "num_logs": 1, "frames_per_log": 5, "seed": 0, "azimuth_step_deg": 1.0,
        "max_range": 40.0}}))
    frames = np.arange(5)
    empty_space = np.array([[30.0, 38.0, 1.0, 1.0, 0.0]])  # nothing there: no points, kept
    boxes = [Boxes.from_bev(np.concatenate([src.frame("synth-000", int(i)).gt.bev, empty_space]))
             for i in frames]
    out = persistence_filter(src, "synth-000", frames, boxes, {})
    for before, after in zip(boxes, out, strict=True):
        assert len(after) <= len(before)
        kept = {tuple(np.round(b, 4)) for b in after.bev.tolist()}
        assert kept <= {tuple(np.round(b, 4)) for b in before.bev.tolist()}
        assert tuple(np.round(empty_space[0], 4)) in kept
    # Parked cars are persistent: the filter removes some ground-truth boxes (MODEST's weakness).
    assert sum(map(len, out)) < sum(map(len, boxes))


def test_resolve_config_fills_defaults_and_reads_the_selftrain_section():
    from oyster.config import load_config
    from oyster.selftrain.config import resolve_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml")
    cfg["selftrain"] = {"rounds": 1, "long_refine": "every"}
    fit, settings = resolve_config(cfg)
    assert settings.rounds == 1 and settings.long_refine == "every"
    assert fit["model"]["init_args"]["focal_alpha"] == 0.5  # a default, filled in
    assert fit["data"]["init_args"]["grid"]["bev_step"] == 0.3125
    cfg["selftrain"] = {"rounds": 1, "long_refin": "every"}
    with pytest.raises(ConfigError, match="did you mean 'long_refine'"):
        resolve_config(cfg)


def test_resolve_config_keeps_a_none_that_means_something():
    """initial_range: null is the full range (M1 and the baselines), not the 40 m default: the
    resolved settings keep it, from the section and from an override alike."""
    from oyster.config import load_config
    from oyster.selftrain.baselines import ABLATION_RUNS, BASELINE_RUNS
    from oyster.selftrain.config import resolve_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml")
    cfg["selftrain"] = {"initial_range": None, "persistence_threshold": None}
    _, settings = resolve_config(cfg)
    assert settings.initial_range is None and settings.persistence_threshold is None
    cfg["selftrain"] = {}
    _, settings = resolve_config(cfg, ["--selftrain.initial_range", "null"])
    assert settings.initial_range is None
    _, settings = resolve_config(cfg)
    assert settings.initial_range == 40.0  # the default stays the default
    full_range = [r.name for r in (*ABLATION_RUNS, *BASELINE_RUNS)
                  if "initial_range" in r.settings and r.settings["initial_range"] is None]
    for name in full_range:
        run = next(r for r in (*ABLATION_RUNS, *BASELINE_RUNS) if r.name == name)
        cfg["selftrain"] = dict(run.settings)
        assert resolve_config(cfg)[1].initial_range is None, name
    assert {"m1", "dbscan_st", "modest"} <= set(full_range)


def test_fit_accepts_a_config_with_a_selftrain_section(tmp_path):
    import yaml

    from oyster.config import load_config
    from oyster.lightning_cli import cli

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml")
    cfg["selftrain"] = {"rounds": 1, "long_refine": "every"}
    path = tmp_path / "with_selftrain.yaml"
    path.write_text(yaml.safe_dump(cfg))
    parsed = cli(["--config", str(path)], run=False)
    # One schema: the section is parsed, typed and completed with the settings' defaults.
    section = parsed.config["selftrain"].as_dict()
    assert section == {**SelfTrainSettings().to_dict(), "rounds": 1, "long_refine": "every"}


def test_one_schema_rejects_a_mistyped_or_unknown_selftrain_key_at_parse_time(tmp_path, capsys):
    import yaml

    from oyster.config import load_config
    from oyster.selftrain.config import resolve_config

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml")
    with pytest.raises(ConfigError, match="selftrain.rounds"):
        resolve_config(cfg, ["--selftrain.rounds", "two"])
    with pytest.raises(ConfigError, match="selftrain.qq"):
        resolve_config(cfg, ["--selftrain.qq", "4"])
    with pytest.raises(ConfigError, match="trainer.max_epochz"):
        resolve_config(cfg, ["--trainer.max_epochz", "4"])
    fit, settings = resolve_config(cfg, ["--selftrain.q", "4", "--trainer.max_epochs", "3"])
    assert settings.q == 4.0 and fit["trainer"]["max_epochs"] == 3
    # A registered name that does not exist, or a parameter it does not take, is refused too,
    # before any step runs.
    with pytest.raises(ConfigError, match="not a registered tracker"):
        resolve_config(cfg, ["--selftrain.tracker", "greedyy"])
    with pytest.raises(ConfigError, match="unknown parameter.*'max_distanse'.*max_distance"):
        resolve_config(cfg, ["--selftrain.tracker_params", "{max_distanse: 2}"])
    # --print_config of any stage shows the section.
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(cfg))
    from oyster.cli import main

    with pytest.raises(SystemExit):
        main(["fit", "--config", str(path), "--print_config"])
    assert "selftrain:" in capsys.readouterr().out


def test_ablation_comparison_table_is_well_formed(tmp_path):
    from oyster.selftrain.baselines import ABLATION_RUNS
    from oyster.selftrain.experiments import write_comparison

    for run, value in (("m2", 0.5), ("m3", 0.25)):
        (tmp_path / run / "round_0").mkdir(parents=True)
        (tmp_path / run / "state.json").write_text(json.dumps(
            {"config": {"selftrain": {"rounds": 0}}}))
        (tmp_path / run / "round_0" / "metrics.json").write_text(json.dumps(
            {"round": 0, "detector_val": _metrics(value)}))
    rows = [r for r in ABLATION_ROWS if r.label in ("M2", "M3")]
    runs = [r for r in ABLATION_RUNS if r.name in ("m2", "m3")]
    table = write_comparison(tmp_path, "ablation", rows, runs)
    assert [r["label"] for r in table] == ["M2", "M3"]
    md = (tmp_path / "comparison.md").read_text()
    assert "| M2 | 40 | · | · | · | · | 50.0 |" in md
    assert "| M3 | 40 | ✓ | · | · | · | 25.0 |" in md
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert len({ln.count("|") for ln in lines}) == 1  # header, alignment and rows line up
    csv_rows = (tmp_path / "comparison.csv").read_text().splitlines()
    assert csv_rows[1].startswith("M2,m2,0,50.0000")


def test_canonical_boxes_keep_the_rectangle_with_length_the_long_side():
    from oyster.geometry import box_corners

    b = Boxes.from_bev(np.array([[10.0, 2.0, 1.8, 4.5, 0.3], [5.0, -1.0, 4.0, 2.0, -2.0]]),
                       score=np.array([0.9, 0.5]))
    c = b.canonical()
    assert np.allclose(c.l, [4.5, 4.0]) and np.allclose(c.w, [1.8, 2.0])
    assert np.isclose(c.yaw[0], 0.3 + np.pi / 2) and np.isclose(c.yaw[1], -2.0)
    assert np.allclose(c.score, b.score)
    # Same corners as a set (the rectangle did not move).
    for i in range(2):
        before = np.asarray(box_corners(b.bev[i:i + 1].astype(np.float64)))[0]
        after = np.asarray(box_corners(c.bev[i:i + 1].astype(np.float64)))[0]
        d = np.linalg.norm(before[:, None] - after[None], axis=2)
        assert np.allclose(d.min(axis=1), 0.0, atol=1e-5)


def test_regression_training_after_inference_mode_in_one_process():
    # The loop predicts (torch.inference_mode) and then trains the next round in the same
    # process: geometry's cached corner signs must not be inference tensors.
    import torch

    from oyster.geometry import iou as iou_mod

    iou_mod._corner_signs.cache_clear()
    a = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.1]], dtype=torch.float32)
    with torch.inference_mode():
        iou_mod.bev_iou_paired_t(a, a + 0.2)
    b = (a + 0.3).requires_grad_(True)
    iou_mod.bev_iou_paired_t(a, b).sum().backward()
    assert b.grad is not None and torch.isfinite(b.grad).all()


def test_builtin_default_is_configs_synthetic_yaml():
    from oyster.config import load_config
    from oyster.selftrain.cli import builtin_default

    # One file: the package's synthetic.yaml, which configs/synthetic.yaml links to.
    shipped = load_config(Path(__file__).resolve().parents[1] / "configs" / "synthetic.yaml")
    assert builtin_default() == shipped


def test_selftrain_print_config_shows_the_resolved_section_and_runs_nothing(tmp_path, capsys):
    import yaml

    from oyster.cli import main

    smoke = str(Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml")
    run = tmp_path / "run"
    assert main(["selftrain", "--config", smoke, "--run_dir", str(run), "--rounds", "2",
                 "--selftrain.q", "4", "--print_config"]) == 0
    shown = yaml.safe_load(capsys.readouterr().out)
    assert shown["selftrain"]["rounds"] == 2 and shown["selftrain"]["q"] == 4.0
    assert shown["selftrain"]["tracker"] == "greedy"  # defaults filled in
    assert not run.exists()


def test_refine_labels_tracks_logs_in_batches_exactly_as_one_by_one(tmp_path, monkeypatch):
    from oyster.data.sources import build_source
    from oyster.labelstore import LabelStore
    from oyster.selftrain import steps

    source = build_source({"name": "synthetic", "options": {"num_logs": 3, "frames_per_log": 9}})
    logs = source.log_ids()
    store = LabelStore(tmp_path / "in")
    rng = np.random.default_rng(0)
    for log in logs:
        n = source.num_frames(log)
        start, vel = rng.uniform(-20, 20, (6, 2)) + [40, 0], rng.normal(0, 0.5, (6, 2))
        boxes = []
        for t in range(n):  # moving boxes (ego frame), some missed, plus false positives
            xy = start + t * vel + rng.normal(0, 0.1, (6, 2))
            bev = np.column_stack([xy, rng.uniform(3.5, 4.5, 6), rng.uniform(1.6, 2.0, 6),
                                   rng.uniform(-0.2, 0.2, 6)])[rng.random(6) < 0.85]
            boxes.append(Boxes.from_bev(bev, score=np.ones(len(bev))))
        store.write(log, boxes, timestamps_ns=source.timestamps(log), frame_indices=list(range(n)),
                    round=1, source="test")
    options = steps.RefineOptions(q=3.0, fill_missed=True)
    monkeypatch.setattr(steps, "LOGS_PER_TRACKING_BATCH", 2)  # batches of 2, then 1
    seen = []
    steps.refine_labels(source, tmp_path / "in", tmp_path / "out", logs, options,
                        on_log=lambda log, r: seen.append(log))
    assert seen == logs
    out = LabelStore(tmp_path / "out")
    for log in logs:
        alone = steps.refine_log_labels(source, store, log, options)
        assert out.read(log) == alone.boxes
        assert any(b.ignore.any() for b in alone.boxes)  # the filter did something


def test_refine_sets_ignored_input_boxes_aside_and_returns_them_unchanged(tmp_path):
    """Boxes flagged ``ignore`` on input (the detector's band below the label threshold) take
    no part in tracking or refinement: the other boxes come out exactly as without them."""
    from oyster.data.sources import build_source
    from oyster.labelstore import LabelStore
    from oyster.selftrain import steps

    source = build_source({"name": "synthetic", "options": {"num_logs": 1, "frames_per_log": 9}})
    log = source.log_ids()[0]
    n = source.num_frames(log)
    rng = np.random.default_rng(1)
    start, vel = rng.uniform(-10, 10, (4, 2)) + [30, 0], rng.normal(0, 0.5, (4, 2))
    labels, band = [], []
    for t in range(n):
        xy = start + t * vel + rng.normal(0, 0.1, (4, 2))
        bev = np.column_stack([xy, rng.uniform(3.5, 4.5, 4), rng.uniform(1.6, 2.0, 4),
                               rng.uniform(-0.2, 0.2, 4)])
        if t == 4:  # a one-frame false positive for the short-tracklet filter
            bev = np.vstack([bev, [60.0, 20.0, 4.0, 1.8, 0.0]])
        labels.append(Boxes.from_bev(bev, score=np.full(len(bev), 0.8)))
        # low-scoring boxes right beside the tracks: tracked, they would join or steal tracklets
        near = bev[:4][rng.random(4) < 0.6] + [0.8, 0.5, 0.0, 0.0, 0.3]
        band.append(Boxes.from_bev(near, score=np.full(len(near), 0.3)))
    both = [Boxes.concatenate([a, b.with_columns(ignore=np.ones(len(b), bool))])
            for a, b in zip(labels, band, strict=True)]
    for name, frames in (("plain", labels), ("band", both)):
        LabelStore(tmp_path / name).write(log, frames, timestamps_ns=source.timestamps(log),
                                          frame_indices=list(range(n)), round=1, source="test")
    options = steps.RefineOptions(q=3.0, percentile=100.0)
    plain = steps.refine_log_labels(source, LabelStore(tmp_path / "plain"), log, options).boxes
    out = steps.refine_log_labels(source, LabelStore(tmp_path / "band"), log, options).boxes
    assert plain[4].ignore.tolist() == [False] * 4 + [True]  # the short filter did something
    assert not np.allclose(plain[0].bev, labels[0].bev)  # and so did the long refinement
    for p, o, b in zip(plain, out, band, strict=True):
        assert len(o) == len(p) + len(b)
        head, tail = o[np.arange(len(p))], o[np.arange(len(p), len(o))]
        np.testing.assert_array_equal(head.bev, p.bev)
        np.testing.assert_array_equal(head.ignore, p.ignore)
        np.testing.assert_array_equal(head.track_id, p.track_id)
        np.testing.assert_array_equal(tail.bev, b.bev)  # not resized or moved
        assert tail.ignore.all() and (tail.track_id == -1).all()
        assert np.allclose(tail.score, 0.3)
