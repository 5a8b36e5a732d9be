"""Pseudo-label refinement from tracklets: short-tracklet filtering, long-tracklet size refinement.

Both refiners map one log's boxes, ``list[Boxes]`` (one per frame, ego frame, with the ``track_id``
and ``consistency`` columns of :func:`oyster.tracking.temporal_consistency`), to a new
``list[Boxes]`` with the same boxes in the same order:

* ``short_track_filter`` (q = 6): boxes with m̃ < q get ``ignore = True`` (neither positive nor
  negative in the next training round). Nothing is deleted; boxes already ignored stay ignored.
* ``long_track_refine`` (percentile r = 100): for every tracklet, the new length and width are the
  r-th percentiles of the lengths and of the widths of all its boxes in the log; every box of the
  tracklet with m̃ ≥ ``min_consistency`` (q = 6, the long ones) is resized to them while keeping the
  corner nearest to the ego origin (of that box's own frame) and the heading fixed.

:func:`refine_log` runs tracking and both steps (:func:`apply_refinement` only the steps), each of
which can be switched off.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from oyster.errors import ConfigError, DataError
from oyster.registry import REFINERS
from oyster.structures import Boxes


def _require(boxes_per_frame: Sequence[Boxes], columns: Sequence[str], who: str) -> None:
    for t, b in enumerate(boxes_per_frame):
        if not isinstance(b, Boxes):
            raise DataError(f"{who}: frame {t} is {type(b).__name__}, expected Boxes")
        missing = [c for c in columns if c not in b and len(b)]
        if missing:
            raise DataError(
                f"{who}: frame {t} boxes lack column(s) {missing}; run "
                "oyster.tracking.temporal_consistency first"
            )


def nearest_corner(bev: np.ndarray) -> np.ndarray:
    """``(N,) int64`` index (``oyster.geometry.box_corners`` order) of each box's corner nearest
    to the origin.

    Args:
        bev: ``(N, 5)`` boxes ``x, y, l, w, yaw`` in the ego frame (metres, radians).
    """
    from oyster.geometry import box_corners

    corners = np.asarray(box_corners(np.asarray(bev, dtype=np.float64)))
    return np.argmin(np.einsum("nki,nki->nk", corners, corners), axis=1).reshape(-1)


def corner_aligned_resize(bev: np.ndarray, length: np.ndarray, width: np.ndarray,
                          corner: np.ndarray | None = None) -> np.ndarray:
    """Resize boxes to ``(length, width)`` keeping one corner and the heading fixed.

    Args:
        bev: ``(N, 5)`` boxes ``x, y, l, w, yaw`` (metres, radians).
        length, width: ``(N,)`` new sizes, metres (> 0).
        corner: ``(N,)`` corner to keep (``box_corners`` order); default the one nearest the origin.

    Returns:
        ``(N, 5) float64`` resized boxes: same heading, the kept corner at the same place.
    """
    from oyster.geometry.boxes import CORNER_SIGNS

    bev = np.asarray(bev, dtype=np.float64).reshape(-1, 5)
    corner = nearest_corner(bev) if corner is None else np.asarray(corner, np.int64)
    signs = np.asarray(CORNER_SIGNS)[corner]  # (N, 2) along heading, across it
    c, s = np.cos(bev[:, 4]), np.sin(bev[:, 4])
    # anchor = centre + R(yaw)·(σ_l l/2, σ_w w/2) must stay put with the new size (L, W):
    # new centre = anchor − R(yaw)·(σ_l L/2, σ_w W/2) = centre + R(yaw)·(σ_l (l−L)/2, σ_w (w−W)/2)
    du = signs[:, 0] * 0.5 * (bev[:, 2] - np.asarray(length, np.float64))
    dv = signs[:, 1] * 0.5 * (bev[:, 3] - np.asarray(width, np.float64))
    out = bev.copy()
    out[:, 0] += c * du - s * dv
    out[:, 1] += s * du + c * dv
    out[:, 2] = length
    out[:, 3] = width
    return out


def grouped_percentile(values: np.ndarray, groups: np.ndarray, percentile: float) -> np.ndarray:
    """Per element, the ``percentile`` of ``values`` over the elements of its group.

    Linear interpolation between order statistics, as ``numpy.percentile``'s default.

    Args:
        values: ``(N,)`` float.
        groups: ``(N,)`` int group label.
        percentile: in [0, 100].

    Returns:
        ``(N,) float64``.
    """
    values = np.asarray(values, np.float64)
    groups = np.asarray(groups)
    if len(values) == 0:
        return np.zeros(0)
    order = np.lexsort((values, groups))
    v, g = values[order], groups[order]
    uniq, start, count = np.unique(g, return_index=True, return_counts=True)
    pos = start + (count - 1) * (percentile / 100.0)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, start + count - 1)
    per_group = v[lo] + (v[hi] - v[lo]) * (pos - lo)
    return per_group[np.searchsorted(uniq, groups)]


@REFINERS.register("short_track_filter")
class ShortTrackFilter:
    """Mark boxes with temporal consistency m̃ < ``q`` as ``ignore`` (they are kept, not deleted).

    Args:
        q: consistency threshold (paper: 6).
    """

    def __init__(self, q: float = 6) -> None:
        if q < 0:
            raise ConfigError(f"short_track_filter q must be >= 0, got {q}")
        self.q = float(q)

    def __repr__(self) -> str:
        return f"ShortTrackFilter(q={self.q:g})"

    def __call__(self, boxes_per_frame: Sequence[Boxes]) -> list[Boxes]:
        _require(boxes_per_frame, ("consistency",), "short_track_filter")
        out = []
        for b in boxes_per_frame:
            if not len(b):
                out.append(b.with_columns(ignore=np.zeros(0, bool)))
                continue
            old = b.get("ignore", np.zeros(len(b), bool))
            out.append(b.with_columns(ignore=old | (b["consistency"] < self.q)))
        return out


@REFINERS.register("long_track_refine")
class LongTrackRefine:
    """Give the long tracklets one size (a percentile of theirs), anchored at the nearest corner.

    Args:
        percentile: r, the percentile of a tracklet's lengths and widths used as its size (paper:
            100 on PandaSet, 95 on Argoverse 2).
        min_consistency: only boxes with m̃ >= this are resized (the long tracklets; paper q = 6).
            The percentile itself is taken over all boxes of the tracklet.
    """

    def __init__(self, percentile: float = 100, min_consistency: float = 6) -> None:
        if not 0 <= percentile <= 100:
            raise ConfigError(f"long_track_refine percentile must be in [0, 100], got {percentile}")
        self.percentile = float(percentile)
        self.min_consistency = float(min_consistency)

    def __repr__(self) -> str:
        return (f"LongTrackRefine(percentile={self.percentile:g}, "
                f"min_consistency={self.min_consistency:g})")

    def __call__(self, boxes_per_frame: Sequence[Boxes]) -> list[Boxes]:
        _require(boxes_per_frame, ("track_id", "consistency"), "long_track_refine")
        boxes_per_frame = list(boxes_per_frame)
        counts = np.array([len(b) for b in boxes_per_frame], np.int64)
        if counts.sum() == 0:
            return boxes_per_frame
        nonempty = [b for b in boxes_per_frame if len(b)]
        tid = np.concatenate([b["track_id"] for b in nonempty])
        m = np.concatenate([b["consistency"] for b in nonempty])
        bev = np.concatenate([b.bev for b in nonempty]).astype(np.float64)
        tracked = tid >= 0
        new_l = bev[:, 2].copy()
        new_w = bev[:, 3].copy()
        new_l[tracked] = grouped_percentile(bev[tracked, 2], tid[tracked], self.percentile)
        new_w[tracked] = grouped_percentile(bev[tracked, 3], tid[tracked], self.percentile)
        change = tracked & (m >= self.min_consistency)
        out_bev = bev.copy()
        out_bev[change] = corner_aligned_resize(bev[change], new_l[change], new_w[change])
        out, start = [], 0
        for b, n in zip(boxes_per_frame, counts.tolist(), strict=True):
            out.append(b.with_bev(out_bev[start:start + n]) if n else b)
            start += n
        return out


def apply_refinement(
    tracked: Sequence[Boxes],
    short_filter: bool = True,
    long_refine: bool = True,
    q: float = 6,
    percentile: float = 100,
) -> list[Boxes]:
    """The two refinement steps on boxes that already carry ``track_id`` and ``consistency``.

    Args:
        tracked: ``T`` ``Boxes`` of one log (e.g. from ``oyster.tracking.temporal_consistency``).
        short_filter: mark boxes with m̃ < ``q`` as ignored.
        long_refine: resize boxes with m̃ >= ``q`` to their tracklet's ``percentile`` size.
        q: the consistency threshold of both steps.
        percentile: r of the long-tracklet refinement.
    """
    out = list(tracked)
    if short_filter:
        out = ShortTrackFilter(q=q)(out)
    if long_refine:
        out = LongTrackRefine(percentile=percentile, min_consistency=q)(out)
    return out


def refine_log(
    boxes_per_frame: Sequence[Boxes],
    poses: np.ndarray,
    tracker: str = "greedy",
    tracker_params: dict[str, Any] | None = None,
    short_filter: bool = True,
    long_refine: bool = True,
    q: float = 6,
    percentile: float = 100,
    log_id: str = "",
) -> list[Boxes]:
    """Track one log in both directions, then filter short and refine long tracklets.

    Args:
        boxes_per_frame: ``T`` ``Boxes`` (ego frame per frame).
        poses: ``(T, 4, 4)`` float64 ``world_from_ego``.
        tracker: a ``TRACKERS`` name; ``tracker_params`` its parameters.
        short_filter, long_refine, q, percentile: see :func:`apply_refinement`.
        log_id: only used in error messages.

    Returns:
        ``T`` ``Boxes``: the same boxes, with ``track_id`` and ``consistency`` filled, ``ignore``
        set by the filter and sizes/centres changed by the refinement.
    """
    from oyster.tracking import attach_tracks, track_log

    tracks = track_log(boxes_per_frame, poses, tracker, log_id=log_id, **(tracker_params or {}))
    return apply_refinement(attach_tracks(boxes_per_frame, tracks), short_filter=short_filter,
                            long_refine=long_refine, q=q, percentile=percentile)
