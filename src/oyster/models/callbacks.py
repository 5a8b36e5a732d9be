"""Lightning callbacks of oyster's training runs (the prediction writer is
:mod:`oyster.models.prediction_writer`).

:class:`EpochCheckpoint` keeps one resumable checkpoint of a fit, rewritten atomically after every
epoch: ``oyster selftrain`` resumes a killed fit from it at the start of the next epoch.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lightning.pytorch.callbacks import Callback


class EpochCheckpoint(Callback):
    """Save the whole training state at the end of every training epoch, atomically, to one path.

    ``trainer.fit(ckpt_path=path)`` then resumes a killed fit at the start of the next epoch.
    """

    def __init__(self, path: Path, on_saved: Callable[[int], None] | None = None) -> None:
        super().__init__()
        self.path = Path(path)
        self.on_saved = on_saved

    def on_train_epoch_end(self, trainer: Any, pl_module: Any) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        trainer.save_checkpoint(tmp)  # under DDP: rank 0 writes, every rank waits for it
        if not trainer.is_global_zero:
            return
        os.replace(tmp, self.path)
        if self.on_saved is not None:
            self.on_saved(int(trainer.current_epoch))


__all__ = ["EpochCheckpoint"]
