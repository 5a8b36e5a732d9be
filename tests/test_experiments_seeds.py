"""``oyster experiments --seeds``: the aggregation maths, the layout, the CLI, resume, the claims
and the reproduction page on fabricated per-seed metrics."""

from __future__ import annotations

import json
import math
import types
from pathlib import Path

import pytest

from _benchmarks import load_benchmark
from oyster.cli import main
from oyster.selftrain import aggregate as agg
from oyster.selftrain.aggregate import RANGES, Claim, check_claims, mean_std
from oyster.selftrain.baselines import FINAL, SEED, SUITES
from oyster.selftrain.experiments import plan, seed_dir, write_seed_comparison

REPO = Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "smoke.yaml")


def _metrics(value: float) -> dict[str, float]:
    """Every key of a table row (all ranges, 0-40 m, 40-80 m) at ``value``."""
    return {k: value for _, bucket in RANGES for k in agg.metric_keys(bucket)}


def _row(label: str, value: float, run: str = "r", rnd: int = 0) -> dict:
    return {"name": label, "label": label, "run": run, "round": rnd, "metrics": _metrics(value)}


# ------------------------------------------------------------------------ the statistic


def test_two_seeds_10_and_20_give_15_plus_minus_7_07():
    mean, std = mean_std([0.10, 0.20])
    assert mean == pytest.approx(0.15) and std == pytest.approx(math.sqrt(0.005))  # 0.0707
    assert agg.cell(mean, std) == "15.0 ± 7.1"
    assert agg.cell(mean, std, digits=2) == "15.00 ± 7.07"


def test_sample_std_is_ddof_1_and_undefined_for_one_seed():
    assert mean_std([0.01, 0.02, 0.03]) == pytest.approx((0.02, 0.01))  # sum sq 2e-4 / (3 - 1)
    mean, std = mean_std([0.354])
    assert mean == pytest.approx(0.354) and math.isnan(std)
    assert agg.cell(mean, std) == "35.4"  # a bare mean: no spread from one seed
    assert all(math.isnan(v) for v in mean_std([0.1, float("nan")]))
    assert agg.cell(*mean_std([])) == "n/a"
    assert agg.combined_std(0.03, 0.04) == pytest.approx(0.05)
    assert agg.combined_std(float("nan"), 0.04) == pytest.approx(0.04)


def test_a_row_missing_in_one_seed_reports_n_and_the_missing_seed():
    per_seed = {0: [_row("A", 0.10), _row("B", 0.30)], 1: [_row("A", 0.20)]}
    rows = agg.aggregate(per_seed)
    assert [r["label"] for r in rows] == ["A", "B"]
    a, b = rows
    assert (a["n"], a["seeds"], a["missing_seeds"]) == (2, [0, 1], [])
    assert (b["n"], b["seeds"], b["missing_seeds"]) == (1, [0], [1])
    assert a["metrics"]["ap@iou0.5"] == pytest.approx(0.15)
    assert a["std"]["ap@iou0.5"] == pytest.approx(0.0707107, abs=1e-6)
    assert math.isnan(b["std"]["ap@iou0.5"])
    md = agg.markdown_tables(rows)
    assert "| A | 2 | 15.0 ± 7.1 |" in md and "| B | 1 | 30.0 |" in md
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert len({ln.count("|") for ln in lines}) == 1  # header, alignment and rows line up
    csv_rows = agg.csv_text(rows).splitlines()
    header = csv_rows[0].split(",")
    assert header[:6] == ["name", "run", "round", "n", "seeds", "missing_seeds"]
    b_cells = dict(zip(header, csv_rows[2].split(","), strict=True))
    assert b_cells["n"] == "1" and b_cells["missing_seeds"] == "1"
    assert b_cells["ap@iou0.5_mean"] == "30.0000" and b_cells["ap@iou0.5_std"] == ""
    a_cells = dict(zip(header, csv_rows[1].split(","), strict=True))
    assert a_cells["ap@iou0.5_std"] == "7.0711"


def test_a_key_missing_in_one_seed_is_n_a_not_averaged_over_the_others():
    first = _row("A", 0.1)
    second = _row("A", 0.2)
    del second["metrics"]["ap@iou0.7"]
    (row,) = agg.aggregate({0: [first], 1: [second]})
    assert math.isnan(row["metrics"]["ap@iou0.7"])
    assert row["metrics"]["ap@iou0.5"] == pytest.approx(0.15)


# ------------------------------------------------------------------------------ the claims


def _agg(values: dict[str, list[float]]) -> list[dict]:
    per_seed: dict[int, list[dict]] = {}
    for label, vs in values.items():
        for s, v in enumerate(vs):
            per_seed.setdefault(s, []).append(_row(label, v))
    return agg.aggregate(per_seed)


def _claim(claims: list[Claim], text: str) -> Claim:
    (c,) = [c for c in claims if c.claim == text]
    return c


def test_ablation_steps_hold_within_one_combined_std():
    claims = check_claims(_agg({
        "M1": [0.10, 0.12],  # 11 ± 1.41
        "M2": [0.10, 0.11],  # 10.5 ± 0.71: Δ -0.5 within sqrt(1.41² + 0.71²) = 1.58
        "M3": [0.30, 0.32],
        "M4": [0.20, 0.22],  # Δ -10 ≪ -1.58: fails
        "M5": [0.20, 0.22],  # Δ 0 holds
        "M6": [0.40, 0.40],
    }))
    assert _claim(claims, "M2 ≥ M1 within 1 std").verdict == "yes (within 1 std)"
    assert _claim(claims, "M3 ≥ M2 within 1 std").verdict == "yes"
    assert _claim(claims, "M4 ≥ M3 within 1 std").holds is False
    assert _claim(claims, "M5 ≥ M4 within 1 std").holds is True
    c = _claim(claims, "M2 ≥ M1 within 1 std")
    assert c.measured == "M2 10.5 ± 0.7 (n=2) − M1 11.0 ± 1.4 (n=2) = -0.5 (1 std 1.6)"
    # Without the baselines, OYSTER is M6 and DBSCAN + init-train M1 (the same runs).
    assert _claim(claims, "OYSTER ≥ 2 × DBSCAN + init-train").holds is True  # 40 vs 11
    assert _claim(claims, "DBSCAN < PP score").holds is None  # not run
    md = agg.claims_markdown(claims)
    assert md.splitlines()[0].startswith("| claim (ap@iou0.5, all ranges) | measured")
    assert "| M4 ≥ M3 within 1 std | " in md and md.count("| no |") == 1


def test_table1_order_and_the_oyster_claims():
    values = {"DBSCAN": [0.02, 0.02], "DBSCAN + init-train": [0.12, 0.14],
              "DBSCAN + self-train": [0.12, 0.12], "PP score": [0.03, 0.03],
              "PP score + init-train": [0.13, 0.14], "MODEST (1 traversal)": [0.08, 0.09],
              "OYSTER (ours)": [0.24, 0.26]}
    claims = check_claims(_agg(values))
    assert _claim(claims, "OYSTER ≥ 2 × DBSCAN + init-train").holds is False  # 25 < 2 × 13
    assert "1.92×" in _claim(claims, "OYSTER ≥ 2 × DBSCAN + init-train").measured
    assert _claim(claims, "DBSCAN < PP score").verdict == "yes"
    assert _claim(claims, "PP score < PP score + init-train").holds is True
    # 13.5 vs 13: right order, but within the seeds' spread.
    assert (_claim(claims, "DBSCAN + init-train < PP score + init-train").verdict
            == "yes (Δ < 1 std)")
    assert _claim(claims, "DBSCAN < MODEST (1 traversal)").holds is True
    assert _claim(claims, "MODEST (1 traversal) < DBSCAN + init-train").holds is True
    assert _claim(claims, "PP score < MODEST (1 traversal)").verdict == "yes"  # 3 < 8.5
    assert _claim(claims, "MODEST (1 traversal) < PP score + init-train").holds is True
    best = _claim(claims, "OYSTER above every other row of Table 1")
    assert best.holds is True and "− PP score + init-train 13.5 ± 0.7" in best.measured
    values["PP score + init-train"] = [0.10, 0.10]
    assert _claim(check_claims(_agg(values)),
                  "DBSCAN + init-train < PP score + init-train").holds is False
    values["MODEST (1 traversal)"] = [0.11, 0.12]  # 11.5 > 10: above PP score + init-train
    assert _claim(check_claims(_agg(values)),
                  "MODEST (1 traversal) < PP score + init-train").holds is False
    # One seed: no std, the tolerance is 0, and the verdict says so.
    one = check_claims(agg.aggregate({0: [_row("M1", 0.1), _row("M2", 0.09)]}))
    assert _claim(one, "M2 ≥ M1 within 1 std").verdict == "no (one seed: no std)"


# --------------------------------------------------------------------- layout and resume


def _fabricate(suite_dir: Path, suite: str, value_of: dict[str, float], skip=()) -> None:
    """Run directories of ``suite`` under ``suite_dir`` whose rows score ``value_of[label]``."""
    runs, rows = SUITES[suite]
    rounds = {r.name: r.settings.get("rounds", 3) for r in runs}
    per_round: dict[tuple[str, int], dict] = {}
    for row in rows:
        if row.label in skip:
            continue
        k = 0 if row.round == SEED else rounds[row.run] if row.round == FINAL else row.round
        entry = per_round.setdefault((row.run, k), {"round": k})
        entry["seed_val" if row.round == SEED else "detector_val"] = _metrics(value_of[row.label])
    for run in runs:
        for k in range(rounds[run.name] + 1):  # round_metrics reads round_0, round_1… in turn
            (suite_dir / run.name / f"round_{k}").mkdir(parents=True, exist_ok=True)
        (suite_dir / run.name / "state.json").write_text(json.dumps(
            {"config": {"selftrain": {"rounds": rounds[run.name]}}, "seconds": {"a": 60.0}}))
    for (run, k), m in per_round.items():
        (suite_dir / run / f"round_{k}" / "metrics.json").write_text(json.dumps(m))


BASE_VALUES = {"DBSCAN": 0.02, "DBSCAN + init-train": 0.12, "DBSCAN + self-train": 0.11,
               "PP score": 0.03, "PP score + init-train": 0.14, "MODEST (1 traversal)": 0.07,
               "OYSTER (ours)": 0.30}
ABL_VALUES = {"M1": 0.12, "M2": 0.13, "M3": 0.15, "M4": 0.18, "M5": 0.26, "M6": 0.30}


def test_seed_comparison_layout_and_a_row_missing_in_one_seed(tmp_path):
    runs, rows = plan("baselines", None, base_rounds=3)
    for s in (0, 1):
        vals = {k: v + 0.1 * s for k, v in BASE_VALUES.items()}
        _fabricate(seed_dir(tmp_path, s), "baselines", vals,
                   skip=("DBSCAN + self-train",) if s == 1 else ())
    table = write_seed_comparison(tmp_path, "baselines", rows, runs, [0, 1])
    for s in (0, 1):  # each seed's own table
        assert (tmp_path / f"seed_{s}" / "comparison.md").is_file()
        assert (tmp_path / f"seed_{s}" / "comparison.csv").is_file()
    md = (tmp_path / "comparison.md").read_text()
    assert md.startswith("# baselines: comparison over 2 seeds (0, 1)")
    assert "| DBSCAN | 2 | 7.0 ± 7.1 |" in md  # 2 and 12
    assert "| DBSCAN + self-train | 1 | 11.0 |" in md
    assert "DBSCAN + self-train n=1 of 2 (missing seeds 1)" in md
    assert "sample standard deviation (ddof = 1" in md
    assert "## The paper's claims this suite can check" in md
    assert {r["label"]: r["n"] for r in table}["OYSTER (ours)"] == 2
    csv_rows = (tmp_path / "comparison.csv").read_text().splitlines()
    assert len(csv_rows) == 1 + 7 and csv_rows[1].startswith("DBSCAN,dbscan_st,-1,2,0 1,,")


class _FakeLoop:
    """Stands in for SelfTrainingLoop: records each run's config and "trains" (writes metrics
    that depend on the run seed) unless its state says it is complete; may fail once."""

    calls: list[tuple[str, str, str]] = []
    donors: list[tuple[str, list[str]]] = []
    fail_at: tuple[str, str] | None = None

    def __init__(self, cfg, run_dir, force_new_round=False, cache_dir=None, seed_labels_from=()):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.cache_dir = Path(cache_dir)
        _FakeLoop.donors.append((f"{self.run_dir.parent.name}/{self.run_dir.name}",
                                 [f"{Path(p).parent.name}/{Path(p).name}"
                                  for p in seed_labels_from]))

    def process_rank(self):
        return types.SimpleNamespace(is_zero=True)

    def run(self):
        where = (self.run_dir.parent.name, self.run_dir.name)
        state = self.run_dir / "state.json"
        if state.is_file():
            _FakeLoop.calls.append(("complete", *where))
            return
        _FakeLoop.calls.append(("work", *where))
        if _FakeLoop.fail_at == where:
            _FakeLoop.fail_at = None
            raise KeyboardInterrupt("killed")
        seed = self.cfg["seed_everything"]
        rounds = self.cfg["selftrain"]["rounds"]
        for k in range(rounds + 1):
            (self.run_dir / f"round_{k}").mkdir(parents=True)
            m = {"round": k, "detector_val": _metrics(0.1 + 0.1 * seed)}
            if k == 0:
                m["seed_val"] = _metrics(0.05)
            (self.run_dir / f"round_{k}" / "metrics.json").write_text(json.dumps(m))
        state.write_text(json.dumps({"config": {**self.cfg, "selftrain": {"rounds": rounds}}}))


@pytest.fixture
def fake_loop(monkeypatch):
    import oyster.selftrain.loop

    _FakeLoop.calls, _FakeLoop.fail_at, _FakeLoop.donors = [], None, []
    monkeypatch.setattr(oyster.selftrain.loop, "SelfTrainingLoop", _FakeLoop)
    return _FakeLoop


def test_run_suite_with_seeds_sets_the_run_seed_only_and_resumes_a_killed_invocation(
        tmp_path, fake_loop, capsys):
    from oyster.config import load_config
    from oyster.selftrain.experiments import run_suite

    cfg = load_config(SMOKE)
    only = ["DBSCAN", "DBSCAN + init-train", "M1"]
    fake_loop.fail_at = ("seed_1", "dbscan_st")
    with pytest.raises(KeyboardInterrupt):
        run_suite("baselines", cfg, tmp_path, only=only[:2], seeds=[0, 1, 2])
    assert fake_loop.calls == [("work", "seed_0", "dbscan_st"), ("work", "seed_1", "dbscan_st")]
    assert not (tmp_path / "comparison.md").exists()
    fake_loop.calls.clear()
    fake_loop.donors.clear()
    table = run_suite("baselines", cfg, tmp_path, only=only[:2], seeds=[0, 1, 2])
    # Each run may take its seed labels from the suite's earlier runs (the loop checks that the
    # labeler and data are the same).
    assert fake_loop.donors == [("seed_0/dbscan_st", []),
                                ("seed_1/dbscan_st", ["seed_0/dbscan_st"]),
                                ("seed_2/dbscan_st", ["seed_0/dbscan_st", "seed_1/dbscan_st"])]
    # The rerun finds seed 0 complete and goes on with seed 1, then 2.
    assert fake_loop.calls == [("complete", "seed_0", "dbscan_st"), ("work", "seed_1", "dbscan_st"),
                               ("work", "seed_2", "dbscan_st")]
    assert "seed 2, run dbscan_st" in capsys.readouterr().out
    for s in (0, 1, 2):
        state = json.loads((tmp_path / f"seed_{s}" / "dbscan_st" / "state.json").read_text())
        assert state["config"]["seed_everything"] == s
        # The data stays: the synthetic world's seed is the config's for every run seed.
        assert state["config"]["data"]["init_args"]["source"]["options"]["seed"] == 0
    init = {r["label"]: r for r in table}["DBSCAN + init-train"]
    assert init["n"] == 3 and init["metrics"]["ap@iou0.5"] == pytest.approx(0.2)  # 10, 20, 30
    assert init["std"]["ap@iou0.5"] == pytest.approx(0.1)
    assert "| DBSCAN | 3 | 5.0 ± 0.0 |" in (tmp_path / "comparison.md").read_text()
    assert not (tmp_path / "dbscan_st").exists()  # nothing in the single-run layout


def test_run_suite_without_seeds_keeps_the_single_run_layout(tmp_path, fake_loop):
    from oyster.config import load_config
    from oyster.selftrain.experiments import run_suite

    table = run_suite("ablation", load_config(SMOKE), tmp_path, only=["M1", "M2"])
    assert [(c[0], c[2]) for c in fake_loop.calls] == [("work", "m1"), ("work", "m2")]
    assert (tmp_path / "m1" / "state.json").is_file() and not list(tmp_path.glob("seed_*"))
    assert [r["label"] for r in table] == ["M1", "M2"] and "std" not in table[0]
    assert "| M1 | 80 | · | · | · | · | 10.0 |" in (tmp_path / "comparison.md").read_text()


def test_bad_seeds_are_refused(tmp_path, fake_loop):
    from oyster.config import load_config
    from oyster.errors import ConfigError
    from oyster.selftrain.experiments import run_suite

    cfg = load_config(SMOKE)
    for seeds, match in (([0, 0], "more than once"), ([-1], "non-negative"),
                         ([], "at least one")):
        with pytest.raises(ConfigError, match=match):
            run_suite("ablation", cfg, tmp_path, seeds=seeds)
    with pytest.raises(ConfigError, match="not both"):
        run_suite("ablation", cfg, tmp_path, seeds=[1], overrides=["--seed_everything", "3"])
    assert fake_loop.calls == []


def test_cli_parses_seeds_as_several_values(tmp_path, monkeypatch):
    import oyster.selftrain.experiments as experiments

    seen = {}

    def fake_run_suite(suite, cfg, out, **kw):
        seen.update(kw, suite=suite)
        return []

    monkeypatch.setattr(experiments, "run_suite", fake_run_suite)
    out = str(tmp_path / "o")
    assert main(["experiments", "--suite", "ablation", "--config", SMOKE, "--out", out,
                 "--seeds", "0", "1", "2", "--trainer.max_epochs", "1"]) == 0
    assert seen["seeds"] == [0, 1, 2] and seen["overrides"] == ["--trainer.max_epochs", "1"]
    assert main(["experiments", "--suite", "ablation", "--config", SMOKE, "--out", out,
                 "--seeds", "[3, 4]"]) == 0
    assert seen["seeds"] == [3, 4]
    assert main(["experiments", "--suite", "ablation", "--config", SMOKE, "--out", out]) == 0
    assert seen["seeds"] is None


@pytest.mark.slow  # two real trainings (~10 s)
def test_seeds_vary_the_training_not_the_data_and_a_rerun_with_more_seeds_resumes(tmp_path):
    """The real loop on the smoke config: seed 0 alone, then seeds 0 and 1 (seed 0 untouched)."""
    import pyarrow.parquet as pq

    out = tmp_path / "base"
    args = ["experiments", "--suite", "baselines", "--config", SMOKE, "--out", str(out),
            "--only", "DBSCAN + init-train", "--selftrain.bev_pictures", "0",
            "--trainer.max_epochs", "1", "--seeds", "0"]
    assert main(args) == 0
    s0 = out / "seed_0" / "dbscan_st"
    before = (s0 / "state.json").read_bytes()
    assert main([*args, "1"]) == 0  # --seeds 0 1
    assert (s0 / "state.json").read_bytes() == before  # seed 0 was complete: nothing redone
    s1 = out / "seed_1" / "dbscan_st"
    assert json.loads((s1 / "state.json").read_text())["config"]["seed_everything"] == 1

    def table(run, store):
        (path,) = sorted((run / "round_0" / store).glob("*.parquet"))
        return pq.read_table(path).drop_columns(["source"])

    # Same world, same seed labels; another training (init, order, target draws) and detections.
    assert table(s0, "labels").equals(table(s1, "labels"))
    assert not table(s0, "val_detections").equals(table(s1, "val_detections"))
    md = (out / "comparison.md").read_text()
    assert md.startswith("# baselines: comparison over 2 seeds (0, 1)")
    assert "| DBSCAN + init-train | 2 | " in md
    assert (out / "seed_0" / "comparison.md").is_file() and not (out / "dbscan_st").exists()


# ------------------------------------------------------------------- the reproduction page


def test_reproduce_page_shows_mean_std_n_and_the_claims(tmp_path, capsys):
    rep = load_benchmark("reproduce")
    out, doc = tmp_path / "runs", tmp_path / "docs" / "results.md"
    results = {}
    for suite, values in (("baselines", BASE_VALUES), ("ablation", ABL_VALUES)):
        runs, rows = plan(suite, None, base_rounds=3)
        for s in (0, 1):
            _fabricate(out / suite / f"seed_{s}", suite,
                       {k: v + 0.02 * s for k, v in values.items()})
        results[suite] = {"rows": write_seed_comparison(out / suite, suite, rows, runs, [0, 1]),
                          "wall_s": 120.0}
    argv = ["--config", SMOKE, "--out", str(out), "--doc", str(doc), "--seeds", "0", "1",
            "--trainer.max_epochs", "1"]
    args = rep.parse_args(argv)
    assert args.seeds == [0, 1] and args.overrides == ["--trainer.max_epochs", "1"]
    text = rep.write_report(args, results, argv).read_text()
    assert "| DBSCAN | synthetic (ours) | 2 | 3.0 ± 1.4 |" in text  # 2 and 4
    assert "| OYSTER (ours) | synthetic (ours) | 2 | 31.0 ± 1.4 |" in text
    assert "| M3 | 40 | ✓ | · | · | · | synthetic (ours) | 2 | 16.0 ± 1.4 |" in text
    assert "| M3 | 40 | ✓ | · | · | · | *PandaSet (paper)* | — | 26.6 |" in text
    assert "**2 seeds.**" in text and "ddof = 1" in text
    assert "Schedule: epochs per round 1" in text and "**a reduced schedule**" in text
    assert "## The paper's claims on our numbers" in text
    assert "| M6 ≥ M5 within 1 std | " in text and "| OYSTER ≥ 2 × DBSCAN + init-train | " in text
    # ... and again on the secondary metrics, each its own table
    for key in ("ap@iou0.3", "ap@dtc1"):
        part = text.split(f"The same claims on {key} (all ranges):")[1].split("\n\n")[1]
        assert part.startswith(f"| claim ({key}, all ranges) |") and "| DBSCAN < PP score |" in part
    # Compute per run names each seed's run directory.
    assert "`seed_0/oyster` 1.0 min" in text
    table3 = text.split("## Table 3")[1].split("##")[0]
    lines = [ln for ln in table3.splitlines() if ln.startswith("|")]
    assert len(lines) == 2 + 12 and len({ln.count("|") for ln in lines}) == 1  # columns line up


def test_reproduce_single_seed_page_still_works(tmp_path):
    from oyster.selftrain.experiments import write_comparison

    rep = load_benchmark("reproduce")
    out, doc = tmp_path / "runs", tmp_path / "results.md"
    runs, rows = plan("baselines", None, base_rounds=3)
    _fabricate(out / "baselines", "baselines", BASE_VALUES)
    results = {"baselines": {"rows": write_comparison(out / "baselines", "baselines", rows, runs),
                             "wall_s": 60.0}}
    argv = ["--config", SMOKE, "--out", str(out), "--doc", str(doc), "--suites", "baselines"]
    text = rep.write_report(rep.parse_args(argv), results, argv).read_text()
    assert "| DBSCAN | synthetic (ours) | 2.0 |" in text and " ± " not in text.split("## The")[0]
    assert "Schedule: epochs per round 2" in text and "the config's own schedule" in text
    assert "one seed (the config's `seed_everything`)" in text
    assert "| OYSTER ≥ 2 × DBSCAN + init-train | " in text and "one seed: no std" in text


def test_reproduce_without_doc_writes_into_its_out_folder(tmp_path):
    # A diagnostic run (no --doc) must not overwrite the curated docs/results.md.
    from oyster.selftrain.experiments import write_comparison

    rep = load_benchmark("reproduce")
    out = tmp_path / "runs"
    runs, rows = plan("baselines", None, base_rounds=3)
    _fabricate(out / "baselines", "baselines", BASE_VALUES)
    results = {"baselines": {"rows": write_comparison(out / "baselines", "baselines", rows, runs),
                             "wall_s": 60.0}}
    argv = ["--config", SMOKE, "--out", str(out), "--suites", "baselines"]
    page = rep.write_report(rep.parse_args(argv), results, argv)
    assert page == out / "results.md" and page.is_file()
    assert (out / "results" / "baselines_recall_vs_round.png").is_file()
    assert "| DBSCAN | synthetic (ours) | 2.0 |" in page.read_text()


def test_run_suite_offers_the_runs_of_earlier_folders_as_seed_label_donors(tmp_path, fake_loop):
    from oyster.config import load_config
    from oyster.selftrain.experiments import run_suite

    cfg = load_config(SMOKE)
    run_suite("baselines", cfg, tmp_path / "a", only=["DBSCAN"], seeds=[0, 1])
    fake_loop.donors.clear()
    run_suite("baselines", cfg, tmp_path / "b", only=["DBSCAN"], seeds=[0],
              seed_labels_from=[tmp_path / "a", tmp_path / "nowhere"])
    # every run directory of the earlier folder (either layout), before this call's own runs
    assert fake_loop.donors == [("seed_0/dbscan_st", ["seed_0/dbscan_st", "seed_1/dbscan_st"])]


def test_reproduce_page_links_resolve_wherever_the_page_is_written(tmp_path):
    import re

    rep = load_benchmark("reproduce")
    for doc in (REPO / "docs" / "results.md", tmp_path / "a" / "b" / "results.md"):
        link = rep.docs_link(doc, "selftrain.md#several-seeds")
        target = re.fullmatch(r"\[selftrain\.md\]\((.+)#several-seeds\)", link).group(1)
        assert (doc.parent / target).resolve() == REPO / "docs" / "selftrain.md"
    assert rep.docs_link(REPO / "docs" / "results.md", "metrics.md") == "[metrics.md](metrics.md)"


def test_reproduce_wall_time_adds_every_invocation_and_an_older_total(tmp_path):
    rep = load_benchmark("reproduce")
    assert rep.record_wall_time(tmp_path / "s", 10.0) == 10.0
    assert rep.record_wall_time(tmp_path / "s", 2.5) == 12.5
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "wall_time.json").write_text(json.dumps({"wall_s": 100.0}))
    assert rep.record_wall_time(tmp_path / "t", 1.0) == 101.0


def test_reproduce_passes_force_new_round_to_the_suites(tmp_path, monkeypatch):
    from oyster.selftrain import experiments

    rep = load_benchmark("reproduce")
    seen = []
    monkeypatch.setattr(experiments, "run_suite",
                        lambda *a, **kw: seen.append(kw["force_new_round"]) or [])
    for argv in ([], ["--force_new_round"]):
        args = rep.parse_args(["--config", SMOKE, "--out", str(tmp_path), "--suites", "ablation",
                               *argv])
        rep.run_suites(args, {})
    assert seen == [False, True]
