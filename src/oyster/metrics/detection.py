"""torchmetrics metrics: IoU- and ΔDTC-matched average precision and recall (class-agnostic).

Each metric matches per frame inside ``update`` (:func:`oyster.metrics.matching.match_frame`) and
keeps only, per detection kept, its score, its outcome per threshold (TP / FP / ignored) and its
range bucket per threshold, plus ground-truth counts. The list states are concatenated and the
counts summed across processes, so results are identical on one process and under DDP, and memory
grows with the number of detections kept (at most ``max_detections`` per frame), not with
frames × budget².

Usage::

    metric = DTCRecall()
    metric.update([{"boxes": det (N, 5), "scores": s (N,)}], [{"boxes": gt (M, 5)}])
    metric.compute()  # {"recall@dtc1.5": tensor(...), "recall@dtc1.5/0-40m": ..., ...}

:class:`DetectionMetrics` computes all four with one matching pass (one IoU and one ΔDTC matrix per
frame). Definitions: ``docs/metrics.md``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities.data import dim_zero_cat

from oyster.errors import ConfigError, DataError
from oyster.metrics import functional as F
from oyster.metrics.inputs import CRITERIA as CRITERIA  # re-exported: the criteria's names
from oyster.metrics.inputs import (
    _check_buckets,
    _check_thresholds,
    _describe,
    _parse_preds,
    _parse_target,
)
from oyster.metrics.matching import (
    IGNORED,
    TP,
    Buckets,
    bucket_dtype,
    in_bucket,
    match_frames,
)
from oyster.structures import FULL_RANGE, Boxes, Region

DEFAULT_IOU_THRESHOLDS: tuple[float, ...] = (0.3, 0.5, 0.7)
DEFAULT_DTC_THRESHOLDS: tuple[float, ...] = (1.5, 1.0, 0.5)  # metres
DEFAULT_BUCKETS: Buckets = ((0.0, 40.0), (40.0, 80.0))  # longitudinal x of the box centre, metres



def bucket_name(bucket: tuple[float, float]) -> str:
    """``(0, 40) -> "0-40m"``: the suffix of per-bucket result keys."""
    return f"{bucket[0]:g}-{bucket[1]:g}m"


def result_key(
    kind: str, criterion: str, threshold: float, bucket: tuple[float, float] | None = None
) -> str:
    """``("ap", "iou", 0.5) -> "ap@iou0.5"``; with a bucket ``"ap@iou0.5/0-40m"``."""
    key = f"{kind}@{criterion}{threshold:g}"
    return key if bucket is None else f"{key}/{bucket_name(bucket)}"


class MatchedDetectionMetric(Metric):
    """Base of the four metrics and of :class:`DetectionMetrics`; not used directly.

    Args:
        thresholds: ``{"iou": (...), "dtc": (...)}``, the criteria this metric evaluates.
        max_detections: per-frame detection budget (the highest scoring after the region crop).
        region: evaluation region, an :class:`oyster.Region` or ``(x_min, x_max, y_min, y_max)``;
            boxes belong to it by centre. **Default: the paper's x 0-80 m forward, y ±40 m**:
            boxes behind the ego or farther out, detections and ground truth alike, are dropped
            (detections *before* the budget). ``None`` crops nothing (360° data, nuScenes).
        buckets: range buckets ``((lo, hi), ...)`` on the longitudinal x of the box centre (metres),
            reported separately, or None. Bucket ``[lo, hi)`` (the one(s) reaching the farthest
            edge closed); buckets may overlap or nest (``(0, 30), (0, 80)``): each is evaluated
            on its own.
        interpolation: ``"all"`` (every recall point) or ``"101"`` (COCO) for AP.
        kwargs: torchmetrics ``Metric`` options (``dist_sync_on_step``, ``sync_on_compute``, ...).
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False
    reports: tuple[str, ...] = ("ap", "recall")

    def __init__(
        self,
        thresholds: Mapping[str, Sequence[float]],
        max_detections: int = 100,
        region: Region | Sequence[float] | None = FULL_RANGE,
        buckets: Sequence[Sequence[float]] | None = DEFAULT_BUCKETS,
        interpolation: F.Interpolation = "all",
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.thresholds = _check_thresholds(thresholds)
        if (
            isinstance(max_detections, bool)
            or not isinstance(max_detections, int)
            or max_detections < 1
        ):
            raise ConfigError(f"max_detections must be a positive int, got {max_detections!r}")
        self.max_detections = max_detections
        try:
            self.region = None if region is None else Region.coerce(region)
        except (DataError, TypeError, ValueError) as err:
            raise ConfigError(f"region: {err}") from err
        self.buckets = _check_buckets(buckets)
        if interpolation not in F.INTERPOLATIONS:
            raise ConfigError(
                f"interpolation must be one of {F.INTERPOLATIONS}, got {interpolation!r}"
            )
        self.interpolation = interpolation

        self.add_state("scores", default=[], dist_reduce_fx="cat")
        for name in self.thresholds:
            self.add_state(f"{name}_outcome", default=[], dist_reduce_fx="cat")
            if self.buckets:
                self.add_state(f"{name}_bucket", default=[], dist_reduce_fx="cat")
        self.add_state(
            "num_gt",
            default=torch.zeros(1 + len(self.buckets), dtype=torch.long),
            dist_reduce_fx="sum",
        )

    def update(self, preds: Sequence[Any], target: Sequence[Any]) -> None:
        """Match one batch of frames and append the results to the state.

        Args:
            preds: one entry per frame: ``{"boxes": (N, 5), "scores": (N,)}`` (tensors or arrays;
                other keys such as ``labels`` are ignored) or :class:`oyster.Boxes` with ``score``.
            target: one entry per frame: ``{"boxes": (M, 5)}`` with optional
                ``"ignore": (M,) bool``, or :class:`oyster.Boxes` (its ``ignore`` column is used
                when present).
        """
        for what, value in (("preds", preds), ("target", target)):
            if isinstance(value, (Mapping, Boxes)) or not isinstance(value, Sequence):
                got = _describe(value)
                if isinstance(value, (Mapping, Boxes)):
                    got = f"a single frame ({got})"
                raise DataError(
                    f"{type(self).__name__}.update: {what} must be a list with one entry per "
                    f"frame, got {got}; for one frame pass a list of one: "
                    "update([pred], [target])"
                )
        if len(preds) != len(target):
            raise DataError(
                f"{type(self).__name__}.update: preds has {len(preds)} frames, target has "
                f"{len(target)}; they must be aligned frame by frame"
            )
        frames = []
        for i, (pred, gt) in enumerate(zip(preds, target, strict=True)):
            frames.append((*_parse_preds(pred, i), *_parse_target(gt, i)))
        rec = match_frames(
            frames,
            thresholds=self.thresholds,
            region=self.region,
            max_detections=self.max_detections,
            buckets=self.buckets,
        )
        # One tensor per state per update call (not per frame): short lists, cheap DDP gathers.
        self.scores.append(self._tensor(rec.scores))
        for name in self.thresholds:
            getattr(self, f"{name}_outcome").append(self._tensor(rec.outcome[name]))
            if self.buckets:
                getattr(self, f"{name}_bucket").append(self._tensor(rec.bucket[name]))
        self.num_gt += torch.as_tensor(rec.num_gt, dtype=torch.long, device=self.num_gt.device)

    def records(self, criterion: str) -> tuple[Tensor, Tensor, Tensor | None]:
        """The pooled state of one criterion (``"iou"`` or ``"dtc"``).

        Returns:
            ``(scores (R,) float32, outcome (R, T) int8, bucket (R, T) or None)`` over the
            ``R`` detections kept so far; outcome codes are :data:`~oyster.metrics.matching.TP`,
            ``FP``, ``IGNORED``; ``bucket`` holds bit masks of the range buckets of each record
            (bit ``b`` for ``buckets[b]``; decode with :meth:`in_bucket` or
            :func:`oyster.metrics.matching.in_bucket`).
        """
        size = len(self.thresholds[criterion])
        scores = _cat(self.scores, (0,), torch.float32, self.device)
        outcome = _cat(getattr(self, f"{criterion}_outcome"), (0, size), torch.int8, self.device)
        bucket = None
        if self.buckets:
            dtype = torch.from_numpy(np.zeros(0, bucket_dtype(len(self.buckets)))).dtype
            bucket = _cat(getattr(self, f"{criterion}_bucket"), (0, size), dtype, self.device)
        return scores, outcome, bucket

    def in_bucket(self, criterion: str, bucket: int | Sequence[float]) -> Tensor:
        """``(R, T) bool``: which records of ``criterion`` belong to a range bucket (its index in
        ``buckets``, or its ``(lo, hi)``), per threshold. Buckets may overlap."""
        if isinstance(bucket, (int, np.integer)):
            b = int(bucket)
        else:
            edges = tuple(float(v) for v in bucket)
            if edges not in self.buckets:
                raise DataError(f"{type(self).__name__}: bucket {edges} is not one of "
                                f"{self.buckets}")
            b = self.buckets.index(edges)
        if not 0 <= b < len(self.buckets):
            raise DataError(f"{type(self).__name__}: bucket index {b} out of range; the metric "
                            f"has {len(self.buckets)} buckets")
        return in_bucket(self.records(criterion)[2], b)

    def plot(self, bucket: tuple[float, float] | None = None, title: str | None = None) -> Any:
        """Precision/recall curves of every criterion and threshold, as a matplotlib ``Figure``
        (one panel per criterion; :func:`oyster.metrics.report.pr_curves_figure`).

        Call after ``update`` (under DDP, on the synced state). ``bucket``: one of ``buckets``
        for that range's curves. Save with ``fig.savefig(path)`` or ``oyster.viz.save_figure``.
        """
        from oyster.metrics.report import pr_curves, pr_curves_figure

        return pr_curves_figure(pr_curves(self, bucket), title=title)

    def compute(self) -> dict[str, Tensor]:
        """``{"ap@iou0.5": tensor, "ap@iou0.5/0-40m": tensor, "recall@dtc1": ..., ...}``.

        Float32 scalars in [0, 1]; NaN where there is no ground truth (in the region or bucket).
        """
        results: dict[str, Tensor] = {}
        num_gt = self.num_gt
        for name, ts in self.thresholds.items():
            scores, outcome, bucket = self.records(name)
            values: dict[str, dict[str, Tensor]] = {kind: {} for kind in self.reports}
            for i, t in enumerate(ts):
                counted = outcome[:, i] != IGNORED
                tp = outcome[:, i] == TP
                groups: list[tuple[tuple[float, float] | None, Tensor, Tensor]] = [
                    (None, counted, num_gt[0])
                ]
                if bucket is not None:
                    for b, edges in enumerate(self.buckets):
                        groups.append((edges, counted & in_bucket(bucket[:, i], b),
                                       num_gt[1 + b]))
                for edges, sel, n in groups:
                    if "ap" in values:
                        ap = F.average_precision(scores[sel], tp[sel], n, self.interpolation)
                        values["ap"][result_key("ap", name, t, edges)] = ap.float()
                    if "recall" in values:
                        rc = F.recall(tp[sel], n)
                        values["recall"][result_key("recall", name, t, edges)] = rc.float()
            # Key order: criterion, AP before recall, threshold, overall before buckets.
            for kind in self.reports:
                results.update(values[kind])
        return results

    def _tensor(self, array: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(array)).to(self.device)


class DetectionMetrics(MatchedDetectionMetric):
    """AP and recall under both criteria, from one matching pass per frame.

    By default only boxes centred in x 0-80 m forward, y ±40 m count (the paper's region);
    ``region=None`` for no crop.

    ``compute()`` returns ``ap@iou{t}``, ``recall@iou{t}``, ``ap@dtc{t}``, ``recall@dtc{t}`` for
    every threshold, each also per range bucket (``.../0-40m``).

    Args:
        iou_thresholds: IoU thresholds (default 0.3, 0.5, 0.7).
        dtc_thresholds: ΔDTC thresholds in metres (default 1.5, 1.0, 0.5).
        max_detections, region, buckets, interpolation, kwargs: see :class:`MatchedDetectionMetric`.
    """

    def __init__(
        self,
        iou_thresholds: Sequence[float] = DEFAULT_IOU_THRESHOLDS,
        dtc_thresholds: Sequence[float] = DEFAULT_DTC_THRESHOLDS,
        max_detections: int = 100,
        region: Region | Sequence[float] | None = FULL_RANGE,
        buckets: Sequence[Sequence[float]] | None = DEFAULT_BUCKETS,
        interpolation: F.Interpolation = "all",
        **kwargs: Any,
    ) -> None:
        super().__init__(
            {"iou": iou_thresholds, "dtc": dtc_thresholds},
            max_detections,
            region,
            buckets,
            interpolation,
            **kwargs,
        )


class _SingleCriterionMetric(MatchedDetectionMetric):
    criterion: str = ""
    default_thresholds: tuple[float, ...] = ()

    def __init__(
        self,
        thresholds: Sequence[float] | None = None,
        max_detections: int = 100,
        region: Region | Sequence[float] | None = FULL_RANGE,
        buckets: Sequence[Sequence[float]] | None = DEFAULT_BUCKETS,
        interpolation: F.Interpolation = "all",
        **kwargs: Any,
    ) -> None:
        ts = self.default_thresholds if thresholds is None else thresholds
        super().__init__(
            {self.criterion: ts}, max_detections, region, buckets, interpolation, **kwargs
        )


class IoUAveragePrecision(_SingleCriterionMetric):
    """AP with IoU matching; keys ``ap@iou{t}`` (+ per bucket).

    Only boxes centred in x 0-80 m forward, y ±40 m count by default (the paper's region);
    ``region=None`` for no crop.

    Args as :class:`MatchedDetectionMetric`; ``thresholds`` default (0.3, 0.5, 0.7).
    """

    criterion = "iou"
    default_thresholds = DEFAULT_IOU_THRESHOLDS
    reports = ("ap",)


class IoURecall(_SingleCriterionMetric):
    """Recall within the budget with IoU matching; keys ``recall@iou{t}`` (+ per bucket).

    Only boxes centred in x 0-80 m forward, y ±40 m count by default (the paper's region);
    ``region=None`` for no crop."""

    criterion = "iou"
    default_thresholds = DEFAULT_IOU_THRESHOLDS
    reports = ("recall",)


class DTCAveragePrecision(_SingleCriterionMetric):
    """AP with ΔDTC matching; keys ``ap@dtc{t}`` (+ per bucket), ``thresholds`` in metres, default
    (1.5, 1.0, 0.5).

    Only boxes centred in x 0-80 m forward, y ±40 m count by default (the paper's region);
    ``region=None`` for no crop."""

    criterion = "dtc"
    default_thresholds = DEFAULT_DTC_THRESHOLDS
    reports = ("ap",)


class DTCRecall(_SingleCriterionMetric):
    """Recall within the budget with ΔDTC matching; keys ``recall@dtc{t}`` (+ per bucket).

    Only boxes centred in x 0-80 m forward, y ±40 m count by default (the paper's region);
    ``region=None`` for no crop."""

    criterion = "dtc"
    default_thresholds = DEFAULT_DTC_THRESHOLDS
    reports = ("recall",)


def _cat(
    state: list[Tensor] | Tensor, shape: tuple[int, ...], dtype: torch.dtype, device: Any
) -> Tensor:
    """A list state concatenated (after a DDP sync it is already one tensor); empty -> ``shape``."""
    if isinstance(state, Tensor):
        return state
    if not state:
        return torch.zeros(shape, dtype=dtype, device=device)
    return dim_zero_cat(state)
