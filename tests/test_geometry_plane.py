"""Plane fitting and the road plane around the sensor (``oyster.geometry.plane``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oyster.geometry.plane import (
    fit_plane_ransac,
    fit_road_plane,
    lstsq_plane,
    plane_height,
    plane_tilt_deg,
)


def _road(rng, plane, n=4000, noise=0.02, r=(3.0, 35.0)):
    rad = rng.uniform(*r, n)
    ang = rng.uniform(-math.pi, math.pi, n)
    xy = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    return np.column_stack([xy, plane_height(np.asarray(plane), xy) + rng.normal(0, noise, n)])


def test_tilt_by_hand():
    assert plane_tilt_deg(np.array([0.0, 0.0, 5.0])) == 0.0
    assert plane_tilt_deg(np.array([1.0, 0.0, 0.0])) == pytest.approx(45.0)
    assert plane_tilt_deg(np.array([0.0, math.tan(math.radians(2.0)), 0.0])) == pytest.approx(2.0)


def test_lstsq_plane_exact():
    pts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.5], [0.0, 1.0, 0.75], [1.0, 1.0, 1.25]])
    np.testing.assert_allclose(lstsq_plane(pts), [0.5, -0.25, 1.0], atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_lstsq_plane_matches_numpy_lstsq(seed):
    # Far from the origin and noisy: the centred normal equations against an SVD solve.
    rng = np.random.default_rng(seed)
    xy = rng.uniform([40.0, -40.0], [80.0, 40.0], (rng.integers(3, 3000), 2))
    z = xy @ rng.normal(0, 0.05, 2) + rng.normal(0, 2) + rng.normal(0, 0.1, len(xy))
    pts = np.column_stack([xy, z])
    ref = np.linalg.lstsq(np.column_stack([xy, np.ones(len(xy))]), z, rcond=None)[0]
    np.testing.assert_allclose(lstsq_plane(pts), ref, rtol=1e-9, atol=1e-9)


def test_lstsq_plane_degenerate_inputs_fall_back_to_the_minimum_norm_solution():
    line = np.array([[0.0, 0.0, 1.0], [1.0, 1.0, 2.0], [2.0, 2.0, 3.0]])  # collinear in x-y
    ref = np.linalg.lstsq(np.column_stack([line[:, :2], np.ones(3)]), line[:, 2], rcond=None)[0]
    np.testing.assert_allclose(lstsq_plane(line), ref, atol=1e-12)
    same = np.tile([[3.0, 4.0, 5.0]], (4, 1))  # one point, four times
    assert np.all(np.isfinite(lstsq_plane(same)))
    np.testing.assert_allclose(plane_height(lstsq_plane(same), same[:1]), [5.0], atol=1e-12)


def test_ransac_ties_on_the_inlier_count_go_to_the_smaller_residual_sum():
    # Two hypotheses can only tie on the count; a dense exact plane plus noise-free points
    # makes every hypothesis through 3 plane points perfect: the plane itself is returned.
    rng = np.random.default_rng(0)
    xy = rng.uniform(-10, 10, (500, 2))
    pts = np.column_stack([xy, 0.1 * xy[:, 0] - 0.2 * xy[:, 1] + 1.0])
    np.testing.assert_allclose(fit_plane_ransac(pts, rng=0), [0.1, -0.2, 1.0], atol=1e-12)


def test_road_plane_under_objects_and_walls():
    rng = np.random.default_rng(3)
    plane = (0.02, -0.01, -0.3)  # about 1.3 deg of slope, road 0.3 m below the origin
    road = _road(rng, plane)
    # Cars (boxes of points 0-1.6 m above the road) and a wall along y = 12 m, 0-6 m high.
    cars = np.concatenate([np.column_stack([rng.uniform(x, x + 4, 300), rng.uniform(y, y + 2, 300),
                                            rng.uniform(0, 1.6, 300)])
                           for x, y in [(8, -3), (15, 2), (-12, 4), (20, -6)]])
    cars[:, 2] += plane_height(np.asarray(plane), cars)
    wall = np.column_stack([rng.uniform(-30, 30, 3000), np.full(3000, 12.0),
                            rng.uniform(-0.3, 6.0, 3000)])
    fit = fit_road_plane(np.concatenate([road, cars, wall]), rng=0)
    assert fit is not None
    assert fit.height == pytest.approx(-0.3, abs=0.02)
    assert fit.tilt_deg == pytest.approx(plane_tilt_deg(np.asarray(plane)), abs=0.2)
    assert fit.num_inliers > 0.9 * ((np.hypot(road[:, 0], road[:, 1]) >= 5)
                                    & (np.hypot(road[:, 0], road[:, 1]) <= 30)).sum()


def test_road_plane_is_deterministic_and_needs_points():
    rng = np.random.default_rng(0)
    pts = _road(rng, (0.0, 0.0, 0.0))
    a, b = fit_road_plane(pts, rng=5), fit_road_plane(pts, rng=5)
    np.testing.assert_array_equal(a.plane, b.plane)
    assert fit_road_plane(pts[:10]) is None
    assert fit_road_plane(np.zeros((0, 3))) is None
    # Only returns inside 5 m: nothing in the ring.
    assert fit_road_plane(pts[np.hypot(pts[:, 0], pts[:, 1]) < 5]) is None


def test_max_tilt_rejects_a_steep_plane():
    rng = np.random.default_rng(1)
    steep = _road(rng, (0.5, 0.0, 0.0), n=500)  # 26.6 deg
    level = _road(rng, (0.0, 0.0, -1.0), n=200)
    pts = np.concatenate([steep, level])
    free = fit_plane_ransac(pts, rng=0)
    capped = fit_plane_ransac(pts, rng=0, max_tilt_deg=10.0)
    assert plane_tilt_deg(free) == pytest.approx(26.57, abs=0.5)
    assert plane_tilt_deg(capped) < 1.0 and capped[2] == pytest.approx(-1.0, abs=0.05)
