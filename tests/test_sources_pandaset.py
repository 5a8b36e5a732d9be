"""PandaSet source on fixtures written in the devkit's exact on-disk layout (pickled DataFrames)."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

pd = pytest.importorskip("pandas")

from oyster import ConfigError, DataError  # noqa: E402
from oyster.data.sources import PandaSetSource, SyntheticSource, build_source  # noqa: E402
from oyster.data.sources.base import count_points_in_boxes  # noqa: E402
from oyster.data.sources.pandaset import CLASS_MAP, PICKLE_WARNING  # noqa: E402
from oyster.geometry.transforms import se3_from_quaternion  # noqa: E402

H = 1.8
PANDASET_LABEL = {"vehicle": "Car", "pedestrian": "Pedestrian", "cyclist": "Bicycle"}


def quat_z(yaw: float) -> dict:
    return {"w": math.cos(yaw / 2), "x": 0.0, "y": 0.0, "z": math.sin(yaw / 2)}


def write_sequence(root, frames, gz=True, seq="001"):
    """Write ego-frame frames as a PandaSet sequence (world frame; lidar x right, y forward)."""
    lidar = root / seq / "lidar"
    cub = root / seq / "annotations" / "cuboids"
    lidar.mkdir(parents=True)
    cub.mkdir(parents=True)
    poses, stamps = [], []
    ext = ".pkl.gz" if gz else ".pkl"
    for i, f in enumerate(frames):
        # The lidar's pose: somewhere in the world, heading (its +y axis) rotated by `yaw`.
        yaw = 0.3 + 0.05 * i
        pos = {"x": 100.0 + 2 * i, "y": -50.0 + i, "z": 10.0}
        poses.append({"position": pos, "heading": quat_z(yaw)})
        stamps.append(1.55e9 + 0.1 * i)
        world_from_lidar = se3_from_quaternion([pos["x"], pos["y"], pos["z"]],
                                               list(quat_z(yaw).values()))
        p = f.points.astype(np.float64)
        lidar_pts = np.column_stack([-p[:, 1], p[:, 0], p[:, 2] - H])
        w = lidar_pts @ world_from_lidar[:3, :3].T + world_from_lidar[:3, 3]
        df = pd.DataFrame({"x": w[:, 0], "y": w[:, 1], "z": w[:, 2],
                           "i": np.zeros(len(w)), "t": np.full(len(w), stamps[-1]),
                           "d": np.zeros(len(w), np.int64)})
        # A few forward-lidar (d = 1) points far away that must be ignored.
        extra = pd.DataFrame({"x": [1e3], "y": [1e3], "z": [0.0], "i": [0.0], "t": [0.0], "d": [1]})
        pd.concat([df, extra], ignore_index=True).to_pickle(lidar / f"{i:02d}{ext}")
        g = f.gt
        c = np.column_stack([-g.y.astype(np.float64), g.x, g.z - H])
        cw = c @ world_from_lidar[:3, :3].T + world_from_lidar[:3, 3]
        # Ego yaw is from ego +x = lidar +y; the world yaw is from world +y: add the lidar's yaw.
        yw = g.yaw.astype(np.float64) + yaw
        cuboids = pd.DataFrame({
            "uuid": [f"u{t}" for t in g.track_id], "label": [PANDASET_LABEL[x] for x in g.label],
            "yaw": yw, "stationary": False, "camera_used": 0,
            "position.x": cw[:, 0], "position.y": cw[:, 1], "position.z": cw[:, 2],
            "dimensions.x": g.w, "dimensions.y": g.l, "dimensions.z": g.h,
            "cuboids.sibling_id": "-", "cuboids.sensor_id": -1})
        # A duplicate seen by the forward lidar only (sensor_id 1) must be dropped.
        dup = cuboids.iloc[:1].copy()
        dup["cuboids.sensor_id"] = 1
        pd.concat([cuboids, dup], ignore_index=True).to_pickle(cub / f"{i:02d}{ext}")
    (lidar / "poses.json").write_text(json.dumps(poses))
    (lidar / "timestamps.json").write_text(json.dumps(stamps))
    return root / seq


@pytest.fixture(scope="module")
def frames():
    s = SyntheticSource(num_logs=1, frames_per_log=2, seed=5, azimuth_step_deg=0.8)
    return [s.frame("synth-000", i) for i in range(2)]


@pytest.mark.parametrize("gz", [True, False])
def test_ego_frame_conversion(tmp_path, frames, gz):
    write_sequence(tmp_path, frames, gz=gz)
    with pytest.warns(UserWarning, match="pickles") as rec:
        src = PandaSetSource(str(tmp_path), sensor_height=H)
    assert str(rec[0].message) == PICKLE_WARNING and "trust" in PICKLE_WARNING
    assert src.log_ids() == ["001"] and src.num_frames("001") == 2
    for i, ref in enumerate(frames):
        f = src.frame("001", i)
        assert len(f) == len(ref)
        np.testing.assert_allclose(f.points, ref.points, atol=2e-3)
        g, r = f.gt, ref.gt
        assert len(g) == len(r)  # the sensor_id 1 duplicate is gone
        np.testing.assert_allclose(np.column_stack([g.x, g.y, g.z, g.l, g.w, g.h]),
                                   np.column_stack([r.x, r.y, r.z, r.l, r.w, r.h]), atol=2e-3)
        np.testing.assert_allclose(np.angle(np.exp(1j * (g.yaw - r.yaw))), 0, atol=1e-5)
        assert list(g.label) == list(r.label)
        assert len(set(g.track_id)) == len(g)
        # Ground near z = 0 and a known box's points inside its ground-truth box.
        near = (ref.meta["hit_kind"] == 0) & (np.hypot(*ref.points[:, :2].T) < 20)
        assert near.sum() > 1000 and np.abs(f.points[near, 2]).max() < 0.5
        big = int(np.argmax(ref.meta["gt_num_points"]))
        n = f.meta["gt_num_points"][big]
        assert n >= ref.meta["gt_num_points"][big] * 0.9
    # Track ids are stable across frames (hash of the uuid).
    a, b = src.frame("001", 0).gt, src.frame("001", 1).gt
    assert len(np.intersect1d(a.track_id, b.track_id)) > 0
    # Beams inferred from elevation match the simulator's beam ids.
    f = src.frame("001", 0)
    assert np.mean(f.beam == frames[0].beam) > 0.95
    # Poses: ego = lidar rotated, origin H below the sensor.
    ts = src.timestamps("001")
    assert ts[0] == 1_550_000_000_000_000_000 and np.diff(ts)[0] == 100_000_000


def test_world_points_preserved_through_pose(tmp_path, frames):
    write_sequence(tmp_path, frames)
    with pytest.warns(UserWarning):
        src = PandaSetSource(str(tmp_path), sensor_height=H)
    f = src.frame("001", 1)
    world = f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
    df = pd.read_pickle(tmp_path / "001" / "lidar" / "01.pkl.gz")
    df = df[df["d"] == 0]
    np.testing.assert_allclose(world, df[["x", "y", "z"]].to_numpy(), atol=2e-3)


def test_estimated_sensor_height(tmp_path, frames):
    write_sequence(tmp_path, frames)
    with pytest.warns(UserWarning):
        src = build_source({"name": "pandaset", "root": str(tmp_path)})
    f = src.frame("001", 0)
    assert f.meta["sensor_height"] == pytest.approx(H, abs=0.1)


def test_class_map_covers_28_classes():
    assert len(CLASS_MAP) == 28
    assert set(CLASS_MAP.values()) == {"vehicle", "pedestrian", "cyclist", "other"}


def test_pandas_imported_lazily():
    import subprocess
    import sys

    code = ("import sys, oyster.data.sources; from oyster.registry import SOURCES; "
            "SOURCES.names(); print('pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_bad_inputs(tmp_path, frames):
    seq = write_sequence(tmp_path, frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # truncated pickle
        p = seq / "lidar" / "01.pkl.gz"
        p.write_bytes(p.read_bytes()[:100])
        src = PandaSetSource(str(tmp_path), sensor_height=H)
        src.frame("001", 0)
        with pytest.raises(DataError, match=r"01\.pkl\.gz: cannot read pickle"):
            src.frame("001", 1)
        # missing file
        p.unlink()
        with pytest.raises(DataError, match="missing 01.pkl.gz"):
            PandaSetSource(str(tmp_path), sensor_height=H).frame("001", 1)
        # NaN point
        df = pd.read_pickle(seq / "lidar" / "00.pkl.gz")
        df.loc[3, "y"] = np.nan
        df.to_pickle(seq / "lidar" / "00.pkl.gz")
        with pytest.raises(DataError, match="frame 0.*point 3 has a non-finite"):
            PandaSetSource(str(tmp_path), sensor_height=H).frame("001", 0)
        # duplicated timestamps, bad pose, length mismatch
        (seq / "lidar" / "timestamps.json").write_text(json.dumps([1.0, 1.0]))
        with pytest.raises(DataError, match="duplicated at frames 0 and 1"):
            PandaSetSource(str(tmp_path), sensor_height=H).timestamps("001")
        (seq / "lidar" / "timestamps.json").write_text(json.dumps([1.0, 1.1]))
        poses = json.loads((seq / "lidar" / "poses.json").read_text())
        del poses[1]["heading"]
        (seq / "lidar" / "poses.json").write_text(json.dumps(poses))
        with pytest.raises(DataError, match=r"poses\.json, frame 1: bad or missing pose"):
            PandaSetSource(str(tmp_path), sensor_height=H).poses("001")
        (seq / "lidar" / "poses.json").write_text(json.dumps(poses[:1]))
        with pytest.raises(DataError, match="poses.json has 1 frames but timestamps.json has 2"):
            PandaSetSource(str(tmp_path), sensor_height=H).num_frames("001")


def test_empty_frame(tmp_path, frames):
    seq = write_sequence(tmp_path, frames)
    pd.DataFrame({c: np.zeros(0) for c in "xyzitd"}).to_pickle(seq / "lidar" / "00.pkl.gz")
    with pytest.warns(UserWarning):
        f = PandaSetSource(str(tmp_path), sensor_height=H).frame("001", 0)
    assert len(f) == 0 and f.points.shape == (0, 3)


def test_count_points_in_boxes_against_loop():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-10, 10, (2000, 3))
    boxes = np.column_stack([rng.uniform(-8, 8, (20, 3)), rng.uniform(0.5, 5, (20, 3)),
                             rng.uniform(-np.pi, np.pi, 20)])
    ref = []
    for x, y, z, l, w, h, yaw in boxes:
        d = pts - [x, y, z]
        u = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
        v = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        ref.append(int(np.sum((abs(u) <= l / 2) & (abs(v) <= w / 2) & (abs(d[:, 2]) <= h / 2))))
    assert count_points_in_boxes(pts, boxes).tolist() == ref


# -- tilted lidar poses over a known road: the ego frame must be levelled, road at z = 0 ---------
#
# A small seeded ray caster writes PandaSet sequences whose lidar is tilted (roll, pitch) over a
# world road z = slope . (x, y) + z0, with upright boxes (annotated cuboids) and an unannotated
# wall. The beams are fixed in the tilted lidar, as on the real car, so beam ids are known exactly.

TRUE_H = 1.75


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def quat_wxyz(r: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (w > 0 branch: rotations < 180°)."""
    w = math.sqrt(max(1.0 + np.trace(r), 0.0)) / 2
    return [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
            (r[1, 0] - r[0, 1]) / (4 * w)]


def cast(origin, dirs, slope, z0, boxes, max_range=120.0):
    """Nearest hit of rays ``origin + t dirs`` on the road and on upright boxes.

    ``boxes``: (B, 7) world [x, y, z, l, w, h, yaw from +x]. Returns (t (R,), kind (R,)): kind -1
    the road, b >= 0 box b, -2 no hit within ``max_range``.
    """
    gx, gy = slope
    denom = dirs[:, 2] - gx * dirs[:, 0] - gy * dirs[:, 1]
    num = z0 + gx * origin[0] + gy * origin[1] - origin[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_road = np.where(denom < -1e-9, num / denom, np.inf)
    best, kind = np.where(t_road > 0, t_road, np.inf), np.full(len(dirs), -1)
    for b, (x, y, z, l, w, h, yaw) in enumerate(boxes):  # a handful of boxes
        r = rot_z(yaw)
        o = r.T @ (origin - [x, y, z])
        d = dirs @ r  # = (r.T @ dirs.T).T
        half = np.array([l, w, h]) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / d, (half - o) / d
        t_in = np.minimum(t1, t2).max(axis=1)
        t_out = np.maximum(t1, t2).min(axis=1)
        hit = (t_in <= t_out) & (t_in > 0) & (t_in < best)
        best, kind = np.where(hit, t_in, best), np.where(hit, b, kind)
    kind = np.where(best <= max_range, kind, -2)
    return best, kind


def write_tilted_sequence(root, *, seed=0, seq="101", frames=4, roll_deg=2.0, pitch_deg=1.0,
                          height=TRUE_H, slope=(0.0, 0.0), noise=0.0, objects=True, wall=False,
                          az_step_deg=1.0):
    """Write a PandaSet sequence with a tilted lidar over a road ``z = slope . (x, y) + z0``.

    The car drives along a seeded world heading ``psi`` (+2 m per frame); ``roll_deg`` and
    ``pitch_deg`` are the lidar's roll about its forward axis and pitch about its right axis (each
    frame jitters them by up to ±0.2°); ``noise`` is the range noise σ (m). Returns a dict with, per
    frame, the true beam ids, the number of returns hitting each cuboid, world_from_lidar and the
    true ego heading; the world cuboids (x, y, z, l, w, h, yaw from world +x) as annotated (5 cm
    larger than the cast boxes on each side); and the world road's tilt in degrees.
    """
    from oyster.data.sources.sensor import pandar64

    rng = np.random.default_rng(seed)
    table = pandar64()
    az = np.radians(np.arange(0.0, 360.0, az_step_deg))
    el = np.repeat(table.elevation, len(az))
    azs = np.tile(az, table.num_beams) + np.repeat(table.azimuth_offset, len(az))
    dirs_l = np.column_stack([np.cos(el) * np.cos(azs), np.cos(el) * np.sin(azs), np.sin(el)])
    beam_true = np.repeat(np.arange(table.num_beams), len(az)).astype(np.int16)

    z0 = 10.0
    psi = float(rng.uniform(-np.pi, np.pi))
    fwd, left = np.array([math.cos(psi), math.sin(psi)]), np.array([-math.sin(psi), math.cos(psi)])
    start = np.array([300.0, -120.0])
    road = lambda xy: z0 + slope[0] * xy[..., 0] + slope[1] * xy[..., 1]  # noqa: E731

    # Cast boxes: cars, pedestrians and a cone beside the path, floating 0.3 m (cars) / 0.15 m above
    # the road, so that no road return falls in an annotated cuboid (5 cm larger on each side).
    cast_boxes, labels = [], []
    if objects:
        for along, across, lab in [(12, 4.0, "Car"), (22, -4.5, "Car"), (-14, 3.5, "Car"),
                                   (8, -7.0, "Pedestrian"), (-6, 6.5, "Pedestrian"),
                                   (16, 2.8, "Cones")]:
            xy = start + (along + rng.uniform(-1, 1)) * fwd + across * left
            l, w, h, clear = {"Car": (4.5, 1.8, 1.5, 0.3), "Pedestrian": (0.6, 0.6, 1.7, 0.15),
                              "Cones": (0.4, 0.4, 0.7, 0.15)}[lab]
            yaw = psi + rng.uniform(-0.3, 0.3)
            cast_boxes.append([xy[0], xy[1], road(xy) + clear + h / 2, l, w, h, yaw])
            labels.append(lab)
    ann = np.array(cast_boxes).reshape(-1, 7) + [0, 0, 0, 0.1, 0.1, 0.1, 0]
    walls = []
    if wall:  # 60 m of 3 m high wall, 9 m to the left of the path, not annotated
        xy = start + 10 * fwd + 9.0 * left
        walls.append([xy[0], xy[1], road(xy) + 1.0, 60.0, 0.3, 6.0, psi])
    all_boxes = np.array(cast_boxes + walls).reshape(-1, 7)

    lidar = root / seq / "lidar"
    cub = root / seq / "annotations" / "cuboids"
    lidar.mkdir(parents=True)
    cub.mkdir(parents=True)
    poses, stamps, out = [], [], {"beam": [], "counts": [], "world_from_lidar": [], "heading": []}
    for i in range(frames):
        xy = start + 2.0 * i * fwd
        origin = np.array([xy[0], xy[1], road(xy) + height])
        roll = math.radians(roll_deg + rng.uniform(-0.2, 0.2))
        pitch = math.radians(pitch_deg + rng.uniform(-0.2, 0.2))
        # lidar +y forward: at zero tilt its +y is world (cos psi, sin psi), so yaw = psi - 90°.
        r = rot_z(psi - math.pi / 2) @ rot_y(roll) @ rot_x(pitch)
        dirs = dirs_l @ r.T
        t, kind = cast(origin, dirs, slope, z0, all_boxes)
        keep = kind != -2
        t = t[keep] + (rng.normal(0, noise, keep.sum()) if noise else 0.0)
        world = origin + t[:, None] * dirs[keep]
        kind = kind[keep]
        stamps.append(1.6e9 + 0.1 * i)
        q = quat_wxyz(r)
        poses.append({"position": dict(zip("xyz", origin.tolist(), strict=True)),
                      "heading": dict(zip("wxyz", q, strict=True))})
        df = pd.DataFrame({"x": world[:, 0], "y": world[:, 1], "z": world[:, 2],
                           "i": np.zeros(len(world)), "t": np.full(len(world), stamps[-1]),
                           "d": np.zeros(len(world), np.int64)})
        gt_lidar = pd.DataFrame({"x": [origin[0] + 5], "y": [origin[1]], "z": [origin[2] + 40],
                                 "i": [0.0], "t": [0.0], "d": [1]})  # PandarGT: ignored
        pd.concat([df, gt_lidar], ignore_index=True).to_pickle(lidar / f"{i:02d}.pkl.gz")
        pd.DataFrame({
            "uuid": [f"obj{k}" for k in range(len(ann))], "label": labels,
            "yaw": ann[:, 6] - math.pi / 2,  # devkit yaw is measured from world +y
            "position.x": ann[:, 0], "position.y": ann[:, 1], "position.z": ann[:, 2],
            "dimensions.x": ann[:, 4], "dimensions.y": ann[:, 3], "dimensions.z": ann[:, 5],
            "cuboids.sensor_id": np.full(len(ann), -1)}).to_pickle(cub / f"{i:02d}.pkl.gz")
        world_from_lidar = np.eye(4)
        world_from_lidar[:3, :3], world_from_lidar[:3, 3] = r, origin
        out["beam"].append(beam_true[keep])
        out["counts"].append(np.bincount(kind[(kind >= 0) & (kind < len(ann))],
                                         minlength=len(ann)))
        out["world_from_lidar"].append(world_from_lidar)
        out["heading"].append(math.atan2(r[1, 1], r[0, 1]))
    (lidar / "poses.json").write_text(json.dumps(poses))
    (lidar / "timestamps.json").write_text(json.dumps(stamps))
    out["cuboids"] = ann
    out["road_tilt_deg"] = math.degrees(math.atan(math.hypot(*slope)))
    return out


def tilted_source(root, **kw) -> PandaSetSource:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*pickles")
        return PandaSetSource(str(root), **kw)


@pytest.mark.parametrize("roll,pitch", [(2.0, 1.0), (-2.5, -0.5)])
def test_tilted_pose_gives_levelled_ego_frame(tmp_path, roll, pitch):
    from oyster.geometry.plane import fit_road_plane

    truth = write_tilted_sequence(tmp_path, roll_deg=roll, pitch_deg=pitch, seed=1)
    src = tilted_source(tmp_path)
    poses = src.poses("101")  # before any frame is read: must estimate the same height
    for i in range(src.num_frames("101")):
        f = src.frame("101", i)
        assert f.meta["sensor_height"] == pytest.approx(TRUE_H, abs=0.01)
        road = fit_road_plane(f.points)
        assert abs(road.height) <= 0.03 and road.tilt_deg <= 0.2
        # The frame: ego z = world z; ego +x = the lidar's forward axis on the world x-y plane;
        # origin sensor_height below the sensor.
        np.testing.assert_allclose(f.pose, poses[i], atol=1e-12)
        psi = truth["heading"][i]
        np.testing.assert_allclose(f.pose[:3, :3], rot_z(psi), atol=1e-9)
        sensor = truth["world_from_lidar"][i][:3, 3]
        np.testing.assert_allclose(f.pose[:3, 3], sensor - [0, 0, f.meta["sensor_height"]],
                                   atol=1e-9)
        # Beams still come from the tilted lidar's own frame (exact on these rays).
        assert np.mean(f.beam == truth["beam"][i]) > 0.995
        # Cuboids: upright in the levelled frame, holding exactly the returns that hit them.
        g = f.gt
        assert f.meta["gt_num_points"].tolist() == truth["counts"][i].tolist()
        assert truth["counts"][i].min() > 0
        dyaw = g.yaw - (truth["cuboids"][:, 6] - psi)
        np.testing.assert_allclose(np.angle(np.exp(1j * dyaw)), 0, atol=1e-6)  # yaw is float32
        assert list(g.label) == ["vehicle"] * 3 + ["pedestrian"] * 2 + ["other"]
        # World points survive the round trip through the pose.
        df = pd.read_pickle(tmp_path / "101" / "lidar" / f"{i:02d}.pkl.gz")
        world = f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
        np.testing.assert_allclose(world, df[df["d"] == 0][["x", "y", "z"]].to_numpy(), atol=1e-4)


@pytest.mark.parametrize("slope,noise", [((0.03, 0.0), 0.02), ((0.0, -0.03), 0.02),
                                         ((0.02, 0.02), 0.0)])
def test_sloped_street_with_objects_and_wall(tmp_path, slope, noise):
    """A 3 % slope (across, along or both), range noise, objects and a wall in the ring."""
    from oyster.geometry.plane import fit_road_plane

    truth = write_tilted_sequence(tmp_path, slope=slope, noise=noise, wall=True, frames=6, seed=2)
    src = tilted_source(tmp_path)
    heights = set()
    for i in range(6):
        f = src.frame("101", i)
        heights.add(f.meta["sensor_height"])
        road = fit_road_plane(f.points)
        assert abs(road.height) <= 0.10
        # ego z is world z: the ego-frame road is exactly as tilted as the world road.
        assert abs(road.tilt_deg - truth["road_tilt_deg"]) <= 0.25
        if noise == 0:
            assert f.meta["gt_num_points"].tolist() == truth["counts"][i].tolist()
        else:  # a few returns on a cuboid's skin are pushed out of it by the range noise
            assert f.meta["gt_num_points"].sum() >= 0.99 * truth["counts"][i].sum()
    assert len(heights) == 1  # one height per log: the frame does not jump
    assert heights.pop() == pytest.approx(TRUE_H, abs=0.05)


def test_sensor_height_option_overrides_estimate(tmp_path):
    from oyster.geometry.plane import fit_road_plane

    write_tilted_sequence(tmp_path, frames=2)
    src = tilted_source(tmp_path, sensor_height=1.6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no estimate, so no fallback warning either
        f = src.frame("101", 1)
    assert f.meta["sensor_height"] == 1.6
    road = fit_road_plane(f.points)
    assert road.height == pytest.approx(1.6 - TRUE_H, abs=0.03) and road.tilt_deg <= 0.2
    for bad in (float("nan"), "1.7"):
        with pytest.raises(ConfigError, match="sensor_height must be a finite number"):
            tilted_source(tmp_path, sensor_height=bad)


def test_height_fallback_warns_naming_the_log(tmp_path):
    from oyster.data.sources.pandaset import DEFAULT_SENSOR_HEIGHT

    write_tilted_sequence(tmp_path, frames=2, seq="207")
    for i in range(2):  # keep only returns within 4 m of the sensor: no 5-30 m ring
        path = tmp_path / "207" / "lidar" / f"{i:02d}.pkl.gz"
        df = pd.read_pickle(path)
        pos = json.loads((tmp_path / "207" / "lidar" / "poses.json").read_text())[i]["position"]
        df[np.hypot(df["x"] - pos["x"], df["y"] - pos["y"]) < 4.0].to_pickle(path)
    src = tilted_source(tmp_path)
    with pytest.warns(UserWarning, match=r"log '207': no road plane .* default sensor_height 1\.8"):
        poses = src.poses("207")
    assert DEFAULT_SENSOR_HEIGHT == 1.8
    f = src.frame("207", 0)
    assert f.meta["sensor_height"] == DEFAULT_SENSOR_HEIGHT
    np.testing.assert_allclose(f.pose, poses[0])


def test_level_pose_keeps_heading_only():
    from oyster.data.sources.pandaset import level_pose

    rng = np.random.default_rng(3)
    poses = np.tile(np.eye(4), (20, 1, 1))
    for k in range(20):
        poses[k, :3, :3] = (rot_z(rng.uniform(-np.pi, np.pi)) @ rot_y(rng.uniform(-0.2, 0.2))
                            @ rot_x(rng.uniform(-0.2, 0.2)))
        poses[k, :3, 3] = rng.uniform(-100, 100, 3)
    lv = level_pose(poses)
    fwd = poses[:, :3, 1]
    np.testing.assert_allclose(lv[:, :3, 2], np.tile([0.0, 0.0, 1.0], (20, 1)), atol=1e-12)
    np.testing.assert_allclose(lv[:, 2, :3], np.tile([0.0, 0.0, 1.0], (20, 1)), atol=1e-12)
    np.testing.assert_allclose(np.arctan2(lv[:, 1, 0], lv[:, 0, 0]),
                               np.arctan2(fwd[:, 1], fwd[:, 0]), atol=1e-12)
    np.testing.assert_allclose(lv[:, :3, 3], poses[:, :3, 3])
    # A level lidar pose: the levelled frame is the lidar frame turned by -90° about z.
    lidar = np.eye(4)
    lidar[:3, :3] = rot_z(0.4)
    np.testing.assert_allclose(level_pose(lidar)[:3, :3], rot_z(0.4 + np.pi / 2), atol=1e-12)
    # A lidar looking straight up has no heading: the error names the file and the frame.
    up = np.tile(np.eye(4), (3, 1, 1))
    up[1, :3, :3] = rot_x(np.pi / 2)
    with pytest.raises(DataError, match=r"seq/lidar/poses\.json: the lidar pose \(frame 1\)"):
        level_pose(up, "seq/lidar/poses.json")
