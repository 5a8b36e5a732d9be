"""``benchmarks/per_log_claims.py``: the line fit by hand and against scipy, the orderings' per-log
differences, and (slow) per-log scores that equal the pooled ones on a single log."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from _benchmarks import load_benchmark
from oyster.cli import main

REPO = Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "smoke.yaml")


def test_line_fit_by_hand():
    pl = load_benchmark("per_log_claims")
    # y = 1 + 2x exactly: zero residual, so zero standard errors
    ft = pl.fit_line([0.0, 1.0, 2.0, 3.0], [1.0, 3.0, 5.0, 7.0])
    assert (ft.slope, ft.intercept, ft.s) == pytest.approx((2.0, 1.0, 0.0))
    assert ft.at(0.5) == pytest.approx((2.0, 0.0))
    assert ft.crossing() == pytest.approx(-0.5)
    # (0, 0), (1, 0), (2, 3): x̄ = 1, Sxx = 2, slope 1.5, intercept -0.5; residuals 0.5, -1, 0.5,
    # s = sqrt(1.5 / 1); at x̄ the standard error is s / sqrt(3)
    ft = pl.fit_line([0.0, 1.0, 2.0], [0.0, 0.0, 3.0])
    assert (ft.slope, ft.intercept) == pytest.approx((1.5, -0.5))
    assert ft.at(1.0) == pytest.approx((1.0, math.sqrt(1.5) / math.sqrt(3)))
    assert ft.at(3.0)[1] == pytest.approx(math.sqrt(1.5) * math.sqrt(1 / 3 + 4 / 2))
    with pytest.raises(ValueError, match="3 or more"):
        pl.fit_line([0.0, 1.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="distinct x"):
        pl.fit_line([1.0, 1.0, 1.0], [0.0, 1.0, 2.0])


def test_line_fit_agrees_with_scipy():
    pl = load_benchmark("per_log_claims")
    rng = np.random.default_rng(3)
    x = rng.uniform(0.0, 1.0, 18)
    y = 4.0 - 9.0 * x + rng.normal(0.0, 2.0, 18)
    ft, ref = pl.fit_line(x, y), stats.linregress(x, y)
    assert (ft.slope, ft.intercept, ft.slope_se) == pytest.approx(
        (ref.slope, ref.intercept, ref.stderr))
    # at the mean of x the fitted mean's standard error is s / sqrt(n)
    assert ft.at(float(x.mean()))[1] == pytest.approx(ft.s / math.sqrt(18))
    # the intercept's standard error is the fitted mean's at x = 0
    assert ft.at(0.0)[1] == pytest.approx(ref.intercept_stderr)


def test_orderings_differences_and_fits():
    pl = load_benchmark("per_log_claims")
    pairs = pl.orderings()
    assert ("MODEST (1 traversal)", "DBSCAN + init-train") in pairs
    assert ("MODEST (1 traversal)", "PP score + init-train") in pairs
    assert len(set(pairs)) == len(pairs)
    # MODEST gains 10 points per unit moving share on DBSCAN + init-train, which stays at 10
    moving = {"a": 0.0, "b": 0.5, "c": 1.0, "d": 0.25}
    ap = {"DBSCAN + init-train": {"a": 10.0, "b": 10.0, "c": 10.0, "d": 10.0},
          "MODEST (1 traversal)": {"a": 5.0, "b": 10.0, "c": 15.0},  # no score on log d
          "PP score": {"a": 1.0}}
    diffs, fits = pl.ordering_fits(ap, moving)
    key = ("MODEST (1 traversal)", "DBSCAN + init-train")
    assert diffs[key] == {"a": 5.0, "b": 0.0, "c": -5.0}
    assert fits[key].slope == pytest.approx(-10.0)
    assert fits[key].crossing() == pytest.approx(0.5)
    # one log in common: the difference, no fit; rows that are not there: no entry
    assert diffs[("PP score", "MODEST (1 traversal)")] == {"a": 4.0}
    assert ("PP score", "MODEST (1 traversal)") not in fits
    assert ("DBSCAN", "PP score") not in diffs


def test_seed_mean_needs_every_seed():
    pl = load_benchmark("per_log_claims")
    per_seed = {0: {"ap@iou0.5": 0.1}, 2: {"ap@iou0.5": 0.3}}
    assert pl.seed_mean(per_seed, "ap@iou0.5", 2) == pytest.approx(0.2)
    assert math.isnan(pl.seed_mean(per_seed, "ap@iou0.5", 3))  # seed 1 did not score the log


@pytest.mark.slow  # one real training (~10 s)
def test_per_log_scores_of_a_single_log_equal_the_pooled_ones(tmp_path):
    out = tmp_path / "repro"
    assert main(["experiments", "--suite", "baselines", "--config", SMOKE,
                 "--out", str(out / "baselines"), "--only", "[DBSCAN, DBSCAN + init-train]",
                 "--selftrain.bev_pictures", "0", "--trainer.max_epochs", "1",
                 "--seeds", "0"]) == 0
    rescore, pl, ms = (load_benchmark(n) for n in ("rescore_logs", "per_log_claims",
                                                    "moving_share"))
    one, three = tmp_path / "one", tmp_path / "three"
    rows = ["--only", "DBSCAN", "DBSCAN + init-train"]
    assert rescore.main(["--runs", str(out), "--logs", "synth-001", "--out", str(one), *rows]) == 0
    assert rescore.main(["--runs", str(out), "--logs", "synth-001", "synth-002", "synth-003",
                         "--num_logs", "4", "--out", str(three), "--reuse", str(one),
                         *rows]) == 0
    # synth-001's detections are the earlier folder's file, linked, not detected again
    rel = Path("baselines", "seed_0", "dbscan_st", "round_0", "synth-001.parquet")
    assert (three / rel).read_bytes() == (one / rel).read_bytes()
    assert (three / rel).stat().st_ino == (one / rel).stat().st_ino
    res = tmp_path / "per_log"
    assert pl.main(["--runs", str(out), "--rescored", str(three), "--num_logs", "4",
                    "--out", str(res)]) == 0
    cached = res / "metrics" / "three" / "baselines" / "seed_0" / "dbscan_st" / "round_0.json"
    per_log = json.loads(cached.read_text())
    assert sorted(per_log) == ["synth-001", "synth-002", "synth-003"]
    pooled = json.loads(
        (one / "baselines" / "seed_0" / "dbscan_st" / "round_0.json").read_text())["metrics"]
    assert per_log["synth-001"] == pytest.approx(pooled, nan_ok=True)
    # the seed row: one store shared by the seeds, scored once
    (seed_cache,) = (res / "metrics" / "three" / "seed_labels").glob("dbscan-*.json")
    seed_pooled = json.loads(
        (one / "baselines" / "seed_0" / "dbscan_st" / "round_-1.json").read_text())["metrics"]
    assert json.loads(seed_cache.read_text())["synth-001"] == pytest.approx(seed_pooled,
                                                                             nan_ok=True)
    # the log's moving share is moving_share.py's for a split of that one log
    facts = json.loads((res / "log_facts.json").read_text())
    from oyster.commands.evaluate import _region
    from oyster.config import load_config

    cfg = load_config(SMOKE)
    cfg["data"]["init_args"]["splits"] = {"val": ["synth-001"]}
    ((n, share),) = ms.source_moving(cfg, _region(cfg), 0.5).values()
    assert (facts["synth-001"]["boxes"], facts["synth-001"]["moving"]) == (n, pytest.approx(share))
    md = (res / "per_log.md").read_text()
    assert "| synth-001 |" in md and "| synth-003 |" in md
