"""The data doctor's judgements: the values of each check against the thresholds, as findings.

Each ``*_findings`` function turns one check's values (:mod:`oyster.data.diagnostics.report`)
into a list of :class:`~oyster.data.diagnostics.report.Finding`, every message one line that
says what is wrong and what to fix. Thresholds: :mod:`oyster.data.diagnostics.thresholds`.
"""

from __future__ import annotations

import numpy as np

from oyster.data.diagnostics.report import (
    ERROR,
    WARNING,
    Finding,
    Ground,
    GTStats,
    Motion,
    PointStats,
    Timing,
)
from oyster.data.diagnostics.thresholds import (
    GAP_FACTOR,
    GROUND_ERROR_HEIGHT_M,
    GROUND_ERROR_TILT_DEG,
    GROUND_WARN_HEIGHT_M,
    GROUND_WARN_TILT_DEG,
    GT_NEAR_RANGE_M,
    MAX_FRAME_INTERVAL_S,
    MAX_HEADING_DEG,
    MAX_SPEED_MPS,
    MIN_FRAME_INTERVAL_S,
    MIN_GT_WITH_POINTS,
    MIN_MOTION_CONSISTENCY,
    POSE_ATOL,
)


def format_seconds(s: float) -> str:
    """A duration in seconds as ``"1.50 s"``, ``"100.0 ms"`` or ``"12.0 µs"``."""
    if s >= 1.0:
        return f"{s:.2f} s"
    if s >= 1e-3:
        return f"{s * 1e3:.1f} ms"
    return f"{s * 1e6:.1f} µs"


def point_findings(p: PointStats, checked: int) -> list[Finding]:
    """Warn about empty frames (``checked``: how many frames ``p`` covers)."""
    if p.empty_frames:
        return [Finding(WARNING, "points", f"{p.empty_frames} of {checked} checked frames have "
                        "no points")]
    return []


def ground_findings(g: Ground) -> list[Finding]:
    """Road height and tilt against ``GROUND_WARN_HEIGHT_M`` … ``GROUND_ERROR_TILT_DEG``."""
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
    """An error for non-increasing timestamps; warnings for an odd frame interval and gaps.

    ``timestamps_ns``: the ``(T,)`` int64 timestamps ``t`` was computed from, to quote the first
    non-increasing pair (optional).
    """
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
                           f"median frame interval {format_seconds(t.dt_median_s)} is outside "
                           f"{format_seconds(MIN_FRAME_INTERVAL_S)}-"
                           f"{format_seconds(MAX_FRAME_INTERVAL_S)}: timestamps must be int64 "
                           "nanoseconds"))
    if t.gaps and t.worst_gap is not None and t.dt_max_s is not None:
        out.append(Finding(WARNING, "time",
                           f"{t.gaps} gap(s) longer than {GAP_FACTOR:g}× the median frame "
                           f"interval; the longest, {format_seconds(t.dt_max_s)}, between frames "
                           f"{t.worst_gap} and {t.worst_gap + 1}: dropped sweeps?"))
    return out


def pose_findings(bad: np.ndarray, num_frames: int) -> list[Finding]:
    """An error naming the frames whose pose is not rigid (``bad``: ``(K,)`` frame indices)."""
    if len(bad) == 0:
        return []
    shown = ", ".join(str(int(i)) for i in bad[:10]) + (", …" if len(bad) > 10 else "")
    return [Finding(ERROR, "poses", f"{len(bad)} of {num_frames} poses are not rigid (R^T R = I "
                    f"and det R = +1 within {POSE_ATOL:g}), frame(s) {shown}")]


def gt_findings(g: GTStats) -> list[Finding]:
    """Warn when few near ground-truth boxes hold a point (``MIN_GT_WITH_POINTS``)."""
    if g.near and g.near_with_points / g.near < MIN_GT_WITH_POINTS:
        share = 100.0 * g.near_with_points / g.near
        return [Finding(WARNING, "gt",
                        f"only {share:.0f} % of the {g.near} ground-truth boxes within "
                        f"{GT_NEAR_RANGE_M:.0f} m hold a point (expected >= "
                        f"{100 * MIN_GT_WITH_POINTS:.0f} %): boxes and points in different "
                        "frames, or another yaw / z convention?")]
    return []
