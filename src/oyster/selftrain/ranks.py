"""Self-training with several processes (Lightning DDP): who does what, and how the others wait.

``oyster selftrain --trainer.strategy ddp --trainer.devices N`` runs the whole driver in every
process: Lightning's launcher re-runs the command for ranks 1..N-1 when rank 0 starts its first
fit, and ``torchrun`` / SLURM start every rank at once. The steps then split in two kinds:

* **collective** steps (``fit``, ``predict`` and the detector half of ``eval``) run a Trainer
  stage in every process: the distributed sampler gives each rank its share of the frames, and
  each rank writes the label files of its own logs (no gather on rank 0);
* **rank-0** steps (seed labels, tracking and refinement, metrics, pictures, the report) and all
  the bookkeeping (``state.json``, renaming staged outputs into place, cleaning up) run on rank 0
  alone.

After every step a rank > 0 waits until rank 0 has recorded the step as complete in
``state.json`` (:class:`StepFollower`), so it never reads an output before it is in place. The
waiting is on the run directory, not on a collective call: rank-0 steps can take longer than a
process group's timeout (30 min), and no process group exists before the first fit. The run
directory must therefore be on a file system every rank sees (as it must already be for the
checkpoints).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from oyster.atomic import atomic_write_text
from oyster.errors import OysterError

# Upper bound on how long a rank > 0 waits for one rank-0 step, seconds (unset: no bound). Rank 0
# failing with an exception, or the parent process (Lightning's launcher) dying, end the wait
# early in any case; the bound is for a rank 0 killed outright under a scheduler that leaves the
# other ranks running.
WAIT_TIMEOUT_ENV = "OYSTER_SELFTRAIN_WAIT_S"
FAILED_FILE = "failed.json"


class RankWaitError(OysterError):
    """A rank > 0 stopped waiting for rank 0 (rank 0 failed, its launcher died, or timeout)."""


@dataclass(frozen=True)
class ProcessRank:
    """This process's place in a multi-process run: global ``rank`` of ``world_size``."""

    rank: int = 0
    world_size: int = 1

    @property
    def is_zero(self) -> bool:
        return self.rank == 0


def _is_one(value: Any) -> bool:
    return value is None or str(value).strip() in ("1", "[0]")


def obviously_single(trainer_config: Mapping[str, Any], environ: Mapping[str, str]) -> bool:
    """True when the trainer section and the environment leave no room for a second process:
    one device, one node, and no launcher variables (``LOCAL_RANK``, ``RANK``, ``WORLD_SIZE``)."""
    if any(k in environ for k in ("LOCAL_RANK", "RANK", "WORLD_SIZE")):
        return False
    devices = trainer_config.get("devices", "auto")
    return _is_one(devices) and _is_one(trainer_config.get("num_nodes", 1))


def trainer_rank(trainer: Any) -> ProcessRank:
    """The rank Lightning gives this process (known once the Trainer exists, before any launch)."""
    return ProcessRank(int(trainer.global_rank), int(trainer.world_size))


def write_failure(root: Path, step: str, error: BaseException) -> None:
    """Rank 0: record that ``step`` failed, so that waiting ranks stop instead of hanging."""
    atomic_write_text(root / FAILED_FILE, json.dumps(
        {"step": step, "error": f"{type(error).__name__}: {error}", "time": time.time()}) + "\n")


def clear_failure(root: Path) -> None:
    (root / FAILED_FILE).unlink(missing_ok=True)


class StepFollower:
    """How a rank > 0 follows rank 0: polls ``state.json`` until a step is recorded complete.

    Args:
        run_dir: the run's :class:`~oyster.selftrain.state.RunDir`.
        poll_s: seconds between reads of ``state.json``.
        timeout_s: the longest wait for one step (None: ``$OYSTER_SELFTRAIN_WAIT_S`` or no
            bound).
    """

    def __init__(self, run_dir: Any, poll_s: float = 0.5, timeout_s: float | None = None) -> None:
        self.run_dir = run_dir
        self.poll_s = float(poll_s)
        env = os.environ.get(WAIT_TIMEOUT_ENV)
        self.timeout_s = timeout_s if timeout_s is not None else (float(env) if env else None)
        self.parent = os.getppid()
        # A failure record older than this process belongs to an earlier attempt.
        self.started = time.time()

    def _check(self, step: str, waited: float) -> None:
        failed = self.run_dir.root / FAILED_FILE
        try:
            if failed.stat().st_mtime >= self.started:
                info = json.loads(failed.read_text(encoding="utf-8"))
                raise RankWaitError(f"rank 0 failed in {info.get('step')} ({info.get('error')}); "
                                    f"this rank stops waiting for {step}")
        except (FileNotFoundError, json.JSONDecodeError):
            pass
        if os.getppid() != self.parent:
            raise RankWaitError(f"the launching process (pid {self.parent}) exited while this "
                                f"rank waited for {step}")
        if self.timeout_s is not None and waited > self.timeout_s:
            raise RankWaitError(f"waited {waited:.0f} s for rank 0 to complete {step} "
                                f"(${WAIT_TIMEOUT_ENV}={self.timeout_s:g})")

    def wait_started(self) -> None:
        """Wait for the run's ``state.json`` (rank 0 creates it before any step)."""
        start = time.monotonic()
        while not self.run_dir.state_path.is_file():
            self._check("the run's state.json", time.monotonic() - start)
            time.sleep(self.poll_s)

    def done(self, step: str) -> bool:
        return step in self.run_dir.completed(fresh=True)

    def wait_done(self, step: str) -> None:
        """Block until rank 0 records ``step`` as complete."""
        start = time.monotonic()
        while not self.done(step):
            self._check(step, time.monotonic() - start)
            time.sleep(self.poll_s)
