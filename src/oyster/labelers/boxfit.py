"""L-shape box fitting: the search-based rectangle fitting of Zhang et al. (2017).

For each candidate heading ``theta`` in ``[0, pi/2)`` (step ``step`` radians) the cluster's BEV
points are projected on ``e1 = (cos, sin)`` and ``e2 = (-sin, cos)``; the enclosing rectangle
aligned with ``(e1, e2)`` is scored and the best heading wins:

* ``"area"``: minus the rectangle's area (smallest rectangle wins);
* ``"closeness"`` (default): for each axis the points' distances to the nearer of the two edges
  (the edge whose distance vector has the smaller norm), ``d_i = min(D1_i, D2_i)``, and the score
  ``sum_i 1 / max(d_i, d0)`` with ``d0 = 0.01`` m;
* ``"variance"``: minus the sum of the variances of the edge distances of the points assigned to
  each edge (``D1_i < D2_i`` → edge 1, ``D2_i < D1_i`` → edge 2).

The returned box is the rectangle at the best heading: centre, ``l >= w`` with ``l`` along the
heading, yaw wrapped to ``[-pi, pi)``. Points give no front/back, so the yaw is in ``[0, pi)``.
Ties between headings go to the smallest heading. Everything is vectorised over headings, and
:func:`fit_lshape_batch` fits many clusters at once with segment reductions (no Python loop over
clusters or points).
"""

from __future__ import annotations

import math

import numpy as np

from oyster._arrays import run_starts, take_rows
from oyster.errors import DataError
from oyster.geometry.transforms import wrap_angle

CRITERIA = ("area", "closeness", "variance")
_D0 = 0.01  # closeness floor, metres (Zhang et al. 2017)
# Headings x points evaluated at once: the block's float32 temporaries (~1.6 MB each) stay in the
# CPU cache, which makes the search ~1.7x faster than whole-array passes (same arithmetic).
_CHUNK = 400_000


def _headings(step: float) -> np.ndarray:
    if not 0 < step <= math.pi / 2:
        raise DataError(f"L-shape heading step must be in (0, pi/2] radians, got {step}")
    return np.arange(0.0, math.pi / 2 - 1e-12, step)


def _check_criterion(criterion: str) -> None:
    if criterion not in CRITERIA:
        raise DataError(f"unknown L-shape criterion {criterion!r}; choose one of {CRITERIA}")


def fit_lshape(
    points_xy: np.ndarray,
    criterion: str = "closeness",
    step: float = math.radians(1.0),
) -> np.ndarray:
    """Fit one BEV box to a cluster.

    Args:
        points_xy: ``(M, >=2)`` points (x, y first), metres, M >= 1.
        criterion: ``"area"``, ``"closeness"`` or ``"variance"``.
        step: heading search step, radians (default 1 degree).

    Returns:
        ``(5,) float64`` ``x, y, l, w, yaw`` (a degenerate cluster gives ``l`` or ``w`` = 0).
    """
    pts = np.asarray(points_xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2 or len(pts) == 0:
        raise DataError(f"fit_lshape needs (M >= 1, 2) points, got shape {pts.shape}")
    labels = np.zeros(len(pts), np.int64)
    return fit_lshape_batch(pts[:, :2], labels, 1, criterion, step)[0]


def fit_lshape_batch(
    points_xy: np.ndarray,
    labels: np.ndarray,
    n_clusters: int | None = None,
    criterion: str = "closeness",
    step: float = math.radians(1.0),
) -> np.ndarray:
    """Fit one box per cluster, all clusters at once.

    Args:
        points_xy: ``(N, >=2)`` points, metres.
        labels: ``(N,) int`` cluster id per point; ids ``< 0`` (noise) are ignored.
        n_clusters: number of clusters K (default ``labels.max() + 1``); ids ``0..K-1``.
        criterion, step: as in :func:`fit_lshape`.

    Returns:
        ``(K, 5) float64`` ``x, y, l, w, yaw`` per cluster id; rows of empty ids are NaN.
    """
    _check_criterion(criterion)
    pts = np.asarray(points_xy, dtype=np.float64)[:, :2]
    labels = np.asarray(labels, dtype=np.int64)
    if labels.shape != (len(pts),):
        raise DataError(
            f"fit_lshape_batch: labels must have shape ({len(pts)},), got {labels.shape}"
        )
    k = int(labels.max()) + 1 if n_clusters is None and len(labels) else int(n_clusters or 0)
    out = np.full((k, 5), np.nan)
    keep = (labels >= 0) & (labels < k)
    if k == 0 or not keep.any():
        return out
    if keep.all() and np.all(labels[1:] >= labels[:-1]):  # already grouped (boxes_from_clusters)
        lab, p = labels, pts
    else:
        order = np.flatnonzero(keep)
        order = order[np.argsort(labels[order], kind="stable")]
        lab, p = labels[order], take_rows(pts, order)
    starts = np.flatnonzero(run_starts(lab))
    ids = lab[starts]
    counts = np.diff(np.append(starts, len(lab)))
    # Centre each cluster first: projections stay small, so the float64 sums are accurate.
    centre = np.add.reduceat(p, starts, axis=0) / counts[:, None]
    seg = np.repeat(np.arange(len(ids)), counts)
    q = p - centre[seg]

    # The heading search runs in float32 (cluster-centred coordinates: micrometre precision, half
    # the memory traffic of the (headings x points) arrays); the final rectangle in float64.
    q32 = np.ascontiguousarray(q.T, dtype=np.float32)  # (2, N): contiguous x and y rows

    thetas = _headings(step)
    best_score = np.full(len(ids), -np.inf)
    best_theta = np.zeros(len(ids))
    per_chunk = max(1, _CHUNK // max(len(q), 1))
    work = _Workspace(min(per_chunk, len(thetas)), len(q))
    for t0 in range(0, len(thetas), per_chunk):
        th = thetas[t0 : t0 + per_chunk]
        score = _scores(q32, starts, counts, th, criterion, work)  # (T, K)
        # argmax takes the first (smallest) heading among equal scores; strict > across chunks.
        j = np.argmax(score, axis=0)
        s = score[j, np.arange(len(ids))]
        better = s > best_score
        best_score[better] = s[better]
        best_theta[better] = th[j[better]]

    c, s_ = np.cos(best_theta), np.sin(best_theta)
    c1 = q[:, 0] * c[seg] + q[:, 1] * s_[seg]
    c2 = -q[:, 0] * s_[seg] + q[:, 1] * c[seg]
    lo1, hi1 = np.minimum.reduceat(c1, starts), np.maximum.reduceat(c1, starts)
    lo2, hi2 = np.minimum.reduceat(c2, starts), np.maximum.reduceat(c2, starts)
    m1, m2 = (lo1 + hi1) / 2, (lo2 + hi2) / 2
    cx = centre[:, 0] + m1 * c - m2 * s_
    cy = centre[:, 1] + m1 * s_ + m2 * c
    len1, len2 = hi1 - lo1, hi2 - lo2
    swap = len2 > len1
    length = np.where(swap, len2, len1)
    width = np.where(swap, len1, len2)
    yaw = wrap_angle(best_theta + np.where(swap, math.pi / 2, 0.0))
    out[ids] = np.column_stack([cx, cy, length, width, yaw])
    return out


class _Workspace:
    """Reused ``(T, N) float32`` buffers of the heading search (no allocation per block)."""

    def __init__(self, n_headings: int, n_points: int) -> None:
        self.bufs = [np.empty((n_headings, n_points), np.float32) for _ in range(3)]

    def get(self, n_headings: int) -> list[np.ndarray]:
        return [b[:n_headings] for b in self.bufs]


def _scores(
    q: np.ndarray, starts: np.ndarray, counts: np.ndarray, th: np.ndarray, criterion: str,
    work: _Workspace,
) -> np.ndarray:
    """``(T, K)`` criterion value per heading and cluster (larger is better); ``q`` ``(2, N)``
    holds each cluster's points relative to the cluster's mean, sorted by cluster.

    The arithmetic is the plain expression's, operation by operation, written into reused buffers.
    """
    c, s = np.cos(th).astype(q.dtype)[:, None], np.sin(th).astype(q.dtype)[:, None]
    c1, c2, tmp = work.get(len(th))
    np.multiply(q[0], c, out=c1)  # c1 = q_x cos + q_y sin   (T, N)
    np.multiply(q[1], s, out=tmp)
    c1 += tmp
    np.multiply(q[1], c, out=c2)  # c2 = q_y cos - q_x sin
    np.multiply(q[0], s, out=tmp)
    c2 -= tmp
    lo1, hi1 = np.minimum.reduceat(c1, starts, axis=1), np.maximum.reduceat(c1, starts, axis=1)
    lo2, hi2 = np.minimum.reduceat(c2, starts, axis=1), np.maximum.reduceat(c2, starts, axis=1)
    if criterion == "area":
        return -(hi1 - lo1).astype(np.float64) * (hi2 - lo2)
    d1 = _edge_distance(c1, lo1, hi1, counts)  # in place of c1
    d2 = _edge_distance(c2, lo2, hi2, counts)  # in place of c2
    if criterion == "closeness":
        inv = np.minimum(d1, d2, out=d1)
        np.maximum(inv, np.float32(_D0), out=inv)
        np.divide(np.float32(1.0), inv, out=inv)
        return np.add.reduceat(inv, starts, axis=1, dtype=np.float64)
    # variance: points nearer edge 1 vote with d1, points nearer edge 2 with d2.
    return -(_masked_var(d1, d1 < d2, starts) + _masked_var(d2, d2 < d1, starts))


def _edge_distance(c: np.ndarray, lo: np.ndarray, hi: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearer edge of one axis, the edge chosen per cluster by the
    smaller norm of the distance vector (Zhang et al.: ``||c_max - C|| <= ||C - c_min||``),
    written over ``c``.

    ``sum (hi - c)^2 - sum (c - lo)^2 = (hi - lo) (M (hi + lo) - 2 sum c)`` and ``sum c = 0`` for
    mean-centred points, so the upper edge is chosen iff ``hi + lo <= 0``: no reduction at all.
    """
    edge = np.where(hi + lo <= 0, hi, lo)
    np.subtract(np.repeat(edge, counts, axis=1), c, out=c)  # the cluster's edge at every point
    return np.abs(c, out=c)


def _masked_var(d: np.ndarray, mask: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per-segment population variance of ``d`` where ``mask`` (0 for an empty selection)."""
    w = mask.astype(np.float64)
    dm = d * w
    n = np.add.reduceat(w, starts, axis=1)
    s1 = np.add.reduceat(dm, starts, axis=1)
    s2 = np.add.reduceat(dm * d, starts, axis=1)
    safe = np.maximum(n, 1.0)
    mean = s1 / safe
    return np.where(n > 0, np.maximum(s2 / safe - mean**2, 0.0), 0.0)


__all__ = ["fit_lshape", "fit_lshape_batch", "CRITERIA"]
