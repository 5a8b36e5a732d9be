"""Argoverse 2 source on fixtures written as the dataset's Feather files (pyarrow), and on the real
sample log of ``../shared`` (skipped where it is absent)."""

from __future__ import annotations

import json
import math
import shutil
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest

from conftest import AV2_SAMPLE_LOG
from oyster import ConfigError, DataError
from oyster.data.sources import AV2Source, SyntheticSource, build_source
from oyster.data.sources.av2 import CLASS_MAP
from oyster.data.sources.av2_map import GroundMap
from oyster.data.sources.base import count_points_in_boxes
from oyster.export.av2 import av2_offset
from oyster.geometry.plane import fit_road_plane
from oyster.geometry.transforms import se3_from_quaternion, transform_points

LIDAR_XY = (1.35, 0.02)  # the up_lidar's position in AV2's egovehicle frame (rear axle origin)
AXLE = 0.3  # AV2's origin (rear-axle centre) above the road in the fixtures
EGO_Z = 3.05  # city z of the fixture's AV2 origin ...
ROAD_Z = 2.75  # ... and of its flat road (exact in float16): the road is 0.3 m below the axle
AV2_CAT = {"vehicle": "REGULAR_VEHICLE", "pedestrian": "PEDESTRIAN", "cyclist": "BICYCLIST"}
LOG = "0c6e62d7-bdfa-3061-8d3d-03b13aa21f68"


def qz(yaw):
    return math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)


def rot2(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def write_map(folder, height=lambda x, y: np.full(np.shape(x), ROAD_Z), angle=0.0, scale=2.0,
              box=((495.0, 510.0), (12.0, 28.0)), shape=(60, 60), centre=(500.0, 20.0)):
    """A float16 ground raster and its img_Sim2_city JSON, written from the definition: cell
    (col, row) holds ``height(x, y)`` of its centre's city x-y inside ``box``, NaN elsewhere. The
    Sim(2) maps the city point ``centre`` to the middle of the raster."""
    mdir = folder / "map"
    mdir.mkdir(exist_ok=True)
    rot = rot2(angle)
    t = np.array([shape[1] / 2, shape[0] / 2]) / scale - rot @ list(centre)
    cols, rows = np.meshgrid(np.arange(shape[1]), np.arange(shape[0]))
    pix = np.stack([cols, rows], axis=-1) / scale - t
    xy = pix @ rot  # R^T (pixel / s - t)
    (x0, x1), (y0, y1) = box
    inside = (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)
    raster = np.where(inside, height(xy[..., 0], xy[..., 1]), np.nan).astype(np.float16)
    np.save(mdir / f"{folder.name}_ground_height_surface____PIT.npy", raster)
    (mdir / f"{folder.name}___img_Sim2_city.json").write_text(json.dumps(
        {"R": rot.ravel().tolist(), "t": t.tolist(), "s": scale}))
    return raster


def write_log(root, frames, log=LOG, float16=False, ground_map=True):
    """The synthetic frames as an AV2 log: points and boxes in AV2's frame (origin on the rear
    axle, AXLE above the road, LIDAR_XY behind the lidar), poses at city z EGO_Z, a flat map road
    at city z ROAD_Z (``ground_map``)."""
    folder = root / "val" / log
    lidar = folder / "sensors" / "lidar"
    (folder / "calibration").mkdir(parents=True)
    lidar.mkdir(parents=True)
    ts = [315_967_000_000_000_000 + i * 100_000_000 for i in range(len(frames))]
    ann = []
    for t, f in zip(ts, frames, strict=True):
        p = f.points.astype(np.float64) + [LIDAR_XY[0], LIDAR_XY[1], -AXLE]
        dt = np.float16 if float16 else np.float32
        feather.write_feather(pa.table({
            "x": p[:, 0].astype(dt), "y": p[:, 1].astype(dt), "z": p[:, 2].astype(dt),
            "intensity": np.zeros(len(p), np.uint8), "laser_number": f.beam.astype(np.uint8),
            "offset_ns": np.zeros(len(p), np.uint32)}), lidar / f"{t}.feather")
        g = f.gt
        q = np.array([qz(y) for y in g.yaw.astype(np.float64)]).reshape(-1, 4)
        ann.append(pa.table({
            "timestamp_ns": np.full(len(g), t, np.int64),
            "track_uuid": [f"track-{k}" for k in g.track_id],
            "category": [AV2_CAT[x] for x in g.label],
            "length_m": g.l, "width_m": g.w, "height_m": g.h,
            "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
            "tx_m": g.x + LIDAR_XY[0], "ty_m": g.y + LIDAR_XY[1], "tz_m": g.z - AXLE,
            "num_interior_pts": f.meta["gt_num_points"].astype(np.uint32)}))
    feather.write_feather(pa.concat_tables(ann), folder / "annotations.feather")
    n = len(ts)
    yaw = 0.1 * np.arange(n)
    feather.write_feather(pa.table({
        "timestamp_ns": np.array(ts, np.int64), "qw": np.cos(yaw / 2), "qx": np.zeros(n),
        "qy": np.zeros(n), "qz": np.sin(yaw / 2), "tx_m": 500.0 + np.arange(n),
        "ty_m": np.full(n, 20.0), "tz_m": np.full(n, EGO_Z)}),
        folder / "city_SE3_egovehicle.feather")
    up = frames[0].meta["sensor_height"] - AXLE  # the up_lidar above the rear axle
    feather.write_feather(pa.table({
        "sensor_name": ["up_lidar", "down_lidar"], "qw": [1.0, 1.0], "qx": [0.0, 0.0],
        "qy": [0.0, 0.0], "qz": [0.0, 0.0], "tx_m": [LIDAR_XY[0], LIDAR_XY[0]],
        "ty_m": [LIDAR_XY[1], LIDAR_XY[1]], "tz_m": [up, up - 0.2]}),
        folder / "calibration" / "egovehicle_SE3_sensor.feather")
    if ground_map:
        write_map(folder)
    return folder, ts


@pytest.fixture(scope="module")
def frames():
    s = SyntheticSource(num_logs=1, frames_per_log=2, seed=9, azimuth_step_deg=0.8)
    return [s.frame("synth-000", i) for i in range(2)]


def test_ego_frame_conversion(tmp_path, frames):
    folder, ts = write_log(tmp_path, frames)
    src = build_source({"name": "av2", "root": str(tmp_path)})
    log = folder.name
    assert src.log_ids() == [log] and src.num_frames(log) == 2
    assert src.timestamps(log).tolist() == ts
    for i, ref in enumerate(frames):
        f = src.frame(log, i)
        np.testing.assert_allclose(f.points, ref.points, atol=1e-4)
        assert np.array_equal(f.beam, ref.beam)
        g, r = f.gt, ref.gt
        np.testing.assert_allclose(np.column_stack([g.x, g.y, g.z, g.l, g.w, g.h]),
                                   np.column_stack([r.x, r.y, r.z, r.l, r.w, r.h]), atol=1e-4)
        np.testing.assert_allclose(np.angle(np.exp(1j * (g.yaw - r.yaw))), 0, atol=1e-5)
        assert list(g.label) == list(r.label)
        assert np.array_equal(f.meta["gt_num_points"], ref.meta["gt_num_points"])
        # Map: road at city z 2.75, AV2 origin at 3.05 -> 0.3 m; the up_lidar 1.5 m above the axle.
        assert f.meta["ground_source"] == "map"
        assert f.meta["axle_height"] == pytest.approx(AXLE, abs=1e-9)
        assert f.meta["sensor_height"] == pytest.approx(ref.meta["sensor_height"], abs=1e-9)
        # Ground near z = 0, a known box's points inside its box.
        near = (ref.meta["hit_kind"] == 0) & (np.hypot(*ref.points[:, :2].T) < 20)
        assert near.sum() > 1000 and np.abs(f.points[near, 2]).max() < 0.5
        big = int(np.argmax(f.meta["gt_num_points"]))
        box = np.column_stack([g.x, g.y, g.z, g.l, g.w, g.h, g.yaw])[big:big + 1]
        assert count_points_in_boxes(f.points, box)[0] >= 0.9 * f.meta["gt_num_points"][big]
    # The pose moves the origin to the road below the lidar: the world position of the ego origin
    # is city_SE3_egovehicle applied to (1.35, 0.02, -0.3), on the map's road.
    p = src.poses(log)[1]
    yaw = 0.1
    expect = [501.0 + math.cos(yaw) * 1.35 - math.sin(yaw) * 0.02,
              20.0 + math.sin(yaw) * 1.35 + math.cos(yaw) * 0.02, ROAD_Z]
    np.testing.assert_allclose(p[:3, 3], expect, atol=1e-9)
    assert len(np.intersect1d(src.frame(log, 0).gt.track_id, src.frame(log, 1).gt.track_id))
    # The AV2 exporter adds the same shift back (its exact inverse), z included.
    np.testing.assert_allclose(av2_offset(src, log), [*LIDAR_XY, -AXLE], atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 0.5, math.pi / 2])
def test_map_road_height_hand_computed(tmp_path, frames, angle):
    """A road sloping 5 % along city x, read at the up_lidar's city x-y: sweep 0's up_lidar is
    at city x = 501.35, sweep 1's at 502.34 (the rear axle, 1.35 m behind, would read 0.07 m
    lower); the per-log value is the median (= mean) of the two. Any rotation of the raster's
    Sim(2) gives the same answer; a transposed or mis-rotated lookup lands on NaN cells (the valid
    box is small) and fails the 'map' check."""
    folder, _ = write_log(tmp_path, frames, ground_map=False)
    write_map(folder, height=lambda x, y: ROAD_Z + 0.05 * (x - 500.0), angle=angle,
              box=((496.0, 507.0), (16.0, 24.5)), scale=4.0, shape=(120, 120))
    x_up = [500.0 + LIDAR_XY[0], 501.0 + math.cos(0.1) * LIDAR_XY[0] - math.sin(0.1) * LIDAR_XY[1]]
    road = np.mean([ROAD_Z + 0.05 * (x - 500.0) - EGO_Z for x in x_up])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f = AV2Source(str(tmp_path)).frame(folder.name, 0)
    assert f.meta["ground_source"] == "map"
    # float16 cells (0.002 m steps at 2.8 m) and the discrete disc (the median cell may sit half a
    # 0.25 m cell off the centre: 0.006 m on this slope)
    assert f.meta["axle_height"] == pytest.approx(-road, abs=0.01)


def test_ground_map_road_height_unit():
    """GroundMap.road_height: a flat road 0.3 m below a pitched ego, NaN far off the raster."""
    m = GroundMap(np.full((40, 40), ROAD_Z, np.float32), np.eye(2), np.array([-490.0, -10.0]),
                  2.0)
    pitch = math.radians(4.0)
    pose = np.eye(4)
    pose[:3, :3] = [[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0],
                    [-math.sin(pitch), 0, math.cos(pitch)]]
    pose[:3, 3] = [500.0, 20.0, EGO_Z]
    far = np.eye(4)
    far[:3, 3] = [900.0, 20.0, EGO_Z]
    h = m.road_height(np.stack([pose, far]))
    # the road plane in the pitched frame, at the origin: -0.3 / cos(pitch)
    assert h[0] == pytest.approx(-AXLE / math.cos(pitch), abs=2e-3) and np.isnan(h[1])


def test_lidar_fallback_without_map(tmp_path, frames):
    folder, _ = write_log(tmp_path, frames, ground_map=False)
    src = AV2Source(str(tmp_path))
    with pytest.warns(UserWarning, match=rf"av2 log '{LOG}': no map folder .*ground_source "
                                         "'lidar'") as rec:
        f = src.frame(folder.name, 0)
        src.frame(folder.name, 1)
        src.poses(folder.name)
    assert len(rec) == 1  # once per log
    assert f.meta["ground_source"] == "lidar"
    assert f.meta["axle_height"] == pytest.approx(AXLE, abs=0.05)
    assert abs(fit_road_plane(f.points).height) < 0.05
    # the same with the option, without a warning, even where a map exists
    write_map(folder)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g = AV2Source(str(tmp_path), ground_source="lidar").frame(folder.name, 0)
    assert g.meta["ground_source"] == "lidar"
    assert g.meta["axle_height"] == f.meta["axle_height"]


def test_map_without_valid_cells_falls_back(tmp_path, frames):
    folder, _ = write_log(tmp_path, frames, ground_map=False)
    write_map(folder, box=((600.0, 610.0), (0.0, 5.0)))  # valid only far from the ego
    with pytest.warns(UserWarning, match="fewer than 10 valid cells within 3.0 m"):
        f = AV2Source(str(tmp_path)).frame(folder.name, 0)
    assert f.meta["ground_source"] == "lidar"


def test_ground_source_none_and_origin_options(tmp_path, frames):
    folder, _ = write_log(tmp_path, frames)
    ref = frames[0]
    f = AV2Source(str(tmp_path), ground_source="none").frame(folder.name, 0)
    assert f.meta["ground_source"] == "none" and f.meta["axle_height"] == 0.0
    assert f.meta["sensor_height"] == pytest.approx(ref.meta["sensor_height"] - AXLE)
    np.testing.assert_allclose(f.points, ref.points - [0, 0, AXLE], atol=1e-4)
    # AV2's x, y kept: the origin on the road below the rear axle.
    src = AV2Source(str(tmp_path), origin_below_sensor=False)
    f = src.frame(folder.name, 0)
    np.testing.assert_allclose(f.points, ref.points + [LIDAR_XY[0], LIDAR_XY[1], 0], atol=1e-4)
    np.testing.assert_allclose(src.poses(folder.name)[0][:3, 3], [500.0, 20.0, ROAD_Z],
                               atol=1e-9)
    assert f.meta["ground_source"] == "map"
    with pytest.raises(ConfigError, match=r"ground_source must be one of \['map', 'lidar', "
                                          r"'none'\], got 'raster'"):
        AV2Source(str(tmp_path), ground_source="raster")


def test_bad_map_files(tmp_path, frames):
    folder, _ = write_log(tmp_path, frames)
    sim = next((folder / "map").glob("*Sim2*.json"))
    sim.write_text(json.dumps({"R": [1, 0, 0], "t": [0, 0], "s": 2}))
    with pytest.raises(DataError, match=r"img_Sim2_city.json: field 'R' must be 4 finite.*"
                                        "ground_source: none"):
        AV2Source(str(tmp_path)).frame(folder.name, 0)
    sim.write_text(json.dumps({"R": [1, 0, 0, 1], "t": [0, 0], "s": -1}))
    with pytest.raises(DataError, match="field 's' must be > 0"):
        AV2Source(str(tmp_path)).poses(folder.name)
    sim.write_text("{")
    with pytest.raises(DataError, match="img_Sim2_city.json: cannot read JSON"):
        AV2Source(str(tmp_path)).poses(folder.name)
    # "none" reads no map at all
    assert AV2Source(str(tmp_path), ground_source="none").poses(folder.name).shape == (2, 4, 4)
    raster = next((folder / "map").glob("*.npy"))
    raster.write_bytes(b"not a npy")
    write_map_json_ok = {"R": [1, 0, 0, 1], "t": [0, 0], "s": 2}
    sim.write_text(json.dumps(write_map_json_ok))
    with pytest.raises(DataError, match="ground_height_surface____PIT.npy: cannot read the "
                                        "ground-height raster"):
        AV2Source(str(tmp_path)).poses(folder.name)


def test_float16_points(tmp_path, frames):
    folder, _ = write_log(tmp_path, frames, float16=True)
    f = AV2Source(str(tmp_path)).frame(folder.name, 0)
    near = np.linalg.norm(frames[0].points, axis=1) < 30
    np.testing.assert_allclose(f.points[near], frames[0].points[near], atol=0.05)


def test_class_map_three_classes():
    assert set(CLASS_MAP.values()) == {"vehicle", "pedestrian", "cyclist"}


def test_bad_inputs(tmp_path, frames):
    folder, ts = write_log(tmp_path, frames)
    log = folder.name
    # missing pose for a sweep
    t = feather.read_table(folder / "city_SE3_egovehicle.feather")
    feather.write_feather(t.slice(0, 1), folder / "city_SE3_egovehicle.feather")
    with pytest.raises(DataError, match=rf"no pose for lidar sweep\(s\) \[{ts[1]}\]"):
        AV2Source(str(tmp_path)).num_frames(log)
    # non-finite quaternion
    bad = t.to_pydict()
    bad["qw"][1] = float("nan")
    feather.write_feather(pa.table(bad), folder / "city_SE3_egovehicle.feather")
    with pytest.raises(DataError, match="pose row 1 has a non-finite"):
        AV2Source(str(tmp_path)).poses(log)
    feather.write_feather(t, folder / "city_SE3_egovehicle.feather")
    # truncated sweep
    sweep = folder / "sensors" / "lidar" / f"{ts[1]}.feather"
    sweep.write_bytes(sweep.read_bytes()[:64])
    src = AV2Source(str(tmp_path))
    src.frame(log, 0)
    with pytest.raises(DataError, match=rf"{ts[1]}\.feather: cannot read Feather"):
        src.frame(log, 1)
    # NaN point
    feather.write_feather(pa.table({"x": [0.0, np.nan], "y": [0.0, 0.0], "z": [0.0, 0.0]}), sweep)
    with pytest.raises(DataError, match="frame 1.*point 1 has a non-finite"):
        AV2Source(str(tmp_path)).frame(log, 1)
    # missing calibration: the error names the option that does without it
    (folder / "calibration" / "egovehicle_SE3_sensor.feather").unlink()
    with pytest.raises(DataError, match=r"egovehicle_SE3_sensor.feather: file not found .*"
                                        r"\{origin_below_sensor: false\}"):
        AV2Source(str(tmp_path)).poses(log)
    f = AV2Source(str(tmp_path), origin_below_sensor=False).frame(log, 0)
    assert math.isnan(f.meta["sensor_height"]) and f.meta["ground_source"] == "map"
    with pytest.raises(DataError, match="no log 'x'"):
        AV2Source(str(tmp_path)).frame("x", 0)


def test_empty_sweep(tmp_path, frames):
    folder, ts = write_log(tmp_path, frames, ground_map=False)
    feather.write_feather(pa.table({"x": np.zeros(0, np.float32), "y": np.zeros(0, np.float32),
                                    "z": np.zeros(0, np.float32)}),
                          folder / "sensors" / "lidar" / f"{ts[0]}.feather")
    with pytest.warns(UserWarning, match="no map folder"):
        f = AV2Source(str(tmp_path)).frame(folder.name, 0)
    assert len(f) == 0 and f.meta["axle_height"] == pytest.approx(AXLE, abs=0.05)
    # no map and nothing to fit: the error says which option does without
    feather.write_feather(pa.table({"x": np.zeros(0, np.float32), "y": np.zeros(0, np.float32),
                                    "z": np.zeros(0, np.float32)}),
                          folder / "sensors" / "lidar" / f"{ts[1]}.feather")
    with pytest.raises(DataError, match=r"no map folder .*, and no road plane was found .*"
                                        r"\{ground_source: none\}"):
        AV2Source(str(tmp_path)).poses(folder.name)
    assert len(AV2Source(str(tmp_path), ground_source="none").frame(folder.name, 1)) == 0


# --------------------------------------------------------------------------- the real sample log
SWEEP0 = 315966265259836000  # the sweep with flow_labels.feather (is_ground_0 per point)


def _raw(folder, ts):
    """(N, 3) float64 raw points (AV2 egovehicle frame) and city_SE3_egovehicle of a sweep."""
    t = feather.read_table(folder / "sensors" / "lidar" / f"{ts}.feather")
    pts = np.column_stack([t.column(c).to_numpy().astype(np.float64) for c in "xyz"])
    p = feather.read_table(folder / "city_SE3_egovehicle.feather").to_pydict()
    i = p["timestamp_ns"].index(ts)
    pose = se3_from_quaternion([p[c][i] for c in ("tx_m", "ty_m", "tz_m")],
                               [p[c][i] for c in ("qw", "qx", "qy", "qz")])
    return pts, pose


@pytest.fixture(scope="module")
def real(av2_sample):
    src = AV2Source(str(av2_sample))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the map is there: no fallback warning
        frames = [src.frame(AV2_SAMPLE_LOG, i) for i in range(src.num_frames(AV2_SAMPLE_LOG))]
    return src, frames, av2_sample / AV2_SAMPLE_LOG


def _ground_flags(folder):
    return feather.read_table(folder / "flow_labels.feather").column("is_ground_0").to_numpy(
        zero_copy_only=False).astype(bool)


def test_real_road_at_zero(real):
    src, frames, folder = real
    assert len(frames) == 2 and frames[0].timestamp_ns == SWEEP0
    f = frames[0]
    assert f.meta["ground_source"] == "map"
    ground = _ground_flags(folder)
    assert len(ground) == len(f)
    r = np.hypot(f.points[:, 0], f.points[:, 1])
    ring = ground & (r >= 5) & (r <= 30)
    assert ring.sum() > 5000
    assert abs(np.median(f.points[ring, 2])) < 0.05  # -0.35 m before the road shift
    for g in frames:
        road = fit_road_plane(g.points)
        assert road is not None and abs(road.height) < 0.10 and road.tilt_deg <= 2.0


def test_real_sensor_height(real):
    src, frames, folder = real
    cal = feather.read_table(folder / "calibration" / "egovehicle_SE3_sensor.feather").to_pydict()
    tz = cal["tz_m"][cal["sensor_name"].index("up_lidar")]
    f = frames[0]
    assert f.meta["sensor_height"] == pytest.approx(tz + f.meta["axle_height"], abs=1e-9)
    assert 0.25 < f.meta["axle_height"] < 0.40
    # against the ground returns closest below the sensor (3-8 m: the car hides the rest)
    raw, _ = _raw(folder, SWEEP0)
    ground = _ground_flags(folder)
    r = np.hypot(raw[:, 0] - 1.35, raw[:, 1])
    below = ground & (r >= 3) & (r <= 8)
    assert below.sum() > 1000
    assert f.meta["sensor_height"] == pytest.approx(tz - np.median(raw[below, 2]), abs=0.10)
    assert 1.85 < f.meta["sensor_height"] < 2.10


def test_real_num_interior_points(real):
    _, frames, _ = real
    for f in frames:
        g = f.gt
        assert len(g) == 81
        boxes = np.column_stack([g.x, g.y, g.z, g.l, g.w, g.h, g.yaw])
        np.testing.assert_array_equal(count_points_in_boxes(f.points, boxes),
                                      f.meta["gt_num_points"])


def test_real_pose_consistent(real):
    src, frames, folder = real
    for f in frames:
        raw, city_from_av2 = _raw(folder, f.timestamp_ns)
        np.testing.assert_allclose(transform_points(f.pose, f.points.astype(np.float64)),
                                   transform_points(city_from_av2, raw), atol=1e-4)
        np.testing.assert_array_equal(f.pose, src.poses(AV2_SAMPLE_LOG)[f.index])


def test_real_lidar_fallback(real, tmp_path):
    """Without map/, the road plane fitted to the sweeps gives the same ground within 0.10 m."""
    _, frames, folder = real
    dst = tmp_path / "val" / AV2_SAMPLE_LOG
    shutil.copytree(folder / "sensors", dst / "sensors")
    (dst / "calibration").mkdir(parents=True)
    shutil.copy(folder / "calibration" / "egovehicle_SE3_sensor.feather", dst / "calibration")
    shutil.copy(folder / "city_SE3_egovehicle.feather", dst)
    with pytest.warns(UserWarning, match=rf"av2 log '{AV2_SAMPLE_LOG}': no map folder"):
        f = AV2Source(str(tmp_path)).frame(AV2_SAMPLE_LOG, 0)
    assert f.meta["ground_source"] == "lidar" and f.gt is None
    assert f.meta["axle_height"] == pytest.approx(frames[0].meta["axle_height"], abs=0.10)
    road = fit_road_plane(f.points)
    assert abs(road.height) < 0.10 and road.tilt_deg <= 2.0
    ground = _ground_flags(folder)
    r = np.hypot(f.points[:, 0], f.points[:, 1])
    assert abs(np.median(f.points[ground & (r >= 5) & (r <= 30), 2])) < 0.10
