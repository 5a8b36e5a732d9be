"""Candidate searches of the online tracker (:mod:`oyster.tracking.greedy`), vectorised.

:func:`candidate_pairs_by_centre_distance`: (tracklet, detection) pairs within the matching gate;
:func:`overlap_candidates`: pairs of boxes whose BEV IoU may exceed the NMS threshold (an exact
upper bound), which ``_nms_keep`` hands to the exact IoU and the NMS walk. Both use a dense
computation for a few boxes and a sweep along x for many; with group labels, independent problems
(the passes tracked in lock-step) are searched at once and never share a pair.
"""

from __future__ import annotations

import math

import numpy as np

from oyster.geometry.pairs import upper_pairs

# Candidate searches over at most this many (a, b) pairs use the dense distance matrix (a dozen
# numpy operations); larger ones the sweep along x (no K x D matrix).
DENSE_PAIRS = 4096

# Up to this many pairs within reach, :func:`overlap_candidates` computes its bound on Python
# floats: a numpy call costs 1-3 µs whatever its size and the vectorised bound takes ~35 of them,
# while a tracker step usually has 0-3 such pairs (a pair costs ~3 µs in the loop).
SCALAR_PAIRS = 8


def candidate_pairs_by_centre_distance(
    a: np.ndarray, b: np.ndarray, radius: float,
    groups_a: np.ndarray | None = None, groups_b: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs of points of ``a`` ``(K, 2)`` and ``b`` ``(D, 2)`` within ``radius`` (metres).

    ``dist = sqrt(dx² + dy²) <= radius``, computed the same way on both paths: a dense ``(K, D)``
    distance matrix for at most :data:`DENSE_PAIRS` pairs, else a sweep along x (``b`` sorted by
    x, each point of ``a`` gets the window ``|Δx| <= radius`` by binary search, and only the pairs
    in those windows have their distance computed: O(K log D + pairs in the band)).

    Args:
        a, b: ``(K, 2)`` and ``(D, 2)`` float64 x, y.
        radius: the gate, metres.
        groups_a, groups_b: optional ``(K,)`` and ``(D,)`` int labels; only pairs with equal labels
            are returned (independent problems searched at once).

    Returns:
        ``(rows, cols, dist)``: ``(P,) int64`` indices into ``a`` and ``b`` and ``(P,) float64``
        distances, sorted by row.
    """
    k, d = len(a), len(b)
    if k == 0 or d == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    if k * d <= DENSE_PAIRS:
        dxy = a[:, None, :] - b[None, :, :]
        dist = np.sqrt((dxy * dxy).sum(axis=2))
        near = dist <= radius
        if groups_a is not None:
            near &= groups_a[:, None] == groups_b[None, :]
        rows, cols = np.nonzero(near)
        return rows, cols, dist[rows, cols]
    return _sweep_pairs(a, b, radius, groups_a, groups_b)


def _sweep_pairs(a: np.ndarray, b: np.ndarray, radius: float,
                 groups_a: np.ndarray | None, groups_b: np.ndarray | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`candidate_pairs_by_centre_distance` by a sweep along x.

    With groups, the sweep key is x shifted by group × :func:`_group_shift`, so one sweep serves
    every group and a window never reaches into another one. The window is slightly widened
    against rounding in the shifted key, so it holds every pair of one group within ``radius``;
    the exact distance test then decides.
    """
    k = len(a)
    if groups_a is None:
        key_a, key_b, win = a[:, 0], b[:, 0], radius
    else:
        shift = _group_shift(a[:, 0], b[:, 0], radius)
        key_a, key_b = a[:, 0] + shift * groups_a, b[:, 0] + shift * groups_b
        win = radius * (1.0 + 1e-9) + 1e-9
    order = key_b.argsort(kind="stable")
    kb = key_b[order]
    lo = kb.searchsorted(key_a - win, side="left")
    counts = kb.searchsorted(key_a + win, side="right") - lo
    end = counts.cumsum()
    rows = np.arange(k, dtype=np.int64).repeat(counts)
    # sorted positions lo[r], lo[r] + 1, ... of each row's window, for all rows at once
    cols = order[np.arange(int(end[-1]), dtype=np.int64) + (lo - end + counts).repeat(counts)]
    # per coordinate: 1-D gathers are ~5x cheaper than gathering (P, 2) rows; dx² + dy² is the
    # dense path's sum, so both paths round alike
    dx = a[:, 0][rows] - b[:, 0][cols]
    dy = a[:, 1][rows] - b[:, 1][cols]
    dist = np.sqrt(dx * dx + dy * dy)
    keep = dist <= radius  # windows never cross groups (see _group_shift)
    return rows[keep], cols[keep], dist[keep]


def _group_shift(xa: np.ndarray, xb: np.ndarray | None, radius: float) -> float:
    """Shift of the sweep key per group, metres: beyond 2 max |x| + 4 radius, so that a window of
    one group (``|Δkey| <= radius``, widened a little) never holds a point of another. ``xb``
    None: the points ``xa`` against themselves."""
    reach = float(np.abs(xa).max())
    if xb is not None:
        reach = max(reach, float(np.abs(xb).max()))
    return 2.0 * reach + 4.0 * radius + 1.0


def overlap_candidates(bev: np.ndarray, iou: float, groups: np.ndarray | None = None
                       ) -> np.ndarray:
    """``(P, 2)`` int64 pairs ``i < j`` of boxes whose BEV IoU *may* exceed ``iou``; all others
    cannot.

    A cheap, exact upper bound on the intersection area: box ``j`` lies inside its axis-aligned
    bounding rectangle in box ``i``'s frame, so ``area(i ∩ j) <= area(i ∩ that rectangle)``, an
    axis-aligned overlap; the bound is taken in both frames and the smaller used. Since IoU =
    I / (A_i + A_j − I) grows with I, a pair whose bounded IoU is <= ``iou`` can be left out of NMS.
    The bound is exact for boxes with the same heading (the common case: one lane, one tracklet).

    Args:
        bev: ``(N, 5)`` float64 boxes.
        iou: the NMS threshold.
        groups: optional ``(N,)`` int labels; only pairs within a group are returned.
    """
    n = len(bev)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    # Per-box columns once, in one copy (1-D gathers per pair are cheaper than gathering (P, 5)
    # rows; this runs at every tracker step on a few dozen boxes, where the number of operations
    # counts).
    x, y, length, width, yaw = np.ascontiguousarray(bev[:, :5].T)
    # boxes farther apart than the sum of their half-diagonals cannot intersect
    i, j = _pairs_within_xy(x, y, 0.5 * np.hypot(length, width), groups)
    if len(i) == 0:
        return np.zeros((0, 2), np.int64)
    if len(i) <= SCALAR_PAIRS:
        maybe = _overlap_bound_few(bev, i, j, iou)
        out = np.empty((len(maybe), 2), np.int64)
        out[:, 0], out[:, 1] = i[maybe], j[maybe]
        return out
    # p, q: both orders of every pair at once, so the bound below runs once for both frames
    m = len(i)
    p, q = np.concatenate((i, j)), np.concatenate((j, i))
    cos, sin = np.cos(yaw), np.sin(yaw)
    c, s = cos[p], sin[p]
    # q's centre and axis-aligned half extents in p's frame, overlap with p's rectangle;
    # |cos|, |sin| of the relative heading from the angle-difference identities
    dx, dy = x[q] - x[p], y[q] - y[p]
    u, v = c * dx + s * dy, c * dy - s * dx
    cq, sq = cos[q], sin[q]
    cp, sp = np.abs(c * cq + s * sq), np.abs(c * sq - s * cq)
    lq, wq = length[q], width[q]
    eu = 0.5 * (cp * lq + sp * wq)
    ev = 0.5 * (sp * lq + cp * wq)
    hl, hw = 0.5 * length[p], 0.5 * width[p]
    ou = np.minimum(hl, u + eu) - np.maximum(-hl, u - eu)
    ov = np.minimum(hw, v + ev) - np.maximum(-hw, v - ev)
    bound = np.maximum(ou, 0.0) * np.maximum(ov, 0.0)
    inter = np.minimum(bound[:m], bound[m:])
    area = length * width
    union = area[i] + area[j] - inter
    # a small relative margin so float rounding in the bound never drops a pair at the threshold
    maybe = (inter > iou * union * (1.0 - 1e-9) - 1e-12).nonzero()[0]
    out = np.empty((len(maybe), 2), np.int64)
    out[:, 0], out[:, 1] = i[maybe], j[maybe]
    return out


def _overlap_bound_few(bev: np.ndarray, i: np.ndarray, j: np.ndarray, iou: float) -> list[int]:
    """The bound of :func:`overlap_candidates` for a few pairs ``(i[k], j[k])``, on Python floats
    (the same formulas, pair by pair): the positions ``k`` of the pairs whose IoU may exceed
    ``iou``. Rounding may differ from the vectorised bound in the last bit, which the relative
    margin absorbs; the exact IoU decides afterwards either way."""
    out = []
    rows_i = bev[i, :5].tolist()
    rows_j = bev[j, :5].tolist()
    pairs = enumerate(zip(rows_i, rows_j, strict=True))
    for k, ((xi, yi, li, wi, ai), (xj, yj, lj, wj, aj)) in pairs:
        ci, si, cj, sj = math.cos(ai), math.sin(ai), math.cos(aj), math.sin(aj)
        # |cos|, |sin| of the relative heading (the same in both frames)
        c, s = abs(ci * cj + si * sj), abs(ci * sj - si * cj)
        dx, dy = xj - xi, yj - yi
        # j's rectangle in i's frame, then i's in j's frame
        in_i = _aligned_overlap(ci * dx + si * dy, ci * dy - si * dx,
                                0.5 * (c * lj + s * wj), 0.5 * (s * lj + c * wj),
                                0.5 * li, 0.5 * wi)
        in_j = _aligned_overlap(-(cj * dx + sj * dy), sj * dx - cj * dy,
                                0.5 * (c * li + s * wi), 0.5 * (s * li + c * wi),
                                0.5 * lj, 0.5 * wj)
        inter = min(in_i, in_j)
        if inter > iou * (li * wi + lj * wj - inter) * (1.0 - 1e-9) - 1e-12:
            out.append(k)
    return out


def _aligned_overlap(u: float, v: float, eu: float, ev: float, hl: float, hw: float) -> float:
    """Area of the overlap of ``[-hl, hl] x [-hw, hw]`` with the rectangle of half extents
    ``eu, ev`` centred at ``(u, v)`` (square metres)."""
    ou = min(hl, u + eu) - max(-hl, u - eu)
    ov = min(hw, v + ev) - max(-hw, v - ev)
    return ou * ov if ou > 0.0 and ov > 0.0 else 0.0


def _pairs_within(xy: np.ndarray, reach: np.ndarray, groups: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``i < j`` of points ``(N, 2)`` closer than ``reach[i] + reach[j]`` (and in one group).

    All pairs for a few points, else a sweep along x (window ``2 max(reach)``) that looks only
    forward in x order (each pair once). A conservative filter: pairs at the limit are kept
    whatever the rounding (squared distances, a relative 1e-12).
    """
    return _pairs_within_xy(np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]),
                            reach, groups)


def _pairs_within_xy(x: np.ndarray, y: np.ndarray, reach: np.ndarray, groups: np.ndarray | None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_pairs_within` on the ``(N,)`` coordinate columns."""
    n = len(x)
    dense = n * (n - 1) // 2 <= DENSE_PAIRS // 2
    if dense:
        i, j = upper_pairs(n)
    else:
        radius = 2.0 * float(reach.max())
        if groups is None:
            key, win = x, radius
        else:  # one sweep for every group, as in _sweep_pairs
            key = x + _group_shift(x, None, radius) * groups
            win = radius * (1.0 + 1e-9) + 1e-9
        order = key.argsort(kind="stable")
        ks = key[order]
        start = np.arange(1, n + 1)
        counts = ks.searchsorted(ks + win, side="right") - start
        end = counts.cumsum()
        # window of sorted position r: r + 1, ..., r + counts[r]
        a = order[np.arange(n, dtype=np.int64).repeat(counts)]
        b = order[np.arange(int(end[-1]), dtype=np.int64) + (start - end + counts).repeat(counts)]
        i, j = np.minimum(a, b), np.maximum(a, b)
    dx, dy = x[i] - x[j], y[i] - y[j]
    limit = reach[i] + reach[j]
    keep = dx * dx + dy * dy < limit * limit * (1.0 + 1e-12)
    if groups is not None and dense:  # (sweep windows never cross groups)
        keep &= groups[i] == groups[j]
    keep = keep.nonzero()[0]
    return i[keep], j[keep]


def _nms_keep(bev: np.ndarray, scores: np.ndarray, iou: float, groups: np.ndarray | None
              ) -> np.ndarray | None:
    """Indices of the boxes kept by rotated NMS at ``iou``, run within each group independently.

    Only boxes in a pair whose IoU may exceed ``iou`` (:func:`overlap_candidates`, pairs within a
    group) can be suppressed or suppress: their exact IoU comes from one
    :func:`oyster.geometry.bev_iou_paired` call and :func:`oyster.geometry.nms.nms_over_pairs`
    walks the score order, which gives what :func:`oyster.geometry.rotated_nms` would give on all
    of them (groups never interact: they share no pair). ``groups``: ``(N,)`` group of each box
    (None: one group). Returns None when every box is kept (no candidate pair).
    """
    pairs = overlap_candidates(bev, iou, groups)
    if len(pairs) == 0:
        return None
    from oyster.geometry import bev_iou_paired
    from oyster.geometry.nms import nms_over_pairs

    pair_iou = bev_iou_paired(bev[pairs[:, 0]], bev[pairs[:, 1]])
    return nms_over_pairs(scores, pairs, pair_iou, iou).nonzero()[0]
