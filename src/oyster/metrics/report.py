"""Reporting: the paper's table row as markdown, and precision/recall curves from a metric's state.

The paper's tables (``spec``, e.g. "Comparison against state-of-the-art") have, per method, AP and
recall at IoU 0.3 / 0.5 / 0.7 and at ΔDTC 1.5 / 1.0 / 0.5 m, in percent with one decimal::

    print(table_header_markdown())
    print(table_row_markdown(DetectionMetrics()(...).compute(), "Ours"))
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from oyster.errors import DataError
from oyster.metrics import functional as F
from oyster.metrics.detection import (
    DEFAULT_DTC_THRESHOLDS,
    DEFAULT_IOU_THRESHOLDS,
    MatchedDetectionMetric,
    bucket_name,
    result_key,
)
from oyster.metrics.matching import IGNORED, TP, in_bucket

if TYPE_CHECKING:
    from matplotlib.figure import Figure

_LABELS = {"ap": "AP", "recall": "Recall", "iou": "IoU", "dtc": "ΔDTC"}


def _columns(
    iou_thresholds: Sequence[float], dtc_thresholds: Sequence[float]
) -> list[tuple[str, str, float]]:
    """The table's columns in the paper's order: AP@IoU, Recall@IoU, AP@ΔDTC, Recall@ΔDTC."""
    return [
        (kind, crit, t)
        for crit, ts in (("iou", iou_thresholds), ("dtc", dtc_thresholds))
        for kind in ("ap", "recall")
        for t in ts
    ]


def table_header_markdown(
    iou_thresholds: Sequence[float] = DEFAULT_IOU_THRESHOLDS,
    dtc_thresholds: Sequence[float] = DEFAULT_DTC_THRESHOLDS,
    first: str = "method",
) -> str:
    """The two header lines of the markdown table (column names, then the alignment row)."""
    names = [first]
    for kind, crit, t in _columns(iou_thresholds, dtc_thresholds):
        unit = " m" if crit == "dtc" else ""
        names.append(f"{_LABELS[kind]} @ {_LABELS[crit]} {t:g}{unit}")
    align = ["---"] + ["---:"] * (len(names) - 1)
    return f"| {' | '.join(names)} |\n| {' | '.join(align)} |"


def table_row_markdown(
    results: Mapping[str, Any],
    name: str,
    iou_thresholds: Sequence[float] = DEFAULT_IOU_THRESHOLDS,
    dtc_thresholds: Sequence[float] = DEFAULT_DTC_THRESHOLDS,
    bucket: tuple[float, float] | None = None,
    digits: int = 1,
) -> str:
    """One markdown table row: the results in percent, ``digits`` decimals, as in the paper.

    Args:
        results: ``compute()`` of :class:`~oyster.metrics.DetectionMetrics` (or the merged dicts of
            the four metrics); values are scalars (tensors or floats) in [0, 1].
        name: the row's first cell (method name).
        bucket: ``(lo, hi)`` to report one range bucket (keys ``.../0-40m``) instead of overall.
        digits: decimals of the percentages. NaN (no ground truth) is written ``n/a``.
    """
    cells = [name]
    missing = []
    for kind, crit, t in _columns(iou_thresholds, dtc_thresholds):
        key = result_key(kind, crit, t, bucket)
        if key not in results:
            missing.append(key)
            continue
        value = float(results[key])
        cells.append("n/a" if math.isnan(value) else f"{100.0 * value:.{digits}f}")
    if missing:
        raise DataError(
            f"table_row_markdown({name!r}): results lack {missing}; present: {sorted(results)}"
        )
    return f"| {' | '.join(cells)} |"


class PRCurve(NamedTuple):
    """A precision/recall curve: one point per distinct score, from the highest score down.

    Attributes: ``precision``, ``recall``, ``thresholds``: ``(P,) float64`` numpy arrays.
    """

    precision: np.ndarray
    recall: np.ndarray
    thresholds: np.ndarray


def pr_curves(
    metric: MatchedDetectionMetric, bucket: tuple[float, float] | None = None
) -> dict[str, PRCurve]:
    """Precision/recall curves of every criterion and threshold from an updated metric's state.

    Args:
        metric: any of the metrics (after ``update``; under DDP, after a sync).
        bucket: one of ``metric.buckets`` to get that range bucket's curves, or None (overall).

    Returns:
        ``{"iou0.5": PRCurve, "dtc1.5": PRCurve, ...}`` (``"iou0.5/0-40m"`` with a bucket).
    """
    if bucket is not None:
        bucket = (float(bucket[0]), float(bucket[1]))
        if bucket not in metric.buckets:
            raise DataError(f"pr_curves: bucket {bucket} is not one of {metric.buckets}")
    col = 0 if bucket is None else 1 + metric.buckets.index(bucket)
    num_gt = int(metric.num_gt[col])
    curves = {}
    for crit, ts in metric.thresholds.items():
        scores, outcome, buckets = metric.records(crit)
        for i, t in enumerate(ts):
            sel = outcome[:, i] != IGNORED
            if bucket is not None and buckets is not None:
                sel &= in_bucket(buckets[:, i], col - 1)  # buckets may overlap
            p, r, s = F.precision_recall_curve(scores[sel], outcome[sel, i] == TP, num_gt)
            key = f"{crit}{t:g}" + ("" if bucket is None else f"/{bucket_name(bucket)}")
            curves[key] = PRCurve(p.cpu().numpy(), r.cpu().numpy(), s.cpu().numpy())
    return curves


def pr_curves_figure(curves: Mapping[str, PRCurve], title: str | None = None) -> Figure:
    """A figure of :func:`pr_curves`: one panel per criterion (IoU, ΔDTC), a line per threshold.

    The drawing is :func:`oyster.viz.pr_curve_figure`'s, one call per panel; a curve is drawn from
    ``(recall 0, its first precision)`` so that it starts at the y axis. Save it with
    :func:`oyster.viz.save_figure`.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from oyster.viz import pr_curve_figure

    panels = [c for c in ("iou", "dtc") if any(k.startswith(c) for k in curves)] or ["iou"]
    fig = Figure(figsize=(5.0 * len(panels), 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, crit in zip(axes, panels, strict=True):
        lines = {}
        for key, curve in curves.items():
            if key.startswith(crit):
                threshold, _, bucket = key[3:].partition("/")
                label = f"{_LABELS[crit]} {threshold}{' m' if crit == 'dtc' else ''}"
                label += f", {bucket}" if bucket else ""
                lines[label] = (
                    np.concatenate([curve.precision[:1], curve.precision]),
                    np.concatenate([[0.0], curve.recall]),
                )
        pr_curve_figure(lines, ax=ax, title=f"{_LABELS[crit]} matching")
    if title:
        fig.suptitle(title)
    return fig
