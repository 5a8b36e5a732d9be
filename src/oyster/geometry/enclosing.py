"""Smallest convex region enclosing two boxes, and the generalised IoU built on it.

For the detector's GIoU-style losses: ``GIoU = IoU - (C - U) / C`` with ``U`` the union area and
``C`` the area of the convex hull of both boxes (the tightest convex enclosure, so GIoU does not
depend on the frame, unlike an axis-aligned enclosing box). The hull of the 8 corners is found by
gift wrapping, batched over pairs: at most 8 steps, each picking, for every pair at once, the
farthest corner with all other corners on its left. The indices carry no gradient; the area is the
shoelace sum over the gathered corners, so it is differentiable in torch.
"""

from __future__ import annotations

import torch

from oyster.geometry._kind import TORCH, Array, as_tensors, cpu_threads
from oyster.geometry.boxes import _corners
from oyster.geometry.iou import _check_paired, intersection_area_paired_t

_TOL_ULPS = 16.0


def enclosing_area_paired_t(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Tensor version of :func:`enclosing_area_paired`: ``(K, 5)`` twice -> ``(K,)``.

    Torch only (on the CPU on threads sized to its ``(K, 8, 8)`` temporaries).
    """
    k = a.shape[0]
    if k == 0:
        return a.new_zeros(0)
    with cpu_threads(a.device, 64 * k):
        return _enclosing_area(a, b)


def _enclosing_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    k = a.shape[0]
    # corners relative to A's centre: float32 stays accurate far from the ego origin, and corners
    # shared by the two boxes come out (nearly) equal
    zero = torch.zeros_like(a[:, :2])
    a_local = torch.cat((zero, a[:, 2:]), dim=1)
    b_local = torch.cat((b[:, :2] - a[:, :2], b[:, 2:]), dim=1)
    pts = torch.cat((_corners(TORCH, a_local), _corners(TORCH, b_local)), dim=1)  # (K, 8, 2)
    rows = torch.arange(k, device=a.device)
    with torch.no_grad():
        p = pts.detach()
        scale = p.abs().amax(dim=(1, 2)).clamp(min=torch.finfo(p.dtype).tiny)
        length_tol = _TOL_ULPS * torch.finfo(p.dtype).eps * scale  # (K,) metres
        tol = (length_tol * scale)[:, None]  # cross products: metres x metres
        near2 = (length_tol * length_tol)[:, None]  # squared distances
        # start at the lowest x (then lowest y): always a hull vertex
        lowest = p[..., 0] == p[..., 0].amin(dim=1, keepdim=True)
        start = torch.argmin(torch.where(lowest, p[..., 1], torch.inf), dim=1)
        first = p[rows, start]
        steps = []
        cur = start
        done = torch.zeros(k, dtype=torch.bool, device=a.device)
        for _ in range(8):
            v = p - p[rows, cur][:, None, :]  # (K, 8, 2) from the current vertex
            cross = v[:, :, None, 0] * v[:, None, :, 1] - v[:, :, None, 1] * v[:, None, :, 0]
            # candidate j: every corner k on the left of (or on) the line cur -> j
            ok = (cross >= -tol[:, :, None]).all(dim=2)
            dist = (v * v).sum(dim=2)
            score = torch.where(ok & (dist > near2), dist, -1.0)
            best, nxt = score.max(dim=1)
            live = ~done & (best >= 0)
            steps.append((cur, nxt, live))
            # back at the start (or at a duplicate of it: identical boxes share corners)
            back = ((p[rows, nxt] - first) ** 2).sum(dim=1) <= near2[:, 0]
            done = done | ~live | back | (nxt == start)
            cur = torch.where(live, nxt, cur)
    area = pts.new_zeros(k)
    for cur, nxt, live in steps:
        c, n = pts[rows, cur], pts[rows, nxt]
        area = area + torch.where(live, 0.5 * (c[:, 0] * n[:, 1] - c[:, 1] * n[:, 0]), 0.0)
    return area.clamp(min=0.0)


def enclosing_area_paired(a: Array, b: Array) -> Array:
    """Area of the convex hull of box ``a[i]`` and box ``b[i]`` together.

    Args:
        a, b: ``(N, 5)`` boxes [x, y, l, w, yaw] (metres, radians).

    Returns:
        ``(N,)`` square metres, same kind and dtype; differentiable in torch. At least the union
        area; equal to it when one box contains the other.
    """
    kind, (ta, tb) = as_tensors(a, b, names=("a", "b"))
    return kind.out(enclosing_area_paired_t(*_check_paired(ta, tb)))


def bev_giou_paired_t(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Tensor version of :func:`bev_giou_paired`."""
    inter = intersection_area_paired_t(a, b)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    hull = enclosing_area_paired_t(a, b)
    tiny = torch.finfo(a.dtype).tiny
    iou = inter / union.clamp(min=tiny)
    return iou - (hull - union).clamp(min=0.0) / hull.clamp(min=tiny)


def bev_giou_paired(a: Array, b: Array) -> Array:
    """Generalised IoU of ``a[i]`` and ``b[i]`` with the convex hull as the enclosing shape.

    ``GIoU = IoU - (C - U) / C``, ``U`` the union area, ``C`` the convex hull area of both boxes.

    Returns:
        ``(N,)`` in ``(-1, 1]``, same kind and dtype; differentiable in torch (also for disjoint
        boxes, whose gradient pulls them together). Pairs of zero-area boxes give 0.
    """
    kind, (ta, tb) = as_tensors(a, b, names=("a", "b"))
    return kind.out(bev_giou_paired_t(*_check_paired(ta, tb)))
