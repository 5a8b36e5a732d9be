"""One log through the data doctor: :func:`check_log` reads a source's log and fills its report.

Poses and timestamps of every frame are measured (cheap), points of a few evenly spaced frames;
what the source refuses to read becomes an error finding instead of an exception.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from oyster.data.diagnostics.findings import (
    ground_findings,
    gt_findings,
    motion_findings,
    point_findings,
    pose_findings,
    timing_findings,
)
from oyster.data.diagnostics.measures import (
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
    PointStats,
)
from oyster.data.diagnostics.thresholds import DEFAULT_FRAMES, GT_NEAR_RANGE_M
from oyster.data.sources.base import Source
from oyster.errors import DataError
from oyster.geometry.plane import fit_road_plane


def _first_line(exc: Exception) -> str:
    """The first line of an exception's message (its type's name when the message is empty)."""
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


@dataclass
class _FrameStats:
    """What one checked frame contributes to its log's report.

    Attributes:
        num_points: points of the frame.
        beams: ``(B,)`` its distinct beam ids ``>= 0``.
        height, tilt: its road plane's height at the origin (metres) and tilt (degrees), None
            without a road plane.
        gt_counts: ``(M,) int64`` points per ground-truth box, None without ground truth.
        gt_near: ``(M,) bool``, boxes within ``GT_NEAR_RANGE_M`` of the ego (BEV, by centre).
        gt_labels: ``M`` class names (``""`` for none).
        counted: how ``gt_counts`` were obtained (``source``, ``3d`` or ``bev``).
    """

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
    """Points per frame and beam ids over the checked frames (``stats`` not empty)."""
    n = np.array([s.num_points for s in stats], dtype=np.int64)
    beams = np.unique(np.concatenate([s.beams for s in stats])) if stats else np.zeros(0)
    return PointStats(min=int(n.min()), median=float(np.median(n)), max=int(n.max()),
                      empty_frames=int((n == 0).sum()), beams=len(beams),
                      beam_min=int(beams.min()) if len(beams) else None,
                      beam_max=int(beams.max()) if len(beams) else None)


def _ground(stats: list[_FrameStats]) -> Ground:
    """Median road height and tilt over the checked frames with a road plane."""
    fits = [(s.height, s.tilt) for s in stats if s.height is not None]
    tried = sum(1 for s in stats if s.num_points)
    if not fits:
        return Ground(None, None, None, None, 0, tried)
    h, t = np.array(fits, dtype=np.float64).T
    return Ground(height_m=float(np.median(h)), tilt_deg=float(np.median(t)),
                  height_min_m=float(h.min()), height_max_m=float(h.max()), fitted=len(fits),
                  tried=tried)


def _gt_stats(stats: list[_FrameStats]) -> GTStats | None:
    """Ground-truth boxes, their points and labels over the checked frames; None without GT."""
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
    becomes an error :class:`~oyster.data.diagnostics.report.Finding` naming the frame.

    Args:
        source: the data source.
        log_id: one of ``source.log_ids()``.
        frames: how many evenly spaced frames to read points from (<= 0: every frame).
        progress: show a tqdm bar (on stderr) over the frames read.

    Returns:
        the log's :class:`~oyster.data.diagnostics.report.LogReport`.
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
