"""Checkpoint compatibility: whether a checkpoint's weights fit a detector module's network.

:func:`check_architecture` raises a :class:`~oyster.ConfigError` naming both architectures (the
checkpoint's saved ``network`` hyper-parameter and the configured one) when weights are missing,
unexpected or of another shape. :class:`~oyster.models.detector.DetectorModule` runs it when a
checkpoint is loaded. The message names the trainer's checkpoint path, or ``<checkpoint>`` without
one (``_checkpoint_path``), which :func:`~oyster.models.detector.load_detector` replaces with the
file it loads.
"""

from __future__ import annotations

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


__all__ = ["check_architecture"]
