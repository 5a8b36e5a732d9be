"""Array helpers for the hot numpy paths (labelers, plane fits, voxelisation).

``sorted_unique(values)`` is ``np.unique(values)`` of a 1-D array by one sort and a mask, 4x
faster on numpy 2.x (52k voxel keys: 0.77 vs 2.96 ms); the mask is ``run_starts(sorted)``, the
first element of each run of equal values, which the labelers and the tracker also cut their
sorted records with. ``take_rows(a, index)`` is ``a[index]``
along the first axis for a 1-D boolean mask or integer index: on numpy 2.x fancy indexing of the
rows of a 2-D array, and boolean masks on any array, go through a slow generic path, and
``np.take`` / ``np.compress`` give the same rows 3-5x faster (48k x 3 float64 points: a boolean
mask 1.3 ms vs 0.22 ms, an integer index 0.73 vs 0.19 ms). A labeler selects such rows some
twenty times per frame, a training sample a dozen. The methods ``a.take`` / ``a.compress`` are
used rather than the functions ``np.take`` / ``np.compress``, whose dispatch costs ~1 µs more per
call (what counts on the tracker's arrays of a few hundred rows: 60 of 200 x 9 rows, by index
``a[index]`` 2.0 µs, ``np.take`` 1.7 µs, ``a.take`` 0.6 µs; by mask 3.4, 2.4 and 1.6 µs).
"""

from __future__ import annotations

import numpy as np


def take_rows(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``a[index]`` (a copy) for ``a`` an ndarray and ``index`` a 1-D bool mask of ``len(a)`` or
    1-D int indices.

    Raises ``IndexError`` for a mask of another length (``np.compress`` alone would silently
    truncate) or an index out of range (as indexing does).
    """
    index = np.asarray(index)
    if index.dtype == bool:
        if index.shape != (len(a),):
            raise IndexError(
                f"take_rows: boolean index of shape {index.shape} for {len(a)} rows"
            )
        return a.compress(index, axis=0)
    return a.take(index, axis=0)


def run_starts(sorted_values: np.ndarray) -> np.ndarray:
    """``(N,) bool``: True at the first element of each run of equal values of a 1-D array
    (sorted, or at least grouped); all False for an empty one."""
    first = np.empty(len(sorted_values), bool)
    first[:1] = True
    np.not_equal(sorted_values[1:], sorted_values[:-1], out=first[1:])
    return first


def sorted_unique(values: np.ndarray) -> np.ndarray:
    """The distinct values of a 1-D array, ascending: ``np.unique(values)`` (NaN-free input)."""
    s = np.sort(np.asarray(values).reshape(-1))
    return s[run_starts(s)]


__all__ = ["run_starts", "sorted_unique", "take_rows"]
