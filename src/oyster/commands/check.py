"""``oyster check``: a data doctor for a source's logs, run before anything else on new data.

For each log it reads the poses and timestamps of every frame (cheap) and the points of a few
evenly spaced frames, and reports what the rest of oyster silently relies on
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

Each anomaly is a :class:`Finding`, a warning or an error; ``oyster check`` prints one block per
log and ends with a verdict line, and exits non-zero (:class:`CheckFailed`) when a log has an
error. Thresholds are the module constants below.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from oyster.data.sources.base import Source
from oyster.errors import DataError

# ----------------------------------------------------------------------------------- thresholds

#: Frames whose points are read per log (evenly spaced, first and last included).
DEFAULT_FRAMES = 10

#: Road height at the ego origin, metres: a warning beyond the first, an error beyond the second.
#: A correct ego frame puts the road within a few centimetres of 0 (fit noise, camber); 0.5 m is
#: half a sensor mounting height, i.e. the origin was left at the sensor or on the vehicle.
GROUND_WARN_HEIGHT_M = 0.10
GROUND_ERROR_HEIGHT_M = 0.50
#: Road tilt against the ego x-y plane, degrees. Roads are rarely level (2 % camber is 1.1°, and a
#: level ego over a 2.5 % grade, as in the synthetic world, sees 1.4°), so the warning starts at 2°;
#: beyond 5° the sensor's mounting rotation was left out.
GROUND_WARN_TILT_DEG = 2.0
GROUND_ERROR_TILT_DEG = 5.0

#: Steps slower than this (m/s, 3-D) count as standing still (pose jitter of a parked car).
MIN_SPEED_MPS = 0.5
#: The median heading of motion must be within this of +x, degrees (turns, side slip and an
#: origin ahead of the rear axle move it by a few degrees; swapped axes by 90° or 180°).
MAX_HEADING_DEG = 25.0
#: The median climb angle of motion (against the x-y plane) must be within this, degrees.
MAX_CLIMB_DEG = 20.0
#: Mean resultant length of the moving steps' directions below which the motion has no direction
#: (random jitter, or poses that do not belong to the frames): a warning, not an error.
MIN_MOTION_CONSISTENCY = 0.7
#: A median moving speed above this (m/s, 216 km/h) means wrong pose or timestamp units.
MAX_SPEED_MPS = 60.0

#: A frame interval longer than this multiple of the median is a gap (dropped sweeps).
GAP_FACTOR = 3.0
#: Plausible median frame interval, seconds (LiDARs spin at 5-20 Hz; key frames at 1-2 Hz).
MIN_FRAME_INTERVAL_S = 0.01
MAX_FRAME_INTERVAL_S = 1.0

#: Tolerance of the pose rigidity test (|R^T R - I|, |det R - 1|, bottom row), as ``is_rigid``.
POSE_ATOL = 1e-4

#: Ground-truth boxes whose centre is within this BEV distance of the ego, metres, should almost
#: all hold a point; far boxes often hold none (occlusion, range), so only near ones are judged.
GT_NEAR_RANGE_M = 40.0
#: Warn when fewer than this share of the near boxes hold at least one point (AV2's sample: 97 %
#: near, 88 % overall): boxes and points in different frames, or a wrong yaw / z convention.
MIN_GT_WITH_POINTS = 0.5

WARNING = "warning"
ERROR = "error"


class CheckFailed(DataError):
    """``oyster check`` found a serious anomaly in at least one log (named in the message)."""


# ------------------------------------------------------------------------------------ values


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
        moving_steps: of those, faster than :data:`MIN_SPEED_MPS`.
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
        gaps: intervals longer than :data:`GAP_FACTOR` times the median.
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
        near: boxes within :data:`GT_NEAR_RANGE_M` of the ego (BEV, by centre).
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
    """Everything ``oyster check`` found about one log; ``None`` parts could not be computed."""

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


# ------------------------------------------------------------------------------ pure checks


def sample_frames(num_frames: int, frames: int) -> list[int]:
    """``frames`` evenly spaced frame indices of ``range(num_frames)``, first and last included.

    ``frames <= 0`` or ``frames >= num_frames`` gives every frame.
    """
    if num_frames <= 0:
        return []
    if frames <= 0 or frames >= num_frames:
        return list(range(num_frames))
    return sorted({int(i) for i in np.round(np.linspace(0, num_frames - 1, frames))})


def ego_displacements(poses: np.ndarray) -> np.ndarray:
    """``(T - 1, 3)`` displacement of frame ``i + 1``'s origin in frame ``i``'s ego frame, metres.

    ``poses`` are ``(T, 4, 4)`` ``world_from_ego``: the displacement is ``R_i^T (t_{i+1} - t_i)``.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    step = poses[1:, :3, 3] - poses[:-1, :3, 3]
    return np.einsum("tji,tj->ti", poses[:-1, :3, :3], step)


def circular_median_deg(angles: np.ndarray) -> float:
    """Median of ``(M >= 1,)`` angles in radians, as degrees in ``[-180, 180)``.

    The angles are unwrapped around their circular mean, so a median of headings near ±180°
    is ±180°, not 0.
    """
    a = np.asarray(angles, dtype=np.float64)
    mean = math.atan2(float(np.sin(a).sum()), float(np.cos(a).sum()))
    offset = (a - mean + math.pi) % (2 * math.pi) - math.pi
    med = mean + float(np.median(offset))
    return (math.degrees(med) + 180.0) % 360.0 - 180.0


def _axis_name(heading_deg: float, climb_deg: float) -> str:
    """The ego axis nearest to a direction given by its BEV heading and climb angle (degrees)."""
    if abs(climb_deg) > 45.0:
        return "+z" if climb_deg > 0 else "-z"
    names = ["+x", "+y", "-x", "-y"]
    return names[int(round(heading_deg / 90.0)) % 4]


def motion_heading(poses: np.ndarray, timestamps_ns: np.ndarray,
                   use_steps: np.ndarray | None = None) -> Motion:
    """The direction and speed of the ego's motion in its own frame.

    Args:
        poses: ``(T, 4, 4)`` ``world_from_ego`` per frame.
        timestamps_ns: ``(T,)`` int64 nanoseconds; steps whose time does not increase are skipped.
        use_steps: optional ``(T - 1,)`` bool, the steps ``i -> i + 1`` to use (e.g. both poses
            rigid); default all.

    Returns:
        a :class:`Motion`: ``forward`` when the moving steps' median heading is within
        :data:`MAX_HEADING_DEG` of +x and their median climb within :data:`MAX_CLIMB_DEG`.
    """
    disp = ego_displacements(poses)
    dt = np.diff(np.asarray(timestamps_ns, dtype=np.int64)).astype(np.float64) * 1e-9
    valid = dt > 0
    if use_steps is not None:
        valid &= np.asarray(use_steps, dtype=bool)
    steps = int(valid.sum())
    if steps == 0:
        return Motion(status="unknown", steps=0, moving_steps=0)
    speed = np.linalg.norm(disp, axis=1) / np.where(valid, dt, 1.0)
    moving = valid & (speed > MIN_SPEED_MPS)
    n_moving = int(moving.sum())
    if n_moving == 0:
        return Motion(status="not moving", steps=steps, moving_steps=0,
                      speed_median_mps=float(np.median(speed[valid])),
                      speed_max_mps=float(speed[valid].max()))
    d = disp[moving]
    bev = np.hypot(d[:, 0], d[:, 1])
    heading = np.arctan2(d[:, 1], d[:, 0])
    unit = np.column_stack([np.cos(heading), np.sin(heading)])
    consistency = float(np.linalg.norm(unit.mean(axis=0)))
    heading_deg = circular_median_deg(heading)
    climb_deg = float(np.degrees(np.median(np.arctan2(d[:, 2], bev))))
    if abs(climb_deg) > MAX_CLIMB_DEG:
        status = "wrong direction"
    elif consistency < MIN_MOTION_CONSISTENCY:
        status = "no direction"
    elif abs(heading_deg) > MAX_HEADING_DEG:
        status = "wrong direction"
    else:
        status = "forward"
    return Motion(status=status, steps=steps, moving_steps=n_moving, heading_deg=heading_deg,
                  climb_deg=climb_deg, consistency=consistency,
                  axis=_axis_name(heading_deg, climb_deg),
                  speed_median_mps=float(np.median(speed[moving])),
                  speed_max_mps=float(speed[moving].max()))


def frame_timing(timestamps_ns: np.ndarray) -> Timing:
    """Frame intervals of ``(T,)`` int64 nanosecond timestamps (see :class:`Timing`)."""
    ts = np.asarray(timestamps_ns, dtype=np.int64).reshape(-1)
    dt = np.diff(ts).astype(np.float64) * 1e-9
    bad = np.flatnonzero(dt <= 0)
    pos = dt[dt > 0]
    if len(pos) == 0:
        return Timing(len(ts), None, None, len(bad), int(bad[0]) if len(bad) else None, 0, None)
    median = float(np.median(pos))
    gap = dt > GAP_FACTOR * median
    return Timing(
        num_frames=len(ts), dt_median_s=median, dt_max_s=float(dt.max()),
        non_increasing=len(bad), first_non_increasing=int(bad[0]) if len(bad) else None,
        gaps=int(gap.sum()), worst_gap=int(np.argmax(dt)) if gap.any() else None,
    )


def non_rigid_frames(poses: np.ndarray, atol: float = POSE_ATOL) -> np.ndarray:
    """Indices of the ``(T, 4, 4)`` poses that are not rigid: ``(K,) int64``.

    Rigid: finite, ``R^T R = I`` and ``det R = +1`` within ``atol``, bottom row ``(0, 0, 0, 1)``.
    """
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    finite = np.isfinite(p).all(axis=(1, 2))
    p = np.where(finite[:, None, None], p, 0.0)
    r = p[:, :3, :3]
    ortho = np.abs(np.einsum("tji,tjk->tik", r, r) - np.eye(3)).max(axis=(1, 2)) <= atol
    det = np.abs(np.linalg.det(r) - 1.0) <= atol
    bottom = np.abs(p[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1) <= atol
    return np.flatnonzero(~(finite & ortho & det & bottom))


def gt_point_counts(frame: Any) -> tuple[np.ndarray, str]:
    """``((M,) int64, how)``: points inside each ground-truth box of ``frame``.

    The source's own counts (``frame.meta["gt_num_points"]``, when present, one per box and none
    negative) come first (``how = "source"``); else points in the upright 3-D box when the boxes
    have ``z`` and ``h`` (``"3d"``), else in the BEV rectangle (``"bev"``).
    """
    from oyster.data.sources.base import count_points_in_boxes

    gt = frame.gt
    known = frame.meta.get("gt_num_points")
    if known is not None:
        known = np.asarray(known).reshape(-1)
        if len(known) == len(gt) and not np.any(known < 0):
            return known.astype(np.int64), "source"
    if gt.z is not None and gt.h is not None:
        boxes = np.column_stack([gt.x, gt.y, gt.z, gt.l, gt.w, gt.h, gt.yaw])
        return count_points_in_boxes(frame.points, boxes), "3d"
    from oyster.geometry import points_in_boxes

    if len(gt) == 0 or len(frame.points) == 0:
        return np.zeros(len(gt), np.int64), "bev"
    inside = np.asarray(points_in_boxes(frame.points[:, :2], gt.bev))
    return inside.sum(axis=0).astype(np.int64), "bev"


# --------------------------------------------------------------------------- findings per check


def point_findings(p: PointStats, checked: int) -> list[Finding]:
    """Warn about empty frames."""
    if p.empty_frames:
        return [Finding(WARNING, "points", f"{p.empty_frames} of {checked} checked frames have "
                        "no points")]
    return []


def ground_findings(g: Ground) -> list[Finding]:
    """Road height and tilt against :data:`GROUND_WARN_HEIGHT_M` … :data:`GROUND_ERROR_TILT_DEG`."""
    if g.tried == 0:
        return []
    if g.fitted == 0 or g.height_m is None or g.tilt_deg is None:
        return [Finding(ERROR, "ground", f"no road plane found in any of the {g.tried} checked "
                        "frames (fewer than 50 returns 5-30 m from the origin, or none level): "
                        "points not in metres, or not in the ego frame (x forward, z up)?")]
    out = []
    h = g.height_m
    if abs(h) > GROUND_WARN_HEIGHT_M:
        where = "above" if h > 0 else "below"
        hint = ("the ego origin must be on the road below the sensor, i.e. "
                "ego_from_sensor[2, 3] = the sensor's height above the road: shift the points' z "
                f"by {-h:+.2f} m and the poses by the same ego_from_sensor (docs/byod.md)")
        out.append(Finding(ERROR if abs(h) > GROUND_ERROR_HEIGHT_M else WARNING, "ground",
                           f"the road is {abs(h):.2f} m {where} the ego origin (median of "
                           f"{g.fitted} frames; expected 0 ± {GROUND_WARN_HEIGHT_M:.2f} m): "
                           + hint))
    if g.tilt_deg > GROUND_WARN_TILT_DEG:
        out.append(Finding(ERROR if g.tilt_deg > GROUND_ERROR_TILT_DEG else WARNING, "ground",
                           f"the road is tilted {g.tilt_deg:.1f}° against the ego x-y plane "
                           f"(median of {g.fitted} frames; expected level within "
                           f"{GROUND_WARN_TILT_DEG:.1f}°): the sensor's mounting rotation "
                           "(roll / pitch in ego_from_sensor) is missing"))
    return out


def motion_findings(m: Motion) -> list[Finding]:
    """An error when the ego does not move along +x; warnings for directionless or fast motion."""
    out = []
    if m.status == "wrong direction":
        out.append(Finding(ERROR, "motion",
                           f"the ego moves along {m.axis} of its own frame (median heading "
                           f"{m.heading_deg:+.0f}°, climb {m.climb_deg:+.0f}° over "
                           f"{m.moving_steps} moving steps), expected +x within "
                           f"{MAX_HEADING_DEG:.0f}°: sensor axes swapped? The ego frame is x "
                           "forward, y left, z up: put the mounting rotation in ego_from_sensor "
                           "and apply it to points and poses"))
    elif m.status == "no direction":
        out.append(Finding(WARNING, "motion",
                           f"the ego's {m.moving_steps} moving steps point every way in its own "
                           f"frame (consistency {m.consistency:.2f} < "
                           f"{MIN_MOTION_CONSISTENCY}): pose jitter, or poses that do not "
                           "belong to the frames?"))
    if (m.speed_median_mps is not None and m.moving_steps
            and m.speed_median_mps > MAX_SPEED_MPS):
        out.append(Finding(WARNING, "motion",
                           f"median speed {m.speed_median_mps:.0f} m/s (> {MAX_SPEED_MPS:.0f}): "
                           "pose translations not in metres, or timestamps not in nanoseconds?"))
    return out


def timing_findings(t: Timing, timestamps_ns: np.ndarray | None = None) -> list[Finding]:
    """An error for non-increasing timestamps; warnings for an odd frame interval and gaps."""
    out = []
    if t.non_increasing:
        i = t.first_non_increasing
        shown = ""
        if timestamps_ns is not None and i is not None:
            shown = f" ({int(timestamps_ns[i])} then {int(timestamps_ns[i + 1])})"
        out.append(Finding(ERROR, "time",
                           f"timestamps do not strictly increase at {t.non_increasing} frame "
                           f"pair(s), first at frames {i} and {i + 1}{shown}: duplicated or "
                           "unsorted sweeps"))
    if t.dt_median_s is not None and not (MIN_FRAME_INTERVAL_S <= t.dt_median_s
                                          <= MAX_FRAME_INTERVAL_S):
        out.append(Finding(WARNING, "time",
                           f"median frame interval {_fmt_seconds(t.dt_median_s)} is outside "
                           f"{_fmt_seconds(MIN_FRAME_INTERVAL_S)}-"
                           f"{_fmt_seconds(MAX_FRAME_INTERVAL_S)}: timestamps must be int64 "
                           "nanoseconds"))
    if t.gaps and t.worst_gap is not None and t.dt_max_s is not None:
        out.append(Finding(WARNING, "time",
                           f"{t.gaps} gap(s) longer than {GAP_FACTOR:g}× the median frame "
                           f"interval; the longest, {_fmt_seconds(t.dt_max_s)}, between frames "
                           f"{t.worst_gap} and {t.worst_gap + 1}: dropped sweeps?"))
    return out


def pose_findings(bad: np.ndarray, num_frames: int) -> list[Finding]:
    """An error naming the frames whose pose is not rigid."""
    if len(bad) == 0:
        return []
    shown = ", ".join(str(int(i)) for i in bad[:10]) + (", …" if len(bad) > 10 else "")
    return [Finding(ERROR, "poses", f"{len(bad)} of {num_frames} poses are not rigid (R^T R = I "
                    f"and det R = +1 within {POSE_ATOL:g}), frame(s) {shown}")]


def gt_findings(g: GTStats) -> list[Finding]:
    """Warn when few near ground-truth boxes hold a point (:data:`MIN_GT_WITH_POINTS`)."""
    if g.near and g.near_with_points / g.near < MIN_GT_WITH_POINTS:
        share = 100.0 * g.near_with_points / g.near
        return [Finding(WARNING, "gt",
                        f"only {share:.0f} % of the {g.near} ground-truth boxes within "
                        f"{GT_NEAR_RANGE_M:.0f} m hold a point (expected >= "
                        f"{100 * MIN_GT_WITH_POINTS:.0f} %): boxes and points in different "
                        "frames, or another yaw / z convention?")]
    return []


# ------------------------------------------------------------------------------ one log


def _first_line(exc: Exception) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


@dataclass
class _FrameStats:
    """What one checked frame contributes to its log's report."""

    num_points: int
    beams: np.ndarray
    height: float | None
    tilt: float | None
    gt_counts: np.ndarray | None = None
    gt_near: np.ndarray | None = None
    gt_labels: list[str] | None = None
    counted: str | None = None


def frame_stats(frame: Any) -> _FrameStats:
    """Points, beams, road plane and ground-truth counts of one frame."""
    from oyster.geometry.plane import fit_road_plane

    beam = np.asarray(frame.beam)
    plane = fit_road_plane(frame.points) if len(frame.points) else None
    s = _FrameStats(num_points=len(frame.points), beams=np.unique(beam[beam >= 0]),
                    height=None if plane is None else plane.height,
                    tilt=None if plane is None else plane.tilt_deg)
    if frame.gt is not None:
        s.gt_counts, s.counted = gt_point_counts(frame)
        s.gt_near = np.hypot(frame.gt.x, frame.gt.y) <= GT_NEAR_RANGE_M
        labels = frame.gt.label
        s.gt_labels = ([""] * len(frame.gt) if labels is None
                       else ["" if x is None else str(x) for x in labels])
    return s


def _point_stats(stats: list[_FrameStats]) -> PointStats:
    n = np.array([s.num_points for s in stats], dtype=np.int64)
    beams = np.unique(np.concatenate([s.beams for s in stats])) if stats else np.zeros(0)
    return PointStats(min=int(n.min()), median=float(np.median(n)), max=int(n.max()),
                      empty_frames=int((n == 0).sum()), beams=len(beams),
                      beam_min=int(beams.min()) if len(beams) else None,
                      beam_max=int(beams.max()) if len(beams) else None)


def _ground(stats: list[_FrameStats]) -> Ground:
    fits = [(s.height, s.tilt) for s in stats if s.height is not None]
    tried = sum(1 for s in stats if s.num_points)
    if not fits:
        return Ground(None, None, None, None, 0, tried)
    h, t = np.array(fits, dtype=np.float64).T
    return Ground(height_m=float(np.median(h)), tilt_deg=float(np.median(t)),
                  height_min_m=float(h.min()), height_max_m=float(h.max()), fitted=len(fits),
                  tried=tried)


def _gt_stats(stats: list[_FrameStats]) -> GTStats | None:
    with_gt = [s for s in stats if s.gt_counts is not None]
    if not with_gt:
        return None
    per_frame = np.array([len(s.gt_counts) for s in with_gt])
    counts = np.concatenate([s.gt_counts for s in with_gt])
    near = np.concatenate([s.gt_near for s in with_gt]).astype(bool)
    labels = Counter(x for s in with_gt for x in s.gt_labels)
    how = sorted({s.counted for s in with_gt if len(s.gt_counts)}) or ["source"]
    return GTStats(frames=len(with_gt), boxes_mean=float(per_frame.mean()),
                   boxes_max=int(per_frame.max()), boxes=len(counts),
                   with_points=int((counts > 0).sum()), near=int(near.sum()),
                   near_with_points=int((counts[near] > 0).sum()),
                   labels=dict(sorted(labels.items())), counted="+".join(how))


def check_log(source: Source, log_id: str, frames: int = DEFAULT_FRAMES,
              progress: bool = False) -> LogReport:
    """Check one log of ``source``: poses and timestamps of every frame, points of ``frames``.

    Never raises for bad data: what the source cannot read (its own checks raise ``DataError``)
    becomes an error :class:`Finding` naming the frame.

    Args:
        source: the data source.
        log_id: one of ``source.log_ids()``.
        frames: how many evenly spaced frames to read points from (<= 0: every frame).
        progress: show a tqdm bar over the frames read.
    """
    from tqdm import tqdm

    report = LogReport(log_id=log_id)
    try:
        n = source.num_frames(log_id)
        ts = np.asarray(source.timestamps(log_id), dtype=np.int64)
        poses = np.asarray(source.poses(log_id), dtype=np.float64).reshape(-1, 4, 4)
    except DataError as exc:
        report.findings.append(Finding(ERROR, "source", _first_line(exc)))
        return report
    report.num_frames = n
    if n == 0:
        report.findings.append(Finding(WARNING, "points", "the log has no frames"))
        return report
    report.timing = frame_timing(ts)
    report.findings += timing_findings(report.timing, ts)
    bad = non_rigid_frames(poses)
    report.rigid_poses = len(poses) - len(bad)
    report.findings += pose_findings(bad, len(poses))
    good = np.ones(len(poses), bool)
    good[bad] = False
    # Motion from consecutive rigid poses only: a step touching a non-rigid pose is left out.
    report.motion = motion_heading(np.where(good[:, None, None], poses, np.eye(4)), ts,
                                   use_steps=good[1:] & good[:-1])
    report.findings += motion_findings(report.motion)

    report.frames_checked = sample_frames(n, frames)
    stats: list[_FrameStats] = []
    for i in tqdm(report.frames_checked, desc=f"check {log_id}", unit="frame", leave=False,
                  disable=not progress):
        try:
            stats.append(frame_stats(source.frame(log_id, i)))
        except DataError as exc:
            msg = _first_line(exc)
            prefix = "" if f"frame {i}" in msg else f"frame {i}: "
            report.findings.append(Finding(ERROR, "source", prefix + msg))
    if stats:
        report.points = _point_stats(stats)
        report.findings += point_findings(report.points, len(stats))
        report.ground = _ground(stats)
        report.findings += ground_findings(report.ground)
        report.gt = _gt_stats(stats)
        if report.gt is not None:
            report.findings += gt_findings(report.gt)
    return report


# ---------------------------------------------------------------------------------- printing


def _fmt_seconds(s: float) -> str:
    if s >= 1.0:
        return f"{s:.2f} s"
    if s >= 1e-3:
        return f"{s * 1e3:.1f} ms"
    return f"{s * 1e6:.1f} µs"


def _line(name: str, text: str) -> str:
    return f"  {name:<8} {text}"


def format_report(r: LogReport) -> str:
    """The doctor's block for one log: one line per check, then its findings, then its status."""
    head = f"log {r.log_id}"
    if r.num_frames is not None:
        head += f": {r.num_frames} frames, {len(r.frames_checked)} checked"
    lines = [head]
    if r.points is not None:
        p = r.points
        lines.append(_line("points", f"{p.min:,} / {p.median:,.0f} / {p.max:,} per frame "
                                     "(min / median / max)"))
        lines.append(_line("beams", f"{p.beams} beam ids ({p.beam_min}-{p.beam_max})" if p.beams
                           else "none (beam = -1): ray dropping keeps every point"))
    if r.ground is not None:
        g = r.ground
        if g.height_m is not None and g.tilt_deg is not None:
            lines.append(_line("ground", f"height {g.height_m:+.3f} m, tilt {g.tilt_deg:.2f}° "
                                         f"(median of {g.fitted} of {g.tried} frames; "
                                         f"range {g.height_min_m:+.3f}..{g.height_max_m:+.3f} m)"))
        elif g.tried:
            lines.append(_line("ground", f"no road plane in {g.tried} frames"))
    if r.motion is not None:
        lines.append(_line("motion", _motion_text(r.motion)))
    if r.timing is not None:
        lines.append(_line("time", _timing_text(r.timing)))
    if r.rigid_poses is not None and r.num_frames is not None:
        lines.append(_line("poses", f"{r.rigid_poses} of {r.num_frames} rigid"))
    if r.gt is not None:
        lines.append(_line("gt", _gt_text(r.gt)))
    elif r.points is not None:
        lines.append(_line("gt", "none"))
    for f in r.findings:
        lines.append(f"  {f.severity.upper():<8} {f.check}: {f.message}")
    lines.append(_line("status", {"ok": "ok", "warnings": "warnings",
                                  "errors": "ERRORS"}[r.status]))
    return "\n".join(lines)


def _motion_text(m: Motion) -> str:
    if m.status == "unknown":
        return "unknown (fewer than two frames with increasing timestamps)"
    if m.status == "not moving":
        return (f"not moving (all {m.steps} steps under {MIN_SPEED_MPS} m/s; max "
                f"{m.speed_max_mps:.2f} m/s)")
    what = {"forward": "forward (+x)", "wrong direction": f"along {m.axis}",
            "no direction": "no consistent direction"}[m.status]
    return (f"{what}: heading {m.heading_deg:+.1f}°, climb {m.climb_deg:+.1f}°, speed "
            f"{m.speed_median_mps:.1f} m/s median ({m.speed_max_mps:.1f} max), moving in "
            f"{m.moving_steps} of {m.steps} steps")


def _timing_text(t: Timing) -> str:
    if t.dt_median_s is None:
        return f"{t.num_frames} frame(s), no frame interval"
    order = ("strictly increasing" if not t.non_increasing
             else f"{t.non_increasing} non-increasing step(s)")
    gaps = "no gaps" if not t.gaps else f"{t.gaps} gap(s), longest {_fmt_seconds(t.dt_max_s)}"
    return (f"dt {_fmt_seconds(t.dt_median_s)} median ({1.0 / t.dt_median_s:.1f} Hz), "
            f"{order}, {gaps}")


def _gt_text(g: GTStats) -> str:
    share = f"{100.0 * g.with_points / g.boxes:.0f} %" if g.boxes else "-"
    near = (f"{100.0 * g.near_with_points / g.near:.0f} % of {g.near} within "
            f"{GT_NEAR_RANGE_M:.0f} m" if g.near else f"none within {GT_NEAR_RANGE_M:.0f} m")
    labels = ", ".join(f"{k or '(no label)'} {v}" for k, v in g.labels.items()) or "no boxes"
    return (f"{g.boxes_mean:.1f} boxes per frame (max {g.boxes_max}), {share} hold points "
            f"({near}); {labels}")


def format_verdict(reports: list[LogReport]) -> str:
    """``"N logs checked: X ok, Y with warnings, Z with errors"``."""
    c = Counter(r.status for r in reports)
    noun = "log" if len(reports) == 1 else "logs"
    return (f"{len(reports)} {noun} checked: {c['ok']} ok, {c['warnings']} with warnings, "
            f"{c['errors']} with errors")


def _json_ready(value: Any) -> Any:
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


def thresholds() -> dict[str, float]:
    """The module's thresholds by name (written into the JSON summary)."""
    names = ("GROUND_WARN_HEIGHT_M", "GROUND_ERROR_HEIGHT_M", "GROUND_WARN_TILT_DEG",
             "GROUND_ERROR_TILT_DEG", "MIN_SPEED_MPS", "MAX_HEADING_DEG", "MAX_CLIMB_DEG",
             "MIN_MOTION_CONSISTENCY", "MAX_SPEED_MPS", "GAP_FACTOR", "MIN_FRAME_INTERVAL_S",
             "MAX_FRAME_INTERVAL_S", "POSE_ATOL", "GT_NEAR_RANGE_M", "MIN_GT_WITH_POINTS")
    return {n.lower(): float(globals()[n]) for n in names}


def summary(source_name: str, reports: list[LogReport], frames: int) -> dict[str, Any]:
    """The machine-readable report: source, per-log reports, counts by status, thresholds."""
    c = Counter(r.status for r in reports)
    return {"source": source_name, "frames": frames,
            "summary": {"logs": len(reports), "ok": c["ok"], "warnings": c["warnings"],
                        "errors": c["errors"]},
            "thresholds": thresholds(), "logs": [r.to_dict() for r in reports]}


# ---------------------------------------------------------------------------------- command


def check(
    config: str | None = None,
    log: list[str] | None = None,
    frames: int = DEFAULT_FRAMES,
    out: str | None = None,
    progress: bool = True,
) -> list[LogReport]:
    """Check a data source's logs before training: ground at z = 0, ego moving along +x, ...

    For each log: points per frame, beam ids, the road plane's height and tilt (must be 0 and
    level), the direction of the ego's motion in its own frame (must be +x), speed, timestamps
    (strictly increasing, frame interval, gaps), pose rigidity, and ground truth (boxes per frame,
    share holding points, class names). Poses and timestamps are read for every frame, points
    for ``--frames`` evenly spaced ones. Prints one block per log and a verdict line; exits
    non-zero when a log has an error (thresholds: ``oyster.commands.check``, docs/byod.md).

    The data source is the config's ``data.init_args.source`` (with no ``--config``, the built-in
    synthetic world).

    Args:
        config: experiment config (YAML).
        log: log id(s) to check (repeatable; default: every log of the source).
        frames: frames per log whose points are checked, evenly spaced (0: all).
        out: also write the report as JSON to this path.
        progress: show a progress bar over the frames read.

    Returns:
        one :class:`LogReport` per log.
    """
    from oyster.atomic import atomic_write_text
    from oyster.config import load_config, source_spec
    from oyster.data.sources.base import SourceSpec, build_source

    spec = source_spec(load_config(config)) if config else SourceSpec()
    source = build_source(spec)
    ids = list(log) if log else source.log_ids()
    for log_id in ids:
        source.check_log(log_id)
    each = "all frames" if frames <= 0 else f"up to {frames} frames each"
    print(f"oyster check: {spec.name} source, {len(ids)} log(s), {each}\n")
    reports = []
    for log_id in ids:
        report = check_log(source, log_id, frames=frames, progress=progress)
        print(format_report(report) + "\n", flush=True)
        reports.append(report)
    print(format_verdict(reports))
    if out is not None:
        text = json.dumps(summary(spec.name, reports, frames), indent=2, allow_nan=False)
        print(f"wrote {atomic_write_text(Path(out), text + chr(10))}")
    failed = [r.log_id for r in reports if r.status == "errors"]
    if failed:
        shown = ", ".join(repr(x) for x in failed[:5]) + (", …" if len(failed) > 5 else "")
        raise CheckFailed(f"{len(failed)} of {len(reports)} log(s) have serious problems: "
                          f"{shown} (see the ERROR lines above)")
    return reports
