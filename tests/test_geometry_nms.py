"""Rotated NMS against a brute-force pure-Python reference with shapely IoU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import oyster.geometry.iou as iou_mod
from oyster.errors import DataError
from oyster.geometry import rotated_nms
from test_geometry_reference import near_boxes, random_boxes, shapely_iou_paired


def nms_reference(bev, scores, thr, pre_max=None, post_max=None) -> list[int]:
    """Textbook greedy NMS, one pair at a time."""
    order = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), i))
    if pre_max is not None:
        order = order[:pre_max]
    kept: list[int] = []
    for i in order:
        if post_max is not None and len(kept) >= post_max:
            break
        if all(shapely_iou_paired(bev[[i]], bev[[j]])[0] <= thr for j in kept):
            kept.append(i)
    return kept


def _clustered_scene(seed: int, n_objects: int = 12, per_object: int = 6):
    rng = np.random.default_rng(seed)
    objects = random_boxes(rng, n_objects, spread=15.0)
    bev = np.concatenate([near_boxes(rng, objects) for _ in range(per_object)])
    scores = np.round(rng.uniform(0.0, 1.0, len(bev)), 1)  # coarse scores: many exact ties
    return bev, scores


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(
    ("thr", "pre_max", "post_max"),
    [(0.1, None, None), (0.5, None, None), (0.1, 30, None), (0.1, None, 5), (0.3, 40, 8)],
)
def test_nms_matches_brute_force(seed, thr, pre_max, post_max):
    bev, scores = _clustered_scene(seed)
    assert len(np.unique(scores)) < len(scores)
    expected = nms_reference(bev, scores, thr, pre_max, post_max)
    kept = rotated_nms(bev, scores, thr, pre_max=pre_max, post_max=post_max)
    assert isinstance(kept, np.ndarray) and kept.dtype == np.int64
    assert kept.tolist() == expected


def test_ties_go_to_the_lower_index():
    box = [0.0, 0.0, 4.0, 2.0, 0.0]
    bev = np.array([box, box, box, [20.0, 0.0, 4.0, 2.0, 0.0]])
    scores = np.array([0.5, 0.9, 0.9, 0.9])
    # 1 and 2 tie at 0.9: 1 wins and suppresses 2 and 0; the far box 3 (also 0.9) survives, after 1
    assert rotated_nms(bev, scores, 0.1).tolist() == [1, 3]
    # IoU must be strictly above the threshold to suppress
    assert rotated_nms(bev, scores, 1.0).tolist() == [1, 2, 3, 0]


def test_torch_input_gives_torch_indices():
    bev, scores = _clustered_scene(7)
    expected = rotated_nms(bev, scores, 0.1, pre_max=50, post_max=10)
    kept = rotated_nms(torch.tensor(bev, dtype=torch.float32), torch.tensor(scores), 0.1, 50, 10)
    assert isinstance(kept, torch.Tensor) and kept.dtype == torch.int64
    assert kept.tolist() == expected.tolist()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_input_gives_cuda_indices():
    bev, scores = _clustered_scene(8)
    expected = rotated_nms(bev, scores, 0.1)
    kept = rotated_nms(torch.tensor(bev, device="cuda"), torch.tensor(scores, device="cuda"), 0.1)
    assert kept.device.type == "cuda" and kept.tolist() == expected.tolist()


def test_edge_cases():
    empty = rotated_nms(np.zeros((0, 5)), np.zeros(0), 0.1)
    assert empty.shape == (0,) and empty.dtype == np.int64
    bev, scores = _clustered_scene(9)
    assert rotated_nms(bev, scores, 0.1, post_max=0).shape == (0,)
    assert rotated_nms(bev, scores, 0.1, pre_max=1).tolist() == [int(np.argmax(scores))]
    with pytest.raises(DataError, match="scores"):
        rotated_nms(bev, scores[:-1], 0.1)
    with pytest.raises(DataError, match="pre_max"):
        rotated_nms(bev, scores, 0.1, pre_max=-1)


def test_blocked_prefilter_gives_the_same_result(monkeypatch):
    bev, scores = _clustered_scene(10)
    expected = nms_reference(bev, scores, 0.1)
    monkeypatch.setattr(iou_mod, "FILTER_PAIRS", 50)  # blocks of one row: the i < j offset matters
    monkeypatch.setattr(iou_mod, "KERNEL_PAIRS", 7)
    assert rotated_nms(bev, scores, 0.1).tolist() == expected


@pytest.mark.parametrize("seed", range(4))
def test_nms_over_pairs_equals_rotated_nms(seed):
    # a caller that knows the IoU of the pairs that can exceed the threshold gets rotated_nms
    from oyster.geometry import bev_iou
    from oyster.geometry.nms import nms_over_pairs

    bev, scores = _clustered_scene(20 + seed)
    iou = np.asarray(bev_iou(bev, bev))
    i, j = np.nonzero(np.triu(iou > 0.0, 1))  # every overlapping pair, listed once
    order = np.random.default_rng(seed).permutation(len(i))  # in any order, either way round
    i, j = i[order], j[order]
    flip = np.arange(len(i)) % 2 == 1
    i[flip], j[flip] = j[flip], i[flip]
    for thr in (0.1, 0.5):
        keep = nms_over_pairs(scores, np.stack([i, j], 1), iou[i, j], thr)
        expected = np.zeros(len(bev), bool)
        expected[rotated_nms(bev, scores, thr)] = True
        np.testing.assert_array_equal(keep, expected)
    assert nms_over_pairs(scores, np.zeros((0, 2), np.int64), np.zeros(0), 0.1).all()


def test_numpy_and_torch_nms_agree():
    from oyster.geometry._kind import NUMPY, TORCH
    from oyster.geometry.nms import _nms

    bev, scores = _clustered_scene(30)
    want = _nms(NUMPY, bev, scores, 0.1, 40, 12).tolist()
    got = _nms(TORCH, torch.from_numpy(bev), torch.from_numpy(scores), 0.1, 40, 12)
    assert got.dtype == torch.int64 and got.tolist() == want
    assert rotated_nms(torch.from_numpy(bev).requires_grad_(True), torch.from_numpy(scores), 0.1,
                       40, 12).tolist() == want
