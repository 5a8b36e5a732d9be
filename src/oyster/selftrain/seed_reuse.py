"""Seed labels copied between runs: what they depend on, and which earlier run can give them.

A run's seed step labels its train and val logs with the seed labeler. The result depends on the
data and on the labeler with its parameters only (every seed labeler is deterministic in its own
parameters; the run seed never reaches the seed step), so runs that agree on those can share it:
``oyster experiments`` runs a suite once per seed, and the ablation's runs all use one labeler.
:func:`seed_inputs` says what must agree; :func:`seed_label_donor` finds an earlier run that can
give a run its seed labels. The copy is then byte for byte what labelling again would write.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from oyster.errors import DataError
from oyster.selftrain.config import get_path
from oyster.selftrain.state import RunDir
from oyster.selftrain.steps import StepName


def seed_inputs(config: Mapping[str, Any]) -> dict[str, Any]:
    """What a run's seed labels depend on, from its full config (``state.json``'s ``config``):
    the data source (less its frame cache folder, which changes no frame), the splits, the
    labeler and its parameters."""
    data = dict(get_path(config, "data.init_args") or {})
    source = copy.deepcopy(data.get("source"))
    if isinstance(source, dict) and isinstance(source.get("options"), dict):
        source["options"].pop("cache_dir", None)
    section = dict(config.get("selftrain") or {})
    return {"source": source, "splits": data.get("splits"),
            "train_split": data.get("train_split"), "val_split": data.get("val_split"),
            "labeler": section.get("labeler"), "labeler_params": section.get("labeler_params")}


def seed_label_donor(candidates: Sequence[Path], run_root: Path, config: Mapping[str, Any],
                     outputs: Sequence[Path]) -> Path | None:
    """The first of the run directories ``candidates`` that can give the run at ``run_root``
    (full config ``config``) its seed labels: its ``round_0/seed`` is complete, it has the stores
    ``outputs`` (paths under ``run_root``) at the same place, and its :func:`seed_inputs` equal
    the run's. None when none can (unreadable or foreign directories are skipped)."""
    mine = seed_inputs(config)
    for other in candidates:
        other = Path(other)
        if other.resolve() == Path(run_root).resolve():
            continue
        donor = RunDir(other)
        try:
            if not donor.exists or not donor.done(str(StepName(0, "seed"))):
                continue
            theirs = donor.load().get("config") or {}
        except (OSError, ValueError, DataError):
            continue
        if seed_inputs(theirs) == mine and all(
                (other / Path(p).relative_to(run_root)).is_dir() for p in outputs):
            return other
    return None


__all__ = ["seed_inputs", "seed_label_donor"]
