"""Rotated BEV IoU: hand cases, a shapely cross-check, invariances, gradients, every array kind."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import oyster.geometry.iou as iou_mod
from oyster.errors import DataError
from oyster.geometry import (
    bev_iou,
    bev_iou_paired,
    box_corners,
    intersection_area_paired,
    polygon_area,
)
from test_geometry_reference import near_boxes, random_boxes, shapely_iou_paired

SQUARE = [0.0, 0.0, 2.0, 2.0, 0.0]


def _iou1(a, b) -> float:
    return float(bev_iou(np.array([a], dtype=np.float64), np.array([b], dtype=np.float64))[0, 0])


# ------------------------------------------------------------------------------------ hand cases


def test_identical_boxes_give_one():
    boxes = np.array([SQUARE, [10.0, -3.0, 4.5, 1.8, 0.7], [70.0, 35.0, 0.5, 9.0, -3.1]])
    np.testing.assert_allclose(np.diag(bev_iou(boxes, boxes)), 1.0, atol=1e-12)
    np.testing.assert_allclose(bev_iou_paired(boxes, boxes), 1.0, atol=1e-12)


def test_disjoint_boxes_give_zero():
    assert _iou1(SQUARE, [5.0, 0.0, 2.0, 2.0, 0.3]) == 0.0
    # bounding boxes overlap but the rotated rectangles do not: the exact kernel must say 0
    assert _iou1([0.0, 0.0, 4.0, 0.5, math.pi / 4], [1.6, -1.6, 4.0, 0.5, math.pi / 4]) == 0.0


def test_contained_box_gives_area_ratio():
    assert _iou1(SQUARE, [0.2, -0.1, 1.0, 0.5, 0.3]) == pytest.approx(0.5 / 4.0, abs=1e-12)
    assert _iou1([3.0, 3.0, 4.0, 4.0, 1.0], [3.0, 3.0, 1.0, 2.0, -0.4]) == pytest.approx(2 / 16)


def test_45_degree_square_is_the_octagon():
    # each corner of the rotated square sticks out by a triangle of area (sqrt2 - 1)^2
    inter = 4.0 - 4.0 * (math.sqrt(2.0) - 1.0) ** 2
    assert inter == pytest.approx(8.0 * math.sqrt(2.0) - 8.0)
    area = intersection_area_paired(
        np.array([SQUARE]), np.array([[0.0, 0.0, 2.0, 2.0, math.pi / 4]])
    )
    assert area[0] == pytest.approx(inter, abs=1e-12)
    assert _iou1(SQUARE, [0.0, 0.0, 2.0, 2.0, math.pi / 4]) == pytest.approx(1 / math.sqrt(2.0))


def test_half_overlap_and_cross():
    assert _iou1(SQUARE, [1.0, 0.0, 2.0, 2.0, 0.0]) == pytest.approx(2.0 / 6.0, abs=1e-12)
    # a 4 x 1 bar crossing a 4 x 1 bar at 90 degrees: the 1 x 1 square in the middle
    assert _iou1([0, 0, 4, 1, 0], [0, 0, 4, 1, math.pi / 2]) == pytest.approx(1.0 / 7.0, abs=1e-12)


@pytest.mark.parametrize(
    "other",
    [
        [2.0, 0.0, 2.0, 2.0, 0.0],  # shared edge
        [2.0, 2.0, 2.0, 2.0, 0.0],  # shared corner
        [1.0 + math.sqrt(2.0), 0.0, 2.0, 2.0, math.pi / 4],  # vertex touching the edge
        [0.0, 2.0, 1.0, 2.0, 0.0],  # shorter box on the edge
    ],
)
def test_touching_boxes_give_zero(other):
    assert _iou1(SQUARE, other) == pytest.approx(0.0, abs=1e-12)
    # the same contact after a joint rotation and translation (rounding may leave a sliver)
    rot = _rigid(np.array([SQUARE, other]), 0.83, 31.0, -17.0)
    assert _iou1(rot[0], rot[1]) == pytest.approx(0.0, abs=1e-9)


def test_degenerate_thin_boxes():
    thin = [0.0, 0.0, 4.0, 1e-3, 0.0]
    # the thin bar through the square: inter = 2 * 1e-3
    assert _iou1(SQUARE, thin) == pytest.approx(2e-3 / (4.0 + 4e-3 - 2e-3), rel=1e-9)
    assert _iou1(thin, thin) == pytest.approx(1.0)
    tilted = [0.0, 0.0, 4.0, 1e-3, 1e-4]
    a, b = np.array([thin]), np.array([tilted])
    np.testing.assert_allclose(bev_iou(a, b)[0], shapely_iou_paired(a, b), atol=1e-6)
    # zero-area boxes: IoU with anything is 0, also with themselves (union 0), never NaN
    line = [0.0, 0.0, 3.0, 0.0, 0.2]
    point = [0.0, 0.0, 0.0, 0.0, 0.0]
    assert _iou1(line, SQUARE) == 0.0
    assert _iou1(line, line) == 0.0
    assert _iou1(point, point) == 0.0


def test_empty_inputs_keep_their_shapes():
    b = np.array([SQUARE] * 3)
    assert bev_iou(np.zeros((0, 5)), b).shape == (0, 3)
    assert bev_iou(b, np.zeros((0, 5))).shape == (3, 0)
    assert bev_iou_paired(np.zeros((0, 5)), np.zeros((0, 5))).shape == (0,)
    t = bev_iou(torch.zeros(0, 5), torch.zeros(2, 5, dtype=torch.float64))
    assert t.shape == (0, 2) and t.dtype == torch.float64


def test_bad_shapes_raise_data_error():
    with pytest.raises(DataError, match=r"\(N, 5\)"):
        bev_iou(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(DataError, match="same count"):
        bev_iou_paired(np.zeros((3, 5)), np.zeros((2, 5)))


# ------------------------------------------------------------------------ shapely cross-check


def _pair_sets(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = random_boxes(rng, n)
    b = near_boxes(rng, a)
    # special configurations: same box, same centre rotated, shared yaw, l/w swapped
    q = n // 10
    b[:q] = a[:q]
    b[q : 2 * q, 4] = a[q : 2 * q, 4] + rng.choice([math.pi / 2, math.pi / 4, math.pi], q)
    b[q : 2 * q, :2] = a[q : 2 * q, :2]
    b[2 * q : 3 * q, 4] = a[2 * q : 3 * q, 4]
    return a, b


def test_paired_matches_shapely_on_many_overlapping_pairs():
    a, b = _pair_sets(seed=0, n=12_000)
    ref = shapely_iou_paired(a, b)
    assert (ref > 0).mean() > 0.8  # the check is about overlaps, not disjoint pairs
    ours = bev_iou_paired(a, b)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-5)
    assert np.abs(ours - ref).max() < 1e-9  # float64 is in fact exact to rounding


def test_pairwise_matches_shapely_on_a_scene():
    rng = np.random.default_rng(1)
    a = random_boxes(rng, 120, spread=12.0)
    b = np.concatenate([near_boxes(rng, a[:60]), random_boxes(rng, 40, spread=12.0)])
    ours = bev_iou(a, b)
    ia, ib = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
    ref = shapely_iou_paired(a[ia.ravel()], b[ib.ravel()]).reshape(ours.shape)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    assert (ref > 0).sum() > 200


def test_float32_close_to_shapely_even_far_from_origin():
    a, b = _pair_sets(seed=2, n=3000)
    a[:, :2] += [70.0, -35.0]
    b[:, :2] += [70.0, -35.0]
    ref = shapely_iou_paired(a, b)
    ours = bev_iou_paired(a.astype(np.float32), b.astype(np.float32))
    assert ours.dtype == np.float32
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-4)


def _contact_pairs(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs with shared edge lines, contact and near-parallel edges, moved off the origin."""
    rng = np.random.default_rng(seed)
    a = random_boxes(rng, n, spread=0.0)
    b = a.copy()
    case = np.arange(n) % 6
    f = rng.uniform(-1.0, 1.0, n)
    c, s = np.cos(a[:, 4]), np.sin(a[:, 4])
    along = np.where(case == 0, f * a[:, 2], np.where(case == 3, a[:, 2], 0.0))
    across = np.where(case == 1, f * a[:, 3], np.where(case == 4, 0.25 * a[:, 3], 0.0))
    b[:, 0] += c * along - s * across
    b[:, 1] += s * along + c * across
    b[case == 2, 4] += rng.choice([1e-12, 1e-9, 1e-6, -1e-7], (case == 2).sum())  # near-parallel
    b[case == 4, 3] *= 0.5  # half-width box sharing one long edge
    swap = case == 5  # the same rectangle written with l and w swapped
    b[swap] = a[swap][:, [0, 1, 3, 2, 4]]
    b[swap, 4] += math.pi / 2
    # case 0: slid along the heading; 1: across; 3: end to end (touching)
    return _rigid(a, 2.1, 43.0, -27.0), _rigid(b, 2.1, 43.0, -27.0), case


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_regression_shared_edges_and_near_parallel_edges(dtype):
    # an edge of B on an edge of A is one piece of the intersection's boundary, not two
    a, b, _ = _contact_pairs(seed=7, n=6000)
    ref = shapely_iou_paired(a, b)
    ours = bev_iou_paired(a.astype(dtype), b.astype(dtype))
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-7 if dtype == np.float64 else 2e-5)


def test_chunking_gives_the_same_matrix(monkeypatch):
    rng = np.random.default_rng(3)
    a = random_boxes(rng, 50, spread=4.0)
    b = random_boxes(rng, 70, spread=4.0)
    full = bev_iou(a, b)
    monkeypatch.setattr(iou_mod, "FILTER_PAIRS", 97)
    monkeypatch.setattr(iou_mod, "KERNEL_PAIRS", 13)
    # only the rounding of vectorised loops may depend on the chunk length
    np.testing.assert_allclose(bev_iou(a, b), full, rtol=0, atol=1e-14)
    np.testing.assert_allclose(bev_iou_paired(a, b[:50]), np.diag(full), rtol=0, atol=1e-14)


# ------------------------------------------------------------------------------- properties


def _rigid(bev: np.ndarray, angle: float, tx: float, ty: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    out = bev.copy()
    out[:, 0] = c * bev[:, 0] - s * bev[:, 1] + tx
    out[:, 1] = s * bev[:, 0] + c * bev[:, 1] + ty
    out[:, 4] = bev[:, 4] + angle
    return out


@pytest.fixture(scope="module")
def scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    a = random_boxes(rng, 80, spread=6.0)
    b = np.concatenate([near_boxes(rng, a[:50]), random_boxes(rng, 30, spread=6.0)])
    return a, b, bev_iou(a, b)


def test_symmetric_and_in_unit_interval(scene):
    a, b, m = scene
    np.testing.assert_allclose(bev_iou(b, a), m.T, atol=1e-12)
    assert m.min() >= 0.0 and m.max() <= 1.0
    np.testing.assert_allclose(np.diag(bev_iou(b, b)), 1.0, atol=1e-12)


def test_invariant_to_joint_rigid_motion(scene):
    a, b, m = scene
    for angle, tx, ty in [(0.3, 5.0, -2.0), (-2.5, 60.0, 30.0), (math.pi, 0.0, 0.0)]:
        moved = bev_iou(_rigid(a, angle, tx, ty), _rigid(b, angle, tx, ty))
        np.testing.assert_allclose(moved, m, atol=1e-9)


def test_invariant_to_box_parameter_symmetries(scene):
    a, b, m = scene
    flipped = b.copy()
    flipped[:, 4] += math.pi
    np.testing.assert_allclose(bev_iou(a, flipped), m, atol=1e-9)
    swapped = b[:, [0, 1, 3, 2, 4]].copy()
    swapped[:, 4] += math.pi / 2
    np.testing.assert_allclose(bev_iou(a, swapped), m, atol=1e-9)


def test_polygon_area_of_corners_is_l_times_w():
    boxes = random_boxes(np.random.default_rng(5), 20)
    np.testing.assert_allclose(polygon_area(box_corners(boxes)), boxes[:, 2] * boxes[:, 3])
    clockwise = box_corners(boxes)[:, ::-1]
    np.testing.assert_allclose(polygon_area(clockwise), -boxes[:, 2] * boxes[:, 3])


# -------------------------------------------------------------------------------- gradients


def test_paired_iou_gradients_are_finite_for_identical_and_disjoint():
    base = torch.tensor([[1.0, 2.0, 4.0, 2.0, 0.3], [0.0, 0.0, 2.0, 2.0, 0.0]], dtype=torch.float64)
    for other in (base.clone(), base + torch.tensor([20.0, 0.0, 0.0, 0.0, 0.0])):
        a = base.clone().requires_grad_(True)
        b = other.clone().requires_grad_(True)
        iou = bev_iou_paired(a, b)
        iou.sum().backward()
        assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()
    # disjoint boxes have zero gradient; touching the origin of sqrt/atan2 must not give NaN
    assert torch.count_nonzero(a.grad) == 0


def test_paired_iou_gradient_matches_finite_differences():
    a = np.array([[0.0, 0.0, 4.0, 2.0, 0.1], [1.0, 1.0, 3.0, 1.5, 0.7], [5.0, 5.0, 2.0, 2.0, 0.3]])
    b = np.array([[0.5, 0.3, 3.5, 2.2, 0.5], [1.2, 0.8, 2.0, 2.0, -0.2], [5.3, 4.9, 1.5, 2.5, 1.2]])
    ta = torch.tensor(a, requires_grad=True)
    tb = torch.tensor(b, requires_grad=True)
    assert (shapely_iou_paired(a, b) > 0.05).all()
    assert torch.autograd.gradcheck(bev_iou_paired, (ta, tb), eps=1e-7, atol=1e-5)


def test_gradient_moves_boxes_together():
    # one gradient-ascent step on IoU must increase it (the loss relies on this direction)
    a = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0]], dtype=torch.float64)
    b = torch.tensor([[1.0, 0.5, 4.0, 2.0, 0.4]], dtype=torch.float64, requires_grad=True)
    iou = bev_iou_paired(a, b)
    iou.sum().backward()
    with torch.no_grad():
        assert bev_iou_paired(a, b + 1e-3 * b.grad)[0] > iou[0]


# ------------------------------------------------------------------------------- array kinds


KINDS = [
    pytest.param("numpy", np.float32, id="numpy-f32"),
    pytest.param("numpy", np.float64, id="numpy-f64"),
    pytest.param("cpu", torch.float32, id="torch-f32"),
    pytest.param("cpu", torch.float64, id="torch-f64"),
    pytest.param(
        "cuda",
        torch.float32,
        id="cuda-f32",
        marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
    ),
]


def _as(kind, dtype, x: np.ndarray):
    if kind == "numpy":
        return x.astype(dtype)
    return torch.tensor(x, dtype=dtype, device=kind)


@pytest.mark.parametrize(("kind", "dtype"), KINDS)
def test_every_kind_gives_the_same_result(kind, dtype, scene):
    a, b, m = scene
    out = bev_iou(_as(kind, dtype, a), _as(kind, dtype, b))
    paired = bev_iou_paired(_as(kind, dtype, a), _as(kind, dtype, b))
    if kind == "numpy":
        assert isinstance(out, np.ndarray) and out.dtype == dtype and paired.dtype == dtype
    else:
        assert isinstance(out, torch.Tensor) and out.dtype == dtype
        assert out.device.type == kind and paired.device.type == kind
        out, paired = out.cpu().numpy(), paired.cpu().numpy()
    atol = 1e-5 if dtype in (np.float32, torch.float32) else 1e-12
    np.testing.assert_allclose(out, m, atol=atol)
    np.testing.assert_allclose(paired, np.diag(m), atol=atol)


def test_mixed_kinds_give_torch_with_promoted_dtype():
    a = np.array([SQUARE], dtype=np.float32)
    b = torch.tensor([SQUARE], dtype=torch.float64)
    out = bev_iou(a, b)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64


# ------------------------------------------------------------------ backends and CPU threads


def _backend_inputs(seed: int, n: int, dtype) -> tuple[np.ndarray, np.ndarray]:
    a, b = _pair_sets(seed, n)
    b[: n // 6] = a[: n // 6]  # identical boxes: shared edges, parallel edges
    return a.astype(dtype), b.astype(dtype)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_numpy_and_torch_backends_run_the_same_kernel(dtype):
    # one spec, every implementation: numpy (CPU, no gradient), torch on the CPU, CUDA if present
    from oyster.geometry._kind import NUMPY, TORCH

    a, b = _backend_inputs(11, 3000, dtype)
    ref = shapely_iou_paired(a.astype(np.float64), b.astype(np.float64))
    outs = {"numpy": iou_mod._paired(NUMPY, a, b, True)}
    outs["torch"] = iou_mod._paired(TORCH, torch.from_numpy(a), torch.from_numpy(b), True).numpy()
    if torch.cuda.is_available():
        ta, tb = torch.from_numpy(a).cuda(), torch.from_numpy(b).cuda()
        outs["cuda"] = iou_mod._paired(TORCH, ta, tb, True).cpu().numpy()
    atol = 1e-9 if dtype == np.float64 else 2e-5
    for name, out in outs.items():
        assert out.dtype == dtype, name
        np.testing.assert_allclose(out, ref, rtol=0, atol=atol, err_msg=name)
    # the same operations in the same dtype: only cos/sin and reduction order may differ
    np.testing.assert_allclose(outs["numpy"], outs["torch"], rtol=0,
                               atol=1e-12 if dtype == np.float64 else 2e-6)


def test_cpu_tensors_without_gradient_go_through_numpy_and_come_back_as_tensors():
    from oyster.geometry._kind import NUMPY, TORCH, as_arrays

    a = torch.tensor([SQUARE], dtype=torch.float32)
    assert as_arrays(a, a, names=("a", "b"))[1] is NUMPY
    assert as_arrays(a.requires_grad_(True), a, names=("a", "b"))[1] is TORCH
    with torch.no_grad():
        assert as_arrays(a, a, names=("a", "b"))[1] is NUMPY
    out = bev_iou(a.detach(), a.detach())
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32 and out.item() == 1.0


def test_numpy_inputs_keep_the_dtype_rules():
    box = np.array([SQUARE])
    assert bev_iou(box.astype(np.float16), box.astype(np.float16)).dtype == np.float32
    assert bev_iou(box.astype(np.float32), box).dtype == np.float64
    assert bev_iou(box.astype(np.int64), box.astype(np.float32)).dtype == np.float64
    assert bev_iou_paired([SQUARE], [SQUARE]).dtype == np.float64  # lists are numpy input


def test_calls_leave_the_torch_thread_count_alone():
    from oyster.geometry import rotated_nms

    before = torch.get_num_threads()
    a, b = _pair_sets(12, 500)
    ta = torch.tensor(a, requires_grad=True)  # the torch path, on the CPU
    bev_iou_paired(ta, torch.tensor(b)).sum().backward()
    bev_iou(a, b)
    rotated_nms(a, np.linspace(1.0, 0.0, len(a)), 0.1)
    assert torch.get_num_threads() == before


def test_cpu_threads_sizes_the_work_and_restores_on_error():
    from oyster.geometry._kind import WORK_PER_THREAD, cpu_threads

    before = torch.get_num_threads()
    with cpu_threads("cpu", 1000):
        assert torch.get_num_threads() == 1
    with cpu_threads("cpu", before * WORK_PER_THREAD):  # enough work for every thread: no change
        assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), cpu_threads("cpu", 10):
        raise RuntimeError("boom")
    assert torch.get_num_threads() == before
    with cpu_threads("cuda", 10):  # other devices: nothing to size
        assert torch.get_num_threads() == before


def test_small_calls_on_a_few_boxes_match_shapely():
    # the tracker's calls: a handful of pairs, parallel (same heading) and crossing ones
    a = np.array([[0.0, 0.0, 4.0, 2.0, 0.0], [10.0, 5.0, 4.5, 1.9, np.pi], [3, 3, 1.0, 1.0, 0]])
    b = np.array([[1.0, 0.5, 4.0, 2.0, 0.0], [10.5, 5.2, 4.5, 1.9, 0.0], [3.2, 3.1, 1, 1, 0.7]])
    for dtype, atol in ((np.float64, 1e-12), (np.float32, 1e-6)):
        np.testing.assert_allclose(bev_iou_paired(a.astype(dtype), b.astype(dtype)),
                                   shapely_iou_paired(a, b), rtol=0, atol=atol)
