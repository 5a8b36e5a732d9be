"""Greedy rotated non-maximum suppression on BEV boxes.

Order by descending score (ties: lower index first, a stable sort), keep the top ``pre_max``,
compute their pairwise :func:`oyster.geometry.bev_iou` once (upper triangle only), then walk the
order: a box is kept unless a kept box before it overlaps it with IoU strictly greater than
``iou_threshold``; stop after ``post_max`` kept boxes. The paper's detector uses ``pre_max=1000``,
``iou_threshold=0.1``, ``post_max=100``; its tracker uses ``iou_threshold=0.1`` over all tracklets.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import torch

from oyster.errors import DataError
from oyster.geometry._kind import NUMPY, TORCH, Array, as_arrays, check_boxes, to_numpy
from oyster.geometry.iou import _paired, candidate_pairs_by_aabb

# Up to this many boxes NMS evaluates every pair directly instead of pre-filtering.
SMALL_K = 16


def _nms(
    xp: SimpleNamespace,
    bev: Array,
    scores: Array,
    iou_threshold: float,
    pre_max: int | None,
    post_max: int | None,
) -> Array:
    """Kept indices ``(K,)`` int64 of the backend ``xp`` (numpy, or torch on ``bev``'s device)."""
    # stable sort on -score: equal scores keep index order, so ties go to the lower index
    order = xp.argsort_desc(scores)
    if pre_max is not None:
        order = order[:pre_max]
    k = order.shape[0]
    limit = k if post_max is None else min(post_max, k)
    if k == 0 or limit == 0:
        return order[:0]
    boxes = bev[order]
    # IoU only where it matters: pairs (i, j), i < j in score order, with overlapping bounding boxes
    over_x = xp.zeros_bool((k, k), boxes)
    with xp.no_grad():
        if k <= SMALL_K:
            # A handful of boxes (the tracker's per-frame NMS): the pre-filter's own per-call
            # overhead exceeds what it saves, so take every pair i < j.
            blocks = [xp.triu_pairs(k, boxes)]
        else:
            blocks = candidate_pairs_by_aabb(boxes, boxes, upper=True)
        for ii, jj in blocks:
            if ii.shape[0]:
                over_x[ii, jj] = _paired(xp, boxes[ii], boxes[jj], True) > iou_threshold
    kept = _greedy_pass(over_x if xp.is_numpy else over_x.cpu().numpy(), limit)
    if xp.is_numpy:
        return order[kept]
    return order[torch.as_tensor(kept, device=order.device)]


def _greedy_pass(over: np.ndarray, limit: int | None = None) -> np.ndarray:
    """The greedy walk of NMS: ``(K,)`` int64 positions kept, ascending.

    ``over``: ``(K, K)`` bool in score order, ``over[i, j]`` (``i < j``) when box ``i`` would
    suppress box ``j`` (their IoU is above the threshold). Position ``i`` is kept unless a kept
    position before it suppresses it; the walk stops after ``limit`` kept. It is inherently
    sequential; it loops over kept boxes only, each step one vectorised OR of a boolean row.
    """
    k = len(over)
    limit = k if limit is None else limit
    suppressed = np.zeros(k, dtype=bool)
    kept: list[int] = []
    for i in range(k):
        if suppressed[i]:
            continue
        kept.append(i)
        if len(kept) == limit:
            break
        suppressed |= over[i]
    return np.asarray(kept, dtype=np.int64)


def nms_over_pairs(scores: np.ndarray, pairs: np.ndarray, iou: np.ndarray,
                   iou_threshold: float) -> np.ndarray:
    """Greedy NMS for a caller that knows the IoU of every pair that can exceed the threshold.

    The result is that of :func:`rotated_nms` (same order, ties, strict threshold) on boxes whose
    pairs not listed in ``pairs`` all have IoU ``<= iou_threshold``; boxes in no pair are kept.
    This lets a caller with a cheap exact pre-filter (the tracker's) compute the IoU of its few
    candidate pairs with :func:`oyster.geometry.bev_iou_paired` and skip the all-pairs work.

    Args:
        scores: ``(N,)`` scores (higher first), numpy.
        pairs: ``(P, 2)`` int indices into ``scores``, each unordered pair at most once.
        iou: ``(P,)`` IoU of each pair.
        iou_threshold: a box is suppressed by a kept, higher-ranked box if their IoU is ``>``.

    Returns:
        ``(N,)`` bool: which boxes are kept.
    """
    keep = np.ones(len(scores), bool)
    # only the pairs above the threshold can suppress: the others change nothing, and with none
    # every box is kept
    hit = (np.asarray(iou) > iou_threshold).nonzero()[0]
    if len(hit) == 0:
        return keep
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2).take(hit, axis=0)
    cand, local = np.unique(pairs, return_inverse=True)
    local = local.reshape(-1, 2)
    order = np.argsort(-np.asarray(scores)[cand], kind="stable")  # ties: lower index first
    rank = np.empty(len(cand), np.int64)
    rank[order] = np.arange(len(cand))
    ri, rj = rank[local[:, 0]], rank[local[:, 1]]
    over = np.zeros((len(cand), len(cand)), bool)
    over[np.minimum(ri, rj), np.maximum(ri, rj)] = True
    kept = np.zeros(len(cand), bool)
    kept[_greedy_pass(over)] = True
    keep[cand[order]] = kept
    return keep


def rotated_nms_t(
    bev: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    pre_max: int | None = None,
    post_max: int | None = None,
) -> torch.Tensor:
    """Tensor version of :func:`rotated_nms`: kept indices, ``(K,)`` int64 on ``bev``'s device.

    CPU tensors are computed on in numpy (NMS needs no gradient), CUDA tensors in torch.
    """
    if bev.device.type != "cpu":
        return _nms(TORCH, bev, scores, iou_threshold, pre_max, post_max)
    b, s = to_numpy(bev, scores)
    return torch.from_numpy(_nms(NUMPY, b, s, iou_threshold, pre_max, post_max))


def rotated_nms(
    bev: Array,
    scores: Array,
    iou_threshold: float,
    pre_max: int | None = None,
    post_max: int | None = None,
) -> Array:
    """Greedy NMS with exact rotated BEV IoU.

    Args:
        bev: ``(N, 5)`` boxes [x, y, l, w, yaw].
        scores: ``(N,)`` confidence scores (higher first).
        iou_threshold: a box is suppressed by a kept, higher-ranked box if their IoU is ``>`` this.
        pre_max: consider only the ``pre_max`` highest-scored boxes (all if None).
        post_max: return at most this many boxes (all survivors if None).

    Returns:
        ``(K,)`` int64 indices into ``bev``, in descending score order (ties: lower index first),
        same kind as ``bev`` (numpy or a tensor on its device).
    """
    kind, xp, (b, s) = as_arrays(bev, scores, names=("bev", "scores"), grad=False)
    b = check_boxes(b, "bev")
    s = s.reshape(-1) if s.ndim == 0 or 0 in tuple(s.shape) else s
    if s.ndim != 1 or s.shape[0] != b.shape[0]:
        raise DataError(
            f"geometry.rotated_nms: scores must have shape ({b.shape[0]},) to match bev, "
            f"got {tuple(s.shape)}"
        )
    for name, value in (("pre_max", pre_max), ("post_max", post_max)):
        if value is not None and (int(value) != value or value < 0):
            raise DataError(
                f"geometry.rotated_nms: {name} must be a non-negative int, got {value!r}"
            )
    pre = None if pre_max is None else int(pre_max)
    post = None if post_max is None else int(post_max)
    return kind.out(_nms(xp, b, s, float(iou_threshold), pre, post))
