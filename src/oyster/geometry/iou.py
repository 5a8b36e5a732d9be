"""Exact rotated BEV IoU (convex polygon intersection) and the appendix's aligned IoU.

The intersection of two rectangles A and B is convex, and by Green's theorem its area is half the
sum of cross(p, dp) along its boundary, which consists of A's edges clipped to B and B's edges
clipped to A. Each clipped edge p + t e, t in [t0, t1], contributes (t1 - t0) cross(p, e) / 2, and
Liang-Barsky gives [t0, t1] with a few comparisons: no vertex list, no sorting, a fixed number of
batched array operations over pairs. It is computed in A's own frame (A centred at the origin,
axis-aligned), which keeps float32 accurate for boxes far from the ego origin. The area is a
continuous, piecewise smooth function of the box parameters, so autograd gives useful gradients
(finite for identical and for disjoint boxes).

Every public function accepts numpy arrays or torch tensors (CPU or CUDA, float32 or float64) and
returns the same kind. The kernel is written once against the array namespace of
:mod:`oyster.geometry._kind`: CPU data without gradient runs in numpy (single-threaded, ~1 µs per
operation), CUDA tensors and tensors that need a gradient in torch (on the CPU inside
:func:`~oyster.geometry._kind.cpu_threads`). Both run the same operations in the same dtype.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from types import SimpleNamespace

import numpy as np
import torch

from oyster.errors import DataError
from oyster.geometry._kind import (
    Array,
    as_arrays,
    backend_of,
    check_boxes,
    check_points,
    on_tensors,
    threads_for,
)
from oyster.geometry.boxes import CORNER_SIGNS

# Float32 pairs handled by one call of the intersection kernel on the CPU (float64: half as many),
# so that its ~25 live temporaries of up to (16, K) elements stay in a core's L2 cache. Measured
# on the 2-core development machine: 4096 float32 / 2048 float64 pairs per call run at ~0.2 /
# ~0.35 µs per pair, 2-3x faster than 65536 pairs per call, whose temporaries stream through memory.
KERNEL_PAIRS = 1 << 12
# The same on a GPU, where big launches are what is fast.
KERNEL_PAIRS_CUDA = 1 << 16
# Box pairs pre-filtered at once in :func:`bev_iou` (bounds memory for large N * M).
FILTER_PAIRS = 1 << 22

# Tolerance, in units of machine epsilon times the pair's coordinate scale, for deciding that an
# edge is parallel to (or lies on) an edge of the other box despite rounding. It only takes
# decisions; clip points are never moved by it.
_TOL_ULPS = 16.0


@functools.lru_cache(maxsize=16)
def _corner_signs(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """``(4, 1)`` signs of the corners' x and y in the box frame, counter-clockwise (cached)."""
    # Never cache an inference tensor: a first call under torch.inference_mode (prediction)
    # would make every later training step fail ("Inference tensors cannot be saved for
    # backward") in the same process, as in a self-training loop.
    with torch.inference_mode(False):
        s = torch.tensor(CORNER_SIGNS, dtype=dtype, device=device)
        return s[:, 0:1].contiguous(), s[:, 1:2].contiguous()


@functools.lru_cache(maxsize=4)
def _corner_signs_np(dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(CORNER_SIGNS, dtype=dtype)
    return s[:, 0:1].copy(), s[:, 1:2].copy()


def _signs(xp: SimpleNamespace, like: Array) -> tuple[Array, Array]:
    if xp.is_numpy:
        return _corner_signs_np(like.dtype)
    return _corner_signs(like.dtype, like.device)


def _intersection_kernel(xp: SimpleNamespace, a: Array, b: Array, iou: bool = False) -> Array:
    """Intersection area (or IoU if ``iou``) of ``a[i]`` with ``b[i]``; ``(K, 5)`` each -> ``(K,)``.

    Green's theorem: the area of the convex set A n B is ``1/2`` the sum of ``cross(p, dp)``
    along its boundary, which is made of A's edges clipped to B and B's edges clipped to A. A
    segment ``p + t e`` clipped to ``[t0, t1]`` contributes ``1/2 (t1 - t0) cross(p, e)``. An edge
    of B lying on an edge of A with the same direction is the same boundary piece twice: only A's
    copy counts. (Opposite directions, boxes touching from outside, cancel.)

    Arrays are ``(group, axis, edge, K pairs)``: group 0 is A's edges in B's frame (clipped to B's
    slabs), group 1 B's edges in A's frame (clipped to A's); pairs last so that every operation
    runs over contiguous memory. A rectangle centred at ``C`` with half-edge vectors ``X`` (along
    its length) and ``Y`` has corners ``C + sx X + sy Y`` (:data:`CORNER_SIGNS`) and edges
    ``-2X, -2Y, 2X, 2Y``; both groups are written this way, which keeps the operation count (it
    is what a call on a few boxes costs) at ~80.
    """
    rows_a, rows_b = xp.rows(a), xp.rows(b)  # (5, K)
    ha, hb = 0.5 * rows_a[2:4], 0.5 * rows_b[2:4]  # half length, half width (2, K)
    hax, hay, hbx, hby = ha[0], ha[1], hb[0], hb[1]
    angles = xp.stack((rows_a[4], rows_b[4] - rows_a[4]))
    cos, sin = xp.cos(angles), xp.sin(angles)
    ca, cb, sa, sb = cos[0], cos[1], sin[0], sin[1]
    # B's centre in A's frame (A: centred at the origin, axis-aligned), and A's centre in B's
    d = rows_b[0:2] - rows_a[0:2]
    cx, cy = ca * d[0] + sa * d[1], ca * d[1] - sa * d[0]
    cax, cay = -(cb * cx + sb * cy), sb * cx - cb * cy
    with xp.no_grad():  # tolerances carry no gradient
        tol = (_TOL_ULPS * xp.eps(a)) * (xp.abs(cx) + xp.abs(cy) + (hax + hay + hbx + hby))

    # half-edge vectors D (group, axis, X or Y, K): A's in B's frame, B's in A's frame
    half = xp.cat((ha, hb))  # (4, K): hax, hay, hbx, hby
    hcb, hsb = cb * half, sb * half
    dv = xp.stack((hcb[0], hsb[1], -hsb[0], hcb[1], hcb[2], -hsb[3], hsb[2], hcb[3]))
    dv = dv.reshape(2, 2, 2, -1)
    centre = xp.stack((cax, cay, cx, cy)).reshape(2, 2, 1, -1)
    sx, sy = _signs(xp, a)
    p = centre + sx * dv[:, :, 0:1] + sy * dv[:, :, 1:2]  # corners (group, axis, 4, K)
    # Liang-Barsky: p + t e stays in the slab |x| <= h for t between (-h - p) / e and (h - p) / e
    # (differences first: p is often within rounding of h), with e = -2D for edges 0, 1 and 2D for
    # edges 2, 3
    h = xp.stack((hb, ha))[:, :, None]  # (group, axis, 1, K): the other box's half extents
    ok = xp.abs(dv) > 0.5 * tol  # |e| > tol: not parallel to the slab
    inv = 0.5 / xp.where(ok, dv, 1.0)
    w = xp.cat((-inv, inv), 2)  # 1 / e per edge
    t1, t2 = ((-h) - p) * w, (h - p) * w
    enter = xp.minimum(t1, t2).reshape(2, 2, 2, 2, -1)  # (group, axis, sign, X/Y, K)
    leave = xp.maximum(t1, t2).reshape(2, 2, 2, 2, -1)
    nok = ~ok[:, :, None]  # (group, axis, 1, X/Y, K)
    if not xp.cheap_branch(a) or bool(nok.any()):
        # A segment parallel to a slab is kept whole if it starts within tol of it, else dropped.
        # B's edge lying on A's edge line with the same direction is dropped too (A's copy
        # counts): on x = +-hax A's edge runs along +-y, on y = +-hay along -+x.
        with xp.no_grad():
            p5 = p.reshape(2, 2, 2, 2, -1)
            h5 = h[:, :, None]
            outside = xp.abs(p5) > h5 + tol
            online = xp.abs(xp.abs(p5[1]) - h5[1]) <= 2.0 * tol
            turned = xp.stack((dv[1, 1], -dv[1, 0]))  # per axis, the other component of B's D
            same = p5[1] * xp.stack((-turned, turned), 1) > 0.0
            outside[1] = outside[1] | (online & same & nok[1])
            drop = nok & outside
        enter = xp.where(drop, 2.0, xp.where(nok, -1.0, enter))
        leave = xp.where(drop, -1.0, xp.where(nok, 2.0, leave))
    lo = xp.clip_min(xp.maximum(enter[:, 0], enter[:, 1]), 0.0)
    hi = xp.clip_max(xp.minimum(leave[:, 0], leave[:, 1]), 1.0)
    frac = xp.clip_min(hi - lo, 0.0).reshape(2, 4, -1)  # (group, edge, K)

    # A's edges, in A's frame, all have cross(p, e) = 2 hax hay. B's edge k from C + sx X + sy Y:
    # cross(p, e) / 2 = cross(X, Y) -+ cross(C, X) or cross(C, Y), with cross(X, Y) = hbx hby,
    # cross(C, X) = hbx cay and cross(C, Y) = -hby cax (A's centre (cax, cay) in B's frame).
    fa, fb = frac[0], frac[1]
    area_a_part = fa.sum(0) * (hax * hay)
    area_b_part = (
        (hbx * hby) * fb.sum(0) + (hbx * cay) * (fb[2] - fb[0]) - (hby * cax) * (fb[3] - fb[1])
    )
    # the bounds 0 <= inter <= min(area) also make degenerate (zero-area) boxes exactly 0
    area_a, area_b = rows_a[2] * rows_a[3], rows_b[2] * rows_b[3]
    inter = xp.minimum(
        xp.clip_min(area_a_part + area_b_part, 0.0), xp.minimum(area_a, area_b)
    )
    return _iou_from_areas(xp, inter, area_a, area_b) if iou else inter


def _iou_from_areas(xp: SimpleNamespace, inter: Array, area_a: Array, area_b: Array) -> Array:
    # 0 <= inter <= min(area_a, area_b), so union = 0 only when inter = 0 too: IoU 0, never NaN
    union = xp.clip_min(area_a + area_b - inter, float(xp.finfo(inter).tiny))
    return xp.clip_max(inter / union, 1.0)


def _paired(xp: SimpleNamespace, a: Array, b: Array, iou: bool) -> Array:
    """The kernel over chunks of ``KERNEL_PAIRS`` float32 (half as many float64) pairs on the CPU,
    ``KERNEL_PAIRS_CUDA`` on a GPU."""
    step = max(1, KERNEL_PAIRS * 4 // xp.itemsize(a)) if xp.cheap_branch(a) else KERNEL_PAIRS_CUDA
    k = a.shape[0]
    with threads_for(xp, a, 16 * min(k, step)):
        if k <= step:
            return _intersection_kernel(xp, a, b, iou)
        return xp.cat(
            [_intersection_kernel(xp, a[i : i + step], b[i : i + step], iou)
             for i in range(0, k, step)]
        )


def intersection_area_paired_t(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Tensor version of :func:`intersection_area_paired` (differentiable)."""
    return on_tensors(lambda xp, x, y: _paired(xp, x, y, False), a, b)


def bev_iou_paired_t(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Tensor version of :func:`bev_iou_paired` (differentiable)."""
    return on_tensors(lambda xp, x, y: _paired(xp, x, y, True), a, b)


def _check_paired(a: Array, b: Array) -> tuple[Array, Array]:
    a, b = check_boxes(a, "a"), check_boxes(b, "b")
    if a.shape[0] != b.shape[0]:
        raise DataError(
            "geometry: paired boxes need the same count, "
            f"got a {tuple(a.shape)}, b {tuple(b.shape)}"
        )
    return a, b


def intersection_area_paired(a: Array, b: Array) -> Array:
    """BEV intersection area of box ``a[i]`` with box ``b[i]``.

    Args:
        a, b: ``(N, 5)`` boxes [x, y, l, w, yaw] (metres, radians).

    Returns:
        ``(N,)`` square metres, same kind and dtype; differentiable in torch.
    """
    kind, xp, (ta, tb) = as_arrays(a, b, names=("a", "b"))
    return kind.out(_paired(xp, *_check_paired(ta, tb), iou=False))


def bev_iou_paired(a: Array, b: Array) -> Array:
    """Rotated BEV IoU of box ``a[i]`` with box ``b[i]``.

    Args:
        a, b: ``(N, 5)`` boxes [x, y, l, w, yaw].

    Returns:
        ``(N,)`` in [0, 1], same kind and dtype. In torch it is differentiable (autograd through the
        intersection polygon), with finite gradients for identical and for disjoint boxes. A pair
        whose union has zero area (two degenerate boxes) has IoU 0.
    """
    kind, xp, (ta, tb) = as_arrays(a, b, names=("a", "b"))
    return kind.out(_paired(xp, *_check_paired(ta, tb), iou=True))


def _aabb_half(xp: SimpleNamespace, bev: Array) -> tuple[Array, Array]:
    """``(N,)`` x and y half-extents of each box's axis-aligned bounding box (slightly padded)."""
    c, s = xp.abs(xp.cos(bev[:, 4])), xp.abs(xp.sin(bev[:, 4]))
    hl, hw = 0.5 * bev[:, 2], 0.5 * bev[:, 3]
    # pad by a relative 1e-6 so rounding in cos/sin can never drop a truly overlapping pair
    pad = 1.0 + 1e-6
    return (c * hl + s * hw) * pad, (s * hl + c * hw) * pad


def candidate_pairs_by_aabb(
    a: Array, b: Array, upper: bool = False
) -> Iterator[tuple[Array, Array]]:
    """Yield, block by block, index pairs ``(i, j)`` whose axis-aligned bounding boxes overlap.

    An exact pre-filter for rotated IoU (touching counts as overlapping): rectangles whose bounding
    boxes are disjoint cannot intersect. Each block covers rows of ``a`` holding at most
    ``FILTER_PAIRS`` pairs, so memory stays bounded. ``upper=True`` (``a`` against itself) keeps
    only ``i < j``.

    Args:
        a: ``(N, 5)`` boxes, numpy array or tensor; b: ``(M, 5)`` boxes of the same kind.

    Yields:
        Two ``(K,)`` int64 index arrays per block (numpy for numpy input, else tensors on ``a``'s
        device), in row-major order.
    """
    xp = backend_of(a)
    n, m = a.shape[0], b.shape[0]
    with xp.no_grad():
        hx, hy = _aabb_half(xp, a if upper else xp.cat((a, b)))  # one pass over both sets
        hax, hay = hx[:n], hy[:n]
        hbx, hby = (hax, hay) if upper else (hx[n:], hy[n:])
        ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
        rows = max(1, FILTER_PAIRS // max(m, 1))
        for r0 in range(0, n, rows):
            r1 = min(n, r0 + rows)
            # |dx| - half_a <= half_b, per axis
            near = xp.abs(ax[r0:r1, None] - bx) - hax[r0:r1, None] <= hbx
            near &= xp.abs(ay[r0:r1, None] - by) - hay[r0:r1, None] <= hby
            if upper:  # keep j > i, i.e. column - row >= r0 + 1 within the block
                near = xp.triu_(near, r0 + 1)
            ii, jj = xp.nonzero(near)
            yield ii + r0, jj


def _bev_iou(xp: SimpleNamespace, a: Array, b: Array) -> Array:
    out = xp.zeros((a.shape[0], b.shape[0]), a)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return out
    with threads_for(xp, a, min(a.shape[0] * b.shape[0], FILTER_PAIRS)):
        for ii, jj in candidate_pairs_by_aabb(a, b):
            if ii.shape[0]:
                out[ii, jj] = _paired(xp, a[ii], b[jj], True)
    return out


def bev_iou_t(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Tensor version of :func:`bev_iou`."""
    return on_tensors(_bev_iou, a, b)


def bev_iou(a: Array, b: Array) -> Array:
    """Pairwise exact rotated BEV IoU.

    Pairs whose axis-aligned bounding boxes do not overlap are skipped (IoU 0, exact); the others go
    through the polygon intersection kernel, in chunks so memory stays bounded for large ``N * M``.

    Args:
        a: ``(N, 5)`` boxes [x, y, l, w, yaw] (metres, radians).
        b: ``(M, 5)`` boxes.

    Returns:
        ``(N, M)`` in [0, 1], same kind as the inputs (torch if either is a tensor), promoted dtype.
        Touching boxes give 0; a pair whose union has zero area gives 0.
    """
    kind, xp, (ta, tb) = as_arrays(a, b, names=("a", "b"))
    return kind.out(_bev_iou(xp, check_boxes(ta, "a"), check_boxes(tb, "b")))


def polygon_area(vertices: Array) -> Array:
    """Signed shoelace area of simple polygons given by ordered vertices.

    Args:
        vertices: ``(..., K, 2)`` x, y of each polygon's vertices in order (closing edge implied).

    Returns:
        ``(...)`` area in square metres: positive for counter-clockwise order (such as
        :func:`oyster.geometry.box_corners`), negative for clockwise. Differentiable in torch.
    """
    kind, xp, (v,) = as_arrays(vertices, names=("vertices",))
    x, y = v[..., 0], v[..., 1]
    area = 0.5 * (x * xp.roll(y, -1, -1) - y * xp.roll(x, -1, -1)).sum(-1)
    return kind.out(area)


def _aligned_iou(xp: SimpleNamespace, xy: Array, bev: Array) -> Array:
    dx = xy[:, None, 0] - bev[None, :, 0]
    dy = xy[:, None, 1] - bev[None, :, 1]
    c, s = xp.cos(bev[:, 4]), xp.sin(bev[:, 4])
    along, across = c * dx + s * dy, c * dy - s * dx
    l, w = bev[:, 2], bev[:, 3]
    inter = xp.clip_min(l - xp.abs(along), 0.0) * xp.clip_min(w - xp.abs(across), 0.0)
    return _iou_from_areas(xp, inter, l * w, l * w)


def aligned_iou_t(xy: torch.Tensor, bev: torch.Tensor) -> torch.Tensor:
    """Tensor version of :func:`aligned_iou`: ``(P, 2)``, ``(M, 5)`` -> ``(P, M)``."""
    return on_tensors(_aligned_iou, xy, bev)


def aligned_iou(points_xy: Array, bev: Array) -> Array:
    """The appendix's "axis-aligned IoU" used for target assignment.

    IoU between box ``j`` and a copy of it with the same size and yaw centred at point ``i``. With
    the offset ``(dx, dy)`` rotated into the box frame,
    ``inter = max(0, l - |dx|) * max(0, w - |dy|)`` and ``union = 2 l w - inter``.

    Args:
        points_xy: ``(P, >=2)`` x, y (e.g. output-pixel centres, ego frame, metres).
        bev: ``(M, 5)`` boxes.

    Returns:
        ``(P, M)`` in [0, 1], same kind as the inputs. Zero-area boxes give 0.
    """
    kind, xp, (p, b) = as_arrays(points_xy, bev, names=("points_xy", "bev"))
    p, b = check_points(p, "points_xy")[:, :2], check_boxes(b, "bev")
    with threads_for(xp, b, p.shape[0] * b.shape[0]):
        return kind.out(_aligned_iou(xp, p, b))
