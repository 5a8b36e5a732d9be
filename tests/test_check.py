"""``oyster check``: the data doctor, on small synthetic worlds, broken folder logs and real AV2.

The folder fixtures are one tiny synthetic log (seed 0, log 0: the ego drives along +x at
~9 m/s) written once, then rewritten with one defect each: points lifted, the ego frame rotated
about z (swapped axes), a parked ego, duplicated timestamps, a non-rigid pose.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import yaml

from oyster import cli
from oyster.data import diagnostics as diag
from oyster.data.sources.folder import write_log
from oyster.data.sources.synthetic import SyntheticSource

#: small, fast synthetic world: 2 logs (log 0 drives, log 1 of seed 0 is parked), 4 frames each
SYNTH = {"num_logs": 2, "frames_per_log": 4, "azimuth_step_deg": 0.4, "seed": 0}


def test_registered_as_a_tool_command():
    assert cli.TOOL_COMMANDS["check"][0] == "oyster.commands.check:check"


def _config(tmp_path, source: dict) -> str:
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump({"data": {"init_args": {"source": source}}}))
    return str(path)


def _run(capsys, config: str, *extra: str) -> tuple[int, str, str]:
    rc = cli.main(["check", "--config", config, "--no-progress", *extra])
    out, err = capsys.readouterr()
    return rc, out, err


def _verdict(text: str) -> str:
    (line,) = [x for x in text.splitlines() if " checked: " in x]
    return line


def _folder(tmp_path, logs: dict[str, list]) -> str:
    root = tmp_path / "logs"
    for log_id, frames in logs.items():
        write_log(root, log_id, frames)
    return _config(tmp_path, {"name": "folder", "root": str(root)})


def _relog(frames, log_id: str, **changes):
    """The frames as log ``log_id``, with per-frame replacements ``changes[name](frame)``."""
    return [dataclasses.replace(f, log_id=log_id, **{k: fn(f) for k, fn in changes.items()})
            for f in frames]


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    r = np.eye(4)
    r[:2, :2] = [[c, -s], [s, c]]
    return r


@pytest.fixture(scope="module")
def drive():
    """The 4 frames of a driving synthetic log (ego along +x), ground truth included."""
    source = SyntheticSource(**{**SYNTH, "num_logs": 1})
    frames = list(source.frames("synth-000"))
    assert diag.motion_heading(source.poses("synth-000"),
                              source.timestamps("synth-000")).status == "forward"
    return frames


# ----------------------------------------------------------------------------- pure functions


def test_sample_frames_evenly_spaced_with_ends():
    assert diag.sample_frames(100, 5) == [0, 25, 50, 74, 99]
    assert diag.sample_frames(3, 10) == [0, 1, 2]
    assert diag.sample_frames(7, 0) == list(range(7))
    assert diag.sample_frames(0, 5) == []


def test_ego_displacements_in_own_frame():
    # ego heading +90° in the world, driving 1 m along world +y per step: +x in its own frame
    poses = np.stack([_rot_z(90.0) for _ in range(3)])
    poses[:, 1, 3] = [0.0, 1.0, 2.0]
    np.testing.assert_allclose(diag.ego_displacements(poses), [[1, 0, 0], [1, 0, 0]], atol=1e-12)


def test_circular_median_across_the_seam():
    a = np.radians([179.0, -179.0, 178.0])
    assert abs(abs(diag.circular_median_deg(a)) - 179.0) < 1e-9
    assert diag.circular_median_deg(np.radians([-10.0, 5.0, 20.0])) == pytest.approx(5.0)


def _straight(n: int, step_m: float, heading_deg: float = 0.0) -> np.ndarray:
    poses = np.stack([np.eye(4)] * n)
    poses[:, 0, 3] = step_m * np.arange(n) * math.cos(math.radians(heading_deg))
    poses[:, 1, 3] = step_m * np.arange(n) * math.sin(math.radians(heading_deg))
    return poses


TS = np.arange(20, dtype=np.int64) * 100_000_000  # 10 Hz


@pytest.mark.parametrize("heading, axis", [(90.0, "+y"), (180.0, "-x"), (-90.0, "-y")])
def test_motion_along_a_wrong_axis_is_an_error(heading, axis):
    # poses fixed, the ego frame rotated: world motion +x is `axis` in the rotated ego frame
    poses = _straight(20, 1.0) @ _rot_z(-heading)
    m = diag.motion_heading(poses, TS)
    assert (m.status, m.axis, m.moving_steps) == ("wrong direction", axis, 19)
    assert m.speed_median_mps == pytest.approx(10.0)
    assert [f.severity for f in diag.motion_findings(m)] == ["error"]


def test_motion_forward_with_a_little_turn_passes():
    m = diag.motion_heading(_straight(20, 1.0, heading_deg=0.0) @ _rot_z(-15.0), TS)
    assert m.status == "forward" and m.heading_deg == pytest.approx(15.0)
    assert diag.motion_findings(m) == []


def test_parked_ego_with_pose_jitter_is_not_an_error():
    rng = np.random.default_rng(0)
    still = np.stack([np.eye(4)] * 20)
    small = still.copy()
    small[:, :3, 3] += rng.normal(0.0, 0.01, (20, 3))  # 1 cm: under MIN_SPEED_MPS
    assert diag.motion_heading(small, TS).status == "not moving"
    large = still.copy()
    large[:, :2, 3] += rng.normal(0.0, 0.1, (20, 2))  # 10 cm: "moving" in random directions
    m = diag.motion_heading(large, TS)
    assert m.status == "no direction"
    assert [f.severity for f in diag.motion_findings(m)] == ["warning"]


def test_motion_along_z_is_an_error():
    poses = _straight(20, 1.0)
    poses[:, 2, 3], poses[:, 0, 3] = poses[:, 0, 3], 0.0
    m = diag.motion_heading(poses, TS)
    assert (m.status, m.axis) == ("wrong direction", "+z")


def test_frame_timing_duplicates_and_gaps():
    ts = TS.copy()
    ts[5] = ts[4]
    t = diag.frame_timing(ts)
    assert (t.non_increasing, t.first_non_increasing) == (1, 4)
    (f,) = diag.timing_findings(t, ts)
    assert f.severity == "error" and "frames 4 and 5" in f.message and "\n" not in f.message
    gap = np.r_[TS[:10], TS[10:] + 2_000_000_000]
    t = diag.frame_timing(gap)
    assert (t.gaps, t.worst_gap, t.dt_median_s) == (1, 9, pytest.approx(0.1))
    assert [f.severity for f in diag.timing_findings(t)] == ["warning"]
    micro = diag.frame_timing(TS // 1000)  # microseconds given as nanoseconds
    assert "nanoseconds" in diag.timing_findings(micro)[0].message


def test_non_rigid_frames():
    poses = np.stack([np.eye(4)] * 4)
    poses[1, :3, :3] *= 1.01  # scaled
    poses[2, :3, :3] = np.diag([1.0, 1.0, -1.0])  # a reflection (det -1)
    poses[3, 3, 0] = 0.5
    np.testing.assert_array_equal(diag.non_rigid_frames(poses), [1, 2, 3])
    assert diag.non_rigid_frames(np.stack([_rot_z(30.0)] * 3)).size == 0


def test_ground_thresholds():
    def g(h, t):
        return [f.severity for f in diag.ground_findings(diag.Ground(h, t, h, h, 3, 3))]

    assert g(0.05, 1.5) == []
    assert g(0.3, 0.0) == ["warning"]
    assert g(-1.8, 0.0) == ["error"]
    assert g(0.0, 3.0) == ["warning"]
    assert g(0.0, 8.0) == ["error"]
    assert [f.severity for f in diag.ground_findings(diag.Ground(None, None, None, None, 0, 3))
            ] == ["error"]


def test_gt_point_counts_fallbacks(drive):
    f = drive[0]
    known, how = diag.gt_point_counts(f)
    assert how == "source"
    counted, how = diag.gt_point_counts(dataclasses.replace(f, meta={}))
    assert how == "3d" and (counted > 0).mean() > 0.9
    bev_only = f.gt.__class__.from_bev(f.gt.bev)
    bev, how = diag.gt_point_counts(dataclasses.replace(f, gt=bev_only, meta={}))
    assert how == "bev" and np.all(bev >= counted)


# -------------------------------------------------------------------------------- the command


def test_synthetic_world_passes_and_writes_json(tmp_path, capsys):
    cfg = _config(tmp_path, {"name": "synthetic", "options": SYNTH})
    out = tmp_path / "report.json"
    rc, text, err = _run(capsys, cfg, "--frames", "2", "--out", str(out))
    assert rc == 0, err
    assert "WARNING" not in text and "ERROR" not in text
    assert _verdict(text) == "2 logs checked: 2 ok, 0 with warnings, 0 with errors"
    assert "forward (+x)" in text and "not moving" in text
    report = json.loads(out.read_text())
    assert report["source"] == "synthetic"
    assert report["summary"] == {"logs": 2, "ok": 2, "warnings": 0, "errors": 0}
    assert report["thresholds"]["ground_warn_height_m"] == diag.GROUND_WARN_HEIGHT_M
    moving, parked = report["logs"]
    for log in report["logs"]:
        assert log["status"] == "ok" and log["findings"] == []
        assert abs(log["ground"]["height_m"]) < 0.05
        assert log["ground"]["tilt_deg"] < diag.GROUND_WARN_TILT_DEG
        assert log["frames_checked"] == [0, 3]
        assert log["points"]["beams"] == 64 and log["points"]["min"] > 10_000
        assert log["timing"]["dt_median_s"] == pytest.approx(0.1)
        assert log["rigid_poses"] == 4
        assert log["gt"]["with_points"] == log["gt"]["boxes"] > 0
        assert set(log["gt"]["labels"]) <= {"vehicle", "pedestrian", "cyclist"}
    assert moving["motion"]["status"] == "forward" and moving["motion"]["axis"] == "+x"
    assert moving["motion"]["speed_median_mps"] > 1.0
    assert parked["motion"]["status"] == "not moving"


def test_log_option_and_unknown_log(tmp_path, capsys):
    cfg = _config(tmp_path, {"name": "synthetic", "options": SYNTH})
    rc, text, _ = _run(capsys, cfg, "--log", "synth-001", "--frames", "1")
    assert rc == 0 and "log synth-001" in text and "log synth-000" not in text
    assert "1 log checked: 1 ok" in text
    rc, _, err = _run(capsys, cfg, "--log", "synth-009")
    assert rc == 1 and "no log 'synth-009'" in err and "synth-000" in err


@pytest.mark.parametrize("lift, severity, rc_expected", [(1.0, "ERROR", 1), (0.3, "WARNING", 0)])
def test_lifted_points_are_a_ground_finding(tmp_path, capsys, drive, lift, severity,
                                            rc_expected):
    frames = _relog(drive, "lifted", points=lambda f: f.points + np.float32([0.0, 0.0, lift]))
    rc, text, err = _run(capsys, _folder(tmp_path, {"lifted": frames}), "--frames", "2")
    assert rc == rc_expected
    (line,) = [x for x in text.splitlines() if x.strip().startswith(severity)]
    assert "ground:" in line and f"{lift:.2f} m above the ego origin" in line
    assert "Traceback" not in err


@pytest.mark.parametrize("deg, axis", [(90.0, "+y"), (180.0, "-x")])
def test_rotated_ego_frame_is_a_motion_error(tmp_path, capsys, drive, deg, axis):
    # a sensor mounted x-left / y-back: the same data in an ego frame rotated by `deg` about z
    r = _rot_z(deg)
    frames = _relog(drive, "swapped", points=lambda f: (f.points @ r[:3, :3].T).astype("f4"),
                    pose=lambda f: f.pose @ r.T, gt=lambda f: None, meta=lambda f: {})
    out = tmp_path / "r.json"
    rc, text, err = _run(capsys, _folder(tmp_path, {"swapped": frames}), "--frames", "2",
                         "--out", str(out))
    assert rc == 1
    assert f"motion   along {axis}" in text
    (line,) = [x for x in text.splitlines() if x.strip().startswith("ERROR")]
    assert f"the ego moves along {axis}" in line
    assert "ground" not in line  # a rotation about z leaves the road at z = 0
    assert _verdict(text).endswith("0 ok, 0 with warnings, 1 with errors")
    assert err.count("\n") == 1 and err.startswith("oyster check: error:") and "'swapped'" in err
    assert json.loads(out.read_text())["logs"][0]["motion"]["axis"] == axis


def test_broken_timestamps_and_poses_are_one_line_errors(tmp_path, capsys, drive):
    dup = _relog(drive, "dup-ts", timestamp_ns=lambda f: drive[min(f.index, 2)].timestamp_ns)
    cfg = _folder(tmp_path, {"good": _relog(drive, "good"), "dup-ts": dup,
                             "bad-pose": _relog(drive, "bad-pose")})
    # scale frame 2's rotation in bad-pose/poses.parquet (Frame itself refuses such a pose)
    import pyarrow.parquet as pq

    path = tmp_path / "logs" / "bad-pose" / "poses.parquet"
    table = pq.read_table(path).to_pydict()
    table["p00"][2] *= 1.2
    import pyarrow as pa

    pq.write_table(pa.table(table), path)
    rc, text, err = _run(capsys, cfg, "--frames", "2")
    assert rc == 1 and "Traceback" not in err
    errors = [x for x in text.splitlines() if x.strip().startswith("ERROR")]
    assert len(errors) == 2
    assert any("duplicated at frames 2 and 3" in x for x in errors)
    assert any("frame 2: pose is not a rigid transform" in x for x in errors)
    assert _verdict(text) == "3 logs checked: 1 ok, 0 with warnings, 2 with errors"
    assert err.strip().count("\n") == 0 and "'bad-pose', 'dup-ts'" in err


def test_parked_ego_is_not_moving_and_passes(tmp_path, capsys, drive):
    frames = _relog(drive, "parked", pose=lambda f: drive[0].pose)
    rc, text, err = _run(capsys, _folder(tmp_path, {"parked": frames}), "--frames", "2")
    assert rc == 0, err
    assert "motion   not moving" in text and "ERROR" not in text
    assert "1 log checked: 1 ok, 0 with warnings, 0 with errors" in text


def test_few_gt_boxes_with_points_warn(tmp_path, capsys, drive):
    # boxes moved 5 m sideways: they miss their objects, as boxes in a wrong frame would
    frames = _relog(drive, "offset", gt=lambda f: f.gt.with_columns(y=f.gt.y + 5.0),
                    meta=lambda f: {})
    rc, text, _ = _run(capsys, _folder(tmp_path, {"offset": frames}), "--frames", "2")
    assert rc == 0
    (line,) = [x for x in text.splitlines() if x.strip().startswith("WARNING")]
    assert "gt:" in line and "hold a point" in line


# ------------------------------------------------------------------------------ real AV2 data


def test_av2_sample(tmp_path, capsys, av2_sample):
    cfg = _config(tmp_path, {"name": "av2", "root": str(av2_sample)})
    out = tmp_path / "av2.json"
    rc, text, err = _run(capsys, cfg, "--out", str(out))
    assert rc in (0, 1), err
    assert "Traceback" not in err
    (log,) = json.loads(out.read_text())["logs"]
    assert log["num_frames"] >= 2 and len(log["frames_checked"]) == log["num_frames"]
    assert math.isfinite(log["ground"]["height_m"]) and math.isfinite(log["ground"]["tilt_deg"])
    assert "ground   height" in text
    assert log["points"]["beams"] >= 32
    # two sweeps 0.1 s apart, the ego creeping at ~0.7 m/s: still enough for a direction
    assert log["motion"]["status"] == "forward" and log["motion"]["axis"] == "+x"
    assert log["gt"]["boxes"] > 0 and "vehicle" in log["gt"]["labels"]
