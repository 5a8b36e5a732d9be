"""Exact DBSCAN: hand-computed cases and cross-checks against scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from sklearn.cluster import DBSCAN
from sklearn.metrics import adjusted_rand_score

from oyster.errors import DataError
from oyster.labelers.cluster import dbscan
from oyster.labelers.neighbourhood import core_and_non_noise, core_mask, non_noise_mask


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal up to a permutation of cluster ids (noise must match exactly)."""
    if not np.array_equal(a == -1, b == -1):
        return False
    m = a >= 0
    pairs = np.unique(np.stack([a[m], b[m]], 1), axis=0)
    return len(pairs) == len(np.unique(a[m])) == len(np.unique(b[m]))


def test_line_core_border_noise_by_hand():
    # Five points 0.3 m apart, eps 0.4, min_samples 3: the three inner points have 3 points within
    # eps (self included) and are core; the two ends have 2 and are border; a far point is noise.
    pts = np.array([[0.0, 0, 0], [0.3, 0, 0], [0.6, 0, 0], [0.9, 0, 0], [1.2, 0, 0], [5.0, 0, 0]])
    labels = dbscan(pts, eps=0.4, min_samples=3)
    assert labels.tolist() == [0, 0, 0, 0, 0, -1]
    assert core_mask(pts, 0.4, 3).tolist() == [False, True, True, True, False, False]
    assert non_noise_mask(pts, 0.4, 3).tolist() == [True] * 5 + [False]


def test_eps_is_inclusive_and_self_counts():
    # Spacing exactly eps (0.5 is exact in binary): neighbours at distance == eps count.
    pts = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]])
    assert dbscan(pts, eps=0.5, min_samples=3).tolist() == [0, 0, 0]
    assert core_mask(pts, 0.5, 3).tolist() == [False, True, False]
    # min_samples = 1: every point is core, so isolated points are singleton clusters.
    assert dbscan(pts * 10, eps=0.5, min_samples=1).tolist() == [0, 1, 2]


def test_border_point_between_two_clusters_joins_its_nearest_core():
    # Two dense blobs; a point with one core of each blob within eps, nearer the right blob.
    left = np.array([[0.0, 0.0]]) + np.linspace(-0.05, 0.05, 10)[:, None] * [1, 0]
    right = np.array([[1.0, 0.0]]) + np.linspace(-0.05, 0.05, 10)[:, None] * [1, 0]
    # At x = 0.505 with eps 0.46 it reaches left x=0.05 (0.455 away) and right x=0.95 (0.445):
    # 3 points with itself, so not core.
    bridge = np.array([[0.505, 0.0]])
    pts = np.vstack([left, right, bridge])
    labels = dbscan(pts, eps=0.46, min_samples=5)
    assert not core_mask(pts, 0.46, 5)[20]
    assert len(set(labels[:10])) == 1 and len(set(labels[10:20])) == 1
    assert labels[0] != labels[10]
    assert labels[20] == labels[10]


def test_ids_numbered_by_first_appearance_and_empty_input():
    pts = np.array([[10.0, 0], [10.1, 0], [0.0, 0], [0.1, 0]])
    assert dbscan(pts, eps=0.2, min_samples=2).tolist() == [0, 0, 1, 1]
    assert dbscan(np.zeros((0, 3))).shape == (0,)
    core, nn = core_and_non_noise(np.zeros((0, 3)))
    assert core.shape == nn.shape == (0,)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dim", [2, 3])
def test_matches_sklearn_on_random_scenes(seed, dim):
    rng = np.random.default_rng(seed)
    eps = float(rng.choice([0.2, 0.4, 0.7]))
    min_samples = int(rng.choice([1, 3, 8, 15]))
    centres = rng.uniform(-10, 10, (12, dim))
    blobs = [c + rng.normal(0, rng.uniform(0.1, 0.8), (rng.integers(20, 400), dim))
             for c in centres]
    # A dense sheet (many points per grid cell: exercises the cell shortcuts) and uniform noise.
    sheet = np.column_stack([rng.uniform(-12, 12, (3000, 2)), rng.normal(0, 0.02, (3000, dim))])
    pts = np.vstack([*blobs, sheet[:, :dim], rng.uniform(-15, 15, (500, dim))])
    sk = DBSCAN(eps=eps, min_samples=min_samples).fit(pts)
    ref = sk.labels_
    ours = dbscan(pts, eps, min_samples)
    assert ours.dtype == np.int64
    assert np.array_equal(ours == -1, ref == -1)
    assert np.array_equal(non_noise_mask(pts, eps, min_samples), ref != -1)
    # Core points (no border ambiguity) are partitioned exactly alike.
    core = np.zeros(len(pts), bool)
    core[sk.core_sample_indices_] = True
    assert np.array_equal(core_mask(pts, eps, min_samples), core)
    assert _same_partition(ours[core], ref[core])
    # Border points may go to any cluster with a core point within eps (these scenes have many
    # such ties, so the ARI can dip below 0.999 legitimately); check that ours is one of them.
    border = np.flatnonzero(~core & (ref != -1))
    tree = cKDTree(pts[core])
    core_labels = ours[core]
    for i, near in zip(border, tree.query_ball_point(pts[border], eps), strict=True):
        assert ours[i] in set(core_labels[near].tolist())
    assert adjusted_rand_score(ref, ours) >= 0.99


def test_touching_dense_walls_and_a_gap_just_over_eps():
    # Two dense planar patches 0.41 m apart (eps 0.4): two clusters; a patch bridging them joins
    # everything. Points are dense, so all connectivity comes from the cell shortcuts + frontier.
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(0, 3, 4000), rng.uniform(0, 3, 4000), np.zeros(4000)])
    b = a + [3.41, 0, 0]
    b[:, 0] = np.maximum(b[:, 0], 3.41)
    a[:, 0] = np.minimum(a[:, 0], 3.0)
    pts = np.vstack([a, b])
    labels = dbscan(pts, 0.4, 8)
    assert len(np.unique(labels)) == 2
    bridge = np.column_stack([np.linspace(3.0, 3.41, 30), np.full(30, 1.5), np.zeros(30)])
    labels = dbscan(np.vstack([pts, bridge]), 0.4, 8)
    assert len(np.unique(labels)) == 1


def test_matches_sklearn_on_a_synthetic_lidar_frame():
    from oyster.data.sources import build_source
    from oyster.structures import NEAR_RANGE

    frame = build_source({"name": "synthetic", "options": {"num_logs": 1}}).frame("synth-000", 0)
    pts = frame.points[NEAR_RANGE.contains(frame.points)]
    ref = DBSCAN(eps=0.4, min_samples=8).fit_predict(pts)
    ours = dbscan(pts)
    assert np.array_equal(ours == -1, ref == -1)
    assert adjusted_rand_score(ref, ours) >= 0.999


def test_bad_inputs_raise_data_error():
    with pytest.raises(DataError, match="shape"):
        dbscan(np.zeros((4, 4)))
    with pytest.raises(DataError, match="eps"):
        dbscan(np.zeros((4, 3)), eps=0.0)
    with pytest.raises(DataError, match="min_samples"):
        dbscan(np.zeros((4, 3)), min_samples=0)
    with pytest.raises(DataError, match="non-finite"):
        dbscan(np.array([[0.0, np.nan, 0.0]]))


def test_huge_extent_is_a_clear_error():
    pts = np.array([[0.0, 0.0, 0.0], [1e17, 1e17, 1e17]])
    with pytest.raises(DataError, match="too large"):
        dbscan(pts)


@pytest.mark.parametrize("seed", range(4))
def test_subset_reuses_the_superset_search_exactly(seed):
    # The labeler's second pass: the neighbourhood of a subset derived from the first pass must
    # equal a fresh one (core flags) and give the same clusters.
    from oyster.labelers.cluster import cluster_labels
    from oyster.labelers.neighbourhood import neighbourhood

    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(0, 20, (6000, 2)), rng.normal(0, 0.02, 6000)])
    blobs = np.vstack([c + rng.normal(0, 0.3, (300, 3)) for c in rng.uniform(0, 20, (8, 3))])
    pts = np.vstack([ground, blobs, rng.uniform(0, 20, (300, 3))])
    first = neighbourhood(pts, 0.4, 8)
    keep = (pts[:, 2] > 0.05) | (rng.random(len(pts)) < 0.2)
    sub = first.subset(keep)
    fresh = neighbourhood(pts[keep], 0.4, 8)
    np.testing.assert_array_equal(sub.core, fresh.core)
    np.testing.assert_array_equal(sub.non_noise(), fresh.non_noise())
    ours, ref = cluster_labels(sub), dbscan(pts[keep])
    np.testing.assert_array_equal(ours == -1, ref == -1)
    assert _same_partition(ours[sub.core], ref[sub.core])
    sk = DBSCAN(eps=0.4, min_samples=8).fit_predict(pts[keep])
    assert adjusted_rand_score(sk, ours) >= 0.999
    # Index-array subsets and an empty subset work too.
    np.testing.assert_array_equal(first.subset(np.flatnonzero(keep)).core, sub.core)
    assert cluster_labels(first.subset(np.zeros(len(pts), bool))).shape == (0,)


def test_renumber_by_first_appearance_and_its_id_range():
    from oyster.labelers.cluster import _renumber

    got = _renumber(np.array([4, -1, 4, 0, 2, 0, -1, 5], np.int64))
    np.testing.assert_array_equal(got, [0, -1, 0, 1, 2, 1, -1, 3])
    np.testing.assert_array_equal(_renumber(np.full(3, -1, np.int64)), [-1, -1, -1])
    with pytest.raises(ValueError, match="cluster id 9"):
        _renumber(np.array([9, 0, 1], np.int64))  # ids must be below the number of points
