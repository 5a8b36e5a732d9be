"""The synthetic LiDAR world: ray casting maths, determinism, ego frame, ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oyster import ConfigError, DataError, Frame
from oyster.data.sources import SyntheticSource, build_source
from oyster.data.sources.base import count_points_in_boxes
from oyster.data.sources.raycast import GROUND, NO_HIT, RayGrid, cast, cast_reference
from oyster.data.sources.scene import VEHICLE_SHAPES, Road, actor_parts
from oyster.data.sources.sensor import infer_beam, pandar64
from oyster.geometry.transforms import invert_rigid, is_rigid
from oyster.registry import SOURCES


def small_grid(beams=(-10.0, -2.0, 0.0, 3.0), cols=360, offsets=None) -> RayGrid:
    elev = np.radians(beams)
    off = np.zeros(len(beams)) if offsets is None else np.radians(offsets)
    return RayGrid(elev, off, cols)


@pytest.fixture(scope="module")
def src() -> SyntheticSource:
    return SyntheticSource(num_logs=3, frames_per_log=6, seed=7)


# ------------------------------------------------------------------------------ ray casting


def test_ground_range_hand_computed():
    # Flat ground, sensor at 2 m: a beam at -10° hits the ground at range 2 / sin(10°).
    grid = small_grid()
    r, hit = cast(grid, grid.directions(), 2.0, (0.0, 0.0), np.zeros((0, 7)), 200.0)
    np.testing.assert_allclose(r[0], 2.0 / math.sin(math.radians(10)), rtol=1e-5)
    assert np.all(hit[0] == GROUND)
    # -2°: 57.3 m; 0° and +3° never reach the ground.
    np.testing.assert_allclose(r[1], 2.0 / math.sin(math.radians(2)), rtol=1e-5)
    assert np.all(hit[2:] == NO_HIT) and np.all(np.isinf(r[2:]))


def test_max_range_cuts_far_ground():
    grid = small_grid(beams=(-1.0,))
    r, hit = cast(grid, grid.directions(), 2.0, (0.0, 0.0), np.zeros((0, 7)), 100.0)
    assert np.all(np.isinf(r)) and np.all(hit == NO_HIT)  # 2 / sin(1°) = 114.6 m > 100 m


def test_sloped_ground_points_lie_on_plane():
    grid = small_grid(beams=(-20.0, -8.0, -4.0), cols=90)
    d = grid.directions()
    slope = (0.03, -0.02)
    r, hit = cast(grid, d, 1.8, slope, np.zeros((0, 7)), 200.0)
    p = d * r[..., None]
    p[..., 2] += 1.8
    ok = np.isfinite(r)
    np.testing.assert_allclose(p[ok][:, 2], slope[0] * p[ok][:, 0] + slope[1] * p[ok][:, 1],
                               atol=1e-4)


def test_box_face_distance_and_occlusion():
    # A 2 m cube centred at x = 10 m, z = 1.8 (sensor height): the horizontal ray straight ahead
    # hits its near face at 9 m; a bigger box behind it is shadowed on that ray but not beside it.
    grid = small_grid(beams=(0.0,), cols=3600)
    front = [10.0, 0.0, 1.8, 2.0, 2.0, 2.0, 0.0]
    back = [30.0, 0.0, 1.8, 2.0, 40.0, 4.0, 0.0]
    r, hit = cast(grid, grid.directions(), 1.8, (0.0, 0.0), np.array([front, back]), 200.0)
    assert hit[0, 0] == 0 and r[0, 0] == pytest.approx(9.0, abs=1e-4)
    az = np.degrees(grid.azimuths()[0])
    az = (az + 180) % 360 - 180
    shadow = np.abs(az) < math.degrees(math.atan2(1.0, 9.0)) - 0.2
    assert np.all(hit[0, shadow] == 0)
    beside = (np.abs(az) > 7.0) & (np.abs(az) < 30.0)
    assert np.all(hit[0, beside] == 1)
    # The back box's near face is at x = 29: range = 29 / cos(azimuth).
    np.testing.assert_allclose(r[0, beside], 29.0 / np.cos(np.radians(az[beside])), rtol=1e-4)


def test_self_shadowing_only_facing_sides_hit():
    grid = small_grid(beams=tuple(np.linspace(-15, 2, 30)), cols=1800)
    box = np.array([[15.0, 6.0, 0.8, 4.5, 1.9, 1.6, -0.4]])
    d = grid.directions()
    r, hit = cast(grid, d, 1.8, (0.0, 0.0), box, 200.0)
    p = d[hit == 0] * r[hit == 0][:, None]
    p[:, 2] += 1.8
    # Points in box frame: all on the faces that look at the sensor.
    c, s = math.cos(-0.4), math.sin(-0.4)
    lx = c * (p[:, 0] - 15) + s * (p[:, 1] - 6)
    ly = -s * (p[:, 0] - 15) + c * (p[:, 1] - 6)
    o = np.array([c * -15 + s * -6, -s * -15 + c * -6])  # sensor in box frame: x < 0, y < 0
    assert o[0] < -2.25 and o[1] < -0.95
    on_back = np.isclose(lx, -2.25, atol=1e-3)
    on_right = np.isclose(ly, -0.95, atol=1e-3)
    on_top = np.isclose(p[:, 2], 1.6, atol=1e-3)
    assert np.all(on_back | on_right | on_top)
    assert on_back.sum() > 10 and on_right.sum() > 10


def test_pruned_cast_matches_bruteforce_reference():
    rng = np.random.default_rng(0)
    t = pandar64()
    grid = RayGrid(t.elevation, t.azimuth_offset, 360)
    d = grid.directions()
    n = 60
    boxes = np.column_stack([
        rng.uniform(-60, 60, n), rng.uniform(-60, 60, n), rng.uniform(0.2, 3, n),
        rng.uniform(0.2, 8, n), rng.uniform(0.2, 4, n), rng.uniform(0.3, 6, n),
        rng.uniform(-np.pi, np.pi, n)])
    boxes = boxes[np.hypot(boxes[:, 0], boxes[:, 1]) > 6]
    boxes = np.vstack([boxes, [[20.0, 80.0, 5.0, 60.0, 10.0, 10.0, 1.2]]])  # a big, near-180° one
    r1, h1 = cast(grid, d, 1.8, (0.01, -0.01), boxes, 150.0)
    r2, h2 = cast_reference(grid, d, 1.8, (0.01, -0.01), boxes, 150.0)
    assert np.mean(h1 == h2) > 0.999  # ties between touching faces may pick either box
    both = np.isfinite(r1) & np.isfinite(r2)
    np.testing.assert_allclose(r1[both], r2[both], rtol=1e-4, atol=1e-3)
    assert np.array_equal(np.isfinite(r1), np.isfinite(r2))


def test_road_arc_geometry():
    road = Road(curvature=1 / 100, lanes_per_side=2, lane_width=3.5, bike_lane=0, parking=0,
                sidewalk=3)
    s = np.array([0.0, 50 * math.pi])  # a quarter circle of radius 100
    x, y, th = road.pose(s, np.zeros(2))
    np.testing.assert_allclose([x[1], y[1], th[1]], [100.0, 100.0, math.pi / 2], atol=1e-9)
    straight = Road(0.0, 1, 3.5, 0, 0, 3)
    x, y, th = straight.pose(np.array([12.0]), np.array([-2.0]))
    np.testing.assert_allclose([x[0], y[0], th[0]], [12.0, -2.0, 0.0])


@pytest.mark.parametrize("shape", sorted(VEHICLE_SHAPES))
def test_actor_parts_inside_actor_box(shape):
    boxes = np.array([[5.0, 2.0, 0.75, 4.5, 1.8, 1.5, 0.3], [1.0, -3.0, 0.9, 0.6, 0.6, 1.8, -2.0],
                      [0.0, 9.0, 1.2, 10.0, 2.5, 3.0, 1.0], [4.0, 4.0, 0.85, 1.8, 0.7, 1.7, 2.5]])
    parts, owner = actor_parts(boxes, np.array([0, 2, 1, 3]), vehicle_shape=shape)
    assert sorted(set(owner)) == [0, 1, 2, 3]
    # Corners of each part, tested inside the owner's box (points-in-box with a tiny margin).
    for p, o in zip(parts, owner, strict=True):
        cx, cy, cz, l, w, h, yaw = p
        c, s = math.cos(yaw), math.sin(yaw)
        corners = np.array([[cx + c * a * l / 2 - s * b * w / 2, cy + s * a * l / 2 + c * b * w / 2,
                             cz + e * h / 2] for a in (-1, 1) for b in (-1, 1) for e in (-1, 1)])
        big = boxes[o].copy()
        big[3:6] += 1e-6
        assert count_points_in_boxes(corners, big[None])[0] == 8


def _plan_view(parts: np.ndarray):
    """Union of the parts' BEV rectangles (shapely)."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    polys = []
    for cx, cy, _, l, w, _, yaw in parts:
        c, s = math.cos(yaw), math.sin(yaw)
        corners = [(cx + c * a * l / 2 - s * b * w / 2, cy + s * a * l / 2 + c * b * w / 2)
                   for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        polys.append(Polygon(corners))
    return unary_union(polys)


@pytest.mark.parametrize("shape", sorted(VEHICLE_SHAPES))
def test_car_parts_fill_the_shrunk_box_exactly(shape):
    # The ground-truth box is tight: the parts' union spans the actor box less the inset on every
    # side but the bottom, in length, width and height, whatever the template.
    box = np.array([[0.0, 0.0, 0.75, 4.6, 1.9, 1.5, 0.0]])
    parts, _ = actor_parts(box, np.array([0]), inset=0.04, vehicle_shape=shape)
    x0, y0, x1, y1 = _plan_view(parts).bounds
    np.testing.assert_allclose([x0, y0, x1, y1], [-2.26, -0.91, 2.26, 0.91], atol=1e-9)
    top = (parts[:, 2] + parts[:, 5] / 2).max()
    bottom = (parts[:, 2] - parts[:, 5] / 2).min()
    np.testing.assert_allclose(top, 1.46, atol=1e-9)  # 1.5 m less the 0.04 m inset
    assert bottom > 0.15  # ground clearance


def test_rounded_car_has_rounded_corners_and_cuboid_has_not():
    # A 4.6 x 1.9 m car: the rounded body leaves its plan-view corners empty (the ends reach
    # 0.44 l in the outer tenth of the width, full length in the middle); the cuboid fills them.
    box = np.array([[0.0, 0.0, 0.75, 4.6, 1.9, 1.5, 0.0]])
    rounded = _plan_view(actor_parts(box, np.array([0]), vehicle_shape="rounded")[0])
    cuboid = _plan_view(actor_parts(box, np.array([0]), vehicle_shape="cuboid")[0])
    from shapely.geometry import Point

    corner = Point(0.49 * 4.6 - 0.04, 0.46 * 1.9 - 0.04)
    middle = Point(0.49 * 4.6 - 0.04, 0.0)
    assert cuboid.covers(corner) and cuboid.covers(middle)
    assert not rounded.covers(corner) and rounded.covers(middle)
    assert rounded.area < cuboid.area - 0.2  # m²: the four corners removed


def test_vehicle_shape_option():
    with pytest.raises(ConfigError, match="vehicle_shape must be one of"):
        SyntheticSource(num_logs=1, frames_per_log=1, vehicle_shape="boxy")
    with pytest.raises(ValueError, match="vehicle_shape"):
        actor_parts(np.zeros((1, 7)), np.array([0]), vehicle_shape="boxy")
    a = SyntheticSource(num_logs=1, frames_per_log=2, seed=3, gt_min_points=0)
    b = SyntheticSource(num_logs=1, frames_per_log=2, seed=3, gt_min_points=0,
                        vehicle_shape="cuboid")
    assert a._cache_key() != b._cache_key()
    fa, fb = a.frame("synth-000", 1), b.frame("synth-000", 1)
    # The same scene and ground truth (the shape is not part of the scene draw), other returns.
    np.testing.assert_array_equal(fa.gt.track_id, fb.gt.track_id)
    np.testing.assert_array_equal(fa.gt.bev, fb.gt.bev)
    assert len(fa.points) != len(fb.points)


# ------------------------------------------------------------------------------ the source


def test_registered_and_built_from_spec():
    assert "synthetic" in SOURCES
    s = build_source({"name": "synthetic", "options": {"num_logs": 2, "frames_per_log": 3}})
    assert s.log_ids() == ["synth-000", "synth-001"]
    assert s.num_frames("synth-001") == 3
    with pytest.raises(ConfigError, match=r"source 'synthetic': unknown parameter.*'num_log'.*"
                                          r"Did you mean 'num_logs'"):
        build_source({"name": "synthetic", "options": {"num_log": 2}})


def test_unknown_log_and_index_errors(src):
    with pytest.raises(DataError, match=r"no log 'synth-999'.*synth-000"):
        src.frame("synth-999", 0)
    with pytest.raises(DataError, match=r"frame index 6 out of range.*0\.\.5"):
        src.frame("synth-000", 6)
    with pytest.raises(DataError, match="out of range"):
        src.frame("synth-000", -1)


def test_frame_types_and_ranges(src):
    f = src.frame("synth-000", 2)
    assert isinstance(f, Frame) and f.log_id == "synth-000" and f.index == 2
    assert f.points.dtype == np.float32 and f.points.shape[1] == 3
    assert f.beam.dtype == np.int16 and f.beam.min() >= 0 and f.beam.max() <= 63
    assert 60_000 < len(f) < 170_000
    assert np.all(np.linalg.norm(f.points - [0, 0, 1.8], axis=1) <= 200.5)
    assert f.gt is not None and set(f.gt.columns) >= {"z", "h", "label", "track_id"}
    assert set(f.gt.label) <= {"vehicle", "pedestrian", "cyclist"}
    assert f.meta["gt_num_points"].shape == (len(f.gt),)
    assert np.all(f.meta["gt_num_points"] >= 1)


def test_deterministic_and_order_independent():
    a = SyntheticSource(num_logs=2, frames_per_log=4, seed=3)
    b = SyntheticSource(num_logs=2, frames_per_log=4, seed=3)
    fa = a.frame("synth-001", 3)
    _ = b.frame("synth-000", 1), b.frame("synth-001", 0)
    fb = b.frame("synth-001", 3)
    assert np.array_equal(fa.points, fb.points) and np.array_equal(fa.beam, fb.beam)
    assert fa.gt == fb.gt
    c = SyntheticSource(num_logs=2, frames_per_log=4, seed=4).frame("synth-001", 3)
    assert len(c) != len(fa) or not np.array_equal(c.points, fa.points)


def test_poses_and_timestamps_match_frames(src):
    poses, ts = src.poses("synth-001"), src.timestamps("synth-001")
    assert poses.shape == (6, 4, 4) and poses.dtype == np.float64
    assert ts.dtype == np.int64 and np.all(np.diff(ts) == 100_000_000)
    for i in (0, 5):
        f = src.frame("synth-001", i)
        assert np.array_equal(f.pose, poses[i]) and f.timestamp_ns == ts[i]
    assert all(is_rigid(p) for p in poses)
    # The ego is level: its z axis is world up.
    np.testing.assert_allclose(poses[:, 2, 2], 1.0)


def test_ground_near_zero_in_ego_frame(src):
    f = src.frame("synth-002", 0)
    ground = f.meta["hit_kind"] == 0
    r = np.hypot(f.points[:, 0], f.points[:, 1])
    near = ground & (r < 20)
    assert near.sum() > 5000
    assert np.abs(f.points[near, 2]).max() < 0.5  # slope <= ~2 % plus noise
    # The ground plane passes through the ego origin (least-squares fit of z = a x + b y + c).
    p = f.points[near].astype(np.float64)
    coef, *_ = np.linalg.lstsq(np.column_stack([p[:, :2], np.ones(len(p))]), p[:, 2], rcond=None)
    assert abs(coef[2]) < 0.01 and np.all(np.abs(coef[:2]) < 0.03)


def test_gt_points_inside_their_boxes(src):
    f = src.frame("synth-000", 4)
    g = f.gt
    n = f.meta["gt_num_points"]
    padded = np.column_stack([g.x, g.y, g.z, g.l + 0.1, g.w + 0.1, g.h + 0.1, g.yaw])
    # Every return from an object lies in its (slightly padded) box; ground returns under a
    # box may add a few more.
    assert np.all(count_points_in_boxes(f.points, padded) >= n - np.ceil(0.02 * n))
    # The parts sit 4 cm inside the box, so with 2 cm range noise nearly all returns are inside
    # the exact box too.
    exact = np.column_stack([g.x, g.y, g.z, g.l, g.w, g.h, g.yaw])
    inside = count_points_in_boxes(f.points, exact)
    many = n >= 20
    assert many.sum() >= 3 and np.all(inside[many] >= 0.9 * n[many])
    assert (n > 100).any()


def test_beams_match_elevations():
    s = SyntheticSource(num_logs=1, frames_per_log=1, range_noise=0.0)
    f = s.frame("synth-000", 0)
    rel = f.points.astype(np.float64) - [0, 0, s.options["sensor_height"]]
    assert np.mean(infer_beam(rel) == f.beam) > 0.999
    elev = np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1]))
    np.testing.assert_allclose(elev, pandar64().elevation[f.beam], atol=1e-4)


def test_world_consistency_static_points_across_frames(src):
    # A building façade seen from two ego poses lands at the same world position.
    f0, f5 = src.frame("synth-000", 0), src.frame("synth-000", 5)
    w0 = f0.points[f0.meta["hit_kind"] == 2] @ f0.pose[:3, :3].T + f0.pose[:3, 3]
    w5 = f5.points[f5.meta["hit_kind"] == 2] @ f5.pose[:3, :3].T + f5.pose[:3, 3]
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(w0).query(w5[::50], k=1)
    assert np.median(dist) < 0.15
    # and the relative pose is a rigid motion along the road
    rel = invert_rigid(f0.pose) @ f5.pose
    assert is_rigid(rel)


def test_gt_tracks_persist_and_move_plausibly(src):
    f0, f1 = src.frame("synth-001", 0), src.frame("synth-001", 1)
    common = np.intersect1d(f0.gt.track_id, f1.gt.track_id)
    assert len(common) > 5
    i0 = {t: i for i, t in enumerate(f0.gt.track_id)}
    i1 = {t: i for i, t in enumerate(f1.gt.track_id)}
    for t in common:
        a = np.r_[f0.gt.x[i0[t]], f0.gt.y[i0[t]], 0, 1]
        b = np.r_[f1.gt.x[i1[t]], f1.gt.y[i1[t]], 0, 1]
        aw, bw = f0.pose @ a, f1.pose @ b
        assert np.hypot(*(aw - bw)[:2]) < 2.0  # < 20 m/s in world frame
        assert f0.gt.l[i0[t]] == f1.gt.l[i1[t]]


def test_cache_round_trip(tmp_path):
    a = SyntheticSource(num_logs=1, frames_per_log=2, cache_dir=str(tmp_path))
    f = a.frame("synth-000", 1)
    files = list(tmp_path.rglob("*.npz"))
    assert len(files) == 1
    b = SyntheticSource(num_logs=1, frames_per_log=2, cache_dir=str(tmp_path))
    g = b.frame("synth-000", 1)
    assert np.array_equal(f.points, g.points) and f.gt == g.gt and np.array_equal(f.pose, g.pose)
    assert np.array_equal(f.meta["gt_num_points"], g.meta["gt_num_points"])
    # A different option set does not reuse the entry.
    SyntheticSource(num_logs=1, frames_per_log=2, seed=1, cache_dir=str(tmp_path)).frame(
        "synth-000", 1)
    assert len(list(tmp_path.rglob("*.npz"))) == 2


def test_bad_options():
    with pytest.raises(ConfigError):
        SyntheticSource(num_logs=0)
    with pytest.raises(ConfigError):
        SyntheticSource(azimuth_step_deg=0.7)


def test_memory_cache_returns_independent_copies():
    s = SyntheticSource(num_logs=1, frames_per_log=2, memory_cache=1)
    a = s.frame("synth-000", 0)
    a.points[:] = 0.0
    a.meta["gt_num_points"][:] = -1
    b = s.frame("synth-000", 0)
    assert np.abs(b.points).max() > 1.0 and np.all(b.meta["gt_num_points"] >= 1)
    assert np.array_equal(b.points, s.simulate("synth-000", 0).points)


def test_actors_never_overlap_except_pedestrians():
    from shapely.geometry import Polygon
    from shapely.strtree import STRtree

    from oyster.data.sources.scene import KINDS
    from oyster.viz import box_corners

    ped = KINDS.index("pedestrian")
    scenes = [src.scene(log) for seed in (0, 1, 2)
              for src in [SyntheticSource(num_logs=8, frames_per_log=50, seed=seed)]
              for log in src.log_ids()]
    for log, scene in enumerate(scenes):
        for t in (0.0, 2.5, 4.9):
            b = scene.actor_boxes(t)
            polys = [Polygon(c) for c in box_corners(b[:, [0, 1, 3, 4, 6]])]
            tree = STRtree(polys)
            for i, p in enumerate(polys):
                for j in tree.query(p):
                    if j > i and not (scene.kind[i] == ped and scene.kind[j] == ped):
                        assert p.intersection(polys[j]).area < 0.01, (log, t, i, j)


def test_road_is_at_z0_in_the_ego_frame():
    """The ego-frame convention every source is held to: a plane fitted through the returns
    5-30 m away has its height at the origin within 0.05 m of 0 on the synthetic world."""
    from oyster.data.sources import build_source
    from oyster.geometry.plane import fit_road_plane

    source = build_source({"name": "synthetic", "options": {"num_logs": 2, "frames_per_log": 3}})
    for log in source.log_ids():
        for i in range(source.num_frames(log)):
            road = fit_road_plane(source.frame(log, i).points)
            assert road is not None and abs(road.height) <= 0.05, (log, i, road)
            assert road.tilt_deg <= 2.0
