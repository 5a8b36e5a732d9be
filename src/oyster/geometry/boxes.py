"""Box corners and point-in-box tests for BEV boxes ``(N, 5) [x, y, l, w, yaw]``.

Every public function accepts numpy arrays or torch tensors (CPU or CUDA, float32 or float64) and
returns the same kind. The corners are written once, against the array namespace of
:mod:`oyster.geometry._kind` (numpy for CPU data without gradient, else torch); the point-in-box
tests in torch (``_*_t`` functions, tensors in and out), on threads sized to the work.

:data:`CORNER_SIGNS` and :func:`box_corners` are the one definition of the corner order in the
package: the IoU kernel, the refinement's corner anchoring and the pictures all use them.
"""

from __future__ import annotations

from types import SimpleNamespace

import torch

from oyster.geometry._kind import (
    Array,
    as_arrays,
    as_tensors,
    check_boxes,
    check_points,
    cpu_threads,
)

# Point-in-box work is chunked over points so that one chunk holds at most this many (point, box)
# pairs (a few tens of MB of temporaries), whatever P * M is.
PAIRS_PER_CHUNK = 1 << 22

# Corner signs in the box frame (along heading, across it): front-left, rear-left, rear-right,
# front-right, i.e. counter-clockwise starting at (+l/2, +w/2). Index k is corner k of
# :func:`box_corners`.
CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))


def _corners(xp: SimpleNamespace, bev: Array) -> Array:
    """``(N, 5)`` boxes -> ``(N, 4, 2)`` corners in the backend ``xp`` (differentiable in torch)."""
    signs = xp.constant(CORNER_SIGNS, bev)  # (4, 2)
    half = 0.5 * bev[:, None, 2:4] * signs  # (N, 4, 2) offsets in the box frame
    c, s = xp.cos(bev[:, 4:5]), xp.sin(bev[:, 4:5])  # (N, 1)
    x = bev[:, None, 0] + c * half[..., 0] - s * half[..., 1]
    y = bev[:, None, 1] + s * half[..., 0] + c * half[..., 1]
    return xp.stack((x, y), -1)


def box_corners(bev: Array) -> Array:
    """Corners of BEV boxes.

    Args:
        bev: ``(N, 5)`` float: x, y, l, w, yaw (metres, radians; yaw counter-clockwise from +x).

    Returns:
        ``(N, 4, 2)`` same kind and dtype: x, y of front-left, rear-left, rear-right, front-right,
        i.e. counter-clockwise starting at ``(+l/2, +w/2)`` in the box frame
        (:data:`CORNER_SIGNS`).
    """
    kind, xp, (b,) = as_arrays(bev, names=("bev",))
    return kind.out(_corners(xp, check_boxes(b, "bev")))


def _local_xy(xy: torch.Tensor, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(P, 2)`` points in the frames of ``(M, 5)`` boxes: ``(P, M)`` along and across heading."""
    dx = xy[:, None, 0] - bev[None, :, 0]
    dy = xy[:, None, 1] - bev[None, :, 1]
    c, s = torch.cos(bev[:, 4]), torch.sin(bev[:, 4])
    return c * dx + s * dy, c * dy - s * dx


def _inside_chunk(xy: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
    u, v = _local_xy(xy, bev)
    return (u.abs() <= 0.5 * bev[:, 2]) & (v.abs() <= 0.5 * bev[:, 3])


def _chunk_size(m: int) -> int:
    return max(1, PAIRS_PER_CHUNK // max(m, 1))


def points_in_boxes_t(points: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
    """Tensor version of :func:`points_in_boxes`: ``(P, M)`` bool."""
    xy = points[:, :2]
    step = _chunk_size(bev.shape[0])
    with cpu_threads(xy.device, min(xy.shape[0], step) * bev.shape[0]):
        if xy.shape[0] <= step:
            return _inside_chunk(xy, bev)
        return torch.cat(
            [_inside_chunk(xy[i : i + step], bev) for i in range(0, xy.shape[0], step)]
        )


def points_in_boxes(points: Array, bev: Array) -> Array:
    """Which points lie inside which boxes, in BEV (z ignored), boundary inclusive.

    Args:
        points: ``(P, >=2)`` float, x, y first (ego frame, metres).
        bev: ``(M, 5)`` boxes.

    Returns:
        ``(P, M)`` bool, same kind as the inputs (torch if either input is a tensor).
    """
    kind, (p, b) = as_tensors(points, bev, names=("points", "bev"))
    return kind.out(points_in_boxes_t(check_points(p, "points"), check_boxes(b, "bev")))


def points_in_boxes_index(points: Array, bev: Array) -> Array:
    """Index of the first box containing each point, ``-1`` if none.

    Memory stays bounded: the ``(P, M)`` test is done in chunks of points, never all at once.

    Args:
        points: ``(P, >=2)`` float, x, y first.
        bev: ``(M, 5)`` boxes.

    Returns:
        ``(P,)`` int64, same kind as the inputs.
    """
    kind, (p, b) = as_tensors(points, bev, names=("points", "bev"))
    p, b = check_points(p, "points"), check_boxes(b, "bev")
    out = torch.full((p.shape[0],), -1, dtype=torch.int64, device=p.device)
    if b.shape[0] == 0:
        return kind.out(out)
    step = _chunk_size(b.shape[0])
    with cpu_threads(p.device, min(p.shape[0], step) * b.shape[0]):
        for i in range(0, p.shape[0], step):
            inside = _inside_chunk(p[i : i + step, :2], b)
            # argmax over a bool row returns the first True; rows with none are reset to -1
            first = inside.to(torch.uint8).argmax(dim=1)
            out[i : i + step] = torch.where(inside.any(dim=1), first, torch.full_like(first, -1))
    return kind.out(out)
