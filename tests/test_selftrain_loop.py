"""End to end: ``oyster selftrain`` on configs/smoke.yaml through the CLI, SIGKILL and resume.

The smoke detector barely trains in two epochs (its scores stay near the 0.01 prior), so these
runs keep every detection as the next round's labels (``score_threshold=0``): later rounds then
train, track and refine real (if poor) boxes instead of empty label sets.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from oyster.cli import main

REPO = Path(__file__).resolve().parents[1]
SMOKE = str(REPO / "configs" / "smoke.yaml")


def _args(run_dir: Path, rounds: int, *extra: str) -> list[str]:
    return ["selftrain", "--config", SMOKE, "--rounds", str(rounds), "--run_dir", str(run_dir),
            "--selftrain.score_threshold", "0.0", "--selftrain.bev_pictures", "1", *extra]


def _subprocess(args: list[str], **env: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "oyster.cli", *args], cwd=REPO,
                            env={**os.environ, **env}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _tables(run_dir: Path) -> str:
    # The report without its title line (which names the run directory).
    return (run_dir / "report.md").read_text().split("\n", 1)[1]


def _metrics(run_dir: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(run_dir.glob("round_*/metrics.json"))]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """An uninterrupted 1-round run (round 0 + one self-training round)."""
    run_dir = tmp_path_factory.mktemp("selftrain") / "reference"
    assert main(_args(run_dir, 1)) == 0
    return run_dir


def test_run_directory_layout(reference):
    state = json.loads((reference / "state.json").read_text())
    assert state["completed"] == [
        "round_0/seed",
        *[f"round_{k}/{s}" for k in (0, 1) for s in ("refine", "fit", "predict", "eval")],
        "round_2/eval",
    ]
    assert state["config"]["selftrain"]["rounds"] == 1
    assert (reference / "config.yaml").is_file()
    for k in (0, 1):
        rd = reference / f"round_{k}"
        assert (rd / "labels" / "synth-000.parquet").is_file()
        assert (rd / "targets" / "synth-000.parquet").is_file()
        assert (rd / "checkpoints" / "last.ckpt").is_file()
        assert (rd / "val_detections" / "synth-001.parquet").is_file()
        assert list((rd / "bev").glob("*.png"))
        assert not (rd / ".tmp").exists() and not (rd / ".partial").exists()
        m = json.loads((rd / "metrics.json").read_text())
        assert {"detector_val", "labels_train", "targets_train"} <= set(m)
        assert 0.0 <= m["detector_val"]["recall@dtc1.5"] <= 1.0
    assert "seed_val" in json.loads((reference / "round_0" / "metrics.json").read_text())
    assert (reference / "round_2" / "labels" / "synth-000.parquet").is_file()
    report = (reference / "report.md").read_text()
    for row in ("| seed labels (dbscan) |", "| round 0 (initial training) |",
                "| round 1 (self-training) |", "| round 2 labels"):
        assert row in report
    assert (reference / "report.csv").is_file() and (reference / "recall_vs_round.png").is_file()


def test_round_1_trains_on_tracked_labels(reference):
    from oyster.labelstore import LabelStore

    targets = LabelStore(reference / "round_1" / "targets").read("synth-000")
    assert sum(len(b) for b in targets) > 0
    assert all({"track_id", "consistency", "ignore"} <= set(b.columns) for b in targets if len(b))


def test_sigkill_mid_fit_then_resume_gives_the_same_numbers(reference, tmp_path):
    run_dir = tmp_path / "killed"
    proc = _subprocess(_args(run_dir, 1), OYSTER_SELFTRAIN_KILL_AT="round_1/fit/epoch_0")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL, err[-2000:]
    state = json.loads((run_dir / "state.json").read_text())
    assert "round_1/refine" in state["completed"] and "round_1/fit" not in state["completed"]
    assert (run_dir / "round_1" / ".partial" / "last_epoch.ckpt").is_file()
    assert not (run_dir / "round_1" / "checkpoints").exists()
    # The same command again resumes at round_1/fit (from the epoch checkpoint).
    assert main(_args(run_dir, 1)) == 0
    assert _metrics(run_dir) == _metrics(reference)
    assert _tables(run_dir) == _tables(reference)


def test_changed_config_is_refused_unless_forced(reference, capsys):
    assert main(_args(reference, 1, "--selftrain.q", "4")) == 1
    err = capsys.readouterr().err
    assert "changed key(s): selftrain.q" in err and "--force-new-round" in err
    assert main(_args(reference, 1, "--selftrain.q", "4", "--force-new-round")) == 0
    state = json.loads((reference / "state.json").read_text())
    assert state["config"]["selftrain"]["q"] == 4.0
    assert state["history"][-1]["changed"] == ["selftrain.q"]
    # Put the reference back for the other tests (nothing reruns: every step is complete).
    assert main(_args(reference, 1, "--force-new-round")) == 0


def test_a_foreign_non_empty_directory_is_not_overwritten(tmp_path, capsys):
    (tmp_path / "other.txt").write_text("mine")
    assert main(_args(tmp_path, 0)) == 1
    assert "not a self-training run" in capsys.readouterr().err
    assert (tmp_path / "other.txt").read_text() == "mine"


@pytest.mark.slow
def test_smoke_two_rounds_random_sigkill_resume(tmp_path):
    """The issue's command, ``--rounds 2``, killed at an arbitrary moment inside round 1."""
    ref = tmp_path / "ref"
    t0 = time.monotonic()
    assert main(_args(ref, 2)) == 0
    assert time.monotonic() - t0 < 180
    run_dir = tmp_path / "killed"
    proc = _subprocess(_args(run_dir, 2))
    state_path = run_dir / "state.json"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if state_path.is_file() and "round_1/refine" in state_path.read_text():
            break
        time.sleep(0.05)
    time.sleep(1.0)  # somewhere inside round 1's fit or predict
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    completed = json.loads(state_path.read_text())["completed"]
    assert "round_1/refine" in completed and "round_3/eval" not in completed
    assert main(_args(run_dir, 2)) == 0
    assert _metrics(run_dir) == _metrics(ref)
    assert _tables(run_dir) == _tables(ref)


def test_experiments_command_writes_the_comparison_table(tmp_path):
    out = tmp_path / "baselines"
    assert main(["experiments", "--suite", "baselines", "--config", SMOKE, "--out", str(out),
                 "--only", "[DBSCAN, DBSCAN + init-train]", "--selftrain.bev_pictures", "0"]) == 0
    md = (out / "comparison.md").read_text()
    assert "| DBSCAN | " in md and "| DBSCAN + init-train | " in md
    rows = (out / "comparison.csv").read_text().splitlines()
    assert rows[0].startswith("name,run,round,") and len(rows) == 3
    assert rows[1].startswith("DBSCAN,dbscan_st,-1,") and rows[2].startswith(
        "DBSCAN + init-train,dbscan_st,0,")
    assert (out / "recall_vs_round.png").is_file()
    # Only the rows asked for were trained: the run stops after round 0.
    state = json.loads((out / "dbscan_st" / "state.json").read_text())
    assert state["config"]["selftrain"]["rounds"] == 0
    assert state["config"]["selftrain"]["tracking"] is False


def test_seed_labels_are_copied_from_a_run_with_the_same_labeler_and_data(reference, tmp_path,
                                                                             capsys):
    from oyster.config import load_config
    from oyster.selftrain.loop import SelfTrainingLoop
    from oyster.selftrain.seed_reuse import seed_inputs

    cfg = load_config(SMOKE)
    cfg["seed_everything"] = 7  # another run seed: the seed labels do not depend on it
    loop = SelfTrainingLoop(cfg, tmp_path / "b", settings={"rounds": 0},
                            seed_labels_from=[tmp_path / "nothing", reference])
    outputs = [loop.run_dir.labels(0), loop.run_dir.round_dir(0) / "seed_val"]
    assert loop.seed_label_donor(outputs) == reference
    loop.seed_step()
    assert "the seed labels of" in capsys.readouterr().out
    for out in outputs:
        theirs = reference / out.relative_to(loop.run_dir.root)
        names = sorted(p.name for p in theirs.iterdir())
        assert names and names == sorted(p.name for p in out.iterdir())
        for name in names:
            assert (out / name).read_bytes() == (theirs / name).read_bytes()
    # Another labeler parameter, or other data: no donor.
    other = SelfTrainingLoop(cfg, tmp_path / "c", seed_labels_from=[reference],
                             settings={"labeler_params": {"eps": 0.5}})
    assert other.seed_label_donor(outputs) is None
    assert seed_inputs(other.config) != seed_inputs(loop.config)
    cfg2 = load_config(SMOKE)
    cfg2["data"]["init_args"]["source"]["options"]["seed"] = 1
    assert SelfTrainingLoop(cfg2, tmp_path / "d", seed_labels_from=[reference]
                            ).seed_label_donor(outputs) is None


def test_ignore_band_keeps_the_outputs_below_the_threshold_as_ignored_labels(reference, tmp_path):
    """``selftrain.ignore_from``: round 1's labels are round 0's outputs down to ``ignore_from``,
    those below ``score_threshold`` flagged ignore; the targets keep them ignored. Continued
    (``--force-new-round``) from a copy of the reference's round 0, whose predictions kept every
    output: so the same boxes must come out, only flagged."""
    import shutil

    from oyster.labelstore import LabelStore

    plain = LabelStore(reference / "round_1" / "labels").read("synth-000")
    cut = float(np.median(np.concatenate([b.score for b in plain])))
    run_dir = tmp_path / "band"
    shutil.copytree(reference / "round_0", run_dir / "round_0")
    shutil.copy2(reference / "config.yaml", run_dir / "config.yaml")
    state = json.loads((reference / "state.json").read_text())
    keep = ("round_0/seed", "round_0/refine", "round_0/fit", "round_0/eval")
    state["completed"] = [c for c in state["completed"] if c in keep]
    state["seconds"] = {k: v for k, v in state["seconds"].items() if k in keep}
    (run_dir / "state.json").write_text(json.dumps(state))
    assert main(_args(run_dir, 1, "--selftrain.score_threshold", str(cut),
                      "--selftrain.ignore_from", "0.0", "--force-new-round")) == 0
    labels = LabelStore(run_dir / "round_1" / "labels").read("synth-000")
    for p, b in zip(plain, labels, strict=True):
        np.testing.assert_array_equal(b.bev, p.bev)
        np.testing.assert_array_equal(b.ignore, p.score < cut)
    n_band = sum(int(b.ignore.sum()) for b in labels)
    assert 0 < n_band < sum(len(b) for b in labels)
    targets = LabelStore(run_dir / "round_1" / "targets").read("synth-000")
    band = [b[b.ignore] for b in labels]
    for t, b in zip(targets, band, strict=True):  # set aside, then appended unchanged
        tail = t[np.arange(len(t) - len(b), len(t))]
        np.testing.assert_array_equal(tail.bev, b.bev)
        assert tail.ignore.all() and (tail.track_id == -1).all()
    # the round-1 labels' metrics leave the ignored boxes out, as for the short filter's
    assert json.loads((run_dir / "round_1" / "metrics.json").read_text())["labels_train"]
