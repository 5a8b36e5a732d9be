"""Boxes, Frame and Region: validation, conversion, transforms, crops."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from oyster import FULL_RANGE, NEAR_RANGE, Boxes, DataError, Frame, Region
from oyster.geometry.transforms import se3_from_xyz_yaw


def _boxes() -> Boxes:
    bev = np.array([[10.0, 2.0, 4.5, 1.9, 0.1], [50.0, -3.0, 0.8, 0.6, 3.0]], np.float32)
    return Boxes.from_bev(bev, score=[0.9, 0.2], z=[0.8, 0.9], h=[1.6, 1.7], track_id=[4, 7])


def test_from_bev_roundtrip_and_dtypes():
    b = _boxes()
    assert len(b) == 2
    assert b.bev.shape == (2, 5) and b.bev.dtype == np.float32
    assert b.track_id.dtype == np.int64 and b.score.dtype == np.float32
    assert b.consistency is None  # absent optional column reads as None
    assert b.columns == ["x", "y", "l", "w", "yaw", "z", "h", "score", "track_id"]


def test_yaw_is_wrapped_to_half_open_interval():
    b = Boxes.from_bev([[0, 0, 2, 1, math.pi], [0, 0, 2, 1, -math.pi], [0, 0, 2, 1, 7.0]])
    pi32 = np.float32(math.pi)
    assert np.all(b.yaw >= -pi32) and np.all(b.yaw < pi32)
    np.testing.assert_allclose(b.yaw[:2], [-math.pi, -math.pi], atol=1e-6)
    np.testing.assert_allclose(b.yaw[2], 7.0 - 2 * math.pi, atol=1e-6)


@pytest.mark.parametrize(
    ("bev", "columns", "match"),
    [
        ([[0, 0, 2, 1]], {}, r"expected shape \(N, 5\)"),
        ([[0, np.nan, 2, 1, 0]], {}, r"column 'y' has a non-finite value at row 0"),
        ([[0, 0, np.inf, 1, 0]], {}, r"'l' has a non-finite"),
        ([[0, 0, 2, 0, 0]], {}, r"column 'w' must be > 0"),
        ([[0, 0, -2, 1, 0]], {}, r"column 'l' must be > 0"),
        ([[0, 0, 2, 1, 0]], {"score": [1.5]}, r"'score' must be in \[0, 1\]"),
        ([[0, 0, 2, 1, 0]], {"score": [0.5, 0.5]}, r"'score' has 2 rows, expected 1"),
        ([[0, 0, 2, 1, 0]], {"colour": [1]}, r"unknown column\(s\) \['colour'\]"),
    ],
)
def test_invalid_boxes_raise_data_error(bev, columns, match):
    with pytest.raises(DataError, match=match):
        Boxes.from_bev(np.asarray(bev, np.float32), context="log a, frame 3", **columns)


def test_error_names_context():
    with pytest.raises(DataError, match=r"\(log a, frame 3\)"):
        Boxes.from_bev([[0, 0, 0, 1, 0]], context="log a, frame 3")


def test_empty_and_concatenate_fill_defaults():
    e = Boxes.empty(["score"])
    assert len(e) == 0 and e.bev.shape == (0, 5) and e.score.shape == (0,)
    a = Boxes.from_bev([[1, 1, 2, 1, 0]], track_id=[3])
    b = Boxes.from_bev([[2, 2, 2, 1, 0]], ignore=[True])
    c = Boxes.concatenate([a, e, b])
    assert len(c) == 2
    np.testing.assert_array_equal(c.track_id, [3, -1])
    np.testing.assert_array_equal(c.ignore, [False, True])
    assert len(Boxes.concatenate([])) == 0


def test_concatenate_keeps_z_h_only_when_every_nonempty_part_has_them():
    with_h = Boxes.from_bev([[1, 1, 2, 1, 0]], z=[0.5], h=[1.5])
    without = Boxes.from_bev([[2, 2, 2, 1, 0]])
    mixed = Boxes.concatenate([with_h, without])  # regression: h was filled with 0 and rejected
    assert len(mixed) == 2 and "h" not in mixed and "z" not in mixed
    kept = Boxes.concatenate([with_h, Boxes.empty(), with_h])
    np.testing.assert_array_equal(kept.h, [1.5, 1.5])


def test_indexing_masks_and_torch_roundtrip():
    b = _boxes()
    sub = b[b.score > 0.5]
    assert len(sub) == 1 and sub.track_id[0] == 4
    assert len(b[1]) == 1
    t = b.to_torch()
    assert isinstance(t["boxes"], torch.Tensor) and t["boxes"].shape == (2, 5)
    assert torch.equal(t["scores"], torch.tensor([0.9, 0.2]))
    back = Boxes.from_bev(t["boxes"], score=t["scores"])
    np.testing.assert_array_equal(back.bev, b.bev)


def test_label_column_holds_strings():
    b = Boxes.from_bev([[1, 1, 2, 1, 0], [5, 1, 2, 1, 0]], label=["vehicle", "cyclist"])
    assert list(b[np.array([1])].label) == ["cyclist"]


def test_transform_by_se3_moves_centres_and_heading():
    b = _boxes()
    pose = se3_from_xyz_yaw(100.0, -5.0, 2.0, math.pi / 2)
    moved = b.transform(pose)
    # A point (x, y) maps to (100 - y, -5 + x) under a 90 degree rotation then translation.
    np.testing.assert_allclose(moved.centers, [[98.0, 5.0], [103.0, 45.0]], atol=1e-4)
    np.testing.assert_allclose(moved.yaw, [0.1 + math.pi / 2, 3.0 + math.pi / 2 - 2 * math.pi],
                               atol=1e-6)
    np.testing.assert_allclose(moved.z, b.z + 2.0, atol=1e-6)
    np.testing.assert_array_equal(moved.l, b.l)
    back = moved.transform(np.linalg.inv(pose))
    np.testing.assert_allclose(back.bev, b.bev, atol=1e-4)


def test_transform_rejects_non_rigid_pose():
    with pytest.raises(DataError, match="rigid"):
        _boxes().transform(np.diag([2.0, 1.0, 1.0, 1.0]))


def test_region_contains_inclusive_and_crop():
    assert FULL_RANGE.as_tuple() == (0.0, 80.0, -40.0, 40.0)
    assert NEAR_RANGE.size == (40.0, 40.0)
    xy = np.array([[0.0, 0.0], [80.0, 40.0], [80.01, 0.0], [-0.1, 0.0], [40.0, -20.0]])
    np.testing.assert_array_equal(FULL_RANGE.contains(xy), [True, True, False, False, True])
    assert len(_boxes().crop(NEAR_RANGE)) == 1
    assert Region.coerce((0, 1, 0, 1)) == Region(0, 1, 0, 1)
    assert Region.coerce({"x_min": 0, "x_max": 1, "y_min": 0, "y_max": 1}) == Region(0, 1, 0, 1)
    with pytest.raises(DataError):
        Region(1.0, 0.0, 0.0, 1.0)


def _frame(points, **kw) -> Frame:
    args = dict(beam=None, timestamp_ns=5, pose=np.eye(4), log_id="log-a", index=3)
    args.update(kw)
    return Frame(points, **args)


def test_frame_validates_and_normalises():
    f = _frame(np.zeros((4, 3), np.float64))
    assert f.points.dtype == np.float32
    np.testing.assert_array_equal(f.beam, [-1, -1, -1, -1])
    assert f.beam.dtype == np.int16
    assert len(_frame(np.zeros((0, 3)))) == 0
    assert len(_frame(np.zeros(0))) == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros((4, 2))}, r"log 'log-a', frame 3: points must have shape \(N, 3\)"),
        ({"points": np.array([[0, 0, np.nan]])}, r"point 0 has a non-finite coordinate"),
        ({"points": np.zeros((2, 3)), "beam": np.zeros(3)}, r"beam must have shape \(2,\)"),
        ({"points": np.zeros((2, 3)), "pose": np.diag([1, 1, 2, 1.0])}, r"pose must be a rigid"),
        ({"points": np.zeros((2, 3), np.int32)}, r"must be floating point"),
    ],
)
def test_frame_errors_name_log_and_frame(kwargs, match):
    pts = kwargs.pop("points")
    with pytest.raises(DataError, match=match):
        _frame(pts, **kwargs)


def test_frame_crop_keeps_points_and_gt_inside():
    pts = np.array([[1.0, 0.0, 0.0], [45.0, 0.0, 0.0], [10.0, 30.0, 1.0]], np.float32)
    gt = Boxes.from_bev([[1.0, 0.0, 2, 1, 0], [45.0, 0.0, 2, 1, 0]])
    f = _frame(pts, beam=np.array([1, 2, 3]), gt=gt).crop(NEAR_RANGE)
    np.testing.assert_array_equal(f.points, pts[:1])
    np.testing.assert_array_equal(f.beam, [1])
    assert len(f.gt) == 1


# ------------------------------------------------------------------------------ with_columns


def _three_boxes() -> Boxes:
    bev = np.array([[1.0, 2.0, 4.0, 2.0, 0.1], [5.0, -1.0, 3.0, 1.5, 3.0],
                    [9.0, 0.0, 1.0, 1.0, -1.0]])
    return Boxes.from_bev(bev, score=[0.2, 0.5, 0.9])


def test_with_columns_adds_checks_and_keeps_the_constructors_result():
    b = _three_boxes()
    got = b.with_columns(consistency=[0, 2, 5], track_id=[7, -1, 3])
    want = Boxes({**{c: getattr(b, c) for c in b.columns},
                  "consistency": [0, 2, 5], "track_id": [7, -1, 3]})
    assert got.columns == want.columns  # the canonical column order
    for c in want.columns:
        assert getattr(got, c).dtype == getattr(want, c).dtype
        np.testing.assert_array_equal(getattr(got, c), getattr(want, c))
    assert b.consistency is None  # the original is untouched
    np.testing.assert_array_equal(b.with_columns(ignore=True).ignore, [True, True, True])
    assert b.with_columns(score=None).score is None


@pytest.mark.parametrize("columns, message", [
    ({"consistency": [0.0, np.nan, 1.0]}, "column 'consistency' has a non-finite value at row 1"),
    ({"track_id": [1, 2]}, "column 'track_id' has 2 rows, expected 3"),
    ({"score": [0.1, 1.5, 0.3]}, "column 'score' must be in \\[0, 1\\]"),
    ({"speed": [1, 2, 3]}, "unknown column"),
    ({"l": [1.0, 0.0, 2.0]}, "column 'l' must be > 0"),  # a BEV column: the full constructor
])
def test_with_columns_rejects_bad_new_columns(columns, message):
    with pytest.raises(DataError, match=message):
        _three_boxes().with_columns(**columns)


def test_required_column_given_as_none_is_missing():
    with pytest.raises(DataError, match="missing required column"):
        Boxes({"x": None, "y": [0.0], "l": [1.0], "w": [1.0], "yaw": [0.0]})
    with pytest.raises(DataError, match="cannot remove required column"):
        _three_boxes().with_columns(x=None)
