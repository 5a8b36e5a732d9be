"""The fit configuration of a self-training run: resolving it and building Lightning from it.

``oyster selftrain`` reads ``oyster fit``'s config (``model``, ``data``, ``trainer``,
``seed_everything``) plus a ``selftrain:`` section. :func:`resolve_config` fills in every default
through the same LightningCLI parser as ``oyster fit`` and checks the section
(:class:`~oyster.selftrain.settings.SelfTrainSettings`); :func:`instantiate_cli` builds the model,
data module and a fresh Trainer of one step from a resolved (and per-step edited) config.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

from oyster.errors import ConfigError
from oyster.selftrain.settings import SelfTrainSettings, coerce_settings


def _cli_kwargs() -> dict[str, Any]:
    from oyster.data.datamodule import OysterDataModule
    from oyster.models.detector import DetectorModule

    # The same construction as oyster.lightning_cli.cli (so `selftrain` reads `fit`'s config),
    # without the config-saving callback: the run directory keeps the one config.yaml.
    return dict(
        model_class=DetectorModule,
        datamodule_class=OysterDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        run=False,
        auto_configure_optimizers=False,
        trainer_defaults={"accelerator": "auto"},
        save_config_callback=None,
        parser_kwargs={"parser_mode": "yaml"},
    )


def _quiet_cli(cls: type, args: Mapping[str, Any]) -> Any:
    import warnings

    with warnings.catch_warnings():
        # LightningCLI warns when a program given `args` also has command-line arguments (ours
        # are the selftrain options); and DetectorModule overrides the batch transfer hooks.
        warnings.filterwarnings("ignore", message=".*LightningCLI's args parameter.*")
        warnings.filterwarnings("ignore", message=".*You have overridden `(transfer_batch_to_"
                                "device|on_after_batch_transfer)`.*")
        return cls(args=dict(args), **_cli_kwargs())


def parse_only_cli(args: Mapping[str, Any]) -> Any:
    from oyster.lightning_cli import OysterCLI

    class _ParseOnly(OysterCLI):
        def instantiate_classes(self) -> None:  # resolve defaults, build nothing
            pass

    return _quiet_cli(_ParseOnly, args)


def instantiate_cli(args: Mapping[str, Any]) -> Any:
    from oyster.lightning_cli import OysterCLI

    return _quiet_cli(OysterCLI, args)


def resolve_config(config: Mapping[str, Any]) -> tuple[dict[str, Any], SelfTrainSettings]:
    """The fully resolved fit config (every default filled in) and the ``selftrain`` settings.

    ``config`` is a LightningCLI config mapping (``model``, ``data``, ``trainer``,
    ``seed_everything``) with an optional top-level ``selftrain`` mapping. The labeler's
    parameters follow :func:`~oyster.selftrain.settings.labeler_params_for` (the preset of the
    data source's name, e.g. AV2's ground percentile 30, under the section's
    ``labeler_params``), as ``oyster label`` does.
    """
    import yaml

    from oyster.selftrain.settings import labeler_params_for

    cfg = copy.deepcopy(dict(config))
    settings = coerce_settings(cfg.pop("selftrain", None))
    try:
        parsed = parse_only_cli(cfg)
    except SystemExit as exc:  # jsonargparse reports config errors by exiting
        raise ConfigError(f"selftrain: invalid fit config (the parser's message is above; exit "
                          f"status {exc.code})") from None
    fit = yaml.safe_load(parsed.parser.dump(parsed.config))
    if not isinstance(fit.get("seed_everything"), int) or isinstance(fit["seed_everything"], bool):
        # Reproducible resumption needs a fixed run seed.
        fit["seed_everything"] = 0
    params = labeler_params_for({**fit, "selftrain": settings.to_dict()}, settings.labeler)
    if params != settings.labeler_params:
        settings = settings.replace(labeler_params=params)
    return fit, settings


def full_config(fit: Mapping[str, Any], settings: SelfTrainSettings) -> dict[str, Any]:
    return {**copy.deepcopy(dict(fit)), "selftrain": settings.to_dict()}


def set_path(cfg: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``cfg[a][b][c] = value`` for ``dotted = "a.b.c"``, creating missing mappings."""
    node = cfg
    keys = dotted.split(".")
    for k in keys[:-1]:
        if not isinstance(node.get(k), dict):
            node[k] = {}
        node = node[k]
    node[keys[-1]] = value


def get_path(cfg: Mapping[str, Any], dotted: str, default: Any = None) -> Any:
    """``cfg[a][b][c]`` for ``dotted = "a.b.c"``, or ``default`` where a key is missing."""
    node: Any = cfg
    for k in dotted.split("."):
        if not isinstance(node, Mapping) or k not in node:
            return default
        node = node[k]
    return node


__all__ = ["full_config", "get_path", "instantiate_cli", "parse_only_cli", "resolve_config",
           "set_path"]
