"""The Trainer stages of the ``oyster`` command: ``fit``, ``validate``, ``test``, ``predict``.

``oyster fit --config configs/synthetic.yaml`` runs :class:`OysterCLI`, a LightningCLI whose model
is a :class:`~oyster.models.DetectorModule` and whose data is an
:class:`~oyster.data.OysterDataModule` (both in subclass mode: configs name them with ``class_path``
/ ``init_args``, so plugins can swap either). The configuration *is* their constructor signatures;
there is no second schema. ``data.init_args.grid`` is linked to ``model.init_args.grid`` (the
network's input channels follow the voxel grid), and a :class:`PredictionWriter` is configured
under ``prediction`` (used by ``predict``: ``--prediction.output_dir DIR``).

``main(["fit", "--config", "configs/smoke.yaml"])`` drives the real CLI from Python (tests do).
"""

from __future__ import annotations

import sys
import warnings
from collections.abc import Sequence
from typing import Any

from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from oyster.data.datamodule import OysterDataModule
from oyster.errors import ConfigError, OysterError
from oyster.models.build import coerce_grid
from oyster.models.detector import DetectorModule
from oyster.models.prediction_writer import PredictionWriter
from oyster.selftrain.settings import SelfTrainSettings

STAGES = ("fit", "validate", "test", "predict")

#: ``trainer.fit(ckpt_path=...)`` names Lightning resolves itself (not files).
_LIGHTNING_CKPT_NAMES = ("last", "best", "hpc", "registry")


def grid_channels(grid: Any) -> int:
    """Input channels of a voxel grid given as a parsed namespace, a mapping or a VoxelGrid."""
    if hasattr(grid, "as_dict"):  # a jsonargparse Namespace at parse time
        grid = grid.as_dict()
    return coerce_grid(grid).channels


class OysterCLI(LightningCLI):
    """LightningCLI with the voxel-grid link and the prediction writer."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        # One voxel grid for data and model: the model's input channels come from it.
        parser.link_arguments("data.init_args.grid", "model.init_args.grid")
        parser.link_arguments(
            "data.init_args.grid", "model.init_args.network.init_args.in_channels",
            compute_fn=grid_channels,
        )
        parser.add_lightning_class_args(PredictionWriter, "prediction")
        # `oyster selftrain` reads this same file: its loop settings are the typed `selftrain:`
        # section (SelfTrainSettings), parsed and checked here with the rest (unknown keys and
        # wrong types are errors at parse time; --print_config shows it). fit/validate/test/
        # predict ignore it.
        parser.add_class_arguments(SelfTrainSettings, "selftrain", instantiate=False)
        # Modules that register plug-in components (a labeler, tracker, refiner, source).
        parser.add_argument("--imports", type=list[str] | None, default=None,
                            help="modules to import first: they register plug-in components")

    def _parse_ckpt_path(self) -> None:
        """Check ``--ckpt_path`` before Lightning reads it: the file is a loadable Lightning
        checkpoint (:func:`~oyster.models.checkpoint.read_checkpoint`) of the configured network
        and voxel grid (:func:`~oyster.models.checkpoint.check_config_matches`); otherwise a
        one-line ``ConfigError`` names the file. Then LightningCLI takes the checkpoint's other
        hyper-parameters (decoding settings) as it does by default."""
        from oyster.models.checkpoint import check_config_matches, read_checkpoint

        self._checkpoint: tuple[str, dict[str, Any]] | None = None
        stage = self.config.get("subcommand")
        path = self.config[stage].get("ckpt_path") if stage else None
        if path and not (stage == "fit" and str(path) in _LIGHTNING_CKPT_NAMES):
            ckpt = read_checkpoint(path)
            cfg = self.config[stage]
            check_config_matches(ckpt, cfg.get("model.init_args.network"),
                                 cfg.get("data.init_args.grid"), path)
            self._checkpoint = (str(path), ckpt)
        super()._parse_ckpt_path()

    def _check_checkpoint_weights(self) -> None:
        """The checkpoint's weights fit the built model (every name and shape), before the
        stage starts its data loaders."""
        from oyster.models.checkpoint import check_architecture

        checked = getattr(self, "_checkpoint", None)
        self._checkpoint = None  # the weights are Lightning's to load: do not keep a copy
        if checked is not None and isinstance(self.model, DetectorModule):
            check_architecture(self.model, checked[1], checked[0])

    def before_fit(self) -> None:
        self._check_checkpoint_weights()

    def before_validate(self) -> None:
        self._check_checkpoint_weights()

    def before_test(self) -> None:
        self._check_checkpoint_weights()

    def before_predict(self) -> None:
        self._check_checkpoint_weights()

    def before_instantiate_classes(self) -> None:
        from oyster.registry import import_modules

        import_modules(self.config.get("imports") or (), "config key 'imports'")

    def after_validate(self) -> None:
        print_metrics_table(self.trainer.callback_metrics, "val", self.model)

    def after_test(self) -> None:
        print_metrics_table(self.trainer.callback_metrics, "test", self.model)


def print_metrics_table(metrics: dict[str, Any], stage: str, model: Any) -> None:
    """Print the paper's table (AP and recall at 3 IoU and 3 ΔDTC thresholds) as markdown."""
    from oyster.metrics.report import table_header_markdown, table_row_markdown

    prefix = f"{stage}/"
    results = {k[len(prefix):]: v for k, v in metrics.items() if k.startswith(prefix)}
    kwargs = {k: v for k, v in getattr(model, "metrics_kwargs", {}).items()
              if k in ("iou_thresholds", "dtc_thresholds")}
    try:
        row = table_row_markdown(results, "detector", **kwargs)
    except OysterError:
        return  # no ground truth in this split: nothing to report
    print(f"\n{stage} metrics (percent):\n{table_header_markdown(**kwargs)}\n{row}")


def cli(args: Sequence[str] | None = None, run: bool = True) -> OysterCLI:
    """Build (and by default run) the CLI on ``args`` = ``[stage, *options]``.

    A bad config key or value raises ``ConfigError``, one line that leads with the key.
    """
    # `oyster fit ...` hands its own argv over as `args`, on purpose: not the mistake this warns of.
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
    import argparse

    from oyster.selftrain.config import describe_parse_error

    try:
        return OysterCLI(
            DetectorModule,
            OysterDataModule,
            subclass_mode_model=True,
            subclass_mode_data=True,
            args=list(args) if args is not None else None,
            run=run,
            auto_configure_optimizers=False,  # the optimiser is DetectorModule's (lr, weight_decay)
            trainer_defaults={"accelerator": "auto"},
            save_config_kwargs={"overwrite": True},
            # A bad key or value raises (ArgumentError) instead of printing the usage and exiting:
            # the except below turns it into one line that leads with the key.
            parser_kwargs={"parser_mode": "yaml", "exit_on_error": False,
                           **{stage: {"exit_on_error": False} for stage in STAGES}},
        )
    except argparse.ArgumentError as exc:  # an unknown key, a mistyped value: one line
        raise ConfigError(describe_parse_error(str(exc))) from None


def main(args: Sequence[str] | None = None) -> int:
    """``main(["fit", "--config", "configs/synthetic.yaml"])``; returns 0 (errors raise)."""
    argv = list(sys.argv[1:] if args is None else args)
    if not argv or argv[0] not in STAGES:
        stage = argv[0] if argv else "(none)"
        raise SystemExit(f"oyster: the trainer stage must be one of {STAGES}, got {stage}")
    try:
        cli(argv)
    finally:
        close_process_group()
    return 0


def close_process_group() -> None:
    """Destroy the DDP process group this run created, if any, before the process exits.

    Left alive, gloo's background threads can still be running at interpreter shutdown, and the
    process then aborts ("terminate called without an active exception") after finishing its work.
    """
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _stage(name: str) -> Any:
    def run(argv: Sequence[str]) -> int:
        return main([name, *argv])

    run.__name__ = run.__qualname__ = name
    run.__doc__ = f"``oyster {name} [options]``: LightningCLI's {name} stage."
    return run


fit = _stage("fit")
validate = _stage("validate")
test = _stage("test")
predict = _stage("predict")


def run(argv: Sequence[str]) -> int:
    """Run a stage from ``argv = [stage, *options]`` (the same as :func:`main`)."""
    return main(argv)
