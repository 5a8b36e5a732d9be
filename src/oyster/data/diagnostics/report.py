"""What the data doctor reports: :class:`Finding`, the per-check values and :class:`LogReport`.

Plain dataclasses, filled by :func:`oyster.data.diagnostics.check_log`; ``LogReport.to_dict`` is
their JSON-ready form. Units are in the field names (``_m``, ``_deg``, ``_s``, ``_mps``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

#: Severities of a :class:`Finding`.
WARNING = "warning"
ERROR = "error"


@dataclass(frozen=True)
class Finding:
    """One anomaly of a log.

    Attributes:
        severity: ``"warning"`` or ``"error"`` (an error makes ``oyster check`` exit non-zero).
        check: which check found it: ``points``, ``ground``, ``motion``, ``time``, ``poses``,
            ``gt`` or ``source`` (the source refused the log or a frame: its own checks).
        message: one line, naming the frames and the expected values.
    """

    severity: str
    check: str
    message: str


@dataclass
class PointStats:
    """Points of the checked frames.

    Attributes:
        min, median, max: points per frame.
        empty_frames: checked frames with no points.
        beams: number of distinct beam ids (0 when every beam is -1, unknown).
        beam_min, beam_max: smallest and largest beam id, None without beams.
    """

    min: int
    median: float
    max: int
    empty_frames: int
    beams: int
    beam_min: int | None
    beam_max: int | None


@dataclass
class Ground:
    """The road plane of the checked frames (medians over the frames where it could be fitted).

    Attributes:
        height_m: median road height at the ego origin, metres (0 when the ego frame is right).
        tilt_deg: median road tilt against the ego x-y plane, degrees.
        height_min_m, height_max_m: range of the per-frame heights, metres.
        fitted: frames with a road plane.
        tried: frames with points.
    """

    height_m: float | None
    tilt_deg: float | None
    height_min_m: float | None
    height_max_m: float | None
    fitted: int
    tried: int


@dataclass
class Motion:
    """How the ego moves in its own frame, from consecutive poses.

    Attributes:
        status: ``forward`` (+x), ``wrong direction``, ``no direction`` (moving steps point every
            way), ``not moving`` (parked) or ``unknown`` (fewer than two frames with valid times).
        steps: consecutive frame pairs with a positive time step.
        moving_steps: of those, faster than
            :data:`~oyster.data.diagnostics.thresholds.MIN_SPEED_MPS`.
        heading_deg: circular median of the moving steps' BEV heading, degrees from +x (CCW).
        climb_deg: median angle of the moving steps above the x-y plane, degrees.
        consistency: mean resultant length of the moving steps' BEV directions, in [0, 1].
        axis: the ego axis closest to the direction of motion (``+x``, ``+y``, ``-x``, ``-y``,
            ``+z``, ``-z``), None when not moving.
        speed_median_mps, speed_max_mps: 3-D speed over the moving steps, m/s.
    """

    status: str
    steps: int
    moving_steps: int
    heading_deg: float | None = None
    climb_deg: float | None = None
    consistency: float | None = None
    axis: str | None = None
    speed_median_mps: float | None = None
    speed_max_mps: float | None = None


@dataclass
class Timing:
    """Frame timestamps.

    Attributes:
        num_frames: frames of the log.
        dt_median_s: median of the positive frame intervals, seconds (None if there is none).
        dt_max_s: longest frame interval, seconds.
        non_increasing: frame pairs whose timestamp does not increase.
        first_non_increasing: first frame ``i`` with ``t[i + 1] <= t[i]``, or None.
        gaps: intervals longer than :data:`~oyster.data.diagnostics.thresholds.GAP_FACTOR` times
            the median.
        worst_gap: frame ``i`` of the longest interval ``t[i] -> t[i + 1]``, or None.
    """

    num_frames: int
    dt_median_s: float | None
    dt_max_s: float | None
    non_increasing: int
    first_non_increasing: int | None
    gaps: int
    worst_gap: int | None


@dataclass
class GTStats:
    """Ground truth of the checked frames.

    Attributes:
        frames: checked frames that carry ground truth.
        boxes_mean, boxes_max: boxes per such frame.
        boxes: total boxes.
        with_points: of those, boxes holding at least one point.
        near: boxes within :data:`~oyster.data.diagnostics.thresholds.GT_NEAR_RANGE_M` of the
            ego (BEV, by centre).
        near_with_points: of those, boxes holding at least one point.
        labels: box count per class name (``""`` for boxes without a label).
        counted: where the point counts come from: ``source`` (the source's own counts),
            ``3d`` (points in the upright box) or ``bev`` (points in the BEV rectangle).
    """

    frames: int
    boxes_mean: float
    boxes_max: int
    boxes: int
    with_points: int
    near: int
    near_with_points: int
    labels: dict[str, int]
    counted: str


@dataclass
class LogReport:
    """Everything the data doctor found about one log; ``None`` parts could not be computed.

    Attributes:
        log_id: the log.
        num_frames: frames of the log (None when the source could not read its poses / times).
        frames_checked: indices of the frames whose points were read.
        points, ground, motion, timing, gt: the per-check values.
        rigid_poses: how many of the log's poses are rigid.
        findings: the anomalies, in check order.
    """

    log_id: str
    num_frames: int | None = None
    frames_checked: list[int] = field(default_factory=list)
    points: PointStats | None = None
    ground: Ground | None = None
    motion: Motion | None = None
    timing: Timing | None = None
    rigid_poses: int | None = None
    gt: GTStats | None = None
    findings: list[Finding] = field(default_factory=list)

    @property
    def status(self) -> str:
        """``ok``, ``warnings`` or ``errors`` (the worst finding)."""
        severities = {f.severity for f in self.findings}
        return "errors" if ERROR in severities else "warnings" if severities else "ok"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (NaN and infinities become None)."""
        return _json_ready({**asdict(self), "status": self.status})


def _json_ready(value: Any) -> Any:
    """``value`` with numpy arrays and scalars as Python lists and numbers, non-finite as None."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value
