"""Exact DBSCAN, fast: grid bounds, a few k-NN queries, and connected components of grid cells.

Same clusters as ``sklearn.cluster.DBSCAN(eps, min_samples).fit_predict`` (Euclidean metric):

* a point counts itself; it is *core* if at least ``min_samples`` points lie within ``eps``
  (inclusive) of it;
* core points within ``eps`` of each other are in the same cluster (connected components);
* a non-core point within ``eps`` of a core point is a *border* point and joins that core point's
  cluster (when it is within reach of several clusters it joins the one of its nearest core point;
  sklearn picks whichever cluster reached it first, so such points may differ, as DBSCAN allows);
* every other point is noise (label -1).

How it is fast, exactly. Points are binned in cubic cells of side ``eps / sqrt(D)`` (diameter
``eps``: all points of a cell are neighbours of each other). For each point and each adjacent cell
(offsets in ``{-1, 0, 1}^D`` with fewer than ``D`` non-zero components: 19 in 3-D) the farthest
corner of that cell is either within ``eps`` of the point ("the point *covers* the cell": every
point of the cell is its neighbour) or not. Summing the counts of the covered cells gives a lower
bound of each point's neighbour count, with no search: a point whose bound reaches
``min_samples`` is core. Only the other points get a k-NN query (``k = min_samples``, bounded by
``eps``): core iff the k-th nearest point is within ``eps``; a non-core point's list then holds
*all* of its ``eps``-neighbours, which is all that border assignment and the noise test need.

* **Noise only** (:meth:`Neighbourhood.non_noise`, the ground step's first pass): a point sharing
  a cell with a core point is not noise, so only the points of cells without a known core point
  are searched (and, where their lists leave it open, the neighbours they list).
* **Subsets** (:meth:`Neighbourhood.subset`, the second pass on the non-ground points): the grid
  and the covered cells are inherited, the bounds recounted on the kept points, and the k-NN
  lists reused: a point that was not core is not core in a subset, and its list restricted to the
  kept points is still complete; a core point whose k listed neighbours are all kept is still
  core. The points still undecided are searched in the superset's k-D tree (no second tree).
* **Clusters** (:func:`cluster_labels`): nodes are cells, which hold mutually connected core
  points; a core point covering an adjacent cell that holds a core point joins the two cells, and
  so does each core neighbour in a k-NN list (no search). Every edge missing after that joins two
  core points in different components at most ``eps`` apart: in the same or adjacent blocks of
  2 x 2 (x 2) cells, and at most 2 cells apart on every axis. Only the core points of the cells
  with a cell of another component that near get the exact ``eps`` pair search. Cluster ids are
  numbered by their first point in input order.

Example::

    labels = dbscan(points, eps=0.4, min_samples=8)   # (N,) int64, -1 = noise
"""

from __future__ import annotations

import math
import threading

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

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


def _check(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise DataError(f"dbscan: points must have shape (N, 2) or (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise DataError("dbscan: points contain non-finite coordinates")
    if not eps > 0:
        raise DataError(f"dbscan: eps must be > 0 (metres), got {eps}")
    if int(min_samples) < 1:
        raise DataError(f"dbscan: min_samples must be >= 1, got {min_samples}")
    return pts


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
    sk = keys[order]
    first = np.empty(len(sk), bool)
    first[:1] = True
    np.not_equal(sk[1:], sk[:-1], out=first[1:])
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
        sub.nbr = new_id[self.nbr[:, present]]
        sub.cover = self.cover[keep]
        return sub

    def lower_bound(self) -> np.ndarray:
        """``(N,) int32``: points in the cells that each point covers (its own cell included), a
        lower bound of its number of points within eps."""
        count = np.append(self.count, 0).astype(np.int32)  # count[-1] = 0: no cell
        bound = count[self.cell]  # the own cell is always covered
        n_off = len(self.nbr)
        for o in range(1, self.n_faces + 1):  # faces: each covered for ~35% of the points
            idx = np.flatnonzero(self.cover & np.uint32(1 << o))
            bound[idx] += count[self.nbr[o, self.cell[idx]]]
        if n_off > self.n_faces + 1:  # edges: rarely covered (~2% each), so select once
            edge_bits = np.uint32(((1 << n_off) - 1) & ~((1 << (self.n_faces + 1)) - 1))
            some = np.flatnonzero(self.cover & edge_bits)
            bits, cells = self.cover[some], self.cell[some]
            for o in range(self.n_faces + 1, n_off):
                hit = np.flatnonzero(bits & np.uint32(1 << o))
                bound[some[hit]] += count[self.nbr[o, cells[hit]]]
        return bound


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


def _kd_tree(pts: np.ndarray) -> cKDTree:
    """A k-D tree for k-NN queries (unbalanced, not compacted: about 2x faster to build; leaves
    of 32 points: faster to build, as fast to query for k = 8)."""
    return cKDTree(pts, leafsize=32, balanced_tree=False, compact_nodes=False)


class Neighbourhood:
    """DBSCAN core flags of a point set, found lazily, with what later steps reuse.

    On construction only the grid bounds run: points whose covered cells hold ``min_samples``
    points are core. :meth:`non_noise` searches only what the noise test needs; :attr:`core`
    (and :func:`cluster_labels`) searches every point still undecided. A k-NN query
    (``k = min_samples``, self included) decides a point: core iff its k-th nearest point is
    within eps; a non-core point has fewer than k points within eps, so its list holds *all* of
    its eps-neighbours.

    Build it with :func:`neighbourhood`; :meth:`subset` gives the neighbourhood of a subset of
    the points (e.g. the non-ground points) reusing this one's grid and searches.

    Attributes:
        pts: ``(N, D) float64``; status: ``(N,) int8`` 1 core, 0 not core, -1 not decided yet;
        sparse: indices of the points that have a k-NN list; knn_dist / knn_idx:
        ``(len(sparse), k)`` sorted distances and indices (``inf`` and ``N`` where fewer than k
        points lie within eps).
    """

    def __init__(self, pts: np.ndarray, eps: float, min_samples: int,
                 grid: _Grid | None = None,
                 parent: tuple[Neighbourhood, np.ndarray, np.ndarray] | None = None) -> None:
        self.pts, self.eps, self.min_samples = pts, float(eps), int(min_samples)
        n = len(pts)
        self.status = np.full(n, -1, np.int8)
        self.sparse = np.zeros(0, np.int64)
        self.knn_dist = np.zeros((0, self.min_samples))
        self.knn_idx = np.zeros((0, self.min_samples), np.int64)
        self._row = np.full(n, -1, np.int64)  # row of each point in the k-NN arrays
        self._tree: cKDTree | None = None
        # (superset neighbourhood, kept indices, superset index -> own index or N): its k-D tree
        # serves this one's queries.
        self._parent = parent
        if n == 0:
            self.grid, self.cell = None, np.zeros(0, np.int64)
            return
        self.grid = grid if grid is not None else _Grid(pts, eps)
        self.cell = self.grid.cell
        self.status[self.grid.lower_bound() >= self.min_samples] = 1

    # ------------------------------------------------------------------------------ searches

    def _query(self, idx: np.ndarray) -> None:
        """k-NN lists of the undecided points ``idx``; decides them."""
        if len(idx) == 0:
            return
        if self._tree is None and self._parent is not None:
            idx = self._query_parent(idx)
            if len(idx) == 0:
                return
        if self._tree is None:
            self._build_tree()
        # Queries in cell order (neighbouring queries walk the same tree nodes).
        idx = self._order[np.sort(self._rank[idx])]
        # The bound is widened by a hair and the inclusive test done on the returned distance.
        dist, nidx = self._tree.query(self.pts[idx], k=self.min_samples,
                                      distance_upper_bound=self.eps * (1 + 1e-9))
        dist = dist.reshape(len(idx), -1)
        nidx = self._order_missing[nidx.reshape(len(idx), -1)]
        self.status[idx] = dist[:, -1] <= self.eps
        self._add_lists(idx, dist, nidx)

    def _build_tree(self) -> None:
        """The k-D tree over the points in cell order (spatially coherent memory: faster to build
        and query), with the maps between the two orders."""
        order = self.grid.order if self.grid.order is not None else np.argsort(self.cell)
        self._tree = _kd_tree(self.pts[order])
        self._order = order
        self._order_missing = np.append(order, len(self.pts))  # tree index (n = missing) -> point
        self._rank = np.empty(len(order), np.int64)
        self._rank[order] = np.arange(len(order))

    def _query_parent(self, idx: np.ndarray) -> np.ndarray:
        """Decide the points ``idx`` of a subset with the superset's k-D tree, which saves
        building one: a query for ``1.5 k`` (then twice, four times as many) neighbours among all
        points, of
        which the kept ones are this subset's, in distance order. A point is decided once ``k``
        kept points are within eps (core) or its list ends beyond eps (then it holds every
        neighbour). Returns the points still undecided (rare)."""
        parent, keep, new_index = self._parent
        if parent._tree is None:
            return idx
        m, k = len(self.pts), self.min_samples
        new_index = new_index[parent._order_missing]  # parent tree index -> own index (m)
        kq = k + (k + 1) // 2
        while len(idx) and kq <= min(8 * k, len(parent.pts)):
            dist, nidx = parent._tree.query(parent.pts[keep[idx]], k=kq,
                                            distance_upper_bound=self.eps * (1 + 1e-9))
            sub = new_index[nidx]  # m for removed points and missing neighbours
            ok = (sub < m) & (dist <= self.eps)
            n_ok = ok.sum(axis=1)
            done = (n_ok >= k) | (dist[:, -1] > self.eps)
            rows = np.flatnonzero(done)
            first = np.argsort(~ok[rows], axis=1, kind="stable")[:, :k]  # kept ones, nearest first
            d = np.take_along_axis(np.where(ok[rows], dist[rows], np.inf), first, axis=1)
            i = np.take_along_axis(sub[rows], first, axis=1)
            i[~np.isfinite(d)] = m
            self.status[idx[rows]] = n_ok[rows] >= k
            self._add_lists(idx[rows], d, i)
            idx, kq = idx[~done], 2 * kq
        return idx

    def _add_lists(self, idx: np.ndarray, dist: np.ndarray, nidx: np.ndarray) -> None:
        self._row[idx] = len(self.sparse) + np.arange(len(idx))
        self.sparse = np.concatenate([self.sparse, idx])
        self.knn_dist = np.concatenate([self.knn_dist, dist])
        self.knn_idx = np.concatenate([self.knn_idx, nidx])

    @property
    def core(self) -> np.ndarray:
        """``(N,) bool`` core flags (searches the points still undecided, once)."""
        self._query(np.flatnonzero(self.status < 0))
        return self.status == 1

    def non_noise(self) -> np.ndarray:
        """``(N,) bool``: core or border points, searching only what this needs.

        A point sharing a cell with a core point is within eps of it. The points of cells with no
        core point known get a k-NN query; a non-core one is not noise iff its (complete) list
        holds a core point, and the listed points not decided yet are searched too.
        """
        n = len(self.pts)
        if n == 0:
            return np.zeros(0, bool)
        n_cells = len(self.grid.count)
        has_core = np.zeros(n_cells, bool)
        has_core[self.cell[self.status == 1]] = True
        self._query(np.flatnonzero(~has_core[self.cell] & (self.status < 0)))
        has_core[self.cell[self.status == 1]] = True
        mask = has_core[self.cell]
        # The rest are non-core points with complete lists (queried now or earlier).
        rest = np.flatnonzero(~mask)
        for _ in range(2):
            rows = self._row[rest]
            idx = self.knn_idx[rows]
            within = self.knn_dist[rows] <= self.eps
            status = np.append(self.status, 0)[idx]
            hit = (within & (status == 1)).any(axis=1)
            open_ = within & (status < 0) & ~hit[:, None]
            mask[rest[hit]] = True
            rest = rest[~hit]
            if not open_.any():
                break
            self._query(np.unique(idx[open_]))
        return mask

    # ------------------------------------------------------------------------------- subsets

    def subset(self, keep: np.ndarray) -> Neighbourhood:
        """The neighbourhood of ``pts[keep]`` (same eps / min_samples), exact, reusing this one.

        Removing points only lowers neighbour counts, so a point that was not core is not core
        now, and its old k-NN list (all its old neighbours) restricted to the kept points is all
        its new neighbours. A point that was core with a full k-NN list whose k neighbours are all
        kept is still core. The grid bounds are recounted on the kept points; what is still
        undecided is searched when needed.
        """
        keep = np.asarray(keep)
        keep = np.flatnonzero(keep) if keep.dtype == bool else keep.astype(np.int64)
        m, n = len(keep), len(self.pts)
        grid = self.grid.restrict(keep) if (self.grid is not None and m) else None
        new_index = np.full(n + 1, m, np.int64)  # old index (n = "missing") -> new index (m)
        new_index[keep] = np.arange(m)
        sub = Neighbourhood(self.pts[keep], self.eps, self.min_samples, grid=grid,
                            parent=(self, keep, new_index))
        if m == 0 or len(self.sparse) == 0:
            return sub
        rows = self._row[keep]
        mine = np.flatnonzero((rows >= 0) & (sub.status < 0))
        rows = rows[mine]
        idx = new_index[self.knn_idx[rows]]
        dropped = idx == m  # removed (or missing) neighbours
        any_dropped = dropped.any(axis=1)
        was_core = self.status[keep[mine]] == 1
        still_core = was_core & ~any_dropped
        reuse = ~was_core | still_core
        mine, idx, rows = mine[reuse], idx[reuse], rows[reuse]
        dist = self.knn_dist[rows]
        # Dropped neighbours move to the end (dist inf, index m); the order, nearest first, is
        # kept. Only rows that lost a neighbour are touched.
        fix = np.flatnonzero(any_dropped[reuse])
        if len(fix):
            d = np.where(dropped[reuse][fix], np.inf, dist[fix])
            order = np.argsort(d, axis=1, kind="stable")
            dist[fix] = np.take_along_axis(d, order, axis=1)
            idx[fix] = np.take_along_axis(idx[fix], order, axis=1)
        sub.status[mine] = still_core[reuse]
        sub._add_lists(mine, dist, idx)
        return sub

    def border_targets(self) -> tuple[np.ndarray, np.ndarray]:
        """Non-core points within eps of a core point and, for each, its nearest such core point.

        Returns ``(border, core_index)``, int64 arrays of point indices.
        """
        core = np.append(self.core, False)
        rows = np.flatnonzero(~core[self.sparse])
        if len(rows) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        idx = self.knn_idx[rows]
        is_core = (self.knn_dist[rows] <= self.eps) & core[idx]  # missing: dist = inf
        has = is_core.any(axis=1)
        first = np.argmax(is_core, axis=1)  # k-NN lists are sorted by distance: nearest core
        return self.sparse[rows[has]], idx[has, first[has]]


def core_mask(points: np.ndarray, eps: float = 0.4, min_samples: int = 8) -> np.ndarray:
    """``(N,) bool``: DBSCAN core points (``min_samples`` points within ``eps``, self included)."""
    pts = _check(points, eps, min_samples)
    if len(pts) == 0:
        return np.zeros(0, bool)
    return Neighbourhood(pts, eps, min_samples).core


def non_noise_mask(points: np.ndarray, eps: float = 0.4, min_samples: int = 8) -> np.ndarray:
    """``(N,) bool``: the points DBSCAN does not call noise (core or border): ``dbscan(...) != -1``.

    Cheaper than :func:`dbscan`: no connected components, and only the points the noise test
    needs are searched.
    """
    pts = _check(points, eps, min_samples)
    return Neighbourhood(pts, eps, min_samples).non_noise()


def core_and_non_noise(
    points: np.ndarray, eps: float = 0.4, min_samples: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """``(core, non_noise)``, two ``(N,) bool`` masks, from one neighbourhood."""
    pts = _check(points, eps, min_samples)
    if len(pts) == 0:
        return np.zeros(0, bool), np.zeros(0, bool)
    nb = Neighbourhood(pts, eps, min_samples)
    non_noise = nb.non_noise()
    return nb.core, non_noise


def dbscan(points: np.ndarray, eps: float = 0.4, min_samples: int = 8) -> np.ndarray:
    """Exact DBSCAN labels.

    Args:
        points: ``(N, 3)`` (or ``(N, 2)``) float coordinates, metres.
        eps: neighbourhood radius, metres, inclusive.
        min_samples: neighbours (self included) within ``eps`` that make a point core.

    Returns:
        ``(N,) int64`` cluster ids ``0..K-1`` numbered by first appearance in input order, -1 for
        noise. Equal to sklearn's labels up to a permutation of ids (and the choice of cluster for
        border points within reach of two clusters).
    """
    pts = _check(points, eps, min_samples)
    if len(pts) == 0:
        return np.full(0, -1, np.int64)
    return cluster_labels(Neighbourhood(pts, eps, min_samples))


def neighbourhood(points: np.ndarray, eps: float = 0.4, min_samples: int = 8) -> Neighbourhood:
    """The first step of DBSCAN (grid bounds; searches follow on demand) of ``(N, D)`` points,
    reusable: ``cluster_labels(nb)`` finishes DBSCAN, ``nb.non_noise()`` gives the noise mask,
    ``nb.subset(mask)`` serves a subset."""
    return Neighbourhood(_check(points, eps, min_samples), eps, min_samples)


def cluster_labels(nb: Neighbourhood) -> np.ndarray:
    """DBSCAN labels ``(N,) int64`` of a :class:`Neighbourhood` (as :func:`dbscan`)."""
    labels = np.full(len(nb.pts), -1, np.int64)
    core = nb.core
    core_idx = np.flatnonzero(core)
    if len(core_idx) == 0:
        return labels
    labels[core_idx] = _core_components(nb, core, core_idx)
    border, target = nb.border_targets()
    labels[border] = labels[target]
    return _renumber(labels)


def _core_components(nb: Neighbourhood, core: np.ndarray, core_idx: np.ndarray) -> np.ndarray:
    """Connected components of the eps-graph of the core points: ``(M,) int64`` component ids.

    Exact, without enumerating every pair within eps (millions on dense walls and ground):

    1. nodes are the grid cells holding core points; core points sharing a cell are within eps,
       hence connected;
    2. a core point covering an adjacent cell that holds a core point joins the two cells, and
       so does every core point in a core point's k-NN list within eps (no search);
    3. any missing edge joins core points of different components at most eps apart, hence in
       the same or adjacent blocks of 2 x 2 (x 2) cells (side ``2 eps / sqrt(D) >= eps``), and in
       cells at most 2 apart on every axis: blocks holding two components, or next to a block
       holding another one, are found first (few lookups), then in them the cells with a cell
       of another component within reach; only their core points get the exact eps pair
       search, and the cross-component pairs are added.
    """
    grid, eps = nb.grid, nb.eps
    cells = grid.cell[core_idx]
    order, starts, node = _sorted_runs(cells)  # node: index of the point's cell among `own`
    own = cells[order[starts]]  # the cells holding core points, sorted
    n_nodes = len(own)
    node_of = np.full(len(grid.count) + 1, -1, np.int64)
    node_of[own] = np.arange(n_nodes)
    # Cover edges, grouped by source node (so the sparse graph is built without sorting).
    covered = np.bitwise_or.reduceat(grid.cover[core_idx[order]], starts)  # (U,) bits
    targets, masks = [], []
    for o in range(1, len(grid.nbr)):
        t = node_of[grid.nbr[o, own]]
        targets.append(t)
        masks.append((covered & np.uint32(1 << o) != 0) & (t >= 0))
    comp = _components_grouped(n_nodes, targets, masks)
    # k-NN lists of core points: their core neighbours within eps, between components so far.
    rows = nb._row[core_idx]
    has = rows >= 0
    if has.any():
        idx = nb.knn_idx[rows[has]]
        ok = (nb.knn_dist[rows[has]] <= eps) & np.append(core, False)[idx]
        point_comp = np.full(len(nb.pts) + 1, -1, np.int64)
        point_comp[core_idx] = comp[node]
        a = np.repeat(comp[node[has]], ok.sum(axis=1))
        b = point_comp[idx[ok]]
        differ = a != b
        if differ.any():
            comp = _components(n_nodes, a[differ], b[differ])[comp]
    # Frontier blocks: a block holds 2^D cells; cells of blocks within one block of each other.
    dim = len(grid.dims)
    ijk = np.empty((dim, n_nodes), np.int64)
    rest = grid.keys[own]
    for k in range(dim - 1, -1, -1):
        rest, ijk[k] = np.divmod(rest, grid.dims[k])
    ijk //= 2
    bdims = np.array([c.max() for c in ijk]) + 2
    bkey = _linear_key(ijk + 1, bdims)
    border_, bstarts, block = _sorted_runs(bkey)
    bkeys = bkey[border_[bstarts]]
    sorted_comp = comp[border_]
    cmin = np.minimum.reduceat(sorted_comp, bstarts)
    cmax = np.maximum.reduceat(sorted_comp, bstarts)
    frontier = cmin != cmax
    half = _positive_half(
        np.stack(np.meshgrid(*[np.arange(-1, 2)] * dim, indexing="ij"), -1).reshape(-1, dim))
    bstride = np.array([int(np.prod(bdims[k + 1:])) for k in range(dim)], np.int64)
    queries = bkeys[None, :] + (half @ bstride)[:, None]
    other = _lookup(bkeys, queries.ravel(), int(np.prod(bdims))).reshape(queries.shape)
    for o in range(len(half)):
        a = np.flatnonzero(other[o] >= 0)
        b = other[o, a]
        differ = (cmin[a] != cmax[b]) | (cmax[a] != cmin[b])
        frontier[a[differ]] = True
        frontier[b[differ]] = True
    # Within those blocks, only cells with a core cell of another component at most 2 cells
    # away on every axis (points within eps are never farther apart, cell-wise).
    near = np.flatnonzero(frontier[block])
    frontier = np.zeros(n_nodes, bool)
    if len(near):
        reach = _positive_half(
            np.stack(np.meshgrid(*[np.arange(-2, 3)] * dim, indexing="ij"), -1).reshape(-1, dim))
        stride = np.array([int(np.prod(grid.dims[k + 1:])) for k in range(dim)], np.int64)
        keys = grid.keys[own[near]]
        queries = keys[None, :] + (reach @ stride)[:, None]
        other = _lookup(keys, queries.ravel(), grid.size).reshape(queries.shape)
        near_comp = comp[near]
        for o in range(len(reach)):
            a = np.flatnonzero(other[o] >= 0)
            b = other[o, a]
            differ = near_comp[a] != near_comp[b]
            frontier[near[a[differ]]] = True
            frontier[near[b[differ]]] = True
    point_comp = comp[node]
    if frontier.any():
        sel = np.flatnonzero(frontier[node])
        pairs = cKDTree(nb.pts[core_idx[sel]]).query_pairs(eps, output_type="ndarray")
        a, b = point_comp[sel[pairs[:, 0]]], point_comp[sel[pairs[:, 1]]]
        cross = a != b
        if cross.any():
            point_comp = _components(n_nodes, a[cross], b[cross])[point_comp]
    return point_comp


def _positive_half(offsets: np.ndarray) -> np.ndarray:
    """The lexicographically positive offsets (``d`` and ``-d`` describe the same cell pair)."""
    first = np.argmax(offsets != 0, axis=1)
    positive = offsets[np.arange(len(offsets)), first] > 0
    return offsets[positive]


def graph_dbscan(
    n: int,
    rows: np.ndarray,
    cols: np.ndarray,
    weights: np.ndarray,
    eps: float,
    min_samples: int,
) -> np.ndarray:
    """DBSCAN on a weighted directed graph of ``n`` nodes (e.g. a k-NN graph, feature distances).

    The sparse matrix has entries ``(rows, cols) = weights``: the neighbours of ``i`` are the
    entries of row ``i`` with weight ``<= eps`` plus ``i`` itself; ``i`` is core with at least
    ``min_samples`` neighbours; core nodes joined by an entry in either direction share a cluster;
    a non-core node listed by a core node joins the cluster of the one behind its lightest such
    entry; the rest is noise (-1). Entries must be distinct ``(row, col)`` pairs (a k-NN graph is).
    On a symmetric matrix this is ``sklearn.cluster.DBSCAN(metric="precomputed")``; on an
    asymmetric one sklearn's expansion follows row entries only, so its clusters depend on the
    visiting order, while here a one-way entry between two core nodes always links them.

    Returns:
        ``(n,) int64`` cluster ids numbered by first node, -1 for noise.
    """
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    weights = np.asarray(weights, np.float64)
    keep = (weights <= eps) & (rows != cols)
    a, b, w = rows[keep], cols[keep], weights[keep]
    core = np.bincount(a, minlength=n) + 1 >= min_samples
    labels = np.full(n, -1, np.int64)
    core_idx = np.flatnonzero(core)
    if len(core_idx) == 0:
        return labels
    node = np.full(n, -1, np.int64)
    node[core_idx] = np.arange(len(core_idx))
    cc = core[a] & core[b]
    labels[core_idx] = _components(len(core_idx), node[a[cc]], node[b[cc]])
    # Border: entries from a core node to a non-core one, lightest first per non-core node.
    bc = core[a] & ~core[b]
    ab, bb, wb = a[bc], b[bc], w[bc]
    order = np.lexsort((wb, bb))
    ab, bb = ab[order], bb[order]
    head = np.ones(len(bb), bool)
    head[1:] = bb[1:] != bb[:-1]
    labels[bb[head]] = labels[ab[head]]
    return _renumber(labels)


def _components_grouped(n: int, targets: list[np.ndarray], masks: list[np.ndarray]) -> np.ndarray:
    """Connected components of the undirected graph on ``n`` nodes with an edge
    ``(u, targets[j][u])`` wherever ``masks[j][u]``: ``(n,) int64`` ids.

    The edges come grouped by source, so the CSR matrix is filled directly (a COO matrix would be
    sorted and its duplicates summed, the slower half of the work).
    """
    counts = np.zeros(n, np.int64)
    for m in masks:
        counts += m
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    indices = np.empty(int(indptr[-1]), np.int64)
    fill = indptr[:-1].copy()
    for t, m in zip(targets, masks, strict=True):
        u = np.flatnonzero(m)
        indices[fill[u]] = t[u]
        fill[u] += 1
    graph = csr_matrix((np.ones(len(indices)), indices, indptr), shape=(n, n))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected-component id per node of the undirected graph with edges ``(a[k], b[k])``."""
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def _renumber(labels: np.ndarray) -> np.ndarray:
    """Cluster ids renumbered 0..K-1 by first appearance; -1 stays -1."""
    out = labels.copy()
    valid = labels >= 0
    if not valid.any():
        return out
    ids, first = np.unique(labels[valid], return_index=True)
    rank = np.empty(len(ids), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(ids))
    out[valid] = rank[np.searchsorted(ids, labels[valid])]
    return out


__all__ = [
    "dbscan",
    "core_mask",
    "non_noise_mask",
    "core_and_non_noise",
    "graph_dbscan",
    "neighbourhood",
    "cluster_labels",
    "Neighbourhood",
]
