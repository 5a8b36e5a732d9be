"""Multi-sweep stacking with ego-motion compensation.

The detector sees the current sweep and the ``num_sweeps - 1`` previous sweeps of the same log
(adjacent frames ``t, t-1, ..., t-4``, whatever the training ``frame_stride``), each moved into the
current ego frame with the poses::

    ego_t_from_ego_{t-k} = inverse(world_from_ego_t) @ world_from_ego_{t-k}

so static structure lines up across sweeps and moving objects leave a trail. At the start of a log
the missing past sweeps are empty (no padding by repetition: a repeated sweep would look static).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from oyster._arrays import take_rows
from oyster.errors import DataError
from oyster.geometry.transforms import invert_rigid, transform_points
from oyster.structures import Frame

if TYPE_CHECKING:
    import torch


def sweep_indices(index: int, num_sweeps: int) -> list[int | None]:
    """Frame indices of the sweeps stacked for frame ``index``: ``[index, index-1, ...]``.

    Indices before the start of the log are ``None`` (empty sweeps).
    """
    return [index - k if index - k >= 0 else None for k in range(num_sweeps)]


def ego_from_past(current_pose: np.ndarray, past_pose: np.ndarray) -> np.ndarray:
    """``(4, 4) float64`` transform taking points of a past ego frame into the current ego frame.

    Both poses are ``world_from_ego``.
    """
    return invert_rigid(current_pose) @ np.asarray(past_pose, dtype=np.float64)


def apply_pose(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(N, 3) float32`` points moved by a ``(4, 4)`` pose, computed in float64."""
    return transform_points(pose, np.asarray(points, dtype=np.float32))


def preimage_bounds(
    transform: np.ndarray, lo: Sequence[float], hi: Sequence[float], margin: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box, in a past ego frame, holding every point that ``transform`` moves
    into the box ``[lo, hi]`` of the current ego frame.

    The preimage of a box under a rigid motion is the convex hull of its 8 moved-back corners, so
    their axis-aligned bounds contain it; ``margin`` (metres) covers float32 rounding. Points
    outside can be left out before stacking without changing any voxel.

    Args:
        transform: ``(4, 4) float64`` ``ego_t_from_ego_{t-k}``.
        lo, hi: ``(3,)`` the box's lower and upper corner in the current ego frame, metres.
        margin: grown on every side, metres.

    Returns:
        ``(lo, hi)``: ``(3,) float64`` corners in the past ego frame.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    corners = np.stack(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij"), -1).reshape(-1, 3)
    back = transform_points(invert_rigid(transform), corners)
    return back.min(axis=0) - margin, back.max(axis=0) + margin


def stack_sweeps(
    frames: Sequence[Frame | None], keep: Sequence[np.ndarray | None] | None = None
) -> list[np.ndarray]:
    """Points of each sweep in the ego frame of ``frames[0]``.

    Args:
        frames: the current frame first, then the previous ones (``None`` = missing, e.g. before the
            start of the log). All must come from the same log.
        keep: optional ``(N_s,) bool`` mask per frame (e.g. from ray dropping), applied before the
            transform; ``None`` entries keep every point.

    Returns:
        ``len(frames)`` arrays ``(N_s, 3) float32`` in the current ego frame, metres; missing sweeps
        are ``(0, 3)``.
    """
    if not frames or frames[0] is None:
        raise DataError("stack_sweeps: the current frame (frames[0]) is missing")
    current = frames[0]
    out: list[np.ndarray] = []
    for k, frame in enumerate(frames):
        if frame is None:
            out.append(np.zeros((0, 3), dtype=np.float32))
            continue
        if frame.log_id != current.log_id:
            raise DataError(
                f"stack_sweeps: sweep {k} is from log {frame.log_id!r} (frame {frame.index}), "
                f"the current frame from log {current.log_id!r} (frame {current.index})"
            )
        pts = frame.points
        mask = keep[k] if keep is not None else None
        if mask is not None:
            pts = take_rows(pts, np.asarray(mask))
        if k == 0:
            out.append(np.ascontiguousarray(pts, dtype=np.float32))
        else:
            out.append(apply_pose(ego_from_past(current.pose, frame.pose), pts))
    return out


def apply_poses_torch(
    transforms: torch.Tensor, points: torch.Tensor, cloud: torch.Tensor
) -> torch.Tensor:
    """Move many sweeps at once, each by its own pose, as torch ops on the points' device.

    The arithmetic of :func:`oyster.geometry.transforms.transform_points` (float64, one multiply
    and one add per term, in the same order, no fused multiply-add), so the float32 results are
    identical to :func:`stack_sweeps`', on CPU and on CUDA.

    Args:
        transforms: ``(P, 4, 4) float64`` ``ego_t_from_ego_{t-k}`` per sweep (identity for the
            current sweep).
        points: ``(N, 3) float32`` points, each in its own sweep's ego frame, metres.
        cloud: ``(N,) int64`` the sweep of each point, indexing ``transforms``.

    Returns:
        ``(N, 3) float32`` points in the current ego frame.
    """
    import torch

    t = transforms.double()
    cols = [points[:, c].double() for c in range(3)]
    out = torch.empty_like(points[:, :3])

    def entry(r: int, c: int) -> torch.Tensor:  # (N,) the entry of each point's transform
        return t[:, r, c].index_select(0, cloud)

    for r in range(3):  # the 3 x 4 matrix entries, not the points
        acc = entry(r, 3) + entry(r, 0) * cols[0]
        for c in (1, 2):
            acc = acc + entry(r, c) * cols[c]
        out[:, r] = acc
    return out
