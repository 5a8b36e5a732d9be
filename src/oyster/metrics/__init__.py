"""IoU- and ΔDTC-matched average precision and recall, class-agnostic, as torchmetrics metrics.

``from oyster.metrics import DTCRecall`` and use it like any torchmetrics metric. Definitions and a
worked example: ``docs/metrics.md``. The maths is in :mod:`oyster.metrics.matching` (per-frame
greedy matching) and :mod:`oyster.metrics.functional` (AP, recall); :mod:`oyster.metrics.report`
writes the paper's table row and PR curves; :class:`EvaluatedGroundTruth` is the rule of which
ground truth counts (:mod:`oyster.groundtruth`).
"""

from oyster.groundtruth import PAPER_GROUND_TRUTH, EvaluatedGroundTruth
from oyster.metrics.detection import (
    DEFAULT_BUCKETS,
    DEFAULT_DTC_THRESHOLDS,
    DEFAULT_IOU_THRESHOLDS,
    DetectionMetrics,
    DTCAveragePrecision,
    DTCRecall,
    IoUAveragePrecision,
    IoURecall,
    MatchedDetectionMetric,
)
from oyster.metrics.functional import average_precision, precision_recall_curve, recall

__all__ = [
    "DEFAULT_BUCKETS",
    "DEFAULT_DTC_THRESHOLDS",
    "DEFAULT_IOU_THRESHOLDS",
    "DetectionMetrics",
    "DTCAveragePrecision",
    "DTCRecall",
    "EvaluatedGroundTruth",
    "IoUAveragePrecision",
    "IoURecall",
    "MatchedDetectionMetric",
    "PAPER_GROUND_TRUTH",
    "average_precision",
    "precision_recall_curve",
    "recall",
]
