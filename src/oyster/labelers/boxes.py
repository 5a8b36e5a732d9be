"""Clusters → filtered ``Boxes``: L-shape fit, height extent, size filters (for all labelers)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from oyster._arrays import run_starts, take_rows
from oyster.labelers.boxfit import fit_lshape_batch
from oyster.structures import Boxes

# Labelers always return these optional columns, so every frame's Boxes look alike.
LABEL_COLUMNS = ("z", "h", "score")
_MIN_HEIGHT = 0.05  # metres: floor of a box height (a flat cluster still gets a valid box)


def empty_boxes() -> Boxes:
    """Zero boxes with the labelers' columns."""
    return Boxes.empty(LABEL_COLUMNS)


def boxes_from_clusters(
    points: np.ndarray,
    labels: np.ndarray,
    ground_height: Callable[[np.ndarray], np.ndarray] | None = None,
    criterion: str = "closeness",
    heading_step: float = math.radians(1.0),
    min_area: float = 0.4,
    max_size: float = 15.0,
    context: str = "",
) -> Boxes:
    """One box per cluster, then the paper's filters.

    Args:
        points: ``(N, 3)`` metres.
        labels: ``(N,) int`` cluster ids (-1 = noise).
        ground_height: maps ``(K, 2)`` box centres to ground heights ``(K,)``; when given, boxes
            reach down to the ground (ground removal cut the objects' lowest points off),
            otherwise to the cluster's lowest point.
        criterion, heading_step: L-shape fitting (:func:`oyster.labelers.boxfit.fit_lshape_batch`).
        min_area: boxes with ``l * w`` below this (m²) are dropped.
        max_size: boxes with ``l`` or ``w`` above this (m) are dropped.

    Returns:
        ``Boxes`` with ``z`` (centre height), ``h`` and ``score`` = 1.0.
    """
    labels = np.asarray(labels, dtype=np.int64)
    valid = labels >= 0
    if not valid.any():
        return empty_boxes()
    k = int(labels.max()) + 1
    order = np.flatnonzero(valid)
    order = order[np.argsort(labels[order], kind="stable")]
    lab = labels[order]
    pts = take_rows(np.asarray(points, dtype=np.float64), order)
    starts = np.flatnonzero(run_starts(lab))
    ids = lab[starts]
    top = np.full(k, -np.inf)
    bottom = np.full(k, np.inf)
    top[ids] = np.maximum.reduceat(pts[:, 2], starts)
    bottom[ids] = np.minimum.reduceat(pts[:, 2], starts)
    # Skip the L-shape search for clusters the filters must reject whatever the heading: a
    # rectangle with both sides <= max_size has a diagonal <= sqrt(2) max_size, and one holding an
    # (ext_x x ext_y) axis-aligned extent has an area <= ext_x ext_y + (ext_x^2 + ext_y^2) / 2
    # at any heading. The cluster's extent along four directions bounds its diameter from below.
    fit = np.zeros(k, bool)
    fit[ids] = _may_pass(pts[:, :2], starts, min_area, max_size)
    sel = fit[lab]
    bev = fit_lshape_batch(take_rows(pts[:, :2], sel), take_rows(lab, sel), k, criterion,
                           heading_step)
    present = np.isfinite(bev[:, 0])
    bev, top, bottom = bev[present], top[present], bottom[present]
    if ground_height is not None and len(bev):
        bottom = np.minimum(bottom, ground_height(bev[:, :2]))
    keep = (bev[:, 2] * bev[:, 3] >= min_area) & (bev[:, 2] <= max_size) & (bev[:, 3] <= max_size)
    keep &= bev[:, 3] > 0  # a cluster on a line has no width: not a box even with min_area = 0
    bev, top, bottom = bev[keep], top[keep], bottom[keep]
    if len(bev) == 0:
        return empty_boxes()
    h = np.maximum(top - bottom, _MIN_HEIGHT)
    return Boxes.from_bev(bev, score=np.ones(len(bev), np.float32), z=bottom + h / 2, h=h,
                          context=context)


def _may_pass(xy: np.ndarray, starts: np.ndarray, min_area: float, max_size: float) -> np.ndarray:
    """``(K,) bool`` per sorted segment: False where the box filters reject any enclosing box."""
    diam = np.zeros(len(starts))
    ext = []
    for angle in (0.0, math.pi / 4, math.pi / 2, 3 * math.pi / 4):
        proj = xy[:, 0] * math.cos(angle) + xy[:, 1] * math.sin(angle)
        e = np.maximum.reduceat(proj, starts) - np.minimum.reduceat(proj, starts)
        diam = np.maximum(diam, e)
        ext.append(e)
    ex, ey = ext[0], ext[2]
    max_area = ex * ey + (ex * ex + ey * ey) / 2
    return (diam <= math.sqrt(2) * max_size * (1 + 1e-9)) & (max_area >= min_area * (1 - 1e-9))


__all__ = ["boxes_from_clusters", "empty_boxes", "LABEL_COLUMNS"]
