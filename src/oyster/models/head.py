"""Classification and regression heads on the FPN's 4×-down feature map.

Classification: ``layers`` × (conv3x3 → BN → ReLU, 48 ch) → conv1x1 → 1 logit per pixel, the bias
set so that the initial probability is ``prior_prob`` (focal-loss initialisation, Lin et al. 2017).
Regression: the same with 128 ch → conv1x1 → 6 values per pixel,
``(dx, dy, log l, log w, sin θ, cos θ)`` (see :mod:`oyster.models.decode` for their meaning).

**Size prior.** The regression's last bias starts at 0, a 1 m × 1 m box.
:meth:`DetectionHead.set_size_prior` moves the ``log l, log w`` biases to a typical object's size
before training (:class:`~oyster.models.DetectorModule` uses the training labels' median, its
``size_prior: labels``), so that the features learn only how an object departs from it. Without
it the whole log length (1.5 for a 4.5 m car) must come from the features, and where they respond
less than on the training frames (another scene, sparser points) the boxes shrink towards 1 m,
lengths most (``docs/detector.md``, "Size prior"). The buffer ``size_prior`` (log metres, NaN until
set) travels in the state dict, so a fine-tuned or resumed network keeps its trained biases; state
dicts saved before it existed load as prior 0 (1 m: their zero-initialised bias).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from oyster.models.backbone import conv_bn_relu

REG_CHANNELS = 6  # dx, dy, log l, log w, sin(yaw), cos(yaw)
SIZE_CHANNELS = slice(2, 4)  # log l, log w


def fill_size_prior(state_dict: dict[str, torch.Tensor], prefix: str) -> None:
    """Give a head's state dict saved before the size prior existed (no ``<prefix>size_prior``)
    the prior its weights were trained from: 0, i.e. 1 m (the zero-initialised bias)."""
    key = prefix + "size_prior"
    if key not in state_dict and any(k.startswith(prefix + "reg.") for k in state_dict):
        state_dict[key] = torch.zeros(2)


def _branch(in_channels: int, channels: int, layers: int, out_channels: int) -> nn.Sequential:
    convs: list[nn.Module] = []
    c = in_channels
    for _ in range(layers):
        convs.append(conv_bn_relu(c, channels, 3))
        c = channels
    convs.append(nn.Conv2d(c, out_channels, 1))
    return nn.Sequential(*convs)


class DetectionHead(nn.Module):
    """Separate classification and regression branches.

    Args:
        in_channels: channels of the FPN output (128).
        cls_channels: classification branch width (48).
        reg_channels: regression branch width (128).
        layers: conv3x3-BN-ReLU layers per branch (4).
        prior_prob: initial foreground probability of every pixel (0.01, the focal-loss paper's).

    ``forward(x (B, in_channels, h, w))`` → ``(cls (B, 1, h, w), reg (B, 6, h, w))`` float32.
    """

    def __init__(
        self,
        in_channels: int = 128,
        cls_channels: int = 48,
        reg_channels: int = 128,
        layers: int = 4,
        prior_prob: float = 0.01,
    ) -> None:
        super().__init__()
        if not 0.0 < prior_prob < 1.0:
            raise ValueError(f"prior_prob must be in (0, 1), got {prior_prob}")
        self.cls = _branch(in_channels, cls_channels, layers, 1)
        self.reg = _branch(in_channels, reg_channels, layers, REG_CHANNELS)
        cls_out = self.cls[-1]
        nn.init.normal_(cls_out.weight, std=0.01)
        nn.init.constant_(cls_out.bias, -math.log((1.0 - prior_prob) / prior_prob))
        # Small initial regression outputs: boxes start near the pixel centre with size ~1 m, so the
        # first IoU losses are finite and well conditioned.
        reg_out = self.reg[-1]
        nn.init.normal_(reg_out.weight, std=0.01)
        nn.init.zeros_(reg_out.bias)
        self.register_buffer("size_prior", torch.full((2,), float("nan")))

    @property
    def has_size_prior(self) -> bool:
        """Whether the regression biases already encode a size (set here or loaded)."""
        return bool(torch.isfinite(self.size_prior).all())

    @torch.no_grad()
    def set_size_prior(self, length: float, width: float) -> None:
        """Make the untrained regression predict ``length`` × ``width`` metres (both > 0)."""
        if not (length > 0 and width > 0 and math.isfinite(length) and math.isfinite(width)):
            raise ValueError(f"size prior must be positive metres, got {length} x {width}")
        logs = torch.tensor([math.log(length), math.log(width)])
        bias = self.reg[-1].bias
        bias[SIZE_CHANNELS] = logs.to(bias)
        self.size_prior.copy_(logs)

    @torch.no_grad()
    def record_size_prior(self) -> None:
        """Record the size the biases encode now as the prior: training is about to start from
        them (no prior could be computed, or ``size_prior: none``), so a later fit must not
        overwrite them."""
        self.size_prior.copy_(self.reg[-1].bias[SIZE_CHANNELS].detach().to(self.size_prior))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[no-untyped-def]
        fill_size_prior(state_dict, prefix)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.cls(x), self.reg(x)
