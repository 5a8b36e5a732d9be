"""``oyster export``: AV2 annotations and KITTI label files, round trips through the readers."""

from __future__ import annotations

import math
import uuid

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
import yaml

from oyster import ConfigError, DataError
from oyster.cli import main
from oyster.data.sources import build_source
from oyster.data.sources.base import count_points_in_boxes
from oyster.export import export_store
from oyster.export.av2 import ANNOTATION_COLUMNS, TRACK_NAMESPACE
from oyster.export.common import map_labels
from oyster.export.kitti import calib_text, kitti_fields, read_kitti_label, read_kitti_log
from oyster.labelstore import LabelStore
from oyster.structures import Boxes
from test_sources_av2 import write_map

LOG = "0c6e62d7-bdfa-3061-8d3d-03b13aa21f68"
LIDAR = (1.35, 0.02, 1.9)  # the up_lidar in AV2's egovehicle frame (rear-axle origin)
AXLE = 0.25  # the rear-axle origin above the road (exact in float16 with the road at city z 1.75)
T0 = 315_967_000_000_000_000


def write_av2_log(root, n_frames=3, seed=0):
    """A minimal AV2 Sensor log: lidar sweeps, city poses, calibration, a flat ground map (the road
    AXLE below AV2's rear-axle origin); no annotations.

    Points are random in AV2's egovehicle frame; returns the log folder and the timestamps.
    """
    rng = np.random.default_rng(seed)
    folder = root / "val" / LOG
    lidar = folder / "sensors" / "lidar"
    lidar.mkdir(parents=True)
    (folder / "calibration").mkdir()
    ts = [T0 + i * 100_000_000 for i in range(n_frames)]
    for t in ts:
        p = rng.uniform([-20, -20, 0], [40, 20, 3], size=(2000, 3)).astype(np.float32)
        feather.write_feather(pa.table({
            "x": p[:, 0], "y": p[:, 1], "z": p[:, 2],
            "intensity": np.zeros(len(p), np.uint8),
            "laser_number": rng.integers(0, 64, len(p)).astype(np.uint8),
            "offset_ns": np.zeros(len(p), np.uint32)}), lidar / f"{t}.feather")
    yaw = 0.2 * np.arange(n_frames)
    feather.write_feather(pa.table({
        "timestamp_ns": np.array(ts, np.int64), "qw": np.cos(yaw / 2),
        "qx": np.zeros(n_frames), "qy": np.zeros(n_frames), "qz": np.sin(yaw / 2),
        "tx_m": 100.0 + np.arange(n_frames), "ty_m": np.full(n_frames, -7.0),
        "tz_m": np.full(n_frames, 2.0)}), folder / "city_SE3_egovehicle.feather")
    feather.write_feather(pa.table({
        "sensor_name": ["up_lidar", "down_lidar"], "qw": [1.0, 1.0], "qx": [0.0, 0.0],
        "qy": [0.0, 0.0], "qz": [0.0, 0.0], "tx_m": [LIDAR[0], LIDAR[0]],
        "ty_m": [LIDAR[1], LIDAR[1]], "tz_m": [LIDAR[2], 1.7]}),
        folder / "calibration" / "egovehicle_SE3_sensor.feather")
    write_map(folder, height=lambda x, y: np.full(np.shape(x), 2.0 - AXLE), centre=(101.0, -7.0),
              box=((90.0, 115.0), (-20.0, 6.0)))
    return folder, ts


def random_boxes(rng, n, with_height=True, labels=("vehicle", "pedestrian", "cyclist")):
    cols = {
        "x": rng.uniform(-30, 60, n), "y": rng.uniform(-30, 30, n),
        "l": rng.uniform(0.5, 10, n), "w": rng.uniform(0.5, 3, n),
        "yaw": rng.uniform(-math.pi, math.pi, n),
        "score": rng.uniform(0, 1, n), "track_id": rng.integers(-1, 5, n),
        "label": rng.choice(np.array(labels, dtype=object), n),
    }
    if with_height:
        cols["h"] = rng.uniform(0.5, 4, n)
        cols["z"] = cols["h"] / 2 + rng.uniform(-0.2, 0.2, n)
    return Boxes(cols)


@pytest.fixture()
def av2_store(tmp_path):
    """An AV2 log, its source config, and a label store of random boxes on its 3 frames."""
    root = tmp_path / "av2"
    folder, ts = write_av2_log(root)
    cfg = tmp_path / "av2.yaml"
    cfg.write_text(yaml.safe_dump({"data": {"init_args": {
        "source": {"name": "av2", "root": str(root)}}}}))
    rng = np.random.default_rng(1)
    frames = [random_boxes(rng, 7), Boxes.empty(("z", "h", "score", "track_id", "label")),
              random_boxes(rng, 5)]
    store = LabelStore(tmp_path / "round_1")
    store.write(LOG, frames, timestamps_ns=ts, round=1, source="detector")
    return {"root": root, "folder": folder, "ts": ts, "cfg": cfg, "frames": frames,
            "labels": store.root}


def assert_same_boxes(got: Boxes, want: Boxes, atol=2e-5):
    assert len(got) == len(want)
    np.testing.assert_allclose(got.x, want.x, atol=atol)
    np.testing.assert_allclose(got.y, want.y, atol=atol)
    np.testing.assert_allclose(got.l, want.l, atol=atol)
    np.testing.assert_allclose(got.w, want.w, atol=atol)
    # yaw: compare on the circle (±pi are the same heading)
    d = np.angle(np.exp(1j * (got.yaw.astype(np.float64) - want.yaw.astype(np.float64))))
    np.testing.assert_allclose(d, 0.0, atol=1e-5)
    if want.z is not None:
        np.testing.assert_allclose(got.z, want.z, atol=atol)
        np.testing.assert_allclose(got.h, want.h, atol=atol)


# --------------------------------------------------------------------------------------- AV2


def test_av2_round_trip_through_the_av2_source(av2_store, tmp_path):
    out = tmp_path / "export"
    assert main(["export", "--labels", str(av2_store["labels"]), "--format", "av2",
                 "--out", str(out), "--config", str(av2_store["cfg"])]) == 0
    path = out / LOG / "annotations.feather"
    table = feather.read_table(path)
    assert tuple(table.column_names) == ANNOTATION_COLUMNS
    assert table.schema.field("timestamp_ns").type == pa.int64()
    assert table.schema.field("num_interior_pts").type == pa.uint32()
    assert table.schema.field("tx_m").type == pa.float32()
    # Put the export into the log (as a user of the AV2 layout would) and read it back.
    (av2_store["folder"] / "annotations.feather").write_bytes(path.read_bytes())
    src = build_source({"name": "av2", "root": str(av2_store["root"])})
    for i, want in enumerate(av2_store["frames"]):
        f = src.frame(LOG, i)
        assert_same_boxes(f.gt, want)
        assert list(f.gt.label) == list(want.label)  # oyster classes survive via AV2 categories
        # num_interior_pts is the number of sweep points inside each 3D box
        b7 = np.stack([want.x, want.y, want.z, want.l, want.w, want.h, want.yaw], axis=1)
        np.testing.assert_array_equal(f.meta["gt_num_points"],
                                      count_points_in_boxes(f.points, b7))
    # The same track id gives the same uuid on every frame; untracked boxes get their own.
    a = table.to_pandas()
    tid = np.concatenate([b.track_id for b in av2_store["frames"]])
    for t in np.unique(tid[tid >= 0]):
        assert a["track_uuid"][tid == t].nunique() == 1
        assert a["track_uuid"][tid == t].iloc[0] == str(uuid.uuid5(TRACK_NAMESPACE, f"{LOG}/{t}"))
    assert a["track_uuid"][tid < 0].nunique() == (tid < 0).sum()
    assert a["timestamp_ns"].tolist() == [av2_store["ts"][0]] * 7 + [av2_store["ts"][2]] * 5


def test_av2_hand_computed_row(tmp_path):
    # One box at ego (10, 2), yaw 90°, no z/h, no label: AV2 centre = ego + up_lidar (x, y), and
    # its height h/2 above oyster's road, which is AXLE below AV2's origin.
    root = tmp_path / "av2"
    write_av2_log(root, n_frames=1)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"data": {"init_args": {"source": {"name": "av2",
                                                                       "root": str(root)}}}}))
    store = LabelStore(tmp_path / "s")
    store.write(LOG, [Boxes.from_bev([[10.0, 2.0, 4.0, 2.0, math.pi / 2]])], timestamps_ns=[T0])
    out = tmp_path / "e"
    main(["export", "--labels", str(store.root), "--format", "av2", "--out", str(out),
          "--config", str(cfg), "--default_height", "1.5"])
    row = feather.read_table(out / LOG / "annotations.feather").to_pylist()[0]
    assert row["category"] == "REGULAR_VEHICLE"
    assert row["tx_m"] == pytest.approx(10.0 + LIDAR[0], abs=1e-6)
    assert row["ty_m"] == pytest.approx(2.0 + LIDAR[1], abs=1e-6)
    assert row["tz_m"] == pytest.approx(0.75 - AXLE) and row["height_m"] == pytest.approx(1.5)
    assert (row["qw"], row["qz"]) == (pytest.approx(math.sqrt(0.5)), pytest.approx(math.sqrt(0.5)))
    assert row["qx"] == row["qy"] == 0.0
    assert (row["length_m"], row["width_m"]) == (4.0, 2.0)


def test_av2_without_source_uses_store_timestamps_and_no_offset(av2_store, tmp_path):
    out = tmp_path / "e"
    export_store(av2_store["labels"], "av2", out, progress=False)
    a = feather.read_table(out / LOG / "annotations.feather").to_pandas()
    want = Boxes.concatenate(av2_store["frames"])
    np.testing.assert_allclose(a["tx_m"], want.x, atol=1e-5)  # oyster's ego frame as is
    assert (a["num_interior_pts"] == 0).all()


def test_av2_filters_scores_and_ignored(tmp_path):
    b = Boxes.from_bev(np.tile([[5.0, 0.0, 4.0, 2.0, 0.0]], (3, 1)), score=[0.2, 0.5, 0.9],
                       ignore=[False, True, False])
    store = LabelStore(tmp_path / "s")
    store.write("log", [b], timestamps_ns=[7])
    s = export_store(store.root, "av2", tmp_path / "e", min_score=0.3, progress=False)
    assert s == {"logs": 1, "frames": 1, "boxes": 1}
    assert feather.read_table(tmp_path / "e" / "log" / "annotations.feather").num_rows == 1
    s = export_store(store.root, "av2", tmp_path / "k", ignored="keep", progress=False)
    assert s["boxes"] == 3


def test_av2_errors_name_the_log(av2_store, tmp_path):
    store = LabelStore(tmp_path / "nots")
    store.write(LOG, [Boxes.empty()])  # no timestamps recorded
    with pytest.raises(DataError, match="no timestamps for log"):
        export_store(store.root, "av2", tmp_path / "e", progress=False)
    src = build_source({"name": "av2", "root": str(av2_store["root"])})
    bad = LabelStore(tmp_path / "bad")
    bad.write(LOG, [Boxes.empty()], timestamps_ns=[123])
    with pytest.raises(DataError, match=r"frame 0: the store's timestamp 123 differs"):
        export_store(bad.root, "av2", tmp_path / "e", source=src, progress=False)
    with pytest.raises(DataError, match="holds no label files"):
        export_store(tmp_path / "empty", "av2", tmp_path / "e", progress=False)
    with pytest.raises(DataError, match=r"no labels for log\(s\) \['nope'\]"):
        export_store(av2_store["labels"], "av2", tmp_path / "e", logs=["nope"], progress=False)
    with pytest.raises(ConfigError, match="--format must be one of"):
        export_store(av2_store["labels"], "csv", tmp_path / "e", progress=False)


# ------------------------------------------------------------------------------------- KITTI


def test_kitti_hand_computed_line():
    # Ego box at (10, 2, z=1), l 4, w 2, h 2, heading +y (yaw 90°).
    b = Boxes({"x": [10.0], "y": [2.0], "z": [1.0], "l": [4.0], "w": [2.0], "h": [2.0],
               "yaw": [math.pi / 2], "score": [0.5], "label": ["vehicle"]})
    types, nums = kitti_fields(b)
    assert types.tolist() == ["Car"]
    alpha, h, w, l_, x, y, z, ry, score = nums[0, [2, 7, 8, 9, 10, 11, 12, 13, 14]]
    assert (h, w, l_) == (2.0, 2.0, 4.0)
    # camera frame: x right = -y_ego, y down = -(bottom height) = 0, z forward = x_ego
    assert (x, y, z) == (pytest.approx(-2.0), pytest.approx(0.0), pytest.approx(10.0))
    # heading +y_ego is camera -x: rotation_y = -pi (wrapped into [-pi, pi))
    assert ry == pytest.approx(-math.pi)
    assert alpha == pytest.approx(-math.pi - math.atan2(-2.0, 10.0))
    assert score == 0.5


def test_kitti_heading_vector_matches_camera_convention():
    # KITTI: heading in camera coordinates is (cos ry, 0, -sin ry); it must equal the ego
    # heading (cos yaw, sin yaw, 0) mapped by Tr_velo_to_cam.
    rng = np.random.default_rng(3)
    b = random_boxes(rng, 50)
    _, nums = kitti_fields(b)
    ry = nums[:, 13]
    yaw = b.yaw.astype(np.float64)
    ego_heading = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    from oyster.export.kitti import TR_VELO_TO_CAM

    cam = ego_heading @ TR_VELO_TO_CAM[:, :3].T
    np.testing.assert_allclose(cam, np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], 1),
                               atol=1e-6)
    # and the location is the bottom-face centre mapped the same way
    centre = np.stack([b.x, b.y, b.z - b.h / 2], axis=1).astype(np.float64)
    np.testing.assert_allclose(nums[:, 10:13], centre @ TR_VELO_TO_CAM[:, :3].T, atol=1e-6)


def test_kitti_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    frames = [random_boxes(rng, 9), Boxes.empty(("score",)), random_boxes(rng, 4, False)]
    store = LabelStore(tmp_path / "s")
    store.write("log-a", frames[:2], frame_indices=[0, 1], timestamps_ns=[1, 2])
    store.write("log-b", frames[2:], frame_indices=[5], timestamps_ns=[3])  # boxes without z/h
    assert main(["export", "--labels", str(store.root), "--format", "kitti",
                 "--out", str(tmp_path / "k"), "--default_category", "Van"]) == 0
    back = {**read_kitti_log(tmp_path / "k" / "log-a"), **read_kitti_log(tmp_path / "k/log-b")}
    assert sorted(back) == [0, 1, 5]
    assert len(back[1]) == 0 and (tmp_path / "k/log-a/label_2/000001.txt").read_text() == ""
    assert_same_boxes(back[0], frames[0], atol=2e-6)
    np.testing.assert_allclose(back[0].score, frames[0].score, atol=1e-6)
    kitti = {"vehicle": "Car", "pedestrian": "Pedestrian", "cyclist": "Cyclist"}
    assert list(back[0].label) == [kitti[x] for x in frames[0].label]
    # no z / h: the documented defaults (h 1.6 m, standing on the ground)
    assert_same_boxes(back[5], frames[2].with_columns(h=np.full(4, 1.6), z=np.full(4, 0.8)),
                      atol=2e-6)
    calib = (tmp_path / "k/log-b/calib/000005.txt").read_text()
    assert calib == calib_text() and "Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0" in calib


def test_kitti_reader_errors_and_dontcare(tmp_path):
    p = tmp_path / "000000.txt"
    p.write_text("DontCare -1 -1 -10 0 0 0 0 -1 -1 -1 -1000 -1000 -1000 -10\n"
                 "Car 0 0 0 0 0 0 0 1.5 1.8 4.2 1.0 1.6 20.0 0.0\n")  # 15 fields: no score
    b = read_kitti_label(p)
    assert len(b) == 1 and b.score.tolist() == [1.0]
    assert (b.x[0], b.y[0], b.z[0]) == (pytest.approx(20.0), pytest.approx(-1.0),
                                        pytest.approx(-0.85))
    p.write_text("Car 0 0\n")
    with pytest.raises(DataError, match=r"000000.txt, line 1: expected 15 or 16 fields"):
        read_kitti_label(p)


def test_label_mapping():
    got = map_labels(np.array(["vehicle", "", "BOX_TRUCK", "tree", "PEDESTRIAN"], dtype=object),
                     5, {"vehicle": "Car", "pedestrian": "Pedestrian"}, "Misc")
    assert got.tolist() == ["Car", "Misc", "Car", "tree", "Pedestrian"]
    assert map_labels(None, 2, {}, "Car").tolist() == ["Car", "Car"]
