"""Index pairs: one cached ``i < j`` table, numpy only (no torch import).

Shared by the box kernels (:mod:`oyster.geometry._kind`) and the tracker's candidate search
(:mod:`oyster.tracking.candidates`), which must stay importable without torch.
"""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=128)
def upper_pairs(k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(i, j)`` ``(k (k - 1) / 2,) int64`` index arrays of every pair ``i < j`` of ``k`` items,
    in ``np.triu_indices`` order (read-only: the cached arrays are shared between calls)."""
    i, j = np.triu_indices(k, 1)
    i, j = i.astype(np.int64), j.astype(np.int64)
    i.flags.writeable = j.flags.writeable = False
    return i, j


__all__ = ["upper_pairs"]
