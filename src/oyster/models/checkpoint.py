"""Checkpoint compatibility: whether a checkpoint's weights fit a detector module's network.

:func:`check_architecture` raises a :class:`~oyster.ConfigError` naming both architectures (the
checkpoint's saved ``network`` hyper-parameter and the configured one) when weights are missing,
unexpected or of another shape. :class:`~oyster.models.detector.DetectorModule` runs it when a
checkpoint is loaded. The message names the trainer's checkpoint path, or ``<checkpoint>`` without
one (``_checkpoint_path``), which :func:`~oyster.models.detector.load_detector` replaces with the
file it loads.
"""

from __future__ import annotations

import os
from typing import Any

import lightning as L
import torch

from oyster.errors import ConfigError
from oyster.models.build import _plain


def _checkpoint_path(module: L.LightningModule) -> str:
    trainer = module._trainer
    path = getattr(trainer, "ckpt_path", None) if trainer is not None else None
    return str(path) if path else "<checkpoint>"


def check_architecture(module: L.LightningModule, checkpoint: dict[str, Any], path: str) -> None:
    """Raise ``ConfigError`` if ``checkpoint``'s weights do not fit ``module``'s network.

    ``module`` is a :class:`~oyster.models.detector.DetectorModule` (its ``network.config`` names
    the configured architecture in the message).
    """
    state = checkpoint.get("state_dict")
    if not isinstance(state, dict):
        raise ConfigError(f"{path}: not a Lightning checkpoint (no 'state_dict')")
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    mismatched = [
        k for k in own
        if k in state and isinstance(state[k], torch.Tensor) and state[k].shape != own[k].shape
    ]
    if not (missing or unexpected or mismatched):
        return
    saved = (checkpoint.get("hyper_parameters") or {}).get("network", "unknown")
    details = []
    if mismatched:
        k = mismatched[0]
        details.append(f"{len(mismatched)} weight(s) of another shape, e.g. {k}: checkpoint "
                       f"{tuple(state[k].shape)} vs model {tuple(own[k].shape)}")
    if missing:
        details.append(f"{len(missing)} weight(s) missing, e.g. {missing[0]}")
    if unexpected:
        details.append(f"{len(unexpected)} unexpected weight(s), e.g. {unexpected[0]}")
    raise ConfigError(
        f"checkpoint {path} was trained with another detector architecture "
        f"({'; '.join(details)}). Checkpoint network: {saved}; configured network: "
        f"{_plain(module.network.config)}. Use the config the checkpoint was trained with "
        f"(model.init_args.network and data.init_args.grid)."
    )


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load the Lightning checkpoint at ``path`` on the CPU with ``weights_only=True``.

    Raises ``ConfigError`` naming the file, in one line, when it does not exist, is a folder, is
    empty, cannot be unpickled (random bytes, a text file, a truncated file) or is not a Lightning
    checkpoint (a plain ``state_dict`` has no ``'state_dict'`` key): never the ``torch.load``
    traceback.
    """
    name = os.fspath(path)
    if not os.path.exists(name):
        raise ConfigError(f"checkpoint {name!r} does not exist")
    if os.path.isdir(name):
        raise ConfigError(f"checkpoint {name!r} is a folder, not a checkpoint file")
    if os.path.getsize(name) == 0:
        raise ConfigError(f"checkpoint {name!r} is empty (0 bytes)")
    try:
        ckpt = torch.load(name, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - whatever fails, the file is not a checkpoint
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ConfigError(f"checkpoint {name!r} cannot be read ({type(exc).__name__}"
                          f"{': ' + first[:200] if first else ''}): truncated, or not a "
                          "checkpoint file") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        what = "a plain state dict" if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ConfigError(f"checkpoint {name!r} is not a Lightning checkpoint (no 'state_dict': "
                          f"{what}); give a file written by the trainer (oyster fit)")
    return ckpt


def check_config_matches(checkpoint: dict[str, Any], network: Any, grid: Any,
                         path: str | os.PathLike[str]) -> None:
    """Raise ``ConfigError`` unless the configured ``network`` and voxel ``grid`` are the ones
    ``checkpoint`` was trained with (its ``network`` and ``grid`` hyper-parameters).

    ``network`` is the config's ``model.init_args.network`` value and ``grid`` the config's
    ``data.init_args.grid`` (mappings, namespaces or objects, as the model takes them). Another
    network would be replaced by the checkpoint's without a word, and another grid (``bev_step``,
    ``region``, sweeps) would feed the trained network inputs of another scale: both are refused,
    naming the differing keys and both values. A checkpoint without these hyper-parameters (a
    plugin module) is not checked.
    """
    from oyster.models.build import _build_network, coerce_grid, grid_to_dict

    hparams = checkpoint.get("hyper_parameters") or {}
    if "grid" not in hparams or "network" not in hparams:
        return

    def plain(value: Any) -> Any:
        return value.as_dict() if hasattr(value, "as_dict") else value

    g = coerce_grid(_plain(plain(grid)) if grid is not None else None)
    configured = {"grid": grid_to_dict(g),
                  "network": _plain(_build_network(_plain(plain(network)), g.channels).config)}
    saved = {"grid": _plain(hparams["grid"]), "network": _plain(hparams["network"])}
    where = {"grid": "data.init_args.grid", "network": "model.init_args.network"}
    for part in ("grid", "network"):
        a, b = saved[part], configured[part]
        if a == b:
            continue
        keys = sorted(k for k in {*a, *b} if a.get(k) != b.get(k)) if (
            isinstance(a, dict) and isinstance(b, dict)) else []
        shown = ", ".join(f"{k}: checkpoint {a.get(k)!r}, configured {b.get(k)!r}"
                          for k in keys[:4]) or f"checkpoint {a!r}, configured {b!r}"
        raise ConfigError(
            f"checkpoint {os.fspath(path)!r} was trained with another {part} than the config's "
            f"{where[part]} ({shown}): use the config the checkpoint was trained with")


__all__ = ["check_architecture", "check_config_matches", "read_checkpoint"]
