"""``oyster._arrays``: take_rows (the rows fancy indexing gives), run_starts, sorted_unique."""

import numpy as np
import pytest

from oyster._arrays import run_starts, sorted_unique, take_rows


@pytest.mark.parametrize("shape", [(0, 3), (1, 3), (7, 3), (50, 8), (20,), (6, 2, 2)])
def test_equals_fancy_indexing_for_masks_and_indices(shape):
    rng = np.random.default_rng(len(shape) * 100 + shape[0])
    a = rng.normal(size=shape)
    mask = rng.random(shape[0]) < 0.5
    idx = rng.integers(-shape[0], shape[0], size=2 * shape[0]) if shape[0] else \
        np.zeros(0, np.int64)
    for index in (mask, np.flatnonzero(mask), idx, np.sort(idx)):
        got = take_rows(a, index)
        assert got.dtype == a.dtype
        np.testing.assert_array_equal(got, a[index])


def test_result_is_a_copy():
    a = np.arange(12.0).reshape(4, 3)
    got = take_rows(a, np.array([True, False, True, False]))
    got[:] = -1
    assert a.min() == 0.0


def test_bad_mask_length_and_out_of_range_index_raise():
    a = np.zeros((4, 3))
    with pytest.raises(IndexError, match="boolean index of shape"):
        take_rows(a, np.array([True, False, True]))
    with pytest.raises(IndexError):
        take_rows(a, np.array([4]))


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.float64])
def test_sorted_unique_equals_np_unique(dtype):
    rng = np.random.default_rng(7)
    for n in (0, 1, 5, 1000):
        values = rng.integers(-50, 50, n).astype(dtype)
        got = sorted_unique(values)
        assert got.dtype == values.dtype
        np.testing.assert_array_equal(got, np.unique(values))


def test_run_starts_by_hand_and_against_np_unique():
    np.testing.assert_array_equal(run_starts(np.array([3, 3, 5, 7, 7, 7, 2])),
                                  [True, False, True, True, False, False, True])
    assert run_starts(np.zeros(0, np.int64)).shape == (0,)
    assert run_starts(np.array([4.0])).tolist() == [True]
    rng = np.random.default_rng(3)
    s = np.sort(rng.integers(0, 40, 500))
    _, first = np.unique(s, return_index=True)
    np.testing.assert_array_equal(np.flatnonzero(run_starts(s)), first)
