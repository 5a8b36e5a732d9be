"""Per-frame matching of detections to ground truth under the IoU and ΔDTC criteria (numpy, CPU).

Matching is per frame, but the work is vectorised over a batch of frames: frames are padded to a
common size (``F`` frames, ``D`` detections, ``M`` ground-truth boxes) and every step below runs on
``(F, ...)`` arrays. The geometry (BEV IoU, DTC) is computed once per batch by :func:`match_frames`
and serves every threshold of both criteria; the thresholds only decide which pairs are *eligible*,
and the greedy pass (:func:`greedy_match`) runs once for all of them.

Definitions (``docs/metrics.md``):

* **IoU criterion**, threshold ``t``: a pair is eligible when ``IoU >= t`` (and ``IoU > 0``).
* **ΔDTC criterion**, threshold ``t`` metres: a pair is eligible when ``|DTC(det) - DTC(gt)| <= t``
  and the boxes overlap (``IoU > 0``): the overlap guard keeps a detection from matching a box in
  the adjacent lane whose nearest corner happens to be as far from the ego vehicle.
* **Greedy**: detections in descending score order (ties: the earlier detection first); each takes
  the still-unmatched eligible ground-truth box of highest IoU (ties: the lower index).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from oyster.structures import Region

# Per-detection outcome codes kept in the metric state (int8).
TP: int = 1
FP: int = 0
IGNORED: int = -1  # matched a ground-truth box flagged ``ignore``: neither TP nor FP

# Frames matched at once by :func:`match_frames`; bounds the padded (F, T, D, M) eligibility masks.
CHUNK_FRAMES = 32

Buckets = tuple[tuple[float, float], ...]
#: Range buckets a metric may have: one bit each in the per-record bit mask (int64).
MAX_BUCKETS = 63
FrameInput = tuple[np.ndarray, np.ndarray, np.ndarray, "np.ndarray | None"]


def in_region(region: Region | None, xy: np.ndarray) -> np.ndarray:
    """``xy.shape[:-1]`` bool: which BEV positions ``(..., 2)`` lie in ``region`` (None: all)."""
    xy = np.asarray(xy)
    if region is None:
        return np.ones(xy.shape[:-1], dtype=bool)
    return region.contains(xy.reshape(-1, 2)).reshape(xy.shape[:-1])


def select_detections(
    centers: np.ndarray, scores: np.ndarray, valid: np.ndarray, region: Region | None,
    max_detections: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Which detections enter the evaluation, per frame, in descending score order.

    Detections whose centre lies outside ``region`` are dropped first; of the rest, the
    ``max_detections`` highest scoring are kept (equal scores: the earlier index first).

    Args:
        centers: ``(F, N, 2)`` float BEV centres ``[x, y]`` in metres.
        scores: ``(F, N)`` float confidences.
        valid: ``(F, N)`` bool, False for padding.
        region: evaluation region (membership by centre, bounds inclusive); None: no crop.
        max_detections: the per-frame budget.

    Returns:
        ``(order, kept)``: ``(F, K) int64`` indices into ``N`` and ``(F, K) bool`` (False where a
        frame has fewer than ``K`` detections), ``K = min(N, max_detections)``.
    """
    f, n = scores.shape
    ok = valid & in_region(region, centers.reshape(f, n, 2))
    # A stable sort of the negated scores keeps equal scores in input order; +inf sorts the dropped
    # ones last.
    key = np.where(ok, -scores.astype(np.float64), np.inf)
    order = np.argsort(key, axis=1, kind="stable")[:, :max_detections]
    return order, np.take_along_axis(ok, order, axis=1)


def bucket_membership(x: np.ndarray, buckets: Buckets) -> np.ndarray:
    """``x.shape + (B,) bool``: which range buckets each longitudinal ``x`` (m) lies in.

    Every bucket is tested on its own, so overlapping or nested buckets (``(0, 30), (0, 80)``)
    each hold every box in their range. Bucket ``(lo, hi)`` is ``[lo, hi)``, except that a
    bucket reaching the farthest edge of all (``hi`` the largest upper bound) is closed
    ``[lo, hi]``, so that the far edge of the region (x = 80 m by default) belongs to it.
    """
    x = np.asarray(x, dtype=np.float64)[..., None]
    if not buckets:
        return np.zeros(x.shape[:-1] + (0,), dtype=bool)
    lo, hi = np.asarray(buckets, dtype=np.float64).T  # (B,) each
    far = hi == hi.max()
    return (x >= lo) & ((x < hi) | (far & (x == hi)))


def bucket_dtype(n_buckets: int) -> np.dtype:
    """The smallest signed integer type holding a bit mask of ``n_buckets`` (at most 63) buckets:
    int8 for up to 7 (the state stays one byte per record for the usual 2 buckets), then int32,
    int64 (types every ``torch.distributed`` backend gathers; gloo has no int16)."""
    for dtype in (np.int8, np.int32, np.int64):
        if n_buckets < 8 * np.dtype(dtype).itemsize:
            return np.dtype(dtype)
    raise ValueError(f"at most {MAX_BUCKETS} buckets, got {n_buckets}")


def bucket_mask(member: np.ndarray) -> np.ndarray:
    """``member.shape[:-1]`` bit masks of a ``(..., B) bool`` membership: bit ``b`` set when in
    bucket ``b`` (dtype :func:`bucket_dtype` ``(B)``)."""
    n = member.shape[-1]
    weights = np.left_shift(1, np.arange(n, dtype=np.int64))
    return (member.astype(np.int64) @ weights).astype(bucket_dtype(n))


def in_bucket(mask: Any, b: int) -> Any:
    """Bool array/tensor of ``mask``'s shape: bit ``b`` of the bucket bit masks (numpy or torch)."""
    return ((mask >> b) & 1) == 1


def assign_buckets(x: np.ndarray, buckets: Buckets) -> np.ndarray:
    """``int8``, ``x``'s shape: the first range bucket holding each longitudinal ``x`` (m), -1 if
    none (bounds as :func:`bucket_membership`). For overlapping buckets use the membership:
    the metrics evaluate every bucket on its own."""
    member = bucket_membership(x, buckets)
    if not buckets:
        return np.full(member.shape[:-1], -1, dtype=np.int8)
    return np.where(member.any(axis=-1), member.argmax(axis=-1), -1).astype(np.int8)


def iou_eligible(iou: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """``(..., T, N, M) bool``: pairs eligible under the IoU criterion for each threshold.

    Args:
        iou: ``(..., N, M)`` BEV IoU of detections (rows) and ground truth (columns).
        thresholds: ``T`` IoU thresholds in (0, 1].
    """
    t = np.asarray(thresholds, dtype=np.float64).reshape(-1, 1, 1)
    iou = iou[..., None, :, :]
    return (iou >= t) & (iou > 0)


def dtc_eligible(iou: np.ndarray, delta_dtc: np.ndarray, thresholds: Sequence[float]) -> np.ndarray:
    """``(..., T, N, M) bool``: pairs eligible under the ΔDTC criterion for each threshold.

    Args:
        iou: ``(..., N, M)`` BEV IoU; only overlapping pairs (``IoU > 0``) are eligible.
        delta_dtc: ``(..., N, M)`` ``|DTC(det) - DTC(gt)|`` in metres.
        thresholds: ``T`` ΔDTC thresholds in metres.
    """
    t = np.asarray(thresholds, dtype=np.float64).reshape(-1, 1, 1)
    return (delta_dtc[..., None, :, :] <= t) & (iou[..., None, :, :] > 0)


def greedy_match(
    affinity: np.ndarray, eligible: np.ndarray, preferred: np.ndarray | None = None
) -> np.ndarray:
    """Greedy one-to-one matching for ``K`` eligibility masks at once, batched over frames.

    Rows (detections) of every frame are **already in descending score order**. Detection ``n``,
    in turn, takes the unmatched ground-truth box ``j`` with ``eligible[f, k, n, j]`` of highest
    ``affinity[f, n, j]`` (ties: lowest ``j``), independently for every frame ``f`` and mask ``k``.
    With ``preferred``, a free eligible preferred box is always taken before any other (this is how
    ``ignore`` ground truth only absorbs detections that match nothing else).

    Args:
        affinity: ``(F, N, M)`` float in [0, 1] (BEV IoU); ``(N, M)`` for one frame.
        eligible: ``(F, K, N, M)`` bool; ``(K, N, M)`` for one frame.
        preferred: ``(F, M)`` bool (``(M,)`` for one frame) or None.

    Returns:
        ``(F, K, N) int64`` (``(K, N)`` for one frame): index of the matched ground-truth box, -1
        where unmatched.
    """
    if affinity.ndim == 2:
        pref = None if preferred is None else preferred[None]
        return greedy_match(affinity[None], eligible[None], pref)[0]
    n_frames, k_masks, n_det, n_gt = eligible.shape
    match = np.full((n_frames, k_masks, n_det), -1, dtype=np.int64)
    if n_det == 0 or n_gt == 0:
        return match
    rank = affinity.astype(np.float64)
    if preferred is not None:
        rank = rank + 2.0 * preferred[:, None, :]  # affinity <= 1: +2 ranks preferred boxes first
    rank = rank[:, None]  # (F, 1, N, M), broadcast over the masks
    free = np.ones((n_frames, k_masks, n_gt), dtype=bool)
    # The greedy order is sequential in the detection rank, so loop over ranks (at most the budget),
    # each step vectorised over frames, masks and ground truth; skip ranks with no candidate at all.
    for n in np.flatnonzero(eligible.any(axis=(0, 1, 3))):
        cand = eligible[:, :, n, :] & free  # (F, K, M)
        j = np.where(cand, rank[:, :, n, :], -np.inf).argmax(axis=2)  # (F, K)
        ok = np.take_along_axis(cand, j[..., None], axis=2)[..., 0]
        fi, ki = np.nonzero(ok)
        free[fi, ki, j[fi, ki]] = False
        match[:, :, n] = np.where(ok, j, -1)
    return match


def candidate_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(..., N, M) bool``: pairs of boxes that *may* overlap (every pair with IoU > 0, and more).

    A conservative bounding-circle test (centre distance <= sum of half-diagonals, padded by a
    relative 1e-5 against rounding); the exact IoU of the survivors comes from
    :func:`oyster.geometry.bev_iou_paired`, and every pair left out has IoU exactly 0.

    Args:
        a: ``(..., N, 5)``, b: ``(..., M, 5)`` boxes ``[x, y, l, w, yaw]``.
    """
    a, b = a.astype(np.float64), b.astype(np.float64)
    ra = 0.5 * np.hypot(a[..., 2], a[..., 3])
    rb = 0.5 * np.hypot(b[..., 2], b[..., 3])
    d2 = ((a[..., :, None, :2] - b[..., None, :, :2]) ** 2).sum(axis=-1)
    reach = (ra[..., :, None] + rb[..., None, :]) * (1.0 + 1e-5)
    return d2 <= reach * reach


class FrameRecords(NamedTuple):
    """What frames contribute to the metric state (``R`` = detections kept, over all frames).

    Attributes:
        scores: ``(R,) float32``: frame by frame, each in descending order.
        outcome: criterion name (``"iou"``/``"dtc"``) -> ``(R, T) int8`` of :data:`TP`, :data:`FP`,
            :data:`IGNORED`, one column per threshold.
        bucket: criterion name -> ``(R, T)`` bit masks (:func:`bucket_dtype`) of the range
            buckets the record belongs to (bit ``b``: bucket ``b``; :func:`in_bucket`): the
            matched ground-truth box's buckets for a match, the detection's own otherwise.
            Buckets may overlap: a record counts in every bucket holding it.
        num_gt: ``(1 + B,) int64``: non-ignored ground truth in the region, then per bucket.
    """

    scores: np.ndarray
    outcome: dict[str, np.ndarray]
    bucket: dict[str, np.ndarray]
    num_gt: np.ndarray

    @classmethod
    def concatenate(cls, parts: Sequence[FrameRecords]) -> FrameRecords:
        """The records of several batches, in order (``parts`` must not be empty)."""
        return cls(
            np.concatenate([p.scores for p in parts]),
            {k: np.concatenate([p.outcome[k] for p in parts]) for k in parts[0].outcome},
            {k: np.concatenate([p.bucket[k] for p in parts]) for k in parts[0].bucket},
            np.sum([p.num_gt for p in parts], axis=0),
        )


def _pad(arrays: Sequence[np.ndarray], width: int, dtype: type) -> tuple[np.ndarray, np.ndarray]:
    """Stack ``(n_i, *tail)`` arrays to ``(F, n_max, *tail)`` (zero-padded); also the valid mask."""
    n = max((len(a) for a in arrays), default=0)
    tail = (width,) if width else ()
    out = np.zeros((len(arrays), n, *tail), dtype=dtype)
    valid = np.zeros((len(arrays), n), dtype=bool)
    for f, a in enumerate(arrays):
        out[f, : len(a)] = a
        valid[f, : len(a)] = True
    return out, valid


def match_frames(
    frames: Sequence[FrameInput],
    *,
    thresholds: dict[str, Sequence[float]],
    region: Region | None,
    max_detections: int,
    buckets: Buckets = (),
) -> FrameRecords:
    """Crop, apply the budget, compute the geometry and match, for a batch of frames.

    Per frame, detections and ground truth outside ``region`` (by centre) are dropped, then the
    ``max_detections`` best detections are kept and matched greedily under every criterion and
    threshold. The geometry is computed once per chunk of frames:
    :func:`oyster.geometry.bev_iou_paired` on the :func:`candidate_pairs`, and
    :func:`oyster.geometry.dtc` of every box (ΔDTC is the absolute difference of the two DTCs).

    Args:
        frames: per frame ``(det_bev (N, 5) float32, det_scores (N,) float32, gt_bev (M, 5) float32,
            gt_ignore (M,) bool or None)``; boxes ``[x, y, l, w, yaw]`` in the ego frame (m, rad).
        thresholds: ``{"iou": (...), "dtc": (...)}``; either key may be absent.
        region: evaluation region; boxes belong to it by centre (None: every box).
        max_detections: per-frame budget, applied after the region crop.
        buckets: range buckets on the longitudinal x of the box centre, metres.

    Returns:
        The records of all frames, concatenated in frame order.
    """
    for name in thresholds:
        if name not in ("iou", "dtc"):
            raise ValueError(f"unknown matching criterion {name!r}; expected 'iou' or 'dtc'")
    parts = [
        _match_chunk(frames[i : i + CHUNK_FRAMES], thresholds, region, max_detections, buckets)
        for i in range(0, len(frames), CHUNK_FRAMES)
    ]
    if parts:
        return FrameRecords.concatenate(parts)
    return FrameRecords(
        np.zeros(0, np.float32),
        {k: np.zeros((0, len(ts)), np.int8) for k, ts in thresholds.items()},
        {k: np.zeros((0, len(ts)), bucket_dtype(len(buckets))) for k, ts in thresholds.items()},
        np.zeros(1 + len(buckets), np.int64),
    )


def _match_chunk(
    frames: Sequence[FrameInput],
    thresholds: dict[str, Sequence[float]],
    region: Region | None,
    max_detections: int,
    buckets: Buckets,
) -> FrameRecords:
    from oyster.geometry import bev_iou_paired, dtc

    n_frames = len(frames)
    det_raw, det_valid = _pad([f[0] for f in frames], 5, np.float32)
    score_raw, _ = _pad([f[1] for f in frames], 0, np.float32)
    gt, gt_valid = _pad([f[2] for f in frames], 5, np.float32)
    ignore, _ = _pad([np.zeros(len(f[2]), bool) if f[3] is None else f[3] for f in frames], 0, bool)

    order, kept = select_detections(det_raw[..., :2], score_raw, det_valid, region, max_detections)
    det = np.take_along_axis(det_raw, order[..., None], axis=1)  # (F, D, 5), descending score
    scores = np.take_along_axis(score_raw, order, axis=1)
    n_gt = gt.shape[1]
    gt_in = gt_valid & in_region(region, gt[..., :2].reshape(n_frames, n_gt, 2))
    counted = gt_in & ~ignore

    gt_member = bucket_membership(gt[..., 0], buckets)  # (F, M, B): each bucket on its own
    gt_bucket = bucket_mask(gt_member)  # (F, M) bit masks
    num_gt = np.zeros(1 + len(buckets), dtype=np.int64)
    num_gt[0] = counted.sum()
    num_gt[1:] = (counted[..., None] & gt_member).sum(axis=(0, 1))

    # Geometry: exact IoU only for pairs whose bounding circles meet, in one call for the chunk.
    pairs = candidate_pairs(det, gt) & kept[:, :, None] & gt_in[:, None, :]
    fi, ii, jj = np.nonzero(pairs)
    iou = np.zeros(pairs.shape)
    iou[fi, ii, jj] = np.asarray(bev_iou_paired(det[fi, ii], gt[fi, jj]), dtype=np.float64)
    masks = []
    for name, ts in thresholds.items():
        if name == "iou":
            masks.append(iou_eligible(iou, ts))
        else:
            dtc_det = np.zeros(kept.shape)
            dtc_det[kept] = np.asarray(dtc(det[kept]), dtype=np.float64)
            dtc_gt = np.zeros(gt_in.shape)
            dtc_gt[gt_in] = np.asarray(dtc(gt[gt_in]), dtype=np.float64)
            masks.append(dtc_eligible(iou, np.abs(dtc_det[:, :, None] - dtc_gt[:, None, :]), ts))
    eligible = np.concatenate(masks, axis=1)  # (F, sum of T, D, M); thresholds is never empty
    preferred = counted if (ignore & gt_in).any() else None
    match = greedy_match(iou, eligible, preferred)

    det_bucket = bucket_mask(bucket_membership(det[..., 0], buckets))  # (F, D) bit masks
    outcome, bucket = {}, {}
    start = 0
    for name, ts in thresholds.items():
        m = match[:, start : start + len(ts)].transpose(0, 2, 1)  # (F, D, T)
        start += len(ts)
        hit = m >= 0
        j = np.where(hit, m, 0).reshape(n_frames, -1)  # (F, D * T)
        if n_gt:
            tp = hit & np.take_along_axis(counted, j, axis=1).reshape(m.shape)
            ign = hit & np.take_along_axis(ignore, j, axis=1).reshape(m.shape)
            gt_b = np.take_along_axis(gt_bucket, j, axis=1).reshape(m.shape)
        else:
            tp = ign = np.zeros(m.shape, bool)
            gt_b = np.zeros(m.shape, gt_bucket.dtype)
        out = np.where(tp, np.int8(TP), np.where(ign, np.int8(IGNORED), np.int8(FP)))
        outcome[name] = out[kept]  # (R, T), frame by frame
        bucket[name] = np.where(hit, gt_b, det_bucket[:, :, None]).astype(gt_bucket.dtype)[kept]
    return FrameRecords(scores[kept].astype(np.float32), outcome, bucket, num_gt)
