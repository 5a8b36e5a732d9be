"""Bidirectional tracking of a log and the temporal consistency score m̃ of every box.

Tracking runs in one fixed frame, the *log frame*: the world frame moved so that the ego at the
log's first frame is the origin (``log_from_ego_t = inv(world_from_ego_0) @ world_from_ego_t``).
It is a world frame (a parked car stays still while the ego drives by) whose coordinates stay small,
so the float64 state and the float32 IoU inside NMS keep full precision even for UTM-sized poses.

The tracker runs forward and backward in time over the same boxes; each box gets
``m̃ = max(m_forward, m_backward)`` and the id of the *forward* tracklet it joined or started (the
forward pass is the canonical identity used by refinement and the pictures).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from oyster.errors import ConfigError, DataError
from oyster.geometry.transforms import invert_rigid, se2_from_se3, wrap_angle
from oyster.structures import Boxes
from oyster.tracking.greedy import OnlineTracker, TrackingResult


@dataclass(frozen=True)
class LogTracks:
    """Both tracking passes over one log.

    Attributes:
        forward, backward: the two :class:`TrackingResult` (backward's per-frame lists are in the
            log's frame order too; its tracklets are reported with ascending frame indices).
        consistency: per frame ``(D_t,) float32`` m̃ = max of the two directions.
        track_id: per frame ``(D_t,) int64`` forward track id of each box.
        world_from_log: ``(4, 4) float64`` pose of the log frame (= ``poses[0]``); tracklet boxes
            are in the log frame.
    """

    forward: TrackingResult
    backward: TrackingResult
    consistency: list[np.ndarray]
    track_id: list[np.ndarray]
    world_from_log: np.ndarray


def build_tracker(tracker: str | OnlineTracker | Any = "greedy", **params: Any) -> Any:
    """A tracker object from a ``TRACKERS`` name and its parameters, or the object itself."""
    if isinstance(tracker, str):
        from oyster.registry import TRACKERS

        try:
            return TRACKERS.build(tracker, **params)
        except TypeError as exc:
            raise ConfigError(f"tracker {tracker!r}: bad parameters {params}: {exc}") from exc
    if params:
        raise ConfigError("tracker parameters are only accepted with a tracker name")
    if not hasattr(tracker, "track"):
        raise ConfigError(f"a tracker needs a .track(frames_bev) method, got {tracker!r}")
    return tracker


def to_log_frame(boxes_per_frame: Sequence[Boxes], poses: np.ndarray,
                 log_id: str = "") -> list[np.ndarray]:
    """Move each frame's ego-frame boxes into the log frame.

    Args:
        boxes_per_frame: ``T`` ``Boxes`` in their frame's ego frame.
        poses: ``(T, 4, 4)`` float64 ``world_from_ego`` per frame.
        log_id: only used in error messages.

    Returns:
        ``T`` arrays ``(D_t, 5) float64`` ``x, y, l, w, yaw`` in the log frame.
    """
    where = f"log {log_id!r}" if log_id else "log"
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise DataError(f"{where}: poses must have shape (T, 4, 4), got {poses.shape}")
    if len(poses) != len(boxes_per_frame):
        raise DataError(
            f"{where}: {len(boxes_per_frame)} frames of boxes but {len(poses)} poses"
        )
    for t, boxes in enumerate(boxes_per_frame):
        if not isinstance(boxes, Boxes):
            raise DataError(f"{where}, frame {t}: expected Boxes, got {type(boxes).__name__}")
    bad = np.flatnonzero(~_rigid_poses(poses))
    if len(bad):
        raise DataError(f"{where}, frame {int(bad[0])}: pose is not a rigid world_from_ego matrix")
    if len(poses) == 0:
        return []
    # all frames at once: log_from_ego_t = inv(world_from_ego_0) @ world_from_ego_t, its SE(2) part
    rel = np.einsum("ij,tjk->tik", invert_rigid(poses[0]), poses)
    yaw = np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    counts = [len(b) for b in boxes_per_frame]
    bev = np.concatenate([b.bev for b in boxes_per_frame]).astype(np.float64).reshape(-1, 5)
    frame = np.repeat(np.arange(len(poses)), counts)
    cf, sf = c[frame], s[frame]
    out = np.empty_like(bev)
    out[:, 0] = bev[:, 0] * cf - bev[:, 1] * sf + rel[frame, 0, 3]
    out[:, 1] = bev[:, 0] * sf + bev[:, 1] * cf + rel[frame, 1, 3]
    out[:, 2:4] = bev[:, 2:4]
    out[:, 4] = wrap_angle(bev[:, 4] + np.arctan2(s, c)[frame])
    return np.split(out, np.cumsum(counts)[:-1])


def _rigid_poses(poses: np.ndarray, atol: float = 1e-4) -> np.ndarray:
    """``(T,) bool``: :func:`oyster.geometry.transforms.is_rigid` of each ``(4, 4)`` pose, batched.

    The same tests with the same tolerances (finite; ``R Rᵀ`` close to ``I``; ``det R`` within
    ``atol`` of 1; bottom row close to ``[0, 0, 0, 1]``), one vectorised pass instead of ~100 µs
    of scalar numpy per frame. A test checks it against ``is_rigid``.
    """
    finite = np.isfinite(poses).all(axis=(1, 2))
    safe = np.where(finite[:, None, None], poses, 0.0)
    rot = safe[:, :3, :3]
    ortho = np.isclose(np.einsum("tij,tkj->tik", rot, rot), np.eye(3), atol=atol).all(axis=(1, 2))
    det = np.abs(np.linalg.det(rot) - 1.0) < atol if len(rot) else np.zeros(0, bool)
    bottom = np.isclose(safe[:, 3], [0.0, 0.0, 0.0, 1.0], atol=atol).all(axis=1)
    return finite & ortho & det & bottom


def track_log(
    boxes_per_frame: Sequence[Boxes],
    poses: np.ndarray,
    tracker: str | OnlineTracker | Any = "greedy",
    log_id: str = "",
    **params: Any,
) -> LogTracks:
    """Track a log forward and backward in time.

    Args:
        boxes_per_frame: ``T`` ``Boxes`` (ego frame of each frame), any of them may be empty.
        poses: ``(T, 4, 4)`` float64 ``world_from_ego``.
        tracker: a ``TRACKERS`` name (``"greedy"``, ``"hungarian"``) or a tracker object.
        log_id: only used in error messages.
        **params: the tracker's parameters (see :class:`OnlineTracker`).

    Returns:
        :class:`LogTracks`: both passes, m̃ and forward ids per box, tracklets in the log frame.
    """
    return track_logs([(boxes_per_frame, poses)], tracker, [log_id], **params)[0]


def track_logs(
    logs: Sequence[tuple[Sequence[Boxes], np.ndarray]],
    tracker: str | OnlineTracker | Any = "greedy",
    log_ids: Sequence[str] | None = None,
    **params: Any,
) -> list[LogTracks]:
    """Track several logs, each forward and backward, in one lock-step run.

    The result for each log is exactly :func:`track_log`'s on it alone (each log in its own log
    frame; no pair, match or suppression crosses logs or directions). A tracker with
    ``track_many`` (the built-in ones) then runs one set of vectorised steps for all ``2 L``
    sequences, so the fixed numpy cost of a step is paid once per step for all logs instead of once
    per log: the refine step tracks its logs this way.

    Args:
        logs: per log, ``(boxes_per_frame, poses)`` as in :func:`track_log` (lengths may differ).
        tracker, **params: as in :func:`track_log`.
        log_ids: per log, its id for error messages (None: none).

    Returns:
        one :class:`LogTracks` per log, in order.
    """
    trk = build_tracker(tracker, **params)
    ids = [""] * len(logs) if log_ids is None else list(log_ids)
    if len(ids) != len(logs):
        raise DataError(f"track_logs: {len(logs)} logs but {len(ids)} log ids")
    frames = [to_log_frame(boxes, poses, lid)
              for (boxes, poses), lid in zip(logs, ids, strict=True)]
    orders = [np.arange(len(f)) for f in frames]
    if hasattr(trk, "track_many"):  # every log and direction in one vectorised state
        seqs = [s for f in frames for s in (f, f[::-1])]
        fids = [o for order in orders for o in (order, order[::-1])]
        res = trk.track_many(seqs, fids)
        passes = [(res[2 * k], res[2 * k + 1]) for k in range(len(frames))]
    else:
        passes = [(trk.track(f, o), trk.track(f[::-1], o[::-1]))
                  for f, o in zip(frames, orders, strict=True)]
    out = []
    for (fwd, bwd_rev), (_, poses) in zip(passes, logs, strict=True):
        bwd = TrackingResult(bwd_rev.consistency[::-1], bwd_rev.track_id[::-1],
                             bwd_rev.tracklets)
        m = [np.maximum(a, b) for a, b in zip(fwd.consistency, bwd.consistency, strict=True)]
        poses = np.asarray(poses, dtype=np.float64)
        origin = poses[0].copy() if len(fwd.consistency) else np.eye(4)
        out.append(LogTracks(fwd, bwd, m, list(fwd.track_id), origin))
    return out


def temporal_consistency(
    boxes_per_frame: Sequence[Boxes],
    poses: np.ndarray,
    tracker: str | OnlineTracker | Any = "greedy",
    **params: Any,
) -> list[Boxes]:
    """The same boxes per frame (ego frame, unchanged) with ``track_id`` and ``consistency`` filled.

    ``consistency`` is m̃ = max(forward m_t, backward m_t), the length of the tracklet a box joined
    before it joined (0 when it started one); ``track_id`` is its forward tracklet's id (unique in
    the log). See :func:`track_log` for the arguments and for the tracklets themselves.
    """
    return attach_tracks(boxes_per_frame, track_log(boxes_per_frame, poses, tracker, **params))


def filled_in_boxes(tracks: LogTracks, poses: np.ndarray) -> list[Boxes]:
    """Per frame, the boxes the forward tracklets extrapolated where their detection was missed.

    A forward tracklet's steps with ``detection == -1`` lie between two of its detections (later
    extrapolations are dropped, see :class:`~oyster.tracking.types.Tracklet`): the paper's "with
    unsupervised tracking, we fill in missed detections". Each becomes a box in its frame's ego
    frame with ``track_id`` the tracklet's id, ``consistency`` the tracklet's length before that
    step (as ``m_t`` of a matched box) and ``score`` the tracklet's confidence after it.

    Args:
        tracks: :func:`track_log`'s result for the log.
        poses: ``(T, 4, 4) float64`` ``world_from_ego`` of the log's frames (those it was tracked
            with).

    Returns:
        ``T`` ``Boxes`` (columns ``x, y, l, w, yaw, score, track_id, consistency``), many empty.
    """
    poses = np.asarray(poses, dtype=np.float64)
    t_total = len(tracks.track_id)
    per_frame: list[list[np.ndarray]] = [[] for _ in range(t_total)]
    for tr in tracks.forward.tracklets:
        gap = np.flatnonzero(tr.detection < 0)
        gap = gap[gap > 0]  # a tracklet starts with a detection; be safe
        for i in gap:
            per_frame[int(tr.frames[i])].append(np.array(
                [*tr.bev[i], tr.confidence[i], tr.track_id, tr.length[i - 1]], dtype=np.float64))
    out = []
    for t, rows in enumerate(per_frame):
        if not rows:
            out.append(Boxes.empty(["score", "track_id", "consistency"]))
            continue
        a = np.stack(rows)
        log_boxes = Boxes.from_bev(a[:, :5], score=np.clip(a[:, 5], 0.0, 1.0),
                                   track_id=a[:, 6].astype(np.int64),
                                   consistency=a[:, 7].astype(np.float32))
        # The exact inverse of to_log_frame's SE(2) move of frame t into the log frame.
        log_from_ego = se2_from_se3(invert_rigid(tracks.world_from_log) @ poses[t])
        out.append(log_boxes.transform(invert_rigid(log_from_ego)))
    return out


def with_filled_in(boxes_per_frame: Sequence[Boxes], tracks: LogTracks,
                   poses: np.ndarray) -> list[Boxes]:
    """Each frame's boxes followed by :func:`filled_in_boxes` of that frame."""
    return [Boxes.concatenate([b, f]) for b, f in
            zip(boxes_per_frame, filled_in_boxes(tracks, poses), strict=True)]


def attach_tracks(boxes_per_frame: Sequence[Boxes], tracks: LogTracks) -> list[Boxes]:
    """``boxes_per_frame`` with the ``track_id`` and ``consistency`` columns of ``tracks``."""
    if len(tracks.track_id) != len(boxes_per_frame):
        raise DataError(f"{len(boxes_per_frame)} frames of boxes but tracks of "
                        f"{len(tracks.track_id)} frames")
    return [
        b.with_columns(track_id=tid, consistency=m)
        for b, tid, m in zip(boxes_per_frame, tracks.track_id, tracks.consistency, strict=True)
    ]
