"""The ``pp_score`` labeler: PP scores, graph DBSCAN, which clusters are kept, MODEST's filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
from sklearn.cluster import DBSCAN
from sklearn.metrics import adjusted_rand_score

from oyster.errors import ConfigError
from oyster.labelers.cluster import graph_dbscan
from oyster.labelers.pp_score import cluster_percentiles, pp_scores
from oyster.registry import LABELERS
from oyster.structures import Boxes, Frame
from test_labelers import box_surface


def test_pp_scores_by_hand():
    counts = np.array([[5, 5, 5, 5, 5], [7, 0, 0, 0, 0], [0, 0, 0, 0, 0], [2, 2, 0, 0, 0]])
    np.testing.assert_allclose(pp_scores(counts), [1.0, 0.0, 0.0, math.log(2) / math.log(5)])
    assert pp_scores(np.ones((3, 1))).tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("seed", range(4))
def test_graph_dbscan_matches_sklearn_precomputed_on_a_symmetric_graph(seed):
    rng = np.random.default_rng(seed)
    n, k = 400, 12
    pts = rng.uniform(0, 10, (n, 2))
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    nbr = np.argsort(dist, axis=1)[:, 1 : k + 1]
    feature = rng.uniform(0, 1, n)
    rows, cols = np.repeat(np.arange(n), k), nbr.reshape(-1)
    knn = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    sym = (knn + knn.T).tocoo()  # the union of both directions, each pair once per direction
    weights = np.abs(feature[sym.row] - feature[sym.col]) + 1e-3
    eps, min_samples = 0.3, 5
    ours = graph_dbscan(n, sym.row, sym.col, weights, eps, min_samples)
    graph = sp.csr_matrix((weights, (sym.row, sym.col)), shape=(n, n))
    sk = DBSCAN(eps=eps, min_samples=min_samples, metric="precomputed").fit(graph)
    assert np.array_equal(ours == -1, sk.labels_ == -1)
    core = np.zeros(n, bool)
    core[sk.core_sample_indices_] = True
    assert adjusted_rand_score(sk.labels_[core], ours[core]) == pytest.approx(1.0)
    assert adjusted_rand_score(sk.labels_, ours) > 0.99


def test_graph_dbscan_joins_cores_linked_in_one_direction():
    # 0 -> 1 only: both core (min_samples 2), one cluster (sklearn's order-dependent expansion
    # could split them; ours treats an entry as a link either way).
    labels = graph_dbscan(3, np.array([0, 1]), np.array([1, 2]), np.array([0.1, 0.1]), 0.2, 2)
    assert labels.tolist() == [0, 0, 0]
    labels = graph_dbscan(3, np.array([0, 1]), np.array([1, 2]), np.array([0.1, 0.5]), 0.2, 2)
    assert labels.tolist() == [0, 0, -1]


class _Log:
    """A tiny source: frames of one log, static ego (identity poses)."""

    def __init__(self, frames: list[Frame]) -> None:
        self._frames = frames

    def num_frames(self, log_id: str) -> int:
        return len(self._frames)

    def frame(self, log_id: str, index: int) -> Frame:
        return self._frames[index]


def _moving_scene(n_frames: int = 6) -> tuple[list[Frame], list[tuple[float, float]]]:
    rng = np.random.default_rng(0)
    gx, gy = np.meshgrid(np.arange(0.0, 40.0, 0.25), np.arange(-15.0, 15.0, 0.25))
    frames, moving_xy = [], []
    for t in range(n_frames):
        ground = np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0, 0.01, gx.size)])
        static = box_surface(15.0, 5.0, 4.5, 1.9, 1.6, 0.2, 0.0, 0.08, rng, noise=0.005)
        # A pedestrian-sized object walking 1.5 m per frame across the road.
        x, y = 20.0, -8.0 + 1.5 * t
        moving = box_surface(x, y, 1.2, 1.0, 1.7, 0.0, 0.0, 0.08, rng, noise=0.005)
        pts = np.vstack([ground, static, moving]).astype(np.float32)
        frames.append(Frame(pts, None, t * 10**8, np.eye(4), "toy", t))
        moving_xy.append((x, y))
    return frames, moving_xy


def _near(boxes, xy, tol):
    return np.hypot(boxes.x - xy[0], boxes.y - xy[1]) < tol


STATIC_XY = (15.0, 5.0)


def test_default_keeps_the_static_and_the_moving_object():
    # keep="all" (the paper's PP-score baseline): the score is a clustering feature, every
    # cluster becomes a box. Static car and walker are both found from the first full window on.
    frames, moving_xy = _moving_scene()
    labeler = LABELERS.build("pp_score")
    assert labeler.keep == "all"
    per_frame = labeler.label_log(_Log(frames), "toy")
    assert len(per_frame) == len(frames)
    for t in (4, 5):  # frames with a full window of 4 earlier frames
        boxes = per_frame[t]
        assert len(boxes) == 2, f"frame {t}: {boxes.bev}"
        car = boxes[_near(boxes, STATIC_XY, 0.5)]
        walker = boxes[_near(boxes, moving_xy[t], 0.5)]
        assert len(car) == 1 and len(walker) == 1
        np.testing.assert_allclose(car.centers[0], STATIC_XY, atol=0.1)
        np.testing.assert_allclose(walker.centers[0], moving_xy[t], atol=0.1)
        np.testing.assert_allclose(sorted(car.bev[0, 2:4]), [1.9, 4.5], atol=0.1)
    # Explicit context frames give the same boxes as label_log.
    direct = labeler(frames[5], frames[:5])
    assert direct == per_frame[5]
    assert len(labeler(frames[5])) == 0  # no context: no evidence of motion


def test_ephemeral_option_drops_the_static_object_only():
    # keep="ephemeral" (MODEST's seed filter): the car, seen alike in all 5 frames (scores 1),
    # is persistent and dropped; the walker (neighbours in one frame only: scores ~0) stays.
    frames, moving_xy = _moving_scene()
    labeler = LABELERS.build("pp_score", keep="ephemeral")
    per_frame = labeler.label_log(_Log(frames), "toy")
    everything = LABELERS.build("pp_score")(frames[5], frames[:5])
    for t in (4, 5):
        boxes = per_frame[t]
        assert len(boxes) == 1, f"frame {t}: {boxes.bev}"
        np.testing.assert_allclose(boxes.centers[0], moving_xy[t], atol=0.1)
    # The same clusters as the default: the filter only removes the persistent one.
    assert per_frame[5] == everything[_near(everything, moving_xy[5], 0.5)]
    for boxes in per_frame:  # the static car is never labelled
        assert not _near(boxes, STATIC_XY, 3.0).any()


def test_cluster_window_scores_and_persistence_by_hand():
    frames, moving_xy = _moving_scene()
    labeler = LABELERS.build("pp_score")
    prepared = [(*labeler.non_ground(f), f.pose) for f in frames[:5]]
    pts = prepared[4][0]
    scores, labels, persistent = labeler.cluster_window(prepared[4], prepared[:4])
    assert scores.shape == labels.shape == (len(pts),)
    car = np.hypot(pts[:, 0] - STATIC_XY[0], pts[:, 1] - STATIC_XY[1]) < 3.0
    walker = np.hypot(pts[:, 0] - moving_xy[4][0], pts[:, 1] - moving_xy[4][1]) < 1.5
    # Static ego, identical car points in all 5 frames: equal counts, entropy 1.
    np.testing.assert_allclose(scores[car], 1.0, atol=1e-9)
    # The walker (1.0 m wide) moves 1.5 m per frame across: most of its points have no
    # neighbour within 0.5 m in any earlier frame (score 0); only its trailing face, 0.5 m from
    # the previous frame's leading face, has some. All are far below the 0.7 cut.
    assert np.median(scores[walker]) == 0.0 and scores[walker].max() < 0.5
    assert len(persistent) == labels.max() + 1 == 2
    assert persistent[labels[car][0]] and not persistent[labels[walker][0]]


def test_cluster_percentiles_match_numpy():
    rng = np.random.default_rng(3)
    values = rng.uniform(0, 1, 500)
    labels = rng.integers(-1, 7, 500)
    labels[labels == 4] = -1  # an id without points: NaN
    for q in (0.0, 20.0, 50.0, 73.5, 100.0):
        got = cluster_percentiles(values, labels, q)
        assert got.shape == (7,) and np.isnan(got[4])
        for c in (0, 1, 2, 3, 5, 6):
            assert got[c] == pytest.approx(np.percentile(values[labels == c], q), abs=1e-12)
    assert cluster_percentiles(values, np.full(500, -1), 20.0).shape == (0,)
    # 10 points, 3 of them ephemeral (0.1), 7 persistent (0.9): MODEST's 20th percentile is
    # 0.1 (< 0.7: kept as possibly mobile), the median 0.9 (persistent).
    v = np.array([0.1] * 3 + [0.9] * 7)
    lab = np.zeros(10, np.int64)
    assert cluster_percentiles(v, lab, 20.0)[0] == pytest.approx(0.1)
    assert cluster_percentiles(v, lab, 50.0)[0] == pytest.approx(0.9)


def test_persistence_filter_drops_boxes_on_persistent_points():
    from oyster.labelers.persistence import persistence_filter

    frames, moving_xy = _moving_scene()
    t = 5
    car = [STATIC_XY[0], STATIC_XY[1], 4.6, 2.0, 0.2]
    walker = [moving_xy[t][0], moving_xy[t][1], 1.3, 1.1, 0.0]
    nothing = [30.0, 12.0, 1.0, 1.0, 0.0]  # no points inside: kept
    boxes = [Boxes.from_bev(np.array([car, walker, nothing]))]
    out = persistence_filter(_Log(frames), "toy", np.array([t]), boxes, {})
    np.testing.assert_allclose(out[0].bev, np.array([walker, nothing]), atol=1e-6)
    # A cut above every score keeps everything.
    out = persistence_filter(_Log(frames), "toy", np.array([t]), boxes, {}, threshold=1.5)
    assert len(out[0]) == 3


def test_pp_score_config_errors():
    with pytest.raises(ConfigError, match="window"):
        LABELERS.build("pp_score", window=1)
    with pytest.raises(ConfigError, match="criterion"):
        LABELERS.build("pp_score", criterion="x")
    with pytest.raises(ConfigError, match="keep must be one of"):
        LABELERS.build("pp_score", keep="mobile")
    with pytest.raises(ConfigError, match="persistence_percentile"):
        LABELERS.build("pp_score", persistence_percentile=120)


class _CountingLog(_Log):
    """A _Log that counts the frames read."""

    def __init__(self, frames: list[Frame]) -> None:
        super().__init__(frames)
        self.reads: list[int] = []

    def frame(self, log_id: str, index: int) -> Frame:
        self.reads.append(index)
        return super().frame(log_id, index)


def test_score_cache_round_trip_length_check_and_keys(tmp_path):
    from oyster.labelers.score_cache import ScoreCache

    cache = ScoreCache(tmp_path, context={"source": {"name": "toy"}})
    params = {"window": 5, "radius": 0.5}
    assert cache.load(params, "log", 3, 4) is None
    scores = np.array([0.0, 0.25, 1.0 / 3.0, 1.0])
    cache.save(params, "log", 3, scores)
    got = cache.load(params, "log", 3, 4)
    np.testing.assert_array_equal(got, scores.astype(np.float32))
    assert got.dtype == np.float64
    assert cache.load(params, "log", 3, 5) is None  # other points: not these scores
    assert cache.load({**params, "radius": 0.6}, "log", 3, 4) is None  # other parameters
    other = ScoreCache(tmp_path, context={"source": {"name": "other"}})
    assert other.load(params, "log", 3, 4) is None  # other data
    calls = []
    out = cache.get_or_compute(params, "log", 4, 2, lambda: calls.append(1) or np.ones(2))
    assert calls == [1] and out.tolist() == [1.0, 1.0]
    cache.get_or_compute(params, "log", 4, 2, lambda: calls.append(1) or np.ones(2))
    assert calls == [1]  # the second time from disk
    assert (cache.folder(params) / "key.json").is_file()
    assert not list(tmp_path.rglob(".*.tmp"))  # atomic writes leave no temporary file


def test_score_cache_changes_no_label_and_spares_the_filter_its_window(tmp_path):
    from oyster.labelers.persistence import persistence_filter
    from oyster.labelers.score_cache import ScoreCache

    frames, moving_xy = _moving_scene()
    plain = LABELERS.build("pp_score").label_log(_Log(frames), "toy")
    cache = ScoreCache(tmp_path)
    cached = LABELERS.build("pp_score", score_cache=cache)
    assert cached.label_log(_Log(frames), "toy") == plain  # cold cache
    assert len(list(cache.folder(cached.score_params()).glob("toy/*.npy"))) == len(frames)
    assert cached.label_log(_Log(frames), "toy") == plain  # warm cache
    # The filter with a warm cache reads only the frames it filters, not their windows, and
    # keeps the same boxes as without a cache.
    t = 5
    boxes = [Boxes.from_bev(np.array([[STATIC_XY[0], STATIC_XY[1], 4.6, 2.0, 0.2],
                                      [moving_xy[t][0], moving_xy[t][1], 1.3, 1.1, 0.0]]))]
    log = _CountingLog(frames)
    warm = persistence_filter(log, "toy", np.array([t]), boxes, {}, score_cache=cache)
    assert log.reads == [t]
    cold_log = _CountingLog(frames)
    cold = persistence_filter(cold_log, "toy", np.array([t]), boxes, {})
    assert sorted(cold_log.reads) == [1, 2, 3, 4, 5]
    assert warm[0] == cold[0] and len(warm[0]) == 1
