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
from oyster.errors import OysterError
from oyster.models.build import coerce_grid
from oyster.models.detector import DetectorModule
from oyster.models.prediction_writer import PredictionWriter
from oyster.selftrain.settings import SelfTrainSettings

STAGES = ("fit", "validate", "test", "predict")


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
    """Build (and by default run) the CLI on ``args`` = ``[stage, *options]``."""
    # `oyster fit ...` hands its own argv over as `args`, on purpose: not the mistake this warns of.
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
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
        parser_kwargs={"parser_mode": "yaml"},
    )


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
