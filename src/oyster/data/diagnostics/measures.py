"""The data doctor's measurements: frame sampling, ego motion, timing, pose rigidity, GT points.

Pure numpy functions of a log's poses, timestamps and frames; judging the values is
:mod:`oyster.data.diagnostics.findings`' job.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from oyster import groundtruth
from oyster.data.diagnostics.report import Motion, Timing
from oyster.data.diagnostics.thresholds import (
    GAP_FACTOR,
    MAX_CLIMB_DEG,
    MAX_HEADING_DEG,
    MIN_MOTION_CONSISTENCY,
    MIN_SPEED_MPS,
    POSE_ATOL,
)
from oyster.geometry.transforms import is_rigid, wrap_angle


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
    med = mean + float(np.median(wrap_angle(a - mean)))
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
        a :class:`~oyster.data.diagnostics.report.Motion`: ``forward`` when the moving steps'
        median heading is within ``MAX_HEADING_DEG`` of +x and their median climb within
        ``MAX_CLIMB_DEG`` (:mod:`~oyster.data.diagnostics.thresholds`).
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
    """Frame intervals of ``(T,)`` int64 nanosecond timestamps.

    Returns:
        a :class:`~oyster.data.diagnostics.report.Timing` (intervals in seconds; every
        non-increasing pair counted, unlike :func:`oyster.data.sources.base.check_timestamps`,
        which raises at the first).
    """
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

    Rigid is :func:`oyster.geometry.transforms.is_rigid` (finite, orthonormal rotation with
    ``det R = +1`` and bottom row ``(0, 0, 0, 1)`` within ``atol``), the test every source's
    :func:`~oyster.data.sources.base.check_poses` applies.
    """
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    return np.array([i for i, pose in enumerate(p) if not is_rigid(pose, atol=atol)],
                    dtype=np.int64)


def gt_point_counts(frame: Any) -> tuple[np.ndarray, str]:
    """``((M,) int64, how)``: points inside each ground-truth box of ``frame``.

    The source's own counts (``frame.meta["gt_num_points"]``, when present, one per box and none
    negative) come first (``how = "source"``); else :func:`oyster.groundtruth.gt_point_counts`
    counts the frame's points in the upright 3-D box when the boxes have ``z`` and ``h``
    (``"3d"``), else in the BEV rectangle over every height (``"bev"``).
    """
    gt = frame.gt
    known = frame.meta.get("gt_num_points")
    if known is not None:
        known = np.asarray(known).reshape(-1)
        if len(known) == len(gt) and not np.any(known < 0):
            return known.astype(np.int64), "source"
    how = "3d" if gt.z is not None and gt.h is not None else "bev"
    return groundtruth.gt_point_counts(frame.points, gt), how
