"""The detector's parts from config values: the voxel grid, the network, plain hyper-parameters.

* :func:`coerce_grid` / :func:`grid_to_dict`: a :class:`~oyster.data.voxelize.VoxelGrid` from a
  grid, a mapping of its fields or None, and back to plain values;
* :func:`network_factory` / ``_build_network``: the network of ``model.init_args.network`` (a
  ``DETECTORS`` name, default ``"pixor"``, or the import path of an ``nn.Module`` class), built
  with ``in_channels`` from the grid and its other arguments checked against its constructor;
* ``_plain``: tuples and regions as lists, so that saved hyper-parameters are plain values and
  checkpoints load with ``torch.load(weights_only=True)``.

:class:`~oyster.models.detector.DetectorModule` builds itself with these.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from torch import nn

from oyster.data.voxelize import VoxelGrid
from oyster.errors import ConfigError
from oyster.registry import check_arguments
from oyster.structures import Region


def grid_to_dict(grid: VoxelGrid) -> dict[str, Any]:
    """A :class:`VoxelGrid` as plain values (``region`` as ``[x_min, x_max, y_min, y_max]``)."""
    out = dataclasses.asdict(grid)
    out["region"] = list(grid.region.as_tuple())
    return out


def coerce_grid(grid: VoxelGrid | dict[str, Any] | None) -> VoxelGrid:
    """A :class:`VoxelGrid` from a grid, a mapping of its fields, or None (the paper's grid)."""
    if grid is None:
        return VoxelGrid()
    if isinstance(grid, VoxelGrid):
        return grid
    if isinstance(grid, dict):
        fields = dict(grid)
        if "region" in fields:
            fields["region"] = Region.coerce(fields["region"])
        try:
            return VoxelGrid(**fields)
        except TypeError as exc:
            raise ConfigError(f"model.grid: {exc}") from exc
    raise ConfigError(f"model.grid must be a VoxelGrid or a mapping, got {type(grid).__name__}")


def _build_network(network: nn.Module | dict[str, Any] | None, channels: int) -> nn.Module:
    """The network from the config: a module, or ``{class_path, init_args}`` / plain arguments.

    ``class_path`` is a ``DETECTORS`` name (default ``"pixor"``, the paper's
    :class:`~oyster.models.network.Detector`) or the import path of an ``nn.Module`` class; it is
    built with ``in_channels`` from the grid and the other arguments, checked against its
    constructor. Anything else is a ``ConfigError`` naming it (never silently the default network).
    """
    if isinstance(network, nn.Module):
        given = getattr(network, "in_channels", channels)
        if given != channels:
            raise ConfigError(
                f"model.network has in_channels={given} but the voxel grid has "
                f"{channels} channels; drop in_channels from the network config (it is taken "
                "from the grid)"
            )
        return network
    kwargs = dict(network or {})
    name = kwargs.pop("class_path", None) or "pixor"
    if "init_args" in kwargs:
        kwargs = dict(kwargs.pop("init_args") or {})
    given = kwargs.pop("in_channels", None)
    if given is not None and int(given) != channels:
        raise ConfigError(
            f"model.network.in_channels={given} but the voxel grid has {channels} channels "
            "(num_sweeps × height bins); drop in_channels from the network config"
        )
    factory = network_factory(str(name))
    check_arguments(factory, {"in_channels": channels, **kwargs}, f"model.network {name!r}")
    try:
        return factory(in_channels=channels, **kwargs)
    except ValueError as exc:
        raise ConfigError(f"model.network {name!r}: {exc}") from exc


def network_factory(name: str) -> Any:
    """The network class for a config's ``class_path``: a ``DETECTORS`` name, or the import path
    of an ``nn.Module`` subclass (``ConfigError`` otherwise)."""
    import importlib

    from oyster.registry import DETECTORS

    if "." not in name or name in DETECTORS:
        return DETECTORS.get(name)  # RegistryError names the registered networks
    module, _, attr = name.rpartition(".")
    try:
        obj = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"model.network class_path {name!r}: cannot import it ({exc})"
                          ) from exc
    if not (isinstance(obj, type) and issubclass(obj, nn.Module)):
        raise ConfigError(f"model.network class_path {name!r} is not a torch.nn.Module class; "
                          f"registered networks: {DETECTORS.names()}")
    return obj


def _plain(value: Any) -> Any:
    """Tuples → lists, recursively (plain YAML/JSON-friendly values)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Region):
        return list(value.as_tuple())
    return value


__all__ = ["coerce_grid", "grid_to_dict", "network_factory"]
