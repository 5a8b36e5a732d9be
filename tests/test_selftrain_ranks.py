"""The multi-process pieces of self-training that need no second process: rank detection, the
follower's waiting, the fit-style command-line overrides."""

from __future__ import annotations

import os
import threading
import time

import pytest

from oyster.selftrain.config import split_overrides
from oyster.selftrain.ranks import (
    RankWaitError,
    StepFollower,
    clear_failure,
    obviously_single,
    write_failure,
)
from oyster.selftrain.state import RunDir


def test_obviously_single_only_for_one_device_one_node_and_no_launcher():
    assert obviously_single({"devices": 1}, {})
    assert obviously_single({"devices": "1", "num_nodes": 1}, {})
    assert not obviously_single({}, {})  # devices default "auto": maybe every GPU
    assert not obviously_single({"devices": 2}, {})
    assert not obviously_single({"devices": 1, "num_nodes": 2}, {})
    assert not obviously_single({"devices": 1}, {"LOCAL_RANK": "1"})
    assert not obviously_single({"devices": 1}, {"RANK": "0", "WORLD_SIZE": "4"})


def _run(tmp_path) -> RunDir:
    rd = RunDir(tmp_path / "run")
    rd.initialise({"a": 1}, "a: 1\n")
    return rd


def test_follower_returns_once_rank_zero_records_the_step(tmp_path):
    rd = _run(tmp_path)
    follower = StepFollower(RunDir(rd.root), poll_s=0.01, timeout_s=10)
    follower.wait_started()
    assert not follower.done("round_0/seed")

    def lead() -> None:
        time.sleep(0.1)
        rd.mark_done("round_0/seed", seconds=1.0)

    t = threading.Thread(target=lead)
    t.start()
    follower.wait_done("round_0/seed")  # sees the change written by the other RunDir
    t.join()
    assert follower.done("round_0/seed")


def test_follower_stops_when_rank_zero_reports_a_failure(tmp_path):
    rd = _run(tmp_path)
    follower = StepFollower(RunDir(rd.root), poll_s=0.01, timeout_s=10)
    write_failure(rd.root, "round_0/refine", ValueError("bad box"))
    with pytest.raises(RankWaitError, match=r"rank 0 failed in round_0/refine \(ValueError: bad"):
        follower.wait_done("round_0/refine")
    clear_failure(rd.root)
    assert not (rd.root / "failed.json").exists()


def test_follower_ignores_a_failure_record_of_an_earlier_attempt(tmp_path):
    rd = _run(tmp_path)
    write_failure(rd.root, "round_0/fit", RuntimeError("old"))
    old = time.time() - 3600
    os.utime(rd.root / "failed.json", (old, old))
    follower = StepFollower(RunDir(rd.root), poll_s=0.01, timeout_s=0.2)
    with pytest.raises(RankWaitError, match="waited"):  # the timeout, not the stale failure
        follower.wait_done("round_0/fit")


def test_follower_waits_for_the_state_file(tmp_path):
    follower = StepFollower(RunDir(tmp_path / "nothing"), poll_s=0.01, timeout_s=0.1)
    with pytest.raises(RankWaitError, match="state.json"):
        follower.wait_started()
    assert follower.done("round_0/seed") is False


def test_config_overrides_are_split_from_the_commands_own_options():
    own, over = split_overrides(["--run_dir", "r", "--trainer.strategy", "ddp",
                                 "--trainer.devices=2", "--selftrain.q", "4", "--roundz", "3",
                                 "--data.init_args.batch_size", "4", "--seed_everything", "7"])
    assert own == ["--run_dir", "r", "--roundz", "3"]
    assert over == ["--trainer.strategy", "ddp", "--trainer.devices=2", "--selftrain.q", "4",
                    "--data.init_args.batch_size", "4", "--seed_everything", "7"]
