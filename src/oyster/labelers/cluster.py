"""Exact DBSCAN, fast: connected components of grid cells on a :class:`Neighbourhood`.

Same clusters as ``sklearn.cluster.DBSCAN(eps, min_samples).fit_predict`` (Euclidean metric):

* a point counts itself; it is *core* if at least ``min_samples`` points lie within ``eps``
  (inclusive) of it;
* core points within ``eps`` of each other are in the same cluster (connected components);
* a non-core point within ``eps`` of a core point is a *border* point and joins that core point's
  cluster (when it is within reach of several clusters it joins the one of its nearest core point;
  sklearn picks whichever cluster reached it first, so such points may differ, as DBSCAN allows);
* every other point is noise (label -1).

The core flags and k-NN lists come from :mod:`oyster.labelers.neighbourhood` (grid bounds of
:mod:`oyster.labelers.grid`, then k-NN queries only for the points the bounds leave open); its
entry points (:func:`neighbourhood`, :class:`Neighbourhood`, :func:`core_mask`,
:func:`non_noise_mask`, :func:`core_and_non_noise`) are re-exported here, with the DBSCAN ones.

* **Clusters** (:func:`cluster_labels`): nodes are cells, which hold mutually connected core
  points; a core point covering an adjacent cell that holds a core point joins the two cells, and
  so does each core neighbour in a k-NN list (no search). Every edge missing after that joins two
  core points in different components at most ``eps`` apart: in the same or adjacent blocks of
  2 x 2 (x 2) cells, and at most 2 cells apart on every axis. Only the core points of the cells
  with a cell of another component that near get the exact ``eps`` pair search. Cluster ids are
  numbered by their first point in input order.
* **Graphs** (:func:`graph_dbscan`): DBSCAN on a given weighted graph (a k-NN graph, feature
  distances), with the same components and numbering.

Example::

    labels = dbscan(points, eps=0.4, min_samples=8)   # (N,) int64, -1 = noise
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from oyster._arrays import run_starts, take_rows
from oyster.labelers.grid import _linear_key, _lookup, _sorted_runs
from oyster.labelers.neighbourhood import (
    Neighbourhood,
    _check,
    core_and_non_noise,
    core_mask,
    neighbourhood,
    non_noise_mask,
)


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
    nbr_nodes = node_of[np.take(grid.nbr, own, axis=1)]  # (O, U) node at each offset, or -1
    targets, masks = [], []
    for o in range(1, len(grid.nbr)):
        t = nbr_nodes[o]
        targets.append(t)
        masks.append((covered & np.uint32(1 << o) != 0) & (t >= 0))
    comp = _components_grouped(n_nodes, targets, masks)
    # k-NN lists of core points: their core neighbours within eps, between components so far.
    rows = nb._row[core_idx]
    has = rows >= 0
    if has.any():
        idx = take_rows(nb.knn_idx, rows[has])
        ok = (take_rows(nb.knn_dist, rows[has]) <= eps) & np.append(core, False)[idx]
        point_comp = np.full(len(nb.pts) + 1, -1, np.int64)
        point_comp[core_idx] = comp[node]
        a = np.repeat(comp[node[has]], ok.sum(axis=1))
        b = point_comp[idx[ok]]
        differ = a != b
        if differ.any():
            comp = _components(n_nodes, take_rows(a, differ), take_rows(b, differ))[comp]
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
        pairs = cKDTree(take_rows(nb.pts, core_idx[sel])).query_pairs(eps, output_type="ndarray")
        a, b = point_comp[sel[pairs[:, 0]]], point_comp[sel[pairs[:, 1]]]
        cross = a != b
        if cross.any():
            point_comp = _components(n_nodes, take_rows(a, cross), take_rows(b, cross))[point_comp]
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
    head = run_starts(bb)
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
    """Cluster ids renumbered 0..K-1 by first appearance; -1 stays -1.

    The ids must lie below ``len(labels)`` (the callers pass connected-component ids of the
    points, or -1): a table over the ids replaces a sort of the points.
    """
    out = labels.copy()
    valid = np.flatnonzero(labels >= 0)
    if len(valid) == 0:
        return out
    lab = labels[valid]
    top = int(lab.max()) + 1
    if top > len(labels):
        raise ValueError(f"_renumber: cluster id {top - 1} >= the {len(labels)} points")
    # The first point of every id (a scatter-min, no sort of the points), then the ids ranked.
    first = np.full(top, len(labels), np.int64)
    np.minimum.at(first, lab, valid)
    used = np.flatnonzero(first < len(labels))
    rank = np.empty(top, np.int64)
    rank[used[np.argsort(first[used], kind="stable")]] = np.arange(len(used))
    out[valid] = rank[lab]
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
