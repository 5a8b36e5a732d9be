"""``benchmarks/moving_share.py`` and the motion rule it shares with ``seed_recall.py``:
hand-computed speeds, the per-frame flags on a fake source, the real AV2 sample's annotations."""

from __future__ import annotations

import types

import numpy as np
import pytest

from _benchmarks import load_benchmark
from oyster.structures import Boxes, Region


def test_central_speeds_by_hand_in_any_input_order():
    sr = load_benchmark("seed_recall")
    # track 7 at t = 0, 1, 2 s and x = 0, 1, 3 m; track 9 seen once
    t = np.array([2.0, 0.0, 5.0, 1.0])
    track = np.array([7, 7, 9, 7])
    xy = np.array([[3.0, 0.0], [0.0, 0.0], [50.0, 50.0], [1.0, 0.0]])
    v = sr.central_speeds(t, track, xy)
    # ends one-sided: (1-0)/1 and (3-1)/1; the middle central: (3-0)/2
    np.testing.assert_allclose(v[[1, 3, 0]], [1.0, 1.5, 2.0])
    assert np.isnan(v[2])
    assert sr.central_speeds(np.zeros(0), np.zeros(0, int), np.zeros((0, 2))).shape == (0,)


def _boxes(x: list[float], tracks: list[int]) -> Boxes:
    n = len(x)
    return Boxes({"x": np.asarray(x, float), "y": np.zeros(n), "l": np.full(n, 4.0),
                  "w": np.full(n, 2.0), "yaw": np.zeros(n),
                  "track_id": np.asarray(tracks, np.int64)})


def test_moving_flags_per_frame_with_ego_motion():
    sr = load_benchmark("seed_recall")
    # The ego drives +x at 10 m/s; track 1 stays 5 m ahead of it (moving at 10 m/s in the
    # world), track 2 is parked at world x = 20 (its ego-frame x falls by 1 m per 0.1 s);
    # track 3 is seen once. Frame 2 has no ground truth.
    poses = []
    for i in range(4):
        p = np.eye(4)
        p[0, 3] = 1.0 * i
        poses.append(p)
    source = types.SimpleNamespace(
        timestamps=lambda log: np.arange(4) * 100_000_000,
        frame=lambda log, i: types.SimpleNamespace(pose=poses[i]))
    gt = [_boxes([5.0, 20.0], [1, 2]), _boxes([5.0, 19.0, 30.0], [1, 2, 3]), None,
          _boxes([5.0, 17.0], [1, 2])]
    flags = sr.moving_flags(source, "log", gt, speed=0.5)
    assert flags[2] is None
    assert [f.tolist() for f in (flags[0], flags[1], flags[3])] == [[1, 0], [1, 0, -1], [1, 0]]


def test_moving_share_of_the_real_av2_log(av2_sample):
    from conftest import AV2_SAMPLE_LOG

    ms = load_benchmark("moving_share")
    shares = ms.av2_moving(av2_sample / AV2_SAMPLE_LOG, Region(0.0, 80.0, -40.0, 40.0), 0.5)
    n_all, share_all = shares["all"]
    # The counted boxes are the three classes' (the rest of the categories are left out) ...
    assert n_all == sum(shares[c][0] for c in ("vehicle", "pedestrian", "cyclist")) > 1000
    assert all(0.0 <= s <= 1.0 for _, s in shares.values())
    # ... a busy city log: some vehicles and pedestrians move, most objects do not.
    assert 0.0 < share_all < 0.5 and shares["vehicle"][1] > 0.1 and shares["pedestrian"][1] > 0.1


def test_moving_share_refuses_an_annotation_without_pose(tmp_path, av2_sample):
    import pyarrow.compute as pc
    import pyarrow.feather as feather

    from conftest import AV2_SAMPLE_LOG

    ms = load_benchmark("moving_share")
    src = av2_sample / AV2_SAMPLE_LOG
    ann = feather.read_table(src / "annotations.feather")
    feather.write_feather(ann, tmp_path / "annotations.feather")
    poses = feather.read_table(src / "city_SE3_egovehicle.feather")
    first = pc.min(ann.column("timestamp_ns"))
    keep = pc.not_equal(poses.column("timestamp_ns"), first)
    feather.write_feather(poses.filter(keep), tmp_path / "city_SE3_egovehicle.feather")
    with pytest.raises(SystemExit, match="no pose for annotated timestamp"):
        ms.av2_moving(tmp_path, Region(0.0, 80.0, -40.0, 40.0), 0.5)
