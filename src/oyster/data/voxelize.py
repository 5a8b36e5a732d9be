"""Binary BEV occupancy: :class:`VoxelGrid`, sparse :func:`voxelize` (numpy) and
:func:`voxelize_torch` (the device path), :func:`densify`.

The detector's input is a ``(C, H, W)`` float32 binary image with ``C = num_sweeps * height_bins``
channels: channel ``s * height_bins + k`` is height bin ``k`` of sweep ``s`` (``s = 0`` the current
sweep, ``s = 1`` the one before, ...). Rows ``i`` index x (forward) from ``region.x_min``, columns
``j`` index y (left) from ``region.y_min``; pixel ``(i, j)`` covers
``[x_min + i*step, x_min + (i+1)*step) x [y_min + j*step, y_min + (j+1)*step)`` and its centre is
``(x_min + (i + 0.5) * step, y_min + (j + 0.5) * step)``. Height bin ``k`` covers
``[z_min + k*z_step, z_min + (k+1)*z_step)``. All intervals are half-open, so a point exactly on the
far edge (x = 80 m) falls outside the grid.

One full-range sample is 175 x 512 x 512 float32 = 183 MB dense, so data workers only emit the
occupied voxels' indices (a few hundred thousand int64 triples) and the model densifies them on
its device with :func:`densify`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from oyster._arrays import sorted_unique, take_rows
from oyster.errors import ConfigError, DataError
from oyster.structures import FULL_RANGE, Region

if TYPE_CHECKING:
    import torch


def _bins(length: float, step: float, what: str) -> int:
    """Number of cells of ``step`` tiling ``length``; the tiling must be exact (to 1e-6 cells)."""
    if not (step > 0 and math.isfinite(step)):
        raise ConfigError(f"VoxelGrid.{what} must be a positive step in metres, got {step}")
    n = length / step
    rounded = round(n)
    if rounded < 1 or abs(n - rounded) > 1e-6:
        raise ConfigError(
            f"VoxelGrid.{what}={step} m does not tile the extent {length} m into a whole number "
            f"of cells ({n:.6f})"
        )
    return int(rounded)


@dataclass(frozen=True)
class VoxelGrid:
    """The voxel grid of the detector's BEV input (defaults: the paper's full-range grid).

    Plain typed fields so that jsonargparse can read it from YAML and LightningCLI can link it from
    the data module to the model.

    Args:
        region: BEV extent, ego frame, metres (default 0-80 m forward, +-40 m lateral).
        bev_step: BEV cell size in metres (0.15625 → 512 x 512 on the full range).
        z_min, z_max: height range in metres (ego frame, origin on the ground).
        z_step: height bin size in metres (0.2 → 35 bins).
        num_sweeps: sweeps stacked as channel groups (current + 4 previous).
    """

    region: Region = field(default_factory=lambda: FULL_RANGE)
    bev_step: float = 0.15625
    z_min: float = -1.5
    z_max: float = 5.5
    z_step: float = 0.2
    num_sweeps: int = 5

    def __post_init__(self) -> None:
        # jsonargparse may hand over a mapping or a sequence for the region.
        object.__setattr__(self, "region", Region.coerce(self.region))
        if self.num_sweeps < 1:
            raise ConfigError(f"VoxelGrid.num_sweeps must be >= 1, got {self.num_sweeps}")
        if not self.z_max > self.z_min:
            raise ConfigError(f"VoxelGrid needs z_min < z_max, got {self.z_min}, {self.z_max}")
        # Validate the tilings now so a bad config fails at parse time, not in a worker.
        _ = self.shape

    @property
    def height_bins(self) -> int:
        """Number of height bins (35 for the defaults)."""
        return _bins(self.z_max - self.z_min, self.z_step, "z_step")

    @property
    def channels(self) -> int:
        """Input channels ``num_sweeps * height_bins`` (175 for the defaults)."""
        return self.num_sweeps * self.height_bins

    @property
    def rows(self) -> int:
        """H: cells along x."""
        return _bins(self.region.x_max - self.region.x_min, self.bev_step, "bev_step")

    @property
    def cols(self) -> int:
        """W: cells along y."""
        return _bins(self.region.y_max - self.region.y_min, self.bev_step, "bev_step")

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, H, W)``: (175, 512, 512) for the defaults, (175, 256, 256) on the near range."""
        return (self.channels, self.rows, self.cols)

    def with_region(self, region: Region) -> VoxelGrid:
        """The same grid over another region (e.g. the near range for round-0 training)."""
        return replace(self, region=Region.coerce(region))

    def to(self, *args, **kwargs) -> VoxelGrid:
        """The grid itself: a grid has no device. Lets Lightning's batch transfer pass it through
        (its ``apply_to_collection`` rejects frozen dataclasses without a ``to`` method)."""
        return self

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``(N,) bool``: which ``(N, 3)`` points fall in a voxel of the grid (as in voxelize)."""
        return _voxel_index(np.asarray(points), self)[3]

    def pixel_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """``(H,) float64`` x centres of the rows and ``(W,) float64`` y centres of the columns."""
        r = self.region
        xs = r.x_min + (np.arange(self.rows) + 0.5) * self.bev_step
        ys = r.y_min + (np.arange(self.cols) + 0.5) * self.bev_step
        return xs, ys


def _voxel_index(pts: np.ndarray, grid: VoxelGrid):
    """``(i, j, k, inside)``: float64 row, column and height-bin indices and the in-grid mask."""
    # float64 for the index arithmetic: float32 x / 0.15625 rounds wrongly near cell edges.
    p = pts[:, :3].astype(np.float64, copy=False)
    r = grid.region
    i = np.floor((p[:, 0] - r.x_min) / grid.bev_step)
    j = np.floor((p[:, 1] - r.y_min) / grid.bev_step)
    k = np.floor((p[:, 2] - grid.z_min) / grid.z_step)
    _, rows, cols = grid.shape
    inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols) & (k >= 0) & (k < grid.height_bins)
    return i, j, k, inside


def voxelize(points_per_sweep: Sequence[np.ndarray], grid: VoxelGrid) -> np.ndarray:
    """Occupied voxels of a stack of sweeps.

    Args:
        points_per_sweep: ``grid.num_sweeps`` arrays ``(N_s, 3)`` float, x, y, z in the current
            ego frame, metres; index 0 is the current sweep. Fewer arrays are allowed (missing
            sweeps are empty); more is an error.
        grid: the voxel grid.

    Returns:
        ``(K, 3) int64`` unique ``[channel, row, col]`` triples sorted lexicographically, with
        ``channel = sweep * grid.height_bins + z_bin``. Points outside the grid are dropped.
    """
    if len(points_per_sweep) > grid.num_sweeps:
        raise DataError(
            f"voxelize: got {len(points_per_sweep)} sweeps, the grid has "
            f"num_sweeps={grid.num_sweeps}"
        )
    _, rows, cols = grid.shape
    nz = grid.height_bins
    flat: list[np.ndarray] = []
    for s, pts in enumerate(points_per_sweep):
        pts = np.asarray(pts)
        if pts.size == 0:
            continue
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise DataError(f"voxelize: sweep {s} points must be (N, 3), got shape {pts.shape}")
        i, j, k, ok = _voxel_index(pts, grid)
        i, j, k = (take_rows(v, ok).astype(np.int64) for v in (i, j, k))
        flat.append(((s * nz + k) * rows + i) * cols + j)
    if not flat:
        return np.zeros((0, 3), dtype=np.int64)
    lin = sorted_unique(np.concatenate(flat))
    ch, rem = np.divmod(lin, rows * cols)
    row, col = np.divmod(rem, cols)
    return np.stack([ch, row, col], axis=1)


def voxelize_torch(points: torch.Tensor, cloud: torch.Tensor, grid: VoxelGrid) -> torch.Tensor:
    """Occupied voxels of a batch of sweep stacks, as torch ops on the points' device.

    The index arithmetic of :func:`voxelize` (float64, half-open cells), so each sample's voxels
    equal ``voxelize`` of its sweeps, and the result equals the CPU path's collated ``voxels``.

    Args:
        points: ``(N, 3) float32`` points in their sample's current ego frame, metres.
        cloud: ``(N,) int64`` ``sample * grid.num_sweeps + sweep`` of each point (sweep 0 the
            current one).
        grid: the voxel grid.

    Returns:
        ``(K, 4) int64`` unique ``[sample, channel, row, col]`` sorted lexicographically, on
        ``points.device``. Points outside the grid are dropped.
    """
    lin, inside = linear_voxel_index_torch(points, cloud, grid)
    return voxels_from_linear_torch(lin[inside], grid)


def linear_voxel_index_torch(points: torch.Tensor, cloud: torch.Tensor, grid: VoxelGrid):
    """Batch-linear voxel index of each point, and which points are in the grid (torch).

    Args:
        points: ``(N, 3) float32`` points in their sample's current ego frame, metres.
        cloud: ``(N,) int64`` ``sample * grid.num_sweeps + sweep``.
        grid: the voxel grid.

    Returns:
        ``lin (N,) int64`` ``((cloud * height_bins + k) * H + i) * W + j``, which is
        ``((sample * C + channel) * H + row) * W + col`` (meaningless where not inside), and
        ``inside (N,) bool``.
    """
    import torch

    p = points[:, :3].double()
    r = grid.region
    i = torch.floor((p[:, 0] - r.x_min) / grid.bev_step)
    j = torch.floor((p[:, 1] - r.y_min) / grid.bev_step)
    k = torch.floor((p[:, 2] - grid.z_min) / grid.z_step)
    _, rows, cols = grid.shape
    nz = grid.height_bins
    inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols) & (k >= 0) & (k < nz)
    lin = ((cloud * nz + k.long()) * rows + i.long()) * cols + j.long()
    return lin, inside


def voxels_from_linear_torch(lin: torch.Tensor, grid: VoxelGrid,
                             sorted_unique: bool = False) -> torch.Tensor:
    """``(K, 4) int64`` unique sorted ``[sample, channel, row, col]`` from ``(N,)`` linear indices
    of :func:`linear_voxel_index_torch` (all in the grid); ``sorted_unique``: ``lin`` is already
    sorted and free of duplicates."""
    import torch

    c, rows, cols = grid.shape
    if not sorted_unique:
        lin = torch.unique(lin, sorted=True)
    plane = rows * cols
    sample, rem = torch.div(lin, c * plane, rounding_mode="floor"), lin % (c * plane)
    ch, rem = torch.div(rem, plane, rounding_mode="floor"), rem % plane
    row, col = torch.div(rem, cols, rounding_mode="floor"), rem % cols
    return torch.stack([sample, ch, row, col], dim=1)


def densify(voxels, batch_size: int, grid: VoxelGrid, channels_last: bool = False):
    """Dense binary BEV images from occupied-voxel indices, on the voxels' device.

    Args:
        voxels: ``(K, 4) int64`` torch tensor ``[sample, channel, row, col]`` (the batch's
            ``voxels``).
        batch_size: B.
        grid: the voxel grid of the batch.
        channels_last: lay the result out as ``torch.channels_last`` (NHWC in memory), which
            cuDNN's fastest mixed-precision convolutions want; built in that layout directly, no
            copy. The values are the same.

    Returns:
        ``(B, C, H, W) float32`` tensor on ``voxels.device``, 1 where a voxel is occupied, else 0.
    """
    import torch

    c, h, w = grid.shape
    out = torch.zeros(batch_size * c * h * w, dtype=torch.float32, device=voxels.device)
    if voxels.numel():
        v = voxels.long()
        if channels_last:
            lin = ((v[:, 0] * h + v[:, 2]) * w + v[:, 3]) * c + v[:, 1]
        else:
            lin = ((v[:, 0] * c + v[:, 1]) * h + v[:, 2]) * w + v[:, 3]
        out[lin] = 1.0
    if channels_last:
        return out.view(batch_size, h, w, c).permute(0, 3, 1, 2)
    return out.view(batch_size, c, h, w)
