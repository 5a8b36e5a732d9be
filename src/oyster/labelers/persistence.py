"""MODEST's persistence filter: drop pseudo-labels whose points are persistent background.

MODEST (You et al. 2022) filters its self-training rounds' pseudo-labels by the persistence-point
score of :mod:`oyster.labelers.pp_score`: a box whose points are persistent (the 20th percentile
of their PP scores above 0.7, MODEST's ``det_filtering.pp_score_percentile=20`` and
``pp_score_threshold=0.7``) covers something that is there in every frame of the window (a wall,
a parked car), not a mobile object. ``oyster selftrain``'s MODEST baseline
(``persistence_filter: true``) applies it to the boxes of rounds >= 1.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

import numpy as np
from tqdm import tqdm

from oyster.geometry import points_in_boxes
from oyster.labelers.pp_score import PPScoreLabeler
from oyster.labelers.score_cache import ScoreCache
from oyster.structures import Boxes


def persistence_filter(source: Any, log_id: str, frames: np.ndarray, boxes: list[Boxes],
                       labeler_params: Mapping[str, Any],
                       threshold: float | None = None,
                       score_cache: ScoreCache | None = None) -> list[Boxes]:
    """MODEST's filter: drop boxes whose points are persistent.

    A box is persistent when the ``persistence_percentile``-th percentile (20) of the PP scores of
    the non-ground points inside it (BEV) exceeds ``threshold``. The PP scores, the percentile
    and the default threshold are the ``pp_score`` labeler's (same window, radius and ground
    removal, from ``labeler_params``; threshold: its ``max_cluster_score``, 0.7), the same rule as
    its ``keep="ephemeral"`` seed filter. Boxes without points are kept.

    Args:
        source: the log's source (frames are read again for their points).
        frames: ``(T,)`` frame indices of ``boxes`` (one ``Boxes`` per frame, ego frame).
        boxes: the pseudo-labels, one ``Boxes`` per entry of ``frames``.
        labeler_params: ``pp_score`` constructor arguments (others are ignored).
        threshold: persistence cut in [0, 1]; None = the labeler's ``max_cluster_score``.
        score_cache: where the PP scores are kept (:mod:`oyster.labelers.score_cache`): a frame
            scored before (by the seed labeler or an earlier round) is not scored again, and its
            window's frames are not read. None = the one in ``labeler_params``, if any.

    Returns:
        one ``Boxes`` per frame, the kept subset of ``boxes`` in their order.
    """
    accepted = inspect.signature(PPScoreLabeler).parameters
    pp = PPScoreLabeler(**{k: v for k, v in labeler_params.items() if k in accepted})
    if score_cache is not None:
        pp.score_cache = score_cache
    cut = pp.max_cluster_score if threshold is None else float(threshold)
    n = source.num_frames(log_id)
    cache: dict[int, tuple[np.ndarray, Any, np.ndarray]] = {}

    def prepared(i: int) -> tuple[np.ndarray, Any, np.ndarray]:
        if i not in cache:
            f = source.frame(log_id, i)
            cache[i] = (*pp.non_ground(f), f.pose)
            for old in [j for j in cache if j < i - pp.window]:
                del cache[old]
        return cache[i]

    out = []
    for i, b in tqdm(list(zip(frames.tolist(), boxes, strict=True)),
                     desc=f"persistence filter {log_id}", unit="frame", leave=False):
        if not len(b):
            out.append(b)
            continue
        window = pp.window_indices(int(i), list(range(n)))
        pts, _, pose = prepared(int(i))
        scores = pp.frame_scores(log_id, int(i), pts, pose,
                                 lambda w=window, i=i: [prepared(j) for j in w if j != i])
        inside = points_in_boxes(pts[:, :2], b.bev)  # (M, B) bool (oyster.geometry)
        counts = inside.sum(axis=0)
        # Percentile of each box's point scores: NaN outside the box, nanpercentile per column.
        vals = np.where(inside, scores[:, None], np.nan)
        stat = np.zeros(len(b))
        has = counts > 0
        if has.any():
            stat[has] = np.nanpercentile(vals[:, has], pp.persistence_percentile, axis=0)
        out.append(b[stat <= cut])
    return out


__all__ = ["persistence_filter"]
