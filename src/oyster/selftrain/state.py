"""The run directory of a self-training run and its ``state.json`` (which steps are complete).

Layout (``docs/selftrain.md``)::

    runs/NAME/
      config.yaml            the full resolved config (fit config + ``selftrain:`` section)
      state.json             completed steps, config fingerprint (written atomically)
      round_k/labels/        LabelStore: the labels round k starts from (k = 0: seed labels)
      round_k/targets/       LabelStore: the training targets after tracking / filtering / refining
      round_k/checkpoints/   last.ckpt: the detector of round k
      round_k/val_detections/ LabelStore: round k's detections on the validation split
      round_k/metrics.json   detector metrics (val split) and label metrics vs ground truth
      round_k/bev/           a few BEV pictures
      report.md, report.csv, recall_vs_round.png

Every step builds its output under ``round_k/.tmp/`` and renames it into place when complete, and
only then is the step recorded in ``state.json``; a killed run therefore never sees a half-written
step: on restart, anything not recorded as complete is deleted and redone.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from oyster.atomic import atomic_write_text, make_temp_dir
from oyster.errors import ConfigError, DataError

STATE_VERSION = 1


# -- atomic file helpers ----------------------------------------------------------------------
def atomic_write_json(path: str | os.PathLike[str], value: Any) -> Path:
    return atomic_write_text(path, json.dumps(value, indent=2, sort_keys=True, allow_nan=True)
                             + "\n")


def remove(path: Path) -> None:
    """Delete a file or folder if it exists."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


# -- config fingerprint -----------------------------------------------------------------------
def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def fingerprint(config: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of ``config`` (key order does not matter)."""
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()


def flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` → ``{"a.b": 1}``; lists stay values."""
    if isinstance(value, Mapping) and value:
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: value}


def changed_keys(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """Dotted keys whose value differs between two configs (added and removed keys included)."""
    a, b = flatten(old), flatten(new)
    return sorted(k for k in set(a) | set(b)
                  if k not in a or k not in b or canonical_json(a[k]) != canonical_json(b[k]))


# Config keys that cannot change a run's numbers: how frames are loaded and cached, how progress
# is shown. A resume that changes only these is accepted without --force-new-round (moving a run
# to a machine with another core count should not need it). Data augmentation is seeded per
# (seed, epoch, log, frame), so the number of loader workers does not change a batch (nor their
# niceness, which only changes when they run), and the frame cache stores the simulated arrays
# unchanged.
NEUTRAL_KEYS = (
    "data.init_args.num_workers",
    "data.init_args.worker_niceness",
    "data.init_args.source.options.cache_dir",
    "trainer.enable_progress_bar",
    "trainer.enable_model_summary",
    "trainer.log_every_n_steps",
)


# -- the run directory ------------------------------------------------------------------------
class RunDir:
    """Paths, the step bookkeeping and the atomic step outputs of one run directory."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.state_path = self.root / "state.json"
        self._state: dict[str, Any] | None = None

    def __repr__(self) -> str:
        return f"RunDir({str(self.root)!r})"

    # paths
    def round_dir(self, k: int) -> Path:
        return self.root / f"round_{k}"

    def labels(self, k: int) -> Path:
        return self.round_dir(k) / "labels"

    def targets(self, k: int) -> Path:
        return self.round_dir(k) / "targets"

    def checkpoint(self, k: int) -> Path:
        return self.round_dir(k) / "checkpoints" / "last.ckpt"

    def partial_checkpoint(self, k: int) -> Path:
        """Where an unfinished fit keeps its last epoch (resumed from, deleted when done)."""
        return self.round_dir(k) / ".partial" / "last_epoch.ckpt"

    def metrics(self, k: int) -> Path:
        return self.round_dir(k) / "metrics.json"

    def tmp_root(self, k: int) -> Path:
        return self.round_dir(k) / ".tmp"

    # state
    @property
    def exists(self) -> bool:
        return self.state_path.is_file()

    def load(self) -> dict[str, Any]:
        if self._state is None:
            try:
                self._state = json.loads(self.state_path.read_text(encoding="utf-8"))
            except FileNotFoundError:
                self._state = None
            except (OSError, json.JSONDecodeError) as exc:
                raise DataError(f"{self.state_path}: unreadable run state ({exc}); it is written "
                                "atomically, so this file was changed by hand") from exc
        if self._state is None:
            raise DataError(f"{self.state_path}: no run state")
        if self._state.get("version") != STATE_VERSION:
            raise DataError(f"{self.state_path}: state version {self._state.get('version')}, "
                            f"expected {STATE_VERSION}")
        return self._state

    def initialise(self, config: Mapping[str, Any], config_yaml: str) -> None:
        """Start a new run: write ``config.yaml`` and an empty ``state.json``."""
        self.root.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.root / "config.yaml", config_yaml)
        self._state = {
            "version": STATE_VERSION,
            "config_sha256": fingerprint(config),
            "config": dict(config),
            "completed": [],
            "history": [],
        }
        self.save()

    def save(self) -> None:
        assert self._state is not None
        atomic_write_json(self.state_path, self._state)

    def check_config(self, config: Mapping[str, Any], config_yaml: str, force: bool,
                     first_incomplete: str | None) -> list[str]:
        """Compare ``config`` with the run's; refuse a change unless ``force``.

        With ``force`` the new config is recorded (``history`` keeps the old fingerprint and the
        changed keys) and applies from the first incomplete step on. Returns the changed keys.
        A change of :data:`NEUTRAL_KEYS` only, or a key added since with the value False or None
        (a new switch left off, an option left unset), is recorded the same way without ``force``
        and returns ``[]``.
        """
        state = self.load()
        if fingerprint(config) == state.get("config_sha256"):
            return []
        changed = changed_keys(state.get("config", {}), config)
        old, new = flatten(state.get("config", {})), flatten(config)
        # A key added since the run started and left off or unset (False, None) keeps the old
        # behaviour (a new switch; or a None the config dump used to leave out).
        material = [k for k in changed if k not in NEUTRAL_KEYS
                    and not (k not in old and new.get(k) in (False, None))]
        if material and not force:
            shown = ", ".join(material[:20]) + (" …" if len(material) > 20 else "")
            raise ConfigError(
                f"run directory {str(self.root)!r} was started with another config; changed "
                f"key(s): {shown}. Use the original config to resume, another --run_dir for a new "
                "run, or --force-new-round to continue this run with the new config from its "
                "first incomplete step"
                + (f" ({first_incomplete})" if first_incomplete else "")
            )
        entry = {"config_sha256": state["config_sha256"], "changed": material or changed,
                 "from_step": first_incomplete, "completed_before": list(state["completed"])}
        if not material:
            entry["neutral"] = True  # loading / display settings only
        state["history"].append(entry)
        state["config_sha256"] = fingerprint(config)
        state["config"] = dict(config)
        atomic_write_text(self.root / "config.yaml", config_yaml)
        self.save()
        return material

    def done(self, step: str) -> bool:
        return step in self.load()["completed"]

    def mark_done(self, step: str, seconds: float | None = None,
                  processes: int | None = None) -> None:
        """Record ``step`` as complete (and how long its last, completing attempt took, and in
        how many processes it ran when that was more than one)."""
        state = self.load()
        if step not in state["completed"]:
            state["completed"].append(step)
            if seconds is not None:
                state.setdefault("seconds", {})[step] = round(float(seconds), 2)
            if processes is not None and processes > 1:
                state.setdefault("processes", {})[step] = int(processes)
            self.save()

    def unmark(self, step: str) -> None:
        """Forget that ``step`` is complete (its output has gone: it is redone)."""
        state = self.load()
        if step in state["completed"]:
            state["completed"].remove(step)
            state.get("seconds", {}).pop(step, None)
            state.get("processes", {}).pop(step, None)
            self.save()

    def completed(self, fresh: bool = False) -> list[str]:
        """The completed steps; ``fresh`` re-reads ``state.json`` (another process writes it)."""
        if fresh:
            self._state = None
            if not self.state_path.is_file():
                return []
        return list(self.load()["completed"])

    # step outputs
    @contextlib.contextmanager
    def staged(self, k: int, final: Path) -> Iterator[Path]:
        """A temporary folder that becomes ``final`` (a folder) when the block ends without error.

        ``final`` is replaced if it exists (it can only exist unrecorded after a crash between
        the rename and ``state.json``).
        """
        tmp_root = self.tmp_root(k)
        tmp_root.mkdir(parents=True, exist_ok=True)
        tmp = make_temp_dir(tmp_root, prefix=f"{final.name}.")  # umask's mode, not 0700
        try:
            yield tmp
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.commit(tmp, final)

    def shared_stage(self, k: int, final: Path) -> Path:
        """The staging folder of ``final`` for a step that several processes write together
        (each rank its own files): one fixed path, so that every rank finds it. Rank 0 moves it
        into place with :meth:`commit` once every rank has written."""
        tmp = self.tmp_root(k) / f"{final.name}.shared"
        tmp.mkdir(parents=True, exist_ok=True)
        return tmp

    @staticmethod
    def commit(tmp: Path, final: Path) -> None:
        """Move a finished staging folder to ``final`` (replacing a leftover ``final``)."""
        final.parent.mkdir(parents=True, exist_ok=True)
        remove(final)
        os.replace(tmp, final)

    def clean_unfinished(self, k: int) -> None:
        """Remove a round's leftovers of interrupted steps (temporary folders)."""
        remove(self.tmp_root(k))

    def round_indices(self) -> list[int]:
        """The ``k`` of every ``round_k`` folder present."""
        out = []
        for p in self.root.glob("round_*"):
            suffix = p.name.removeprefix("round_")
            if p.is_dir() and suffix.isdigit():
                out.append(int(suffix))
        return sorted(out)
