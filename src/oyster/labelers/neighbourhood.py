"""DBSCAN's first step: which points are core, found lazily (:class:`Neighbourhood`), and noise.

Same rule as ``sklearn.cluster.DBSCAN(eps, min_samples)`` (Euclidean metric): a point counts
itself; it is *core* if at least ``min_samples`` points lie within ``eps`` (inclusive) of it; a
non-core point within ``eps`` of a core point is a *border* point; every other point is noise.

The grid bounds of :mod:`oyster.labelers.grid` decide, with no search, every point whose covered
cells hold ``min_samples`` points: it is core. Only the other points get a k-NN query
(``k = min_samples``, bounded by ``eps``): core iff the k-th nearest point is within ``eps``; a
non-core point's list then holds *all* of its ``eps``-neighbours, which is all that border
assignment and the noise test need.

* **Noise only** (:meth:`Neighbourhood.non_noise`, the ground step's first pass): a point sharing
  a cell with a core point is not noise, so only the points of cells without a known core point
  are searched (and, where their lists leave it open, the neighbours they list).
* **Subsets** (:meth:`Neighbourhood.subset`, the second pass on the non-ground points): the grid
  and the covered cells are inherited, the bounds recounted on the kept points, and the k-NN
  lists reused: a point that was not core is not core in a subset, and its list restricted to the
  kept points is still complete; a core point whose k listed neighbours are all kept is still
  core. The points still undecided are searched in the superset's k-D tree (no second tree).

The clusters (connected components of the core points) are :mod:`oyster.labelers.cluster`'s.

Example::

    nb = neighbourhood(points, eps=0.4, min_samples=8)
    core, non_noise = nb.core, nb.non_noise()   # (N,) bool each
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from oyster._arrays import sorted_unique, take_rows
from oyster.errors import DataError
from oyster.labelers.grid import _Grid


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


def _kd_tree(pts: np.ndarray) -> cKDTree:
    """A k-D tree for k-NN queries (unbalanced, not compacted: about 2x faster to build; leaves
    of 32 points: faster to build, as fast to query for k = 8)."""
    return cKDTree(pts, leafsize=32, balanced_tree=False, compact_nodes=False)


class Neighbourhood:
    """DBSCAN core flags of a point set, found lazily, with what later steps reuse.

    On construction only the grid bounds run: points whose covered cells hold ``min_samples``
    points are core. :meth:`non_noise` searches only what the noise test needs; :attr:`core`
    (and :func:`~oyster.labelers.cluster.cluster_labels`) searches every point still undecided.
    A k-NN query (``k = min_samples``, self included) decides a point: core iff its k-th nearest
    point is within eps; a non-core point has fewer than k points within eps, so its list holds
    *all* of its eps-neighbours.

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
        dist, nidx = self._tree.query(take_rows(self.pts, idx), k=self.min_samples,
                                      distance_upper_bound=self.eps * (1 + 1e-9))
        dist = dist.reshape(len(idx), -1)
        nidx = self._order_missing[nidx.reshape(len(idx), -1)]
        self.status[idx] = dist[:, -1] <= self.eps
        self._add_lists(idx, dist, nidx)

    def _build_tree(self) -> None:
        """The k-D tree over the points in cell order (spatially coherent memory: faster to build
        and query), with the maps between the two orders."""
        order = self.grid.order if self.grid.order is not None else np.argsort(self.cell)
        self._tree = _kd_tree(take_rows(self.pts, order))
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
            dist, nidx = parent._tree.query(take_rows(parent.pts, keep[idx]), k=kq,
                                            distance_upper_bound=self.eps * (1 + 1e-9))
            sub = new_index[nidx]  # m for removed points and missing neighbours
            ok = (sub < m) & (dist <= self.eps)
            n_ok = ok.sum(axis=1)
            done = (n_ok >= k) | (dist[:, -1] > self.eps)
            rows = np.flatnonzero(done)
            ok_r = take_rows(ok, rows)
            first = np.argsort(~ok_r, axis=1, kind="stable")[:, :k]  # kept ones, nearest first
            d = np.take_along_axis(np.where(ok_r, take_rows(dist, rows), np.inf), first, axis=1)
            i = np.take_along_axis(take_rows(sub, rows), first, axis=1)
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
            idx = take_rows(self.knn_idx, rows)
            within = take_rows(self.knn_dist, rows) <= self.eps
            status = np.append(self.status, 0)[idx]
            hit = (within & (status == 1)).any(axis=1)
            open_ = within & (status < 0) & ~hit[:, None]
            mask[rest[hit]] = True
            rest = rest[~hit]
            if not open_.any():
                break
            self._query(sorted_unique(idx[open_]))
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
        sub = Neighbourhood(take_rows(self.pts, keep), self.eps, self.min_samples, grid=grid,
                            parent=(self, keep, new_index))
        if m == 0 or len(self.sparse) == 0:
            return sub
        rows = self._row[keep]
        mine = np.flatnonzero((rows >= 0) & (sub.status < 0))
        rows = rows[mine]
        idx = new_index[take_rows(self.knn_idx, rows)]
        dropped = idx == m  # removed (or missing) neighbours
        any_dropped = dropped.any(axis=1)
        was_core = self.status[keep[mine]] == 1
        still_core = was_core & ~any_dropped
        reuse = np.flatnonzero(~was_core | still_core)
        mine, idx, rows = mine[reuse], take_rows(idx, reuse), rows[reuse]
        dist = take_rows(self.knn_dist, rows)
        # Dropped neighbours move to the end (dist inf, index m); the order, nearest first, is
        # kept. Only rows that lost a neighbour are touched.
        fix = np.flatnonzero(any_dropped[reuse])
        if len(fix):
            d = np.where(take_rows(dropped, reuse[fix]), np.inf, take_rows(dist, fix))
            order = np.argsort(d, axis=1, kind="stable")
            dist[fix] = np.take_along_axis(d, order, axis=1)
            idx[fix] = np.take_along_axis(take_rows(idx, fix), order, axis=1)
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
        idx = take_rows(self.knn_idx, rows)
        is_core = (take_rows(self.knn_dist, rows) <= self.eps) & core[idx]  # missing: dist = inf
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

    Cheaper than :func:`~oyster.labelers.cluster.dbscan`: no connected components, and only the
    points the noise test needs are searched.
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


def neighbourhood(points: np.ndarray, eps: float = 0.4, min_samples: int = 8) -> Neighbourhood:
    """The first step of DBSCAN (grid bounds; searches follow on demand) of ``(N, D)`` points,
    reusable: ``cluster_labels(nb)`` finishes DBSCAN, ``nb.non_noise()`` gives the noise mask,
    ``nb.subset(mask)`` serves a subset."""
    return Neighbourhood(_check(points, eps, min_samples), eps, min_samples)


__all__ = [
    "Neighbourhood",
    "core_and_non_noise",
    "core_mask",
    "neighbourhood",
    "non_noise_mask",
]
