"""The spatial hash of exact DBSCAN: points binned in cells of diameter ``eps``, with cover bits.

Points are binned in cubic cells of side ``eps / sqrt(D)`` (diameter ``eps``: all points of a cell
are neighbours of each other). For each point and each adjacent cell (offsets in ``{-1, 0, 1}^D``
with fewer than ``D`` non-zero components: 19 in 3-D) the farthest corner of that cell is either
within ``eps`` of the point ("the point *covers* the cell": every point of the cell is its
neighbour) or not. Summing the counts of the covered cells gives a lower bound of each point's
neighbour count, with no search (:meth:`_Grid.lower_bound`); :meth:`_Grid.restrict` keeps the cells
and cover bits for a subset of the points.

Also the cell-key helpers that :mod:`oyster.labelers.neighbourhood` and
:mod:`oyster.labelers.cluster` share: adjacent offsets, sorted runs, row-major linear keys and key
lookups (a dense per-thread table, or a binary search beyond ``_LUT_MAX`` cells).
"""

from __future__ import annotations

import math
import threading

import numpy as np

from oyster._arrays import run_starts
from oyster.errors import DataError

# Cells are shrunk by this relative amount so that float rounding in the binning can never put two
# points farther apart than eps into one cell.
_CELL_SHRINK = 1e-6
# The cover test (float32, in cell units) keeps this relative margin below eps^2, far above its
# rounding error (~1e-6 relative), so a covered cell is always entirely within eps.
_COVER_MARGIN = 1e-5
# Largest grid (cells) whose keys get a dense int32 lookup table (64 MiB, allocated once per
# thread and reused; larger grids fall back to a binary search).
_LUT_MAX = 1 << 24

def _adjacent_offsets(dim: int) -> np.ndarray:
    """``(O, D) int64`` offsets in ``{-1, 0, 1}^D`` with fewer than ``D`` non-zero components,
    the zero offset first (19 in 3-D, 5 in 2-D). A cell at an all-non-zero offset is never
    covered: its farthest corner is at least ``side * sqrt(D) = eps`` away (the cell shrink puts
    that a hair under eps, a set of measure zero the bound may ignore)."""
    grid = np.stack(np.meshgrid(*[np.arange(-1, 2)] * dim, indexing="ij"), -1).reshape(-1, dim)
    grid = grid[(grid != 0).sum(axis=1) < dim]
    return grid[np.argsort((grid != 0).sum(axis=1), kind="stable")]


def _sorted_runs(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(order, starts, run_id)``: an argsort of ``keys``, the start of each run of equal
    keys in sorted order, and the run index of every element (in input order)."""
    order = np.argsort(keys)
    first = run_starts(keys[order])
    run = np.empty(len(keys), np.int64)
    run[order] = np.cumsum(first) - 1
    return order, np.flatnonzero(first), run


_LUT_LOCAL = threading.local()


def _lookup(sorted_keys: np.ndarray, queries: np.ndarray, size: int) -> np.ndarray:
    """Position of every query key in ``sorted_keys`` (distinct keys in ``[0, size)``), -1 where
    absent: ``(Q,) int32`` (int64 beyond the table).

    A dense int32 table over ``[0, size)`` when ``size <= _LUT_MAX``: one buffer per thread,
    filled with -1 once and put back to -1 after each use, so a lookup costs a scatter and a
    gather instead of a 64 MiB allocation; else a binary search.
    """
    if size > _LUT_MAX:
        pos = np.minimum(np.searchsorted(sorted_keys, queries), max(len(sorted_keys) - 1, 0))
        return np.where(sorted_keys[pos] == queries, pos, -1) if len(sorted_keys) else \
            np.full(len(queries), -1, np.int64)
    lut = getattr(_LUT_LOCAL, "table", None)
    if lut is None or len(lut) < size:
        # Grown in steps of 4 Mi entries, so that frames of similar extent reuse one table.
        lut = np.full(min(-(-size // (1 << 22)) * (1 << 22), _LUT_MAX), -1, np.int32)
        _LUT_LOCAL.table = lut
    lut[sorted_keys] = np.arange(len(sorted_keys), dtype=np.int32)
    try:
        return lut[queries]
    finally:
        lut[sorted_keys] = -1


class _Grid:
    """Points binned in cubic cells of side ``eps / sqrt(D) * (1 - 1e-6)`` (cell diameter < eps).

    The neighbour table is offset-major (one contiguous row per adjacent offset) and the cover
    flags are one bit mask per point, so every numpy pass over them is contiguous.

    Attributes:
        cell: ``(N,) int64`` cell index per point, ``0..C-1`` in increasing key order.
        order: ``(N,) int64`` the points sorted by cell (None until needed for a subset's grid).
        count: ``(C,) int64`` points per cell.
        keys: ``(C,) int64`` sorted linear cell keys (coordinates padded by two cells, so that
            every offset up to 2 cells stays inside the key range).
        nbr: ``(O, C) int32`` index of the cell at each adjacent offset (:func:`_adjacent_offsets`;
            row 0 is the cell itself), -1 where that cell holds no point (per-cell arrays get a
            sentinel last element, which -1 picks).
        cover: ``(N,) uint32`` bit ``o`` set when every point of the cell at offset ``o`` from
            the point's cell is within eps of the point (bit 0, the cell itself, always is).
    """

    PAD = 2

    def __init__(self, pts: np.ndarray, eps: float) -> None:
        dim = pts.shape[1]
        cols = np.ascontiguousarray(pts.T)  # (D, N)
        self.origin = np.array([c.min() for c in cols])
        self.side = eps / math.sqrt(dim) * (1.0 - _CELL_SHRINK)
        rel = (cols - self.origin[:, None]) / self.side  # cell units
        ijk = np.floor(rel)
        frac = (rel - ijk).astype(np.float32)
        ijk = ijk.astype(np.int64) + self.PAD
        self.dims = np.array([c.max() for c in ijk]) + 1 + self.PAD
        if float(np.prod(self.dims.astype(np.float64))) >= 2.0**62:
            raise DataError(
                f"dbscan: the points span {np.ptp(pts, axis=0).tolist()} m, too large for "
                f"eps = {eps} (grid keys would overflow); split the data or use a larger eps"
            )
        self.size = int(np.prod(self.dims))
        key = _linear_key(ijk, self.dims)
        self.order, starts, self.cell = _sorted_runs(key)
        self.keys = key[self.order[starts]]
        self.count = np.diff(np.append(starts, len(pts)))
        offsets = _adjacent_offsets(dim)
        stride = np.array([int(np.prod(self.dims[k + 1:])) for k in range(dim)], np.int64)
        queries = self.keys[None, :] + (offsets @ stride)[:, None]  # (O, C)
        self.nbr = _lookup(self.keys, queries.ravel(), self.size).reshape(queries.shape)
        self.n_faces = int(((offsets != 0).sum(axis=1) == 1).sum())  # offsets 1..n_faces
        self.cover = _cover(frac, offsets, eps / self.side)

    def restrict(self, keep: np.ndarray) -> _Grid:
        """The same cells (geometry, cover flags) for the points ``keep`` (int indices)."""
        sub = object.__new__(_Grid)
        sub.origin, sub.side, sub.dims, sub.size = self.origin, self.side, self.dims, self.size
        sub.n_faces = self.n_faces
        sub.order = None  # sorted on demand
        old = self.cell[keep]
        present = np.zeros(len(self.keys), bool)
        present[old] = True
        n_new = int(present.sum())
        new_id = np.full(len(self.keys) + 1, -1, np.int32)  # new_id[-1]: missing stays -1
        new_id[:-1][present] = np.arange(n_new)
        sub.keys = self.keys[present]
        sub.cell = new_id[old]
        sub.count = np.bincount(sub.cell, minlength=n_new)
        sub.nbr = new_id[np.compress(present, self.nbr, axis=1)]
        sub.cover = self.cover[keep]
        return sub

    def lower_bound(self) -> np.ndarray:
        """``(N,) int32``: points in the cells that each point covers (its own cell included), a
        lower bound of its number of points within eps."""
        count = np.append(self.count, 0).astype(np.int32)  # count[-1] = 0: no cell
        nf, n_off = self.n_faces, len(self.nbr)
        bits = self.cover.view(np.int32)  # at most 19 bits: the same bits, signed
        # Contiguous passes, no selection: per point, the counts of its own and its face cells
        # (np.take along axis 1 is ~3x faster than fancy indexing there), each face's added where
        # its cover bit is set (bit * count).
        counts = np.take(count[self.nbr[:nf + 1]], self.cell, axis=1)  # (1 + faces, N)
        bound = counts[0]  # the own cell is always covered
        term = np.empty_like(bound)
        for o in range(1, nf + 1):  # faces: each covered for ~35% of the points
            _add_if_bit(bound, bits, o, counts[o], term)
        if n_off > nf + 1:  # edges: rarely covered (~2% each), so the points with any, once
            edge_bits = np.int32(((1 << n_off) - 1) & ~((1 << (nf + 1)) - 1))
            some = np.flatnonzero(bits & edge_bits)
            some_bits = bits[some]
            counts = np.take(count[self.nbr[nf + 1:]], self.cell[some], axis=1)  # (edges, S)
            extra = np.zeros(len(some), np.int32)
            term = np.empty_like(extra)
            for e, o in enumerate(range(nf + 1, n_off)):
                _add_if_bit(extra, some_bits, o, counts[e], term)
            bound[some] += extra
        return bound


def _add_if_bit(total: np.ndarray, bits: np.ndarray, bit: int, value: np.ndarray,
                term: np.ndarray) -> None:
    """``total += value`` where bit ``bit`` of ``bits`` is set (int32 arrays, in place; ``term``
    is scratch space of the same shape)."""
    np.right_shift(bits, bit, out=term)
    np.bitwise_and(term, 1, out=term)
    np.multiply(term, value, out=term)
    total += term


def _linear_key(ijk: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Row-major linear keys ``(N,) int64`` of ``(D, N)`` integer coordinates in ``[0, dims)``."""
    key = ijk[0].copy()
    for k in range(1, len(ijk)):
        key *= int(dims[k])
        key += ijk[k]
    return key


def _cover(frac: np.ndarray, offsets: np.ndarray, eps_cells: float) -> np.ndarray:
    """``(N,) uint32`` cover bits (bit ``o`` for offset ``o``) from ``(D, N)`` float32 positions
    inside the cells (cell units).

    Along one axis, the farthest point of the cell at offset -1, 0, +1 is ``1 + f``,
    ``max(f, 1 - f)``, ``2 - f`` away; a cell is covered when the squared sum is within eps.
    """
    one = np.float32(1.0)
    far = [np.stack([(one + f) ** 2, np.maximum(f, one - f) ** 2, (2 * one - f) ** 2])
           for f in frac]  # per axis: (3, N) for offsets -1, 0, +1
    limit = np.float32(eps_cells**2 * (1.0 - _COVER_MARGIN))
    bits = np.zeros(frac.shape[1], np.uint32)
    for o, off in enumerate(offsets):
        total = far[0][off[0] + 1] + far[1][off[1] + 1]
        for k in range(2, len(far)):
            total += far[k][off[k] + 1]
        bits |= (total <= limit).astype(np.uint32) << np.uint32(o)
    return bits
