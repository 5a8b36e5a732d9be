"""The device path of the data pipeline: a :class:`~oyster.data.batch.PointsBatch` of raw sweeps
→ the :class:`~oyster.data.batch.SweepBatch` the detector trains on, as torch ops on the batch's
device (GPU when training on one; CPU works too, e.g. in tests).

Per batch, for all samples and sweeps at once (no loop over points):

1. motion compensation: each point is moved by its sweep's ``ego_t_from_ego_{t-k}``
   (:func:`oyster.data.sweeps.apply_poses_torch`);
2. the points outside the grid are left out (dropping rays per point commutes with that);
3. ray dropping with the draws made on the CPU by the sample's seeded generator
   (:func:`oyster.data.raydrop.keep_mask_torch`), on the points in their own ego frames;
4. voxelisation: unique sorted ``[sample, channel, row, col]``
   (:func:`oyster.data.voxelize.voxels_from_linear_torch`).

This is the CPU path's order (``SweepDataset`` in ``oyster.data.dataset``) with the same
float64 arithmetic, so both give the same voxels for the same seed (``tests/test_data_device.py``).

On a CPU the batch goes through in passes of at most :data:`CPU_PASS_POINTS` points (whole sweeps
per pass): the float64 temporaries of a whole batch (millions of points) do not fit in the caches,
and streaming each elementwise op through memory made one pass ~4x slower than passes of a few
sweeps. On CUDA one pass takes the whole batch (one kernel per op, no host synchronisation until
the final ``unique``).
"""

from __future__ import annotations

import torch

from oyster.data.batch import PointsBatch, SweepBatch
from oyster.data.raydrop import keep_mask_torch
from oyster.data.sweeps import apply_poses_torch
from oyster.data.voxelize import linear_voxel_index_torch, voxels_from_linear_torch
from oyster.errors import DataError

#: Points per pass on a CPU device (about two sweeps of a 64-beam sensor).
CPU_PASS_POINTS = 1 << 18


def point_clouds(counts: torch.Tensor, num_points: int, first: int = 0) -> torch.Tensor:
    """``(N,) int64`` the sweep index (``sample * S + sweep``) of each point.

    Args:
        counts: ``(P,)`` or ``(B, S)`` points per sweep, in the points' order.
        num_points: N = ``counts.sum()``, known on the host (spares a device synchronisation).
        first: the sweep index of ``counts``' first entry (a pass over a slice of the batch).
    """
    flat = counts.reshape(-1)
    ids = torch.arange(first, first + flat.numel(), device=flat.device)
    return torch.repeat_interleave(ids, flat, output_size=num_points)


def _passes(counts: torch.Tensor, max_points: int) -> list[tuple[int, int, int, int]]:
    """``(first sweep, end sweep, first point, end point)`` of consecutive sweeps, each pass
    holding at most ``max_points`` points (or one sweep, if that sweep alone is larger)."""
    sizes = counts.reshape(-1).tolist()
    out = []
    c0 = p0 = n = 0
    for c, size in enumerate(sizes):
        if n and n + size > max_points:
            out.append((c0, c, p0, p0 + n))
            c0, p0, n = c, p0 + n, 0
        n += size
    out.append((c0, len(sizes), p0, p0 + n))
    return out


def _linear_voxels(batch: PointsBatch, c0: int, c1: int, p0: int, p1: int) -> torch.Tensor:
    """Sorted unique batch-linear voxel indices of sweeps ``[c0, c1)`` (points ``[p0, p1)``)."""
    b, s = batch.counts.shape
    points = batch.points[p0:p1]
    cloud = point_clouds(batch.counts.reshape(-1)[c0:c1], p1 - p0, first=c0)
    moved = apply_poses_torch(batch.transforms.reshape(b * s, 4, 4), points, cloud)
    lin, inside = linear_voxel_index_torch(moved, cloud, batch.grid)
    idx = torch.nonzero(inside).squeeze(1)
    if batch.drop is not None:
        keep = keep_mask_torch(points[idx], batch.beam[p0:p1][idx], cloud[idx],
                               batch.drop.reshape(b * s, -1), batch.sensor_height.reshape(-1),
                               batch.min_norm)
        idx = idx[keep]
    return torch.unique(lin[idx], sorted=True)


def voxelize_points_batch(batch: PointsBatch, max_points: int | None = None) -> SweepBatch:
    """Ray drop (when the batch has draws), motion-compensate and voxelise on ``batch.device``.

    Args:
        batch: the raw sweeps.
        max_points: points per pass (whole sweeps per pass); None: all at once on CUDA,
            :data:`CPU_PASS_POINTS` on a CPU. The result does not depend on it.

    Returns:
        the :class:`SweepBatch` of the same samples (targets, ground truth and meta passed
        through), its ``voxels`` ``(K, 4) int64`` on the batch's device.
    """
    b, s = batch.counts.shape
    grid = batch.grid
    if s != grid.num_sweeps:
        raise DataError(f"PointsBatch has {s} sweeps per sample, its grid num_sweeps="
                        f"{grid.num_sweeps}")
    n = batch.points.shape[0]
    if max_points is None:
        max_points = n if batch.device.type == "cuda" else CPU_PASS_POINTS
    if n <= max_points:
        passes = [(0, b * s, 0, n)]
    else:
        passes = _passes(batch.counts, max_points)
    # Linear indices grow with the sweep index, so the passes' sorted uniques concatenate sorted.
    lin = torch.cat([_linear_voxels(batch, *p) for p in passes])
    return SweepBatch(
        voxels=voxels_from_linear_torch(lin, grid, sorted_unique=True),
        grid=grid,
        boxes=batch.boxes,
        ignore=batch.ignore,
        gt=batch.gt,
        meta=batch.meta,
    )


__all__ = ["CPU_PASS_POINTS", "point_clouds", "voxelize_points_batch"]
