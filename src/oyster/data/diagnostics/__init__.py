"""The data doctor behind ``oyster check``: what a source's logs must satisfy, checked per log.

:func:`check_log` reads the poses and timestamps of every frame of a log (cheap) and the points of
a few evenly spaced frames, and reports what the rest of oyster silently relies on
(``docs/conventions.md``):

* **points**: per-frame counts (min / median / max) and whether beam ids are present;
* **ground**: the road plane (:func:`oyster.geometry.plane.fit_road_plane`) must lie at z = 0 and be
  level in the ego frame (the origin is on the road below the sensor, z up);
* **motion**: the ego's displacement between consecutive frames, in its own frame, must point
  along +x (x forward): swapped sensor axes show up as motion along +y, -x or z;
* **time**: timestamps strictly increasing, a plausible frame interval, no long gaps;
* **poses**: rigid (orthonormal rotation, det +1);
* **ground truth** (when present): boxes per frame, the share of boxes that hold a point and
  the class names.

Each anomaly is a :class:`Finding`, a warning or an error, in the log's :class:`LogReport`.
Nothing here prints; ``oyster check`` (:mod:`oyster.commands.check`) formats the reports.

Modules: :mod:`~oyster.data.diagnostics.thresholds` (the limits),
:mod:`~oyster.data.diagnostics.report` (the report dataclasses),
:mod:`~oyster.data.diagnostics.measures` (motion, timing, rigidity, GT point counts),
:mod:`~oyster.data.diagnostics.findings` (values against limits) and
:mod:`~oyster.data.diagnostics.log` (:func:`check_log`).
"""

from __future__ import annotations

from oyster.data.diagnostics.findings import (
    format_seconds,
    ground_findings,
    gt_findings,
    motion_findings,
    point_findings,
    pose_findings,
    timing_findings,
)
from oyster.data.diagnostics.log import check_log
from oyster.data.diagnostics.measures import (
    circular_median_deg,
    ego_displacements,
    frame_timing,
    gt_point_counts,
    motion_heading,
    non_rigid_frames,
    sample_frames,
)
from oyster.data.diagnostics.report import (
    ERROR,
    WARNING,
    Finding,
    Ground,
    GTStats,
    LogReport,
    Motion,
    PointStats,
    Timing,
)
from oyster.data.diagnostics.thresholds import (
    DEFAULT_FRAMES,
    GAP_FACTOR,
    GROUND_ERROR_HEIGHT_M,
    GROUND_ERROR_TILT_DEG,
    GROUND_WARN_HEIGHT_M,
    GROUND_WARN_TILT_DEG,
    GT_NEAR_RANGE_M,
    MAX_CLIMB_DEG,
    MAX_FRAME_INTERVAL_S,
    MAX_HEADING_DEG,
    MAX_SPEED_MPS,
    MIN_FRAME_INTERVAL_S,
    MIN_GT_WITH_POINTS,
    MIN_MOTION_CONSISTENCY,
    MIN_SPEED_MPS,
    POSE_ATOL,
    thresholds,
)

__all__ = [
    "DEFAULT_FRAMES", "ERROR", "GAP_FACTOR", "GROUND_ERROR_HEIGHT_M", "GROUND_ERROR_TILT_DEG",
    "GROUND_WARN_HEIGHT_M", "GROUND_WARN_TILT_DEG", "GT_NEAR_RANGE_M", "MAX_CLIMB_DEG",
    "MAX_FRAME_INTERVAL_S", "MAX_HEADING_DEG", "MAX_SPEED_MPS", "MIN_FRAME_INTERVAL_S",
    "MIN_GT_WITH_POINTS", "MIN_MOTION_CONSISTENCY", "MIN_SPEED_MPS", "POSE_ATOL", "WARNING",
    "Finding", "GTStats", "Ground", "LogReport", "Motion", "PointStats", "Timing",
    "check_log", "circular_median_deg", "ego_displacements", "format_seconds", "frame_timing",
    "ground_findings", "gt_findings", "gt_point_counts", "motion_findings",
    "motion_heading", "non_rigid_frames", "point_findings", "pose_findings", "sample_frames",
    "thresholds", "timing_findings",
]
