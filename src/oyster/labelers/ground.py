"""Ground removal: a conservative RANSAC ground plane, fitted in two rounds (paper appendix).

Recipe (``docs/labelers.md`` lists every choice the paper leaves open):

1. a first DBSCAN (``eps`` 0.4 m, ``min_samples`` 8) finds the non-outlier points; only which
   points are noise is needed, so no connected components are computed;
2. the ``percentile``-th height (50; 30 on AV2) of the non-outlier points is a ceiling; the
   non-outlier points below it are the ground candidates (at least ``min_points`` = 1000, the
   paper's "minimum sample size": the lowest points make up the number when fewer lie below);
3. round 1: RANSAC fits a plane ``z = a x + b y + c`` to the candidates;
4. the candidates above the first plane are removed and round 2 refits RANSAC on the rest, so
   objects' lowest parts and low vegetation that pulled the first plane up no longer count;
5. the final plane is lowered by a small ``offset`` (-0.05 m: conservative), and points up to
   ``margin`` (0.3 m) above it are ground.

RANSAC hypotheses are planes through 3 random points, all solved at once, scored on a random subset,
refitted by least squares on the inliers; seeded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oyster._arrays import take_rows
from oyster.errors import DataError

# The plane maths lives in geometry; re-exported here, where the labeler recipe uses it.
from oyster.geometry.plane import fit_plane_ransac, plane_height
from oyster.labelers.neighbourhood import Neighbourhood, neighbourhood


@dataclass(frozen=True)
class GroundFit:
    """The result of :func:`fit_ground`.

    Attributes:
        non_ground: ``(N,) bool``, True for points kept (more than ``margin`` above the plane).
        plane: ``(3,) float64`` ``(a, b, c)`` of the final plane ``z = a x + b y + c`` (metres).
        non_noise: ``(N,) bool`` non-outlier points of the first pass.
        first_pass: the first pass's :class:`oyster.labelers.neighbourhood.Neighbourhood`, so that
            the second DBSCAN can reuse it (``first_pass.subset(non_ground)``); None for no points.
    """

    non_ground: np.ndarray
    plane: np.ndarray
    non_noise: np.ndarray
    first_pass: Neighbourhood | None = field(default=None, repr=False, compare=False)

    @property
    def core(self) -> np.ndarray:
        """``(N,) bool`` DBSCAN core points of the first pass (searched on first access: the
        noise mask alone needs fewer searches)."""
        if self.first_pass is None:
            return np.zeros(len(self.non_ground), bool)
        return self.first_pass.core

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Plane height ``(M,) float64`` at ``(M, >=2)`` positions."""
        return plane_height(self.plane, xy)


def fit_ground(
    points: np.ndarray,
    eps: float = 0.4,
    min_samples: int = 8,
    percentile: float = 50.0,
    min_points: int = 1000,
    ransac_trials: int = 200,
    ransac_threshold: float = 0.1,
    offset: float = -0.05,
    margin: float = 0.3,
    seed: int = 0,
) -> GroundFit:
    """Fit the conservative ground plane of ``(N, 3)`` ego-frame points (see the module doc).

    Args:
        points: ``(N, 3)`` metres, ego frame (z up).
        eps, min_samples: the first DBSCAN pass (non-outlier points).
        percentile: height percentile of the non-outlier points below which ground is sought
            (50; 30 for AV2).
        min_points: the paper's "minimum sample size": each RANSAC round fits at least this many
            points; when fewer lie below the percentile (or below the first plane), the lowest
            non-outlier points make up the number.
        ransac_trials, ransac_threshold: :func:`fit_plane_ransac` arguments.
        offset: metres added to the final plane (< 0: the ground estimate sits slightly low,
            "conservative").
        margin: points up to this height above the (offset) final plane are ground, metres.
        seed: RANSAC seed (round 2 uses ``seed + 1``).

    With fewer than 3 points the plane is horizontal at the lowest point, so empty and tiny frames
    work.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"fit_ground: points must have shape (N, 3), got {pts.shape}")
    n = len(pts)
    if n == 0:
        empty = np.zeros(0, bool)
        return GroundFit(empty, np.zeros(3), empty)
    first = neighbourhood(pts, eps, min_samples)
    non_noise = first.non_noise()
    base = take_rows(pts, non_noise) if non_noise.sum() >= 3 else pts
    if len(base) < 3:
        plane = np.array([0.0, 0.0, float(base[:, 2].min())])
    else:
        cand = _candidates(base, percentile, min_points)
        plane = fit_plane_ransac(cand, ransac_trials, ransac_threshold, rng=seed)
        # Round 2 on the candidates not above the first plane: objects' lowest parts, curbs and
        # low vegetation that pulled the first fit up are gone.
        below = take_rows(cand, cand[:, 2] <= plane_height(plane, cand))
        if len(below) < min(min_points, len(cand)):
            below = cand[np.argsort(cand[:, 2] - plane_height(plane, cand))[:min_points]]
        if len(below) >= 3:
            plane = fit_plane_ransac(below, ransac_trials, ransac_threshold, rng=seed + 1)
    plane = plane + np.array([0.0, 0.0, offset])
    non_ground = pts[:, 2] > plane_height(plane, pts) + margin
    return GroundFit(non_ground, plane, non_noise, first)


def _candidates(base: np.ndarray, percentile: float, min_points: int) -> np.ndarray:
    """The ground candidates of ``(M, 3)`` points, lowest first (stable): those at or below the
    ``percentile``-th height, or the ``min_points`` lowest when fewer lie there.

    The same array as sorting all of ``base`` by height and taking that prefix, but only the
    candidates are sorted (the percentile is found by partitioning).
    """
    z = base[:, 2]
    low = np.flatnonzero(z <= np.percentile(z, percentile))
    if len(low) < min_points:
        low = np.argsort(z, kind="stable")[:min_points]
    return take_rows(base, low[np.argsort(z[low], kind="stable")])


def remove_ground(points: np.ndarray, **kwargs: float) -> np.ndarray:
    """``(N,) bool`` mask of the non-ground points of ``(N, 3)`` points; ``kwargs`` go to
    :func:`fit_ground` (``eps``, ``min_samples``, ``percentile``, ``offset``, ``margin``, …)."""
    return fit_ground(points, **kwargs).non_ground


__all__ = ["GroundFit", "fit_ground", "remove_ground", "fit_plane_ransac", "plane_height"]
