"""The fast seed-labelling paths give the same results: against scikit-learn on real and synthetic
frames, and each shortcut (grid bounds, noise-only search, subset reuse, lookup tables, candidate
selection, blocked L-shape search) against the plain computation it replaces."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from sklearn.cluster import DBSCAN
from sklearn.metrics import adjusted_rand_score

import oyster.labelers.boxfit as boxfit
import oyster.labelers.grid as spatial_grid
from oyster.data.sources import build_source
from oyster.labelers.boxfit import fit_lshape_batch
from oyster.labelers.cluster import cluster_labels, dbscan
from oyster.labelers.ground import _candidates, fit_ground
from oyster.labelers.neighbourhood import core_mask, neighbourhood
from oyster.registry import LABELERS
from oyster.structures import FULL_RANGE


def _check_against_sklearn(labeler, frame) -> None:
    """The labeler's two DBSCAN passes equal sklearn's: first-pass noise, second-pass noise and
    clusters (ARI >= 0.999: only border points within reach of two clusters may differ)."""
    pts = frame.points[FULL_RANGE.contains(frame.points)].astype(np.float64)
    kept, labels, ground = labeler.cluster_points(frame.points)
    first = DBSCAN(eps=0.4, min_samples=8).fit_predict(pts)
    np.testing.assert_array_equal(ground.non_noise, first != -1)
    second = DBSCAN(eps=0.4, min_samples=8).fit_predict(kept)
    for ours in (labels, dbscan(kept)):
        np.testing.assert_array_equal(ours == -1, second == -1)
        assert adjusted_rand_score(second, ours) >= 0.999


def test_real_av2_sweep_matches_sklearn(av2_sample):
    source = build_source({"name": "av2", "root": str(av2_sample)})
    log = source.log_ids()[0]
    frame = source.frame(log, 0)
    assert len(frame.points) > 90_000
    _check_against_sklearn(LABELERS.build("dbscan", ground_percentile=30.0), frame)


@pytest.mark.parametrize("log", ["synth-001", "synth-002"])
def test_synthetic_frame_matches_sklearn(log):
    source = build_source({"name": "synthetic", "options": {"num_logs": 3}})
    frame = source.frame(log, 5)
    assert len(frame.points) > 90_000
    _check_against_sklearn(LABELERS.build("dbscan"), frame)


def _scene(rng: np.random.Generator, dim: int) -> np.ndarray:
    """Dense sheets, blobs of several densities and sparse noise (every kind of cell)."""
    sheet = np.column_stack([rng.uniform(0, 8, (4000, 2)), rng.normal(0, 0.03, (4000, 1))])
    blobs = [c + rng.normal(0, s, (300, 3)) for c, s in
             zip(rng.uniform(0, 8, (6, 3)), rng.uniform(0.05, 0.6, 6), strict=True)]
    noise = rng.uniform(0, 8, (600, 3))
    return np.vstack([sheet, *blobs, noise])[:, :dim]


@pytest.mark.parametrize("dim", [2, 3])
def test_grid_bound_is_a_lower_bound_and_cover_is_exact(dim):
    rng = np.random.default_rng(dim)
    pts = _scene(rng, dim)
    eps = 0.4
    grid = spatial_grid._Grid(pts, eps)
    bound = grid.lower_bound()
    count = cKDTree(pts).query_ball_point(pts, eps, return_length=True)
    assert np.all(bound <= count)
    assert np.mean(bound >= 8) > 0.5  # the bound decides most points of this scene
    # Every covered cell lies entirely within eps: check the farthest point of each, for a sample.
    order = np.argsort(grid.cell, kind="stable")
    starts = np.searchsorted(grid.cell[order], np.arange(len(grid.count) + 1))
    far, checked = 0.0, 0
    for i in rng.choice(len(pts), 400, replace=False):
        for o in range(len(grid.nbr)):
            c = grid.nbr[o, grid.cell[i]]
            if c < 0 or not grid.cover[i] & np.uint32(1 << o):
                continue
            members = order[starts[c]:starts[c + 1]]
            far = max(far, float(np.linalg.norm(pts[members] - pts[i], axis=1).max()))
            checked += 1
    assert far <= eps and checked > 400
    assert (grid.cover & 1).all()  # a point's own cell is always covered


def test_noise_only_search_equals_the_full_search():
    rng = np.random.default_rng(3)
    pts = _scene(rng, 3)
    lazy = neighbourhood(pts)
    non_noise = lazy.non_noise()
    searched = len(lazy.sparse)
    full = neighbourhood(pts)
    full.core  # noqa: B018  (decides every point)
    np.testing.assert_array_equal(non_noise, full.non_noise())
    np.testing.assert_array_equal(non_noise, DBSCAN(eps=0.4, min_samples=8).fit_predict(pts) != -1)
    assert searched < len(full.sparse)  # the noise test searched fewer points
    np.testing.assert_array_equal(lazy.core, core_mask(pts))


def test_subset_uses_the_superset_tree_and_equals_a_fresh_neighbourhood():
    rng = np.random.default_rng(4)
    pts = _scene(rng, 3)
    first = neighbourhood(pts)
    first.non_noise()  # builds the superset's k-D tree, as the ground step does
    keep = (pts[:, 2] > 0.06) | (rng.random(len(pts)) < 0.1)
    sub = first.subset(keep)
    fresh = neighbourhood(pts[keep])
    np.testing.assert_array_equal(sub.core, fresh.core)
    assert sub._tree is None  # every undecided point was served by the superset's tree
    np.testing.assert_array_equal(sub.non_noise(), fresh.non_noise())
    labels = cluster_labels(sub)
    sk = DBSCAN(eps=0.4, min_samples=8).fit_predict(pts[keep])
    np.testing.assert_array_equal(labels == -1, sk == -1)
    assert adjusted_rand_score(sk, labels) >= 0.999


def test_sparse_chains_between_blobs_need_the_pair_search():
    # Core points on chains 0.39 m apart (eps 0.4, min_samples 3): no cell is covered by another
    # component, every link must come from the k-NN lists or the frontier pair search.
    rng = np.random.default_rng(5)
    a = rng.normal(0, 0.2, (400, 3))
    b = rng.normal(0, 0.2, (400, 3)) + [6.0, 0.0, 0.0]
    chain = np.column_stack([np.arange(0.4, 5.6, 0.39), np.zeros(14), np.zeros(14)])
    lone = chain[:6] + [0.0, 3.0, 0.0]  # a separate short chain
    pts = np.vstack([a, b, chain, lone])
    for min_samples in (2, 3):
        ours = dbscan(pts, 0.4, min_samples)
        sk = DBSCAN(eps=0.4, min_samples=min_samples).fit_predict(pts)
        np.testing.assert_array_equal(ours == -1, sk == -1)
        assert adjusted_rand_score(sk, ours) == 1.0


def test_lookup_table_and_binary_search_agree(monkeypatch):
    rng = np.random.default_rng(6)
    pts = _scene(rng, 3)
    with_table = dbscan(pts)
    monkeypatch.setattr(spatial_grid, "_LUT_MAX", 0)  # every lookup by binary search
    np.testing.assert_array_equal(dbscan(pts), with_table)


def test_ground_candidates_equal_the_sorted_prefix():
    rng = np.random.default_rng(7)
    base = rng.uniform(-1, 1, (5000, 3))
    base[:, 2] = np.round(base[:, 2], 2)  # many ties in height
    for percentile, min_points in ((30.0, 1000), (5.0, 1000), (50.0, 10)):
        ref = base[np.argsort(base[:, 2], kind="stable")]
        ceiling = np.percentile(ref[:, 2], percentile)
        ref = ref[: max(int(np.searchsorted(ref[:, 2], ceiling, side="right")), min_points)]
        np.testing.assert_array_equal(_candidates(base, percentile, min_points), ref)


def test_ground_fit_core_flags_are_the_first_pass_core():
    rng = np.random.default_rng(8)
    pts = _scene(rng, 3)
    fit = fit_ground(pts)
    np.testing.assert_array_equal(fit.core, core_mask(pts))


@pytest.mark.parametrize("criterion", ["closeness", "area", "variance"])
def test_lshape_search_blocks_do_not_change_the_boxes(monkeypatch, criterion):
    rng = np.random.default_rng(9)
    sizes = rng.integers(20, 900, 12)
    pts = np.vstack([c + rng.normal(0, rng.uniform(0.2, 2.0), (n, 2))
                     for c, n in zip(rng.uniform(-30, 30, (12, 2)), sizes, strict=True)])
    labels = np.repeat(np.arange(12), sizes)
    perm = rng.permutation(len(pts))  # not grouped: the sorting path too
    pts, labels = pts[perm], labels[perm]
    whole = fit_lshape_batch(pts, labels, None, criterion)
    monkeypatch.setattr(boxfit, "_CHUNK", 997)  # one heading per block, odd sizes
    np.testing.assert_array_equal(fit_lshape_batch(pts, labels, None, criterion), whole)
