"""The folder format: round trip from the simulator, every point-file kind, and bad input."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from oyster import DataError
from oyster.data.sources import FolderSource, SyntheticSource, build_source, write_log
from oyster.data.sources.folder import POSE_COLUMNS
from oyster.geometry.transforms import se3_from_xyz_yaw
from oyster.structures import Boxes


@pytest.fixture(scope="module")
def synth() -> SyntheticSource:
    return SyntheticSource(num_logs=2, frames_per_log=3, seed=11)


def test_round_trip_identical(synth, tmp_path):
    for log in synth.log_ids():
        write_log(tmp_path, log, synth.frames(log))
    src = build_source({"name": "folder", "root": str(tmp_path)})
    assert src.log_ids() == synth.log_ids()
    for log in synth.log_ids():
        assert np.array_equal(src.poses(log), synth.poses(log))
        assert np.array_equal(src.timestamps(log), synth.timestamps(log))
        for a, b in zip(synth.frames(log), src.frames(log), strict=True):
            assert np.array_equal(a.points, b.points) and a.points.dtype == b.points.dtype
            assert np.array_equal(a.beam, b.beam) and np.array_equal(a.pose, b.pose)
            assert a.timestamp_ns == b.timestamp_ns and a.index == b.index
            assert a.gt == b.gt
            assert np.array_equal(a.meta["gt_num_points"], b.meta["gt_num_points"])


def write_poses(folder, ts, poses):
    folder.mkdir(parents=True, exist_ok=True)
    flat = np.asarray(poses, np.float64).reshape(-1, 16)
    table = pa.table({"timestamp_ns": pa.array(np.asarray(ts, np.int64)),
                      **{c: pa.array(flat[:, j]) for j, c in enumerate(POSE_COLUMNS)}})
    pq.write_table(table, folder / "poses.parquet")


def make_log(root, n=3, kind="npz", name="log-a"):
    folder = root / name
    (folder / "points").mkdir(parents=True)
    rng = np.random.default_rng(0)
    pts = []
    for i in range(n):
        p = rng.normal(size=(50 + i, 3)).astype(np.float32)
        beam = np.arange(len(p), dtype=np.int16) % 64
        pts.append((p, beam))
        f = folder / "points" / f"{i:06d}.{kind}"
        if kind == "npz":
            np.savez(f, points=p, beam=beam)
        elif kind == "npy":
            np.save(f, np.column_stack([p, beam]).astype(np.float32))
        else:
            pq.write_table(pa.table({"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "beam": beam}), f)
    write_poses(folder, 1000 + np.arange(n) * 100,
                [se3_from_xyz_yaw(i, 0.5 * i, 0.0, 0.1 * i) for i in range(n)])
    return folder, pts


@pytest.mark.parametrize("kind", ["npz", "npy", "parquet"])
def test_point_file_kinds(tmp_path, kind):
    _, pts = make_log(tmp_path, kind=kind)
    src = FolderSource(str(tmp_path))
    f = src.frame("log-a", 2)
    np.testing.assert_array_equal(f.points, pts[2][0])
    np.testing.assert_array_equal(f.beam, pts[2][1])
    assert f.gt is None and f.timestamp_ns == 1200
    np.testing.assert_allclose(f.pose, se3_from_xyz_yaw(2, 1.0, 0.0, 0.2))


def test_npy_without_beam_gives_minus_one(tmp_path):
    folder, _ = make_log(tmp_path, kind="npy")
    np.save(folder / "points" / "000001.npy", np.ones((4, 3), np.float32))
    f = FolderSource(str(tmp_path)).frame("log-a", 1)
    assert np.all(f.beam == -1)


def test_empty_frame_is_legal(tmp_path):
    folder, _ = make_log(tmp_path)
    np.savez(folder / "points" / "000000.npz", points=np.zeros((0, 3), np.float32))
    f = FolderSource(str(tmp_path)).frame("log-a", 0)
    assert len(f) == 0 and f.points.shape == (0, 3) and f.beam.shape == (0,)


def test_gt_grouped_by_frame(tmp_path):
    folder, _ = make_log(tmp_path)
    pq.write_table(pa.table({
        "frame": [0, 2, 0], "x": [1.0, 2.0, 3.0], "y": [0.0, 0.0, 1.0], "z": [0.5, 0.5, 0.7],
        "l": [4.0, 4.0, 0.6], "w": [2.0, 2.0, 0.6], "h": [1.5, 1.5, 1.7], "yaw": [0.0, 0.1, 0.2],
        "label": ["vehicle", "vehicle", "pedestrian"], "track_id": [5, 5, 9]}),
        folder / "gt.parquet")
    src = FolderSource(str(tmp_path))
    g0, g1, g2 = (src.frame("log-a", i).gt for i in range(3))
    assert len(g0) == 2 and list(g0.label) == ["vehicle", "pedestrian"]
    assert len(g1) == 0 and "track_id" in g1
    assert g2.track_id.tolist() == [5] and g2.yaw[0] == pytest.approx(0.1)


# ------------------------------------------------------------------------------- bad input


def test_missing_root_and_unknown_log(tmp_path):
    with pytest.raises(DataError, match="not a folder"):
        FolderSource(str(tmp_path / "nope"))
    make_log(tmp_path)
    with pytest.raises(DataError, match=r"no log folder\(s\) \['log-b'\]"):
        FolderSource(str(tmp_path), logs=["log-b"])
    with pytest.raises(DataError, match="no log 'log-b'"):
        FolderSource(str(tmp_path)).frame("log-b", 0)


def test_missing_point_file(tmp_path):
    folder, _ = make_log(tmp_path)
    (folder / "points" / "000001.npz").unlink()
    with pytest.raises(DataError, match=r"missing point file\(s\) for frame\(s\) \[1\]"):
        FolderSource(str(tmp_path)).frame("log-a", 0)


def test_truncated_point_file(tmp_path):
    folder, _ = make_log(tmp_path)
    path = folder / "points" / "000001.npz"
    path.write_bytes(path.read_bytes()[:40])
    src = FolderSource(str(tmp_path))
    src.frame("log-a", 0)  # other frames still read
    with pytest.raises(DataError, match=r"000001\.npz: cannot read points"):
        src.frame("log-a", 1)


def test_nan_points(tmp_path):
    folder, _ = make_log(tmp_path)
    p = np.zeros((5, 3), np.float32)
    p[3, 1] = np.inf
    np.savez(folder / "points" / "000002.npz", points=p)
    with pytest.raises(DataError, match=r"000002\.npz.*frame 2.*point 3 has a non-finite"):
        FolderSource(str(tmp_path)).frame("log-a", 2)


@pytest.mark.parametrize("ts,msg", [([0, 200, 100], "not sorted"), ([0, 100, 100], "duplicated")])
def test_bad_timestamps(tmp_path, ts, msg):
    folder, _ = make_log(tmp_path)
    write_poses(folder, ts, [np.eye(4)] * 3)
    with pytest.raises(DataError, match=rf"poses\.parquet.*{msg} at frames 1 and 2"):
        FolderSource(str(tmp_path)).frame("log-a", 0)


def test_non_rigid_pose(tmp_path):
    folder, _ = make_log(tmp_path)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    write_poses(folder, [0, 1, 2], [np.eye(4), bad, np.eye(4)])
    with pytest.raises(DataError, match=r"poses\.parquet, frame 1: pose is not a rigid"):
        FolderSource(str(tmp_path)).poses("log-a")


def test_missing_pose_value(tmp_path):
    folder, _ = make_log(tmp_path)
    poses = np.stack([np.eye(4)] * 3)
    poses[2, 0, 3] = np.nan
    write_poses(folder, [0, 1, 2], poses)
    with pytest.raises(DataError, match="frame 2: pose has a non-finite"):
        FolderSource(str(tmp_path)).poses("log-a")


def test_missing_pose_columns_and_corrupt_parquet(tmp_path):
    folder, _ = make_log(tmp_path)
    pq.write_table(pa.table({"timestamp_ns": [0, 1, 2]}), folder / "poses.parquet")
    with pytest.raises(DataError, match=r"missing column\(s\) \['p00'"):
        FolderSource(str(tmp_path)).timestamps("log-a")
    (folder / "poses.parquet").write_bytes(b"PAR1garbage")
    with pytest.raises(DataError, match="cannot read Parquet"):
        FolderSource(str(tmp_path)).timestamps("log-a")


def test_more_poses_than_point_files(tmp_path):
    folder, _ = make_log(tmp_path, n=2)
    write_poses(folder, [0, 1, 2], [np.eye(4)] * 3)
    with pytest.raises(DataError, match=r"for frame\(s\) \[2\]"):
        FolderSource(str(tmp_path)).num_frames("log-a")


def test_gt_frame_out_of_range(tmp_path):
    folder, _ = make_log(tmp_path)
    cols = {c: [1.0] for c in ("x", "y", "z", "l", "w", "h", "yaw")}
    pq.write_table(pa.table({"frame": [7], **cols, "label": ["vehicle"], "track_id": [1]}),
                   folder / "gt.parquet")
    with pytest.raises(DataError, match=r"gt\.parquet: row 0 names frame 7.*0\.\.2"):
        FolderSource(str(tmp_path)).frame("log-a", 0)


# --------------------------------------------------------------------- ground truth: gt.parquet


def _gt_boxes(heights: bool = True) -> Boxes:
    cols = {"x": [5.0, 10.0], "y": [0.0, 3.0], "l": [2.0, 1.0], "w": [2.0, 1.0],
            "yaw": [0.0, 0.3], "label": ["vehicle", "pedestrian"], "track_id": [4, 9]}
    if heights:
        cols.update(z=[1.0, 0.9], h=[2.0, 1.8])
    return Boxes(cols)


def _points_log(tmp_path, pts: np.ndarray, n: int = 2):
    """A log of ``n`` frames whose every frame holds ``pts``."""
    folder = tmp_path / "log-a"
    (folder / "points").mkdir(parents=True)
    for i in range(n):
        np.savez(folder / "points" / f"{i:06d}.npz", points=pts.astype(np.float32))
    write_poses(folder, np.arange(n) * 100, [np.eye(4)] * n)
    return folder


# 3 points in the first box (one more above it, z = 2.5 > its top 2.0), 1 in the second
POINTS = np.array([[5.0, 0.0, 0.5], [5.5, 0.5, 1.0], [4.2, -0.8, 1.9], [5.0, 0.0, 2.5],
                   [10.0, 3.0, 0.2], [30.0, 0.0, 0.0]])


def test_write_gt_round_trip(tmp_path):
    from oyster.data.sources import write_gt

    _points_log(tmp_path, POINTS, n=3)
    path = write_gt(tmp_path, "log-a", [_gt_boxes(), None, _gt_boxes()[0]],
                    num_points=[[7, 8], None, [-1]])
    assert path == tmp_path / "log-a" / "gt.parquet"
    schema = pq.read_schema(path)
    assert {f.name: str(f.type) for f in schema} == {
        "frame": "int64", "x": "float", "y": "float", "z": "float", "l": "float", "w": "float",
        "h": "float", "yaw": "float", "label": "string", "track_id": "int64",
        "num_points": "int64"}
    src = FolderSource(str(tmp_path))
    f0, f1, f2 = (src.frame("log-a", i) for i in range(3))
    assert f0.gt == _gt_boxes() and f2.gt == _gt_boxes()[0]
    assert len(f1.gt) == 0 and f1.gt.columns == ["x", "y", "l", "w", "yaw", "z", "h", "label",
                                                 "track_id"]
    assert f0.meta["gt_num_points"].tolist() == [7, 8]  # the file's counts
    assert f2.meta["gt_num_points"].tolist() == [3]  # -1: counted in the 3D box


def test_gt_num_points_counted_when_the_file_has_none(tmp_path):
    """3D counts with z/h (the point above the first box is out), BEV counts without."""
    from oyster.data.sources import write_gt

    _points_log(tmp_path, POINTS)
    write_gt(tmp_path, "log-a", [_gt_boxes(), _gt_boxes()])
    f = FolderSource(str(tmp_path)).frame("log-a", 1)
    assert f.meta["gt_num_points"].tolist() == [3, 1]
    assert f.meta["gt_num_points"].dtype == np.int64
    write_gt(tmp_path, "log-a", [_gt_boxes(heights=False), Boxes.empty()])
    assert "z" not in pq.read_schema(tmp_path / "log-a" / "gt.parquet").names
    src = FolderSource(str(tmp_path))
    f = src.frame("log-a", 0)
    assert f.gt.z is None and f.gt.h is None
    assert f.meta["gt_num_points"].tolist() == [4, 1]  # BEV: every height
    g = src.frame("log-a", 1)
    assert len(g.gt) == 0 and g.gt.z is None and g.meta["gt_num_points"].shape == (0,)


def test_gt_label_must_be_a_class_name(tmp_path):
    folder = _points_log(tmp_path, POINTS)
    cols = {c: [1.0, 2.0, 3.0] for c in ("x", "y", "z", "l", "w", "h", "yaw")}
    pq.write_table(pa.table({"frame": [0, 0, 1], **cols, "label": ["vehicle", "cyclist", "Car"],
                             "track_id": [1, 2, 3]}), folder / "gt.parquet")
    with pytest.raises(DataError, match=r"log-a/gt\.parquet: row 2: label 'Car' is not a class "
                                        r"name; expected one of \['vehicle', 'pedestrian', "
                                        r"'cyclist', 'other'\]"):
        FolderSource(str(tmp_path)).frame("log-a", 0)


def test_gt_bad_columns(tmp_path):
    folder = _points_log(tmp_path, POINTS)
    base = {"frame": [0], "x": [1.0], "y": [1.0], "l": [1.0], "w": [1.0], "yaw": [0.0],
            "label": ["vehicle"], "track_id": [1]}
    for extra, msg in [({"z": [0.5]}, r"column 'z' without 'h'"),
                       ({"label": [None]}, r"row 0: column 'label' is null"),
                       ({"track_id": [1.5]}, r"'track_id' must be an integer column"),
                       ({"x": ["a"]}, r"column 'x' must be numeric")]:
        pq.write_table(pa.table({**base, **extra}), folder / "gt.parquet")
        with pytest.raises(DataError, match=msg):
            FolderSource(str(tmp_path)).frame("log-a", 0)
    pq.write_table(pa.table({k: v for k, v in base.items() if k != "label"}),
                   folder / "gt.parquet")
    with pytest.raises(DataError, match=r"missing column\(s\) \['label'\]"):
        FolderSource(str(tmp_path)).frame("log-a", 0)


def test_write_gt_errors(tmp_path):
    from oyster.data.sources import write_gt

    bad = Boxes({**{c: [1.0] for c in ("x", "y", "l", "w")}, "yaw": [0.0], "label": ["truck"]})
    with pytest.raises(DataError, match=r"frame 1, box 0: label 'truck' is not one of"):
        write_gt(tmp_path, "log-a", [_gt_boxes(), bad])
    with pytest.raises(DataError, match=r"frame 0: boxes have no label column"):
        write_gt(tmp_path, "log-a", [Boxes.from_bev(np.array([[1.0, 1, 1, 1, 0]]))])
    with pytest.raises(DataError, match=r"frame 1: boxes without z and h while other frames"):
        write_gt(tmp_path, "log-a", [_gt_boxes(), _gt_boxes(heights=False)])
    with pytest.raises(DataError, match=r"frame 0: 1 point counts for 2 boxes"):
        write_gt(tmp_path, "log-a", [_gt_boxes()], num_points=[[3]])
    assert not (tmp_path / "log-a" / "gt.parquet").exists()


def test_write_log_without_point_counts_reads_back_counted(synth, tmp_path):
    """Frames without ``gt_num_points`` used to be written as -1 and read back as -1 (every box
    then held "no point"): now they are counted from the points."""
    from dataclasses import replace

    from oyster.data.sources.base import count_points_in_boxes

    frames = [replace(f, meta={}) for f in synth.frames("synth-000")]
    write_log(tmp_path, "synth-000", frames)
    got = FolderSource(str(tmp_path)).frame("synth-000", 1)
    g = got.gt
    want = count_points_in_boxes(got.points, np.column_stack([g.x, g.y, g.z, g.l, g.w, g.h,
                                                              g.yaw]))
    np.testing.assert_array_equal(got.meta["gt_num_points"], want)
    # the simulator's own counts (its ray hits per object) agree on which boxes hold points
    hits = synth.frame("synth-000", 1).meta["gt_num_points"]
    assert ((want > 0) == (hits > 0)).mean() > 0.9
