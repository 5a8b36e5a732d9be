"""The ``pp_score`` labeler: persistence-point clustering (You et al. 2022, MODEST, one traversal).

Per frame, with a window of 5 frames (the current one and the 4 before it):

1. crop every frame to the region of interest and remove its ground (the ``dbscan`` labeler's
   ground fit, :func:`oyster.labelers.ground.fit_ground`), then move the window's non-ground points
   into the current ego frame with the poses;
2. for each current non-ground point count the points within ``radius`` (0.5 m) in each frame of
   the window, itself included in the current frame (capped at ``max_count`` = 32);
3. PP score = entropy of the counts over the window's frames divided by ``log(window)``: close to
   1 when a point's neighbourhood is equally filled in every frame (persistent background), low
   when the neighbours appear in few frames (ephemeral: moving objects);
4. a k-NN graph over the current non-ground points (the ``k`` = 70 nearest within
   ``neighbour_radius``), each edge weighted by the L1 difference of the two scores;
5. DBSCAN on that graph (``eps`` 0.1, ``min_samples`` 10;
   :func:`oyster.labelers.cluster.graph_dbscan`);
6. which clusters are kept (``keep``):

   * ``"all"`` (default): every cluster. The OYSTER paper's PP-score baseline uses the scores "as
     a feature for clustering" and lists no persistence filter for it (its appendix names only the
     graph, DBSCAN and the area/size filters shared by all baselines); MODEST's filter is applied
     to the pseudo-labels of the self-training rounds (``oyster.labelers.persistence``);
   * ``"ephemeral"``: MODEST's seed filter (its ``generate_mask.yaml``): a cluster is persistent,
     and dropped, when the ``persistence_percentile``-th (20) percentile of its points' scores
     exceeds ``max_cluster_score`` (0.7), i.e. when at least 80 % of its points are persistent;

   the kept clusters get L-shape boxes and the area/size filters, as in ``dbscan``. Score 1.0.

It needs neighbouring frames: ``labeler(frame, context_frames)`` takes them explicitly (any
order; the 4 most recent earlier frames are used), and ``labeler.label_log(source, log_id)`` labels
a whole log, reading each frame once. When a log has fewer than 4 earlier frames (its start), the
window is completed with the nearest later frames, so every frame of a log of 5+ frames is scored
on 5 frames.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from oyster.errors import ConfigError, DataError
from oyster.geometry.transforms import invert_rigid
from oyster.grouped import percentile_per_group
from oyster.labelers.boxes import boxes_from_clusters, empty_boxes
from oyster.labelers.boxfit import CRITERIA
from oyster.labelers.cluster import graph_dbscan
from oyster.labelers.ground import GroundFit, fit_ground
from oyster.labelers.score_cache import ScoreCache
from oyster.registry import LABELERS
from oyster.structures import FULL_RANGE, Boxes, Frame, Region

#: Values of the ``keep`` argument: which clusters become boxes.
KEEP = ("all", "ephemeral")


def pp_scores(counts: np.ndarray) -> np.ndarray:
    """Persistence-point scores ``(N,) float64`` in [0, 1] from ``(N, T)`` neighbour counts.

    ``H(p) / log(T)`` with ``p = counts / counts.sum(1)``; rows of all zeros score 0.
    """
    counts = np.asarray(counts, dtype=np.float64)
    n, t = counts.shape
    if t < 2:
        return np.zeros(n)
    total = counts.sum(axis=1, keepdims=True)
    p = counts / np.maximum(total, 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.where(p > 0, p * np.log(p), 0.0).sum(axis=1)
    return np.where(total[:, 0] > 0, h / math.log(t), 0.0)


def cluster_percentiles(values: np.ndarray, labels: np.ndarray, q: float) -> np.ndarray:
    """The ``q``-th percentile (0-100, numpy's linear interpolation) of ``values`` per cluster.

    Args:
        values: ``(N,)`` per-point values (PP scores).
        labels: ``(N,) int`` cluster ids ``0..K-1``, -1 = noise (ignored).
        q: percentile in [0, 100].

    Returns:
        ``(K,) float64`` with ``K = labels.max() + 1``; NaN for an id without points.
    """
    return percentile_per_group(values, labels, q)


@LABELERS.register("pp_score")
class PPScoreLabeler:
    """Persistence-point (PP) score clustering, the MODEST one-traversal baseline.

    Args:
        region: region of interest ``(x_min, x_max, y_min, y_max)``, metres.
        window: frames per PP score (the current one included).
        radius: neighbour radius of the counts, metres.
        k: neighbours per point in the score graph.
        neighbour_radius: graph neighbours farther than this are not linked, metres.
        eps: DBSCAN radius on the score graph (L1 score difference).
        min_samples: DBSCAN core threshold on the graph, self included.
        keep: which clusters become boxes: ``"all"`` (the OYSTER paper's PP-score baseline,
            default) or ``"ephemeral"`` (MODEST's seed filter: persistent clusters dropped).
        max_cluster_score: the persistence cut in [0, 1]: a cluster (with ``keep="ephemeral"``;
            a box, in :func:`oyster.labelers.persistence.persistence_filter`) is persistent when
            the ``persistence_percentile``-th percentile of its points' PP scores exceeds it
            (MODEST: 0.7).
        persistence_percentile: that percentile, in [0, 100] (MODEST: 20; 50 is the median).
        max_count: neighbour counts are capped here (a k-NN query instead of a full count;
            a point with that many neighbours in every frame is persistent either way).
        ground_percentile: the ground fit's height percentile (50; 30 for AV2), as ``dbscan``.
        ground: other keyword arguments of :func:`oyster.labelers.ground.fit_ground` (paper
            defaults).
        criterion, heading_step_deg, min_area, max_size: box fitting and filters, as ``dbscan``.
        score_cache: a :class:`oyster.labelers.score_cache.ScoreCache` (or its folder) where each
            frame's PP scores are kept, keyed by :meth:`score_params`; None = none. Used where
            the window is the log's own (:meth:`label_log` and the persistence filter; not
            ``__call__``, whose caller picks the context frames). ``oyster selftrain`` gives its
            runs one.
    """

    def __init__(
        self,
        region: Region | Sequence[float] = FULL_RANGE,
        window: int = 5,
        radius: float = 0.5,
        k: int = 70,
        neighbour_radius: float = 1.0,
        eps: float = 0.1,
        min_samples: int = 10,
        keep: str = "all",
        max_cluster_score: float = 0.7,
        persistence_percentile: float = 20.0,
        max_count: int = 32,
        ground_percentile: float = 50.0,
        ground: dict[str, Any] | None = None,
        criterion: str = "closeness",
        heading_step_deg: float = 1.0,
        min_area: float = 0.4,
        max_size: float = 15.0,
        score_cache: ScoreCache | str | os.PathLike[str] | None = None,
    ) -> None:
        if window < 2:
            raise ConfigError(f"pp_score labeler: window must be >= 2 frames, got {window}")
        if criterion not in CRITERIA:
            raise ConfigError(f"pp_score labeler: criterion must be one of {CRITERIA}, "
                              f"got {criterion!r}")
        if keep not in KEEP:
            raise ConfigError(f"pp_score labeler: keep must be one of {KEEP}, got {keep!r}")
        if not 0.0 <= persistence_percentile <= 100.0:
            raise ConfigError(f"pp_score labeler: persistence_percentile must be in [0, 100], "
                              f"got {persistence_percentile}")
        self.region = Region.coerce(region)
        self.window, self.radius = int(window), float(radius)
        self.k, self.neighbour_radius = int(k), float(neighbour_radius)
        self.eps, self.min_samples = float(eps), int(min_samples)
        self.keep = keep
        self.max_cluster_score = float(max_cluster_score)
        self.persistence_percentile = float(persistence_percentile)
        self.max_count = int(max_count)
        self.ground_kwargs = {"percentile": float(ground_percentile), **dict(ground or {})}
        self.criterion = criterion
        self.heading_step = math.radians(heading_step_deg)
        self.min_area, self.max_size = float(min_area), float(max_size)
        self.score_cache = (ScoreCache(score_cache) if isinstance(score_cache, (str, os.PathLike))
                            else score_cache)

    def score_params(self) -> dict[str, Any]:
        """What a frame's PP scores depend on besides the data (the score cache's key)."""
        return {"window": self.window, "radius": self.radius, "max_count": self.max_count,
                "region": list(self.region.as_tuple()), "ground": self.ground_kwargs}

    def __repr__(self) -> str:
        return (f"PPScoreLabeler(window={self.window}, radius={self.radius}, k={self.k}, "
                f"keep={self.keep!r})")

    # -- per-frame preprocessing ---------------------------------------------------------------
    def non_ground(self, frame: Frame) -> tuple[np.ndarray, GroundFit]:
        """``((M, 3) float64 non-ground ROI points, ego frame), GroundFit`` of one frame: the
        per-frame preprocessing of every window frame."""
        pts = frame.points.astype(np.float64)
        pts = pts[self.region.contains(pts)]
        try:
            fit = fit_ground(pts, **self.ground_kwargs)
        except TypeError as exc:
            raise ConfigError(f"pp_score labeler: bad ground option: {exc}") from exc
        return pts[fit.non_ground], fit

    # -- public API ----------------------------------------------------------------------------
    def __call__(self, frame: Frame, context_frames: Sequence[Frame] = ()) -> Boxes:
        """Boxes of ``frame``, its PP scores computed with ``context_frames`` (other frames of
        the same log; the ``window - 1`` nearest earlier ones are used, later ones only when too
        few earlier frames are given). Without context frames there is no evidence of motion and
        the result is empty."""
        others = [f for f in context_frames if f.index != frame.index]
        for f in others:
            if f.log_id != frame.log_id:
                raise DataError(
                    f"pp_score: context frame {f.where} is not from {frame.where}'s log"
                )
        chosen = self.window_indices(frame.index, sorted({f.index for f in others} |
                                                          {frame.index}))
        by_index = {f.index: f for f in others}
        prepared = {i: self.non_ground(by_index[i]) + (by_index[i].pose,)
                    for i in chosen if i != frame.index}
        cur = self.non_ground(frame) + (frame.pose,)
        # No score cache here: the caller chooses the context frames, so the window may not be
        # the log's.
        return self._label(frame, cur, [prepared[i] for i in chosen if i != frame.index])

    def frame_scores(
        self, log_id: str, index: int, points: np.ndarray, pose: np.ndarray,
        context: Callable[[], Sequence[tuple[np.ndarray, Any, np.ndarray]]],
    ) -> np.ndarray:
        """PP scores ``(M,) float64`` of frame ``index`` of ``log_id`` (its non-ground
        ``points``, ``pose``), from the score cache when it has them; else computed with
        ``context()`` (the window's other frames, as in :meth:`scores`; called only then) and
        cached. Zeros without context frames."""
        def compute() -> np.ndarray:
            ctx = context()
            return self.scores(points, pose, ctx) if ctx else np.zeros(len(points))

        if self.score_cache is None:
            return compute()
        return self.score_cache.get_or_compute(self.score_params(), log_id, index, len(points),
                                               compute)

    def label_log(self, source: Any, log_id: str, progress: bool = False) -> list[Boxes]:
        """Boxes of every frame of ``log_id`` in ``source`` (a :class:`oyster.data.sources.Source`),
        each frame read and ground-fitted once (a sliding cache of the window)."""
        n = source.num_frames(log_id)
        all_idx = list(range(n))
        cache: OrderedDict[int, tuple[np.ndarray, GroundFit, np.ndarray, Frame]] = OrderedDict()

        def get(i: int) -> tuple[np.ndarray, GroundFit, np.ndarray, Frame]:
            if i not in cache:
                f = source.frame(log_id, i)
                cache[i] = (*self.non_ground(f), f.pose, f)
                while len(cache) > self.window + 1:
                    cache.popitem(last=False)
            cache.move_to_end(i)
            return cache[i]

        out = []
        for i in tqdm(all_idx, desc=f"pp_score {log_id}", disable=not progress, leave=False):
            chosen = self.window_indices(i, all_idx)
            ctx = [get(j)[:3] for j in chosen if j != i]
            pts, fit, pose, frame = get(i)
            out.append(self._label(frame, (pts, fit, pose), ctx, key=(log_id, i)))
        return out

    # Older private names (kept for callers written against them).
    _non_ground = non_ground

    # -- internals -----------------------------------------------------------------------------
    def window_indices(self, index: int, available: Sequence[int]) -> list[int]:
        """Sorted frame indices of ``index``'s window among ``available``: ``index``, the
        ``window - 1`` nearest earlier ones, then the nearest later ones to fill the window."""
        earlier = [i for i in available if i < index][::-1][: self.window - 1]
        later = [i for i in available if i > index][: self.window - 1 - len(earlier)]
        return sorted([index, *earlier, *later])

    _window_indices = window_indices

    def scores(
        self, points: np.ndarray, pose: np.ndarray,
        context: Sequence[tuple[np.ndarray, Any, np.ndarray]],
    ) -> np.ndarray:
        """PP scores ``(M,)`` of the current non-ground ``points`` (ego frame) given the context
        frames' ``(non-ground points, ground fit, world_from_ego pose)``."""
        counts = np.empty((len(points), len(context) + 1))
        counts[:, 0] = self._count(points, points)
        ego_from_world = invert_rigid(pose)
        for t, (pts, _, other_pose) in enumerate(context, start=1):
            rel = ego_from_world @ other_pose
            counts[:, t] = self._count(pts @ rel[:3, :3].T + rel[:3, 3], points)
        # float32-rounded: what the score cache stores, so cached and fresh scores are equal.
        return pp_scores(counts).astype(np.float32).astype(np.float64)

    def _count(self, cloud: np.ndarray, queries: np.ndarray) -> np.ndarray:
        """Points of ``cloud`` within ``radius`` of each query, capped at ``max_count``.

        A k-NN query with ``k = max_count`` and an upper bound costs the same on dense walls as on
        sparse ground, where an exact count would enumerate hundreds of neighbours per point.
        """
        if len(cloud) == 0:
            return np.zeros(len(queries))
        k = min(self.max_count, len(cloud))
        dist, _ = cKDTree(cloud, balanced_tree=False, compact_nodes=False).query(
            queries, k=k, distance_upper_bound=self.radius * (1 + 1e-9)
        )
        return (dist.reshape(len(queries), -1) <= self.radius).sum(axis=1)

    def cluster_window(
        self, current: tuple[np.ndarray, Any, np.ndarray],
        context: Sequence[tuple[np.ndarray, Any, np.ndarray]],
        key: tuple[str, int] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The score-graph clusters of the current frame, before any persistence or box filter.

        Args:
            current: the current frame's ``(non-ground points (M, 3), ground fit, pose)``.
            context: the window's other frames, the same triples (:meth:`non_ground` + pose).
            key: the current frame's ``(log_id, index)``, for the score cache; None = no cache.

        Returns:
            ``(scores (M,) float64, labels (M,) int64, persistent (K,) bool)``: the PP scores,
            the cluster ids (-1 = noise) and, per cluster, whether it is persistent (see
            ``max_cluster_score``). Empty labels (all -1) without context or points.
        """
        pts = current[0]
        m = len(pts)
        if m < self.min_samples or not context:
            return np.zeros(m), np.full(m, -1, np.int64), np.zeros(0, bool)
        if key is None:
            score = self.scores(pts, current[2], context)
        else:
            score = self.frame_scores(key[0], key[1], pts, current[2], lambda: context)
        # k-NN graph (k nearest within neighbour_radius, self excluded), L1 score weights.
        k = min(self.k + 1, m)
        tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
        dist, idx = tree.query(pts, k=k, distance_upper_bound=self.neighbour_radius)
        rows = np.repeat(np.arange(m), k)
        cols = idx.reshape(-1)
        ok = np.isfinite(dist.reshape(-1)) & (cols != rows)
        rows, cols = rows[ok], cols[ok]
        labels = graph_dbscan(m, rows, cols, np.abs(score[rows] - score[cols]),
                              self.eps, self.min_samples)
        persistent = (cluster_percentiles(score, labels, self.persistence_percentile)
                      > self.max_cluster_score)
        return score, labels, persistent

    def _label(self, frame: Frame, current: tuple[np.ndarray, GroundFit, np.ndarray],
               context: Sequence[tuple[np.ndarray, Any, np.ndarray]],
               key: tuple[str, int] | None = None) -> Boxes:
        pts, fit, _ = current
        _, labels, persistent = self.cluster_window(current, context, key)
        if not len(persistent):
            return empty_boxes()
        if self.keep == "ephemeral":
            labels = np.where((labels >= 0) & ~persistent[np.maximum(labels, 0)], labels, -1)
        return self.cluster_boxes(pts, labels, fit, context=frame.where)

    def cluster_boxes(self, pts: np.ndarray, labels: np.ndarray, ground: GroundFit,
                      context: str = "") -> Boxes:
        """One L-shape fit per cluster of ``labels`` (``(M,)`` int, -1 noise, over the
        non-ground ``pts``, ``(M, 3+)`` float, ego frame, metres) that passes the size filters
        (``min_area``, ``max_size``), with this labeler's criterion; no persistence filter."""
        return boxes_from_clusters(
            pts, labels, ground_height=ground.height, criterion=self.criterion,
            heading_step=self.heading_step, min_area=self.min_area, max_size=self.max_size,
            context=context,
        )


__all__ = ["KEEP", "PPScoreLabeler", "cluster_percentiles", "pp_scores"]
