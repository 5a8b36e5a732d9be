"""``benchmarks/rescore_logs.py``: finished runs scored again on chosen logs, nothing retrained."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from _benchmarks import load_benchmark
from oyster.cli import main

REPO = Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "smoke.yaml")


@pytest.mark.slow  # one real training (~10 s)
def test_rescoring_on_the_runs_own_validation_log_gives_the_runs_own_numbers(tmp_path):
    """On the log the run validated on, the seed row and the detector row must come out as the
    run's own ``metrics.json`` has them: the same labeler, checkpoint, step seed and scoring."""
    out = tmp_path / "repro"
    assert main(["experiments", "--suite", "baselines", "--config", SMOKE,
                 "--out", str(out / "baselines"), "--only", "[DBSCAN, DBSCAN + init-train]",
                 "--selftrain.bev_pictures", "0", "--trainer.max_epochs", "1",
                 "--seeds", "0"]) == 0
    run = out / "baselines" / "seed_0" / "dbscan_st"
    own = json.loads((run / "round_0" / "metrics.json").read_text())
    rescore = load_benchmark("rescore_logs")
    work = tmp_path / "re"
    assert rescore.main(["--runs", str(out), "--logs", "synth-001", "--out", str(work),
                         "--only", "DBSCAN", "DBSCAN + init-train"]) == 0
    cached = work / "baselines" / "seed_0" / "dbscan_st"
    seed = json.loads((cached / "round_-1.json").read_text())
    det = json.loads((cached / "round_0.json").read_text())
    assert seed["logs"] == det["logs"] == ["synth-001"]
    seed, det = seed["metrics"], det["metrics"]
    for mine, theirs in ((seed, own["seed_val"]), (det, own["detector_val"])):
        shared = [k for k in mine if not k.startswith("box/")]
        assert shared and all(k in theirs for k in shared)
        assert {k: mine[k] for k in shared} == pytest.approx(
            {k: theirs[k] for k in shared}, nan_ok=True)
    assert 0.0 < det["recall@dtc1"] <= 1.0
    (shared,) = (work / "seed_labels").iterdir()  # one store per labeler and parameters
    assert shared.name.startswith("dbscan-")
    md = (work / "rescore.md").read_text()
    assert "| DBSCAN | 1 | " in md and "| DBSCAN + init-train | 1 | " in md
    # a second invocation reuses the stored metrics and writes the same page
    assert rescore.main(["--runs", str(out), "--logs", "synth-001", "--out", str(work),
                         "--only", "DBSCAN", "DBSCAN + init-train"]) == 0
    assert (work / "rescore.md").read_text() == md
    # Asked for one more log, the same folder detects that log only (synth-001's file is not
    # written again) and scores both: the cached metrics of one log are not taken for two.
    first = cached / "round_0" / "synth-001.parquet"
    stamp = first.stat().st_mtime_ns
    assert rescore.main(["--runs", str(out), "--logs", "synth-001", "synth-002",
                         "--num_logs", "3", "--out", str(work),
                         "--only", "DBSCAN", "DBSCAN + init-train"]) == 0
    assert first.stat().st_mtime_ns == stamp
    assert sorted(p.name for p in (cached / "round_0").iterdir()) == [
        "synth-001.parquet", "synth-002.parquet"]
    two = json.loads((cached / "round_0.json").read_text())
    assert two["logs"] == ["synth-001", "synth-002"] and two["metrics"] != det
    assert (work / "rescore.md").read_text() != md
