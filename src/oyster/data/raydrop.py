"""Ray-dropping augmentation (training only): beam dropping, then spherical dropping.

Both make a dense LiDAR sweep look like one from a sparser sensor, which is what lets a detector
trained on near-range (dense) pseudo-labels generalise to the sparse far range (paper, appendix
"Ray-Dropping based Data Augmentations"). Defaults are the paper's.

1. **Beam dropping**: sample a ratio ``b`` from ``beam_ratios`` (1, 2, 3) and an offset ``o``
   uniformly in ``[0, b)``; keep the points whose beam id satisfies ``(beam - o) % b == 0``.
2. **Spherical dropping**: the points with norm > ``min_norm`` (0.1 m) go to spherical coordinates
   about the sensor, azimuth ``theta = atan2(y, x)`` in ``[-pi, pi)`` and polar angle
   ``phi = arccos(z / r)`` in ``[0, pi]``. Sample the numbers of columns (theta bins over 2 pi) and
   rows (phi bins over pi) independently from ``spherical_resolutions`` (600 ... 1500), one drop
   ratio ``s`` from ``spherical_ratios`` (1, 2) and offsets in ``[0, s)`` for rows and columns;
   keep the points with ``(col - o_col) % s == 0`` and ``(row - o_row) % s == 0``.

Choices where the paper is silent (also in ``docs/pipeline.md``):

* Points with an unknown beam (``-1``) are kept by beam dropping (sources without beam ids should
  infer them, as the PandaSet source does from elevation); spherical dropping still applies to them.
* Points with norm <= ``min_norm`` cannot be given angles and are kept.
* One spherical ratio serves rows and columns ("the sampled spherical drop ratio"); the offsets are
  random, like the beam offset.
* Angles are taken about the sensor: the ego origin lies on the ground, so ``sensor_height`` (or the
  frame's ``meta["sensor_height"]``, see :mod:`oyster.data.dataset`) is subtracted from z first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from oyster._arrays import take_rows
from oyster.errors import ConfigError

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class RayDropParams:
    """One draw of the augmentation's random choices (identity when both ratios are 1)."""

    beam_ratio: int = 1
    beam_offset: int = 0
    theta_resolution: int = 600
    phi_resolution: int = 600
    spherical_ratio: int = 1
    theta_offset: int = 0
    phi_offset: int = 0

    @property
    def is_identity(self) -> bool:
        return self.beam_ratio == 1 and self.spherical_ratio == 1

    def as_tuple(self) -> tuple[int, int, int, int, int, int, int]:
        """The seven draws in field order: the row layout of the device path's ``drop`` tensor
        (:func:`keep_mask_torch`)."""
        return (self.beam_ratio, self.beam_offset, self.theta_resolution, self.phi_resolution,
                self.spherical_ratio, self.theta_offset, self.phi_offset)


def beam_keep_mask(beam: np.ndarray, ratio: int, offset: int) -> np.ndarray:
    """``(N,) bool``: points kept by beam dropping.

    Args:
        beam: ``(N,)`` integer beam ids, ``-1`` = unknown (always kept).
        ratio: keep every ``ratio``-th beam (1 keeps all).
        offset: the first kept beam id, in ``[0, ratio)``.
    """
    beam = np.asarray(beam)
    if ratio == 1:
        return np.ones(beam.shape, dtype=bool)
    b = beam.astype(np.int64)
    return (b < 0) | ((b - offset) % ratio == 0)


def spherical_bins(
    points: np.ndarray, theta_resolution: int, phi_resolution: int, sensor_height: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discretised spherical coordinates of ``(N, 3)`` ego-frame points about the sensor.

    Returns ``(col, row, norm)``: ``(N,) int64`` azimuth bin in ``[0, theta_resolution)``,
    ``(N,) int64`` polar bin in ``[0, phi_resolution)`` and ``(N,) float64`` distance to the sensor
    (metres; where it is ~0 the bins are meaningless).
    """
    p = np.asarray(points, dtype=np.float64)[:, :3]
    x, y, z = p[:, 0], p[:, 1], p[:, 2] - sensor_height
    r = np.sqrt(x * x + y * y + z * z)
    valid = r > 1e-9
    theta = np.arctan2(y, x)  # (-pi, pi]
    with np.errstate(invalid="ignore", divide="ignore"):
        phi = np.arccos(np.clip(np.where(valid, z / np.where(valid, r, 1.0), 1.0), -1.0, 1.0))
    col = np.floor((theta + math.pi) / (2.0 * math.pi) * theta_resolution).astype(np.int64)
    row = np.floor(phi / math.pi * phi_resolution).astype(np.int64)
    # theta = pi and phi = pi land on the upper edge: fold them into the last bin.
    np.clip(col, 0, theta_resolution - 1, out=col)
    np.clip(row, 0, phi_resolution - 1, out=row)
    return col, row, r


def spherical_keep_mask(
    points: np.ndarray,
    theta_resolution: int,
    phi_resolution: int,
    ratio: int,
    theta_offset: int = 0,
    phi_offset: int = 0,
    sensor_height: float = 0.0,
    min_norm: float = 0.1,
) -> np.ndarray:
    """``(N,) bool``: points kept by spherical dropping (all when ``ratio == 1``)."""
    n = len(points)
    if ratio == 1 or n == 0:
        return np.ones(n, dtype=bool)
    col, row, norm = spherical_bins(points, theta_resolution, phi_resolution, sensor_height)
    on_grid = ((col - theta_offset) % ratio == 0) & ((row - phi_offset) % ratio == 0)
    return (norm <= min_norm) | on_grid


@dataclass(frozen=True)
class RayDrop:
    """Settings of the ray-dropping augmentation (paper defaults); plain fields for jsonargparse.

    Args:
        enabled: False makes it the identity (it is never applied outside training anyway).
        beam_ratios: beam drop ratios to sample from.
        spherical_resolutions: theta / phi discretisations to sample from.
        spherical_ratios: spherical drop ratios to sample from.
        min_norm: points closer than this to the sensor (metres) are not spherically dropped.
        sensor_height: sensor height above the ego origin (metres) used for the angles when the
            frame does not say (``Frame.meta["sensor_height"]``).
        per_sweep: draw new parameters for every sweep of a sample (True) or one draw for all its
            sweeps (False, default: a sparser sensor is sparser in every sweep).

    Example::

        drop = RayDrop()
        params = drop.sample(np.random.default_rng(0))
        keep = drop.keep_mask(frame.points, frame.beam, params)
    """

    enabled: bool = True
    beam_ratios: tuple[int, ...] = (1, 2, 3)
    spherical_resolutions: tuple[int, ...] = (600, 900, 1200, 1500)
    spherical_ratios: tuple[int, ...] = (1, 2)
    min_norm: float = 0.1
    sensor_height: float = 0.0
    per_sweep: bool = False

    def __post_init__(self) -> None:
        for name in ("beam_ratios", "spherical_resolutions", "spherical_ratios"):
            vals = tuple(int(v) for v in getattr(self, name))
            if not vals or any(v < 1 for v in vals):
                raise ConfigError(
                    f"RayDrop.{name} must be a non-empty list of integers >= 1, got {vals}"
                )
            object.__setattr__(self, name, vals)

    @classmethod
    def disabled(cls) -> RayDrop:
        return cls(enabled=False)

    def sample(self, rng: np.random.Generator) -> RayDropParams:
        """Draw one set of parameters. Always consumes the same number of random draws."""
        u = rng.random(7)
        if not self.enabled:
            return RayDropParams()

        def pick(options: tuple[int, ...], x: float) -> int:
            return options[min(int(x * len(options)), len(options) - 1)]

        beam_ratio = pick(self.beam_ratios, u[0])
        sph_ratio = pick(self.spherical_ratios, u[4])
        return RayDropParams(
            beam_ratio=beam_ratio,
            beam_offset=min(int(u[1] * beam_ratio), beam_ratio - 1),
            theta_resolution=pick(self.spherical_resolutions, u[2]),
            phi_resolution=pick(self.spherical_resolutions, u[3]),
            spherical_ratio=sph_ratio,
            theta_offset=min(int(u[5] * sph_ratio), sph_ratio - 1),
            phi_offset=min(int(u[6] * sph_ratio), sph_ratio - 1),
        )

    def keep_mask(
        self,
        points: np.ndarray,
        beam: np.ndarray,
        params: RayDropParams,
        sensor_height: float | None = None,
    ) -> np.ndarray:
        """``(N,) bool``: the points of one sweep (``(N, 3)`` in its own ego frame) that survive."""
        n = len(points)
        if not self.enabled or params.is_identity:
            return np.ones(n, dtype=bool)
        h = self.sensor_height if sensor_height is None else sensor_height
        keep = beam_keep_mask(beam, params.beam_ratio, params.beam_offset)
        idx = np.flatnonzero(keep)
        # Spherical dropping runs on the beam-dropped points (the paper applies them in order).
        sph = spherical_keep_mask(
            take_rows(np.asarray(points), idx), params.theta_resolution, params.phi_resolution,
            params.spherical_ratio, params.theta_offset, params.phi_offset, h, self.min_norm,
        )
        keep[idx[~sph]] = False
        return keep

    def __call__(
        self, points: np.ndarray, beam: np.ndarray, rng: np.random.Generator,
        sensor_height: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Drop rays from one sweep with fresh parameters; returns the kept ``(points, beam)``."""
        keep = self.keep_mask(points, beam, self.sample(rng), sensor_height)
        return take_rows(np.asarray(points), keep), take_rows(np.asarray(beam), keep)


def keep_mask_torch(
    points: torch.Tensor,
    beam: torch.Tensor,
    cloud: torch.Tensor,
    params: torch.Tensor,
    sensor_height: torch.Tensor,
    min_norm: float = 0.1,
) -> torch.Tensor:
    """Ray dropping of many sweeps at once, as torch ops on the points' device.

    The same arithmetic as :meth:`RayDrop.keep_mask` (float64 angles, the same operation order),
    so with the same draws it keeps the same points: exactly on CPU; on CUDA ``atan2``/``acos``
    may differ from numpy's in the last bit, which moves only a point within ~1e-16 rad of a bin
    edge.

    Args:
        points: ``(N, 3) float32`` points, each in its own sweep's ego frame, metres.
        beam: ``(N,)`` integer laser ids, -1 unknown (kept by beam dropping).
        cloud: ``(N,) int64`` the sweep of each point, indexing ``params``.
        params: ``(P, 7) int64`` one :meth:`RayDropParams.as_tuple` per sweep (drawn on the CPU
            with the sample's generator); a row with both ratios 1 keeps every point.
        sensor_height: ``(P,) float64`` sensor height above the ego origin per sweep, metres.
        min_norm: points closer than this to the sensor are not spherically dropped (metres).

    Returns:
        ``(N,) bool`` on ``points.device``: the points that survive.
    """
    import torch

    def per_point(col: int) -> torch.Tensor:  # (N,) a draw of each point's sweep
        return params[:, col].index_select(0, cloud)

    beam_ratio, beam_offset = per_point(0), per_point(1)
    keep = (beam < 0) | ((beam.long() - beam_offset) % beam_ratio == 0)
    sph_ratio = per_point(4)
    p = points[:, :3].double()
    x, y = p[:, 0], p[:, 1]
    z = p[:, 2] - sensor_height.double().index_select(0, cloud)
    r = torch.sqrt(x * x + y * y + z * z)
    valid = r > 1e-9
    theta = torch.atan2(y, x)
    cos_phi = torch.where(valid, z / torch.where(valid, r, torch.ones_like(r)), torch.ones_like(r))
    phi = torch.acos(cos_phi.clamp(-1.0, 1.0))
    t_res, p_res = per_point(2), per_point(3)
    col = torch.floor((theta + math.pi) / (2.0 * math.pi) * t_res.double()).long()
    row = torch.floor(phi / math.pi * p_res.double()).long()
    # theta = pi and phi = pi land on the upper edge: fold them into the last bin.
    col = torch.minimum(col.clamp(min=0), t_res - 1)
    row = torch.minimum(row.clamp(min=0), p_res - 1)
    on_grid = ((col - per_point(5)) % sph_ratio == 0) & ((row - per_point(6)) % sph_ratio == 0)
    return keep & ((r <= min_norm) | on_grid)
