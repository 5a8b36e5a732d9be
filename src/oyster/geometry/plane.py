"""Planes ``z = a x + b y + c``: RANSAC fitting, and the road plane around the sensor.

The road plane is what every source's ego frame is checked against (``docs/conventions.md``: the
origin is on the road, z up): :func:`fit_road_plane` fits the returns 5-30 m from the origin and
reports the plane's height at the origin and its tilt. Sources use it to estimate the sensor height
(PandaSet, AV2 without a map), ``oyster check`` to tell a user whether a log's ground is at 0, and
the tests to hold every source to it. numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oyster._arrays import take_rows
from oyster.errors import DataError


def plane_height(plane: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``z = a x + b y + c`` at ``(M, >=2)`` positions: ``(M,) float64``."""
    xy = np.asarray(xy, dtype=np.float64)
    return xy[:, 0] * plane[0] + xy[:, 1] * plane[1] + plane[2]


def plane_tilt_deg(plane: np.ndarray) -> float:
    """Angle between the plane's normal and +z, degrees (0 for a level plane)."""
    return math.degrees(math.atan(math.hypot(float(plane[0]), float(plane[1]))))


def lstsq_plane(points: np.ndarray) -> np.ndarray:
    """Least-squares ``(a, b, c)`` of ``(M >= 3, 3)`` points (vertical residuals).

    Solved on the centred points by the 2 x 2 normal equations (a few passes over the points,
    ~4x faster than an SVD of the (M, 3) design matrix); points (nearly) on one vertical plane,
    where that system is singular, go to ``numpy.linalg.lstsq`` (its minimum-norm solution).
    """
    pts = np.asarray(points, dtype=np.float64)
    mean = pts.mean(axis=0)
    d = pts - mean
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    sxx, syy, sxy = dx @ dx, dy @ dy, dx @ dy
    sxz, syz = dx @ dz, dy @ dz
    det = sxx * syy - sxy * sxy
    if not det > 1e-9 * sxx * syy:  # collinear in x-y (or a single point): degenerate
        a = np.column_stack([pts[:, 0], pts[:, 1], np.ones(len(pts))])
        return np.linalg.lstsq(a, pts[:, 2], rcond=None)[0]
    a_ = (sxz * syy - syz * sxy) / det
    b_ = (syz * sxx - sxz * sxy) / det
    return np.array([a_, b_, mean[2] - a_ * mean[0] - b_ * mean[1]])


def fit_plane_ransac(
    points: np.ndarray,
    trials: int = 200,
    threshold: float = 0.1,
    score_points: int = 2000,
    rng: np.random.Generator | int | None = 0,
    max_tilt_deg: float | None = None,
) -> np.ndarray:
    """RANSAC plane ``z = a x + b y + c`` through ``(M, 3)`` points: ``(3,) float64 (a, b, c)``.

    Each hypothesis is the plane through 3 random points (vertical or degenerate triples are
    skipped, and so are planes tilted more than ``max_tilt_deg`` when it is given); hypotheses are
    scored on a random subset of ``score_points`` points (all if fewer) by their number of inliers
    (vertical residual ``<= threshold``; ties: smaller residual sum); the winner is refitted by
    least squares on its inliers among all points, twice.

    Args:
        points: ``(M, 3)`` metres, M >= 3.
        trials: number of hypotheses.
        threshold: inlier band, metres of vertical residual.
        score_points: size of the scoring subset.
        rng: seed or ``numpy.random.Generator``.
        max_tilt_deg: reject hypotheses steeper than this (a wall or a car's side is no road).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise DataError(f"fit_plane_ransac needs (M >= 3, 3) points, got shape {pts.shape}")
    rng = np.random.default_rng(rng)
    m = len(pts)
    tri = pts[rng.integers(0, m, size=(int(trials), 3))]  # (T, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normal, axis=1)
    ok = np.abs(normal[:, 2]) > 1e-3 * np.maximum(norm, 1e-12)  # not vertical, not degenerate
    if max_tilt_deg is not None:
        ok &= np.abs(normal[:, 2]) >= math.cos(math.radians(max_tilt_deg)) * norm
    if not ok.any():
        return lstsq_plane(pts)
    normal, tri = normal[ok], tri[ok]
    a = -normal[:, 0] / normal[:, 2]
    b = -normal[:, 1] / normal[:, 2]
    c = tri[:, 0, 2] - a * tri[:, 0, 0] - b * tri[:, 0, 1]
    planes = np.column_stack([a, b, c])
    sub = pts if m <= score_points else pts[rng.choice(m, int(score_points), replace=False)]
    # All hypotheses' heights at once as one (T, 3) @ (3, S) product; residuals in place.
    resid = planes @ np.vstack([sub[:, 0], sub[:, 1], np.ones(len(sub))])
    np.subtract(resid, sub[:, 2], out=resid)
    np.abs(resid, out=resid)
    inl = resid <= threshold
    n_in = np.count_nonzero(inl, axis=1)
    # Ties on the inlier count are broken by the residual sum, needed for the tied ones only.
    tied = np.flatnonzero(n_in == n_in.max())
    score = np.sum(resid[tied], axis=1, where=inl[tied])
    plane = planes[tied[np.argmin(score)]]
    for _ in range(2):
        inliers = np.abs(pts[:, 2] - plane_height(plane, pts)) <= threshold
        if inliers.sum() < 3:
            break
        plane = lstsq_plane(take_rows(pts, inliers))
    return plane


@dataclass(frozen=True)
class RoadPlane:
    """The road plane fitted by :func:`fit_road_plane`.

    Attributes:
        plane: ``(3,) float64`` ``(a, b, c)`` of ``z = a x + b y + c``, metres.
        num_points: returns in the 5-30 m ring that were fitted.
        num_inliers: of those, within the inlier band of the final plane.
    """

    plane: np.ndarray
    num_points: int
    num_inliers: int

    @property
    def height(self) -> float:
        """Height of the plane at the origin (x = y = 0), metres: 0 when the ego frame is right."""
        return float(self.plane[2])

    @property
    def tilt_deg(self) -> float:
        """Tilt of the plane against the frame's x-y plane, degrees."""
        return plane_tilt_deg(self.plane)


def fit_road_plane(
    points: np.ndarray,
    r_min: float = 5.0,
    r_max: float = 30.0,
    low_percentile: float = 50.0,
    threshold: float = 0.1,
    trials: int = 300,
    max_tilt_deg: float = 10.0,
    min_points: int = 50,
    rng: np.random.Generator | int | None = 0,
) -> RoadPlane | None:
    """The road plane under ``(N, 3)`` points (z up), fitted on returns ``r_min``-``r_max`` m away.

    The road is the large, nearly level surface at the bottom of the ring: RANSAC (hypotheses
    tilted more than ``max_tilt_deg`` rejected) runs on the ring's points at or below its
    ``low_percentile``-th height (objects, walls and trees stand above the road), then the plane is
    refitted by least squares on every ring point within ``threshold`` of it. Returns None when the
    ring has fewer than ``min_points`` returns.

    Args:
        points: ``(N, 3)`` metres, in any frame with z roughly up and the sensor near the origin.
        r_min, r_max: the ring of horizontal distances from the origin, metres.
        low_percentile: candidates are the ring's points at or below this height percentile.
        threshold: inlier band, metres of vertical residual.
        trials: RANSAC hypotheses.
        max_tilt_deg: steepest plane accepted as road.
        min_points: fewest ring returns worth a fit.
        rng: RANSAC seed or generator.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    r = np.hypot(pts[:, 0], pts[:, 1])
    ring = pts[(r >= r_min) & (r <= r_max)]
    if len(ring) < max(min_points, 3):
        return None
    cand = ring[ring[:, 2] <= np.percentile(ring[:, 2], low_percentile)]
    if len(cand) < 3:
        cand = ring
    plane = fit_plane_ransac(cand, trials=trials, threshold=threshold, rng=rng,
                             max_tilt_deg=max_tilt_deg)
    inliers = np.abs(ring[:, 2] - plane_height(plane, ring)) <= threshold
    if inliers.sum() >= 3:
        plane = lstsq_plane(ring[inliers])
        inliers = np.abs(ring[:, 2] - plane_height(plane, ring)) <= threshold
    return RoadPlane(plane=plane, num_points=len(ring), num_inliers=int(inliers.sum()))


__all__ = ["RoadPlane", "fit_plane_ransac", "fit_road_plane", "lstsq_plane", "plane_height",
           "plane_tilt_deg"]
