"""oyster.selftrain: the self-training loop (``oyster selftrain``) and the paper's experiments.

* :class:`SelfTrainingLoop` (:mod:`~oyster.selftrain.loop`): seed labels, then track / refine /
  retrain / predict per round, in a resumable run directory (:mod:`~oyster.selftrain.state`).
* :class:`SelfTrainingCallback` (:mod:`~oyster.selftrain.callback`): the same rounds inside one
  ``trainer.fit`` of the user's own Trainer (a thin adapter over the loop's steps).
* :class:`SelfTrainSettings` and the paper's presets (:mod:`~oyster.selftrain.settings`).
* the ablation rows M1-M6 and the baselines (:mod:`~oyster.selftrain.baselines`), run by
  :func:`run_suite` (:mod:`~oyster.selftrain.experiments`, ``oyster experiments``).
* reports (:mod:`~oyster.selftrain.report`): ``report.md``, comparison tables, recall per round.

Imported lazily: ``import oyster.selftrain`` does not load Lightning.
"""

from __future__ import annotations

from typing import Any

_LAZY = {
    "SelfTrainingLoop": "oyster.selftrain.loop",
    "SelfTrainingCallback": "oyster.selftrain.callback",
    "SelfTrainSettings": "oyster.selftrain.settings",
    "PRESETS": "oyster.selftrain.settings",
    "run_suite": "oyster.selftrain.experiments",
}

__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'oyster.selftrain' has no attribute {name!r}")
