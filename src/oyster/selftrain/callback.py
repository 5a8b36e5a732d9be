"""The callback form of self-training: :class:`SelfTrainingLoop`'s rounds inside one ``fit``.

::

    loop = SelfTrainingLoop(load_config("configs/synthetic.yaml"), "runs/cb", {"rounds": 2})
    trainer = L.Trainer(max_epochs=30, callbacks=[loop.as_callback(epochs_per_round=10)])
    trainer.fit(model, datamodule=datamodule)     # an OysterDataModule

The driver (``oyster selftrain``, :meth:`SelfTrainingLoop.run`) is the core: a fresh Trainer per
stage, every step resumable, DDP-aware. This adapter runs the same steps (the loop's seed and
refine steps, :mod:`oyster.selftrain.steps`; its settings and its run-directory layout:
``round_k/labels``, ``round_k/targets``) from a user's own Trainer, for code that already owns
its training loop:

* ``setup`` (fit): the seed labels and round 0's targets (tracked and filtered), and the
  near-range training region of round 0;
* every ``epochs_per_round`` epochs, until ``rounds`` rounds are done: detect on the training
  logs with the model being trained (full range, score ≥ ``score_threshold``), track, filter and
  refine per the schedule, and swap the data module's training labels (full range from round 1
  on); Lightning reloads the training loader at the next epoch.

What it does not do, by design (use the driver for these): fresh weights or optimiser per round
(the model keeps training: ``init: finetune`` only), resuming a killed fit (no ``state.json``),
validation-split metrics per round, and more than one process.
"""

from __future__ import annotations

from typing import Any

import torch
from lightning.pytorch.callbacks import Callback

from oyster.errors import ConfigError


class SelfTrainingCallback(Callback):
    """Swap in each round's pseudo-labels every ``epochs_per_round`` training epochs.

    Args:
        loop: the :class:`~oyster.selftrain.SelfTrainingLoop` whose settings, data source and run
            directory to use.
        epochs_per_round: training epochs per round; the fit's ``max_epochs`` should be
            ``epochs_per_round * (rounds + 1)`` to train every round equally.
    """

    def __init__(self, loop: Any, epochs_per_round: int) -> None:
        super().__init__()
        if int(epochs_per_round) < 1:
            raise ConfigError(f"epochs_per_round must be >= 1, got {epochs_per_round}")
        self.loop = loop
        self.epochs_per_round = int(epochs_per_round)
        self.round = 0  # the round whose targets are being trained on

    def setup(self, trainer: Any, pl_module: Any, stage: str) -> None:
        if stage != "fit":
            return
        from oyster.data.datamodule import OysterDataModule
        from oyster.selftrain.steps import initial_region

        if trainer.world_size > 1:
            raise ConfigError("SelfTrainingCallback runs in one process; under DDP run the driver "
                              "(oyster selftrain --trainer.strategy ddp ...)")
        dm = trainer.datamodule
        if not isinstance(dm, OysterDataModule):
            raise ConfigError("SelfTrainingCallback needs trainer.fit(..., datamodule=...) with an "
                              f"OysterDataModule, got {type(dm).__name__}")
        loop, rd = self.loop, self.loop.run_dir
        rd.root.mkdir(parents=True, exist_ok=True)
        if not rd.targets(0).is_dir():
            if not rd.labels(0).is_dir():
                loop.seed_step()
            loop.refine_step(0)
        region = initial_region(loop.grid_region, loop.settings.initial_range)
        dm.set_training_labels(rd.targets(0), None if region == loop.grid_region else region)
        # Lightning rebuilds the training loader (and so reads the new targets) every N epochs.
        trainer.reload_dataloaders_every_n_epochs = self.epochs_per_round
        self.round = 0

    def on_train_epoch_end(self, trainer: Any, pl_module: Any) -> None:
        if (trainer.current_epoch + 1) % self.epochs_per_round:
            return
        loop, rd = self.loop, self.loop.run_dir
        k = self.round
        if k >= loop.settings.rounds:
            return
        with rd.staged(k + 1, rd.labels(k + 1)) as tmp:
            self._predict(trainer, pl_module, tmp, k + 1)
            loop.complete_store(tmp, loop.train_split, k + 1)
        loop.refine_step(k + 1)
        trainer.datamodule.set_training_labels(rd.targets(k + 1), None)
        self.round = k + 1

    def _predict(self, trainer: Any, pl_module: Any, out: Any, label_round: int) -> None:
        """Detect on the training logs over the full grid with the current weights → ``out``."""
        from oyster.models.prediction_writer import PredictionWriter

        dm = trainer.datamodule
        writer = PredictionWriter(output_dir=str(out),
                                  score_threshold=self.loop.settings.score_threshold,
                                  ignore_from=self.loop.settings.ignore_from,
                                  round=label_round, source="detector")
        writer.on_predict_start(trainer, pl_module)
        was_training = pl_module.training
        pl_module.eval()
        try:
            # no_grad rather than inference_mode: training goes on with these modules afterwards.
            with torch.no_grad():
                for i, batch in enumerate(dm.predict_dataloader()):
                    batch = dm.on_after_batch_transfer(batch.to(pl_module.device), 0)
                    writer.on_predict_batch_end(trainer, pl_module,
                                                pl_module.predict_step(batch, i), batch, i)
        finally:
            pl_module.train(was_training)
        writer.on_predict_end(trainer, pl_module)
