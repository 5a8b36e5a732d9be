"""Which ground truth counts in evaluation: one rule, the paper's, used by every command.

The paper evaluates class-agnostically over "all classes (vehicle, pedestrian, cyclist)"; a box
that holds no LiDAR point cannot be detected from the sweep and is not counted either. Everything
else a log annotates (bollards, cones, signs, strollers: oyster's class ``other``; empty boxes) is
*ignored*, not deleted: a detection on it is neither a hit nor a false positive, through the
``ignore`` flag the metrics already understand (:mod:`oyster.metrics.matching`). It lives beside
:mod:`oyster.structures` because the data module and the metrics both use it.

:class:`EvaluatedGroundTruth` is that rule. ``oyster validate`` / ``test`` (the data module's
validation samples), ``selftrain``'s evaluation and report, and ``oyster evaluate`` all call
:meth:`EvaluatedGroundTruth.targets` on a source's frames, with the rule read from the same config
key (``data.init_args.evaluated_gt``, see :func:`oyster.config.evaluated_gt`). The evaluation
*region* is the metric's own (``DetectionMetrics(region=...)``, the grid's region, the paper's
0-80 m by default). Definitions: ``docs/metrics.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oyster.errors import ConfigError
from oyster.structures import Boxes, Frame

#: oyster's class names (every source maps its native classes onto these; ``docs/data.md``).
CLASS_NAMES: tuple[str, ...] = ("vehicle", "pedestrian", "cyclist", "other")
#: The classes the paper evaluates, class-agnostically.
PAPER_CLASSES: tuple[str, ...] = ("vehicle", "pedestrian", "cyclist")


@dataclass(frozen=True)
class EvaluatedGroundTruth:
    """The rule that decides which ground-truth boxes count (the rest are ignored).

    Args:
        classes: oyster class names that count (default the paper's vehicle, pedestrian,
            cyclist); None counts every class. Boxes without a ``label`` column count whatever
            this says (a source without classes has nothing to leave out).
        min_points: fewest LiDAR points of the frame inside a box for it to count (1: boxes with
            no point are ignored; 0 counts empty boxes too).
    """

    classes: tuple[str, ...] | None = PAPER_CLASSES
    min_points: int = 1

    def __post_init__(self) -> None:
        if self.classes is not None:
            if isinstance(self.classes, str):
                raise ConfigError(f"evaluated_gt.classes must be a list of class names, got "
                                  f"{self.classes!r}")
            classes = tuple(str(c) for c in self.classes)
            unknown = [c for c in classes if c not in CLASS_NAMES]
            if unknown:
                raise ConfigError(f"evaluated_gt.classes: unknown class(es) {unknown}; oyster's "
                                  f"classes are {list(CLASS_NAMES)}")
            if not classes:
                raise ConfigError("evaluated_gt.classes is empty: no ground truth would count "
                                  "(null counts every class)")
            object.__setattr__(self, "classes", classes)
        if isinstance(self.min_points, bool) or not isinstance(self.min_points, (int, np.integer)) \
                or self.min_points < 0:
            raise ConfigError(f"evaluated_gt.min_points must be an int >= 0, got "
                              f"{self.min_points!r}")

    def counted(self, gt: Boxes, num_points: np.ndarray | None) -> np.ndarray:
        """``(M,) bool``: which of the ``M`` boxes count.

        Args:
            gt: ground-truth boxes (``label`` column optional).
            num_points: ``(M,)`` LiDAR points inside each box, or None to skip the point rule.
        """
        keep = np.ones(len(gt), dtype=bool)
        if self.classes is not None and gt.label is not None:
            keep &= np.isin(np.asarray(gt.label, dtype=str), np.asarray(self.classes, dtype=str))
        if self.min_points > 0 and num_points is not None:
            n = np.asarray(num_points).reshape(-1)
            if len(n) != len(gt):
                raise ConfigError(f"EvaluatedGroundTruth: {len(n)} point counts for {len(gt)} "
                                  "ground-truth boxes")
            keep &= n >= self.min_points
        return keep

    def apply(self, gt: Boxes, num_points: np.ndarray | None) -> Boxes:
        """``gt`` with ``ignore`` set on the boxes that do not count (an existing ``ignore`` flag
        is kept: a source may already mark boxes it cannot evaluate)."""
        ignore = ~self.counted(gt, num_points)
        if gt.ignore is not None:
            ignore |= gt.ignore
        return gt.with_columns(ignore=ignore)

    def targets(self, frame: Frame) -> Boxes | None:
        """The evaluation targets of ``frame``: its ground truth with ``ignore`` set, or None.

        Point counts come from ``frame.meta["gt_num_points"]`` (every built-in source fills it)
        and are computed from the frame's points where it is absent.
        """
        if frame.gt is None:
            return None
        n = frame.meta.get("gt_num_points")
        if n is None or len(n) != len(frame.gt):
            n = gt_point_counts(frame.points, frame.gt) if self.min_points > 0 else None
        return self.apply(frame.gt, n)

    @classmethod
    def coerce(cls, value: EvaluatedGroundTruth | dict | None) -> EvaluatedGroundTruth:
        """Accept the rule, a mapping ``{classes, min_points}`` (a config section) or None (the
        paper's rule)."""
        if value is None:
            return cls()
        if isinstance(value, EvaluatedGroundTruth):
            return value
        if isinstance(value, dict):
            unknown = sorted(set(value) - {"classes", "min_points"})
            if unknown:
                raise ConfigError(f"evaluated_gt: unknown key(s) {unknown}; expected classes, "
                                  "min_points")
            classes = value.get("classes", PAPER_CLASSES)
            return cls(classes=None if classes is None else tuple(classes),
                       min_points=value.get("min_points", 1))
        raise ConfigError(f"evaluated_gt must be a mapping {{classes, min_points}}, got {value!r}")


#: The paper's rule: vehicle, pedestrian and cyclist boxes holding at least one point.
PAPER_GROUND_TRUTH = EvaluatedGroundTruth()


def gt_point_counts(points: np.ndarray, gt: Boxes) -> np.ndarray:
    """``(M,) int64`` points of ``(N, 3)`` ``points`` inside each ground-truth box.

    Upright 3D boxes when ``gt`` has ``z`` and ``h``; otherwise the BEV rectangle over every
    height.
    """
    from oyster.data.sources.base import count_points_in_boxes

    bev = gt.bev.astype(np.float64)
    if gt.z is not None and gt.h is not None:
        z, h = gt.z.astype(np.float64), gt.h.astype(np.float64)
    else:
        z, h = np.zeros(len(gt)), np.full(len(gt), np.inf)
    boxes = np.column_stack([bev[:, 0], bev[:, 1], z, bev[:, 2], bev[:, 3], h, bev[:, 4]])
    return count_points_in_boxes(points, boxes)


__all__ = ["CLASS_NAMES", "PAPER_CLASSES", "PAPER_GROUND_TRUTH", "EvaluatedGroundTruth",
           "gt_point_counts"]
