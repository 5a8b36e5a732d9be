"""Data types of the online tracker's output: one :class:`Tracklet` per track, one
:class:`TrackingResult` per tracking pass (see :mod:`oyster.tracking.greedy`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tracklet:
    """One tracklet of one tracking direction, in time order (ascending frame index).

    Attributes:
        track_id: id, unique within its tracking pass.
        frames: ``(L,) int64`` frame indices (positions in the log), ascending, consecutive.
        detection: ``(L,) int64`` index of the matched detection in that frame, ``-1`` where the box
            was extrapolated (a filled-in missed detection).
        bev: ``(L, 5) float64`` ``x, y, l, w, yaw`` in the tracking frame (metres, radians).
        confidence: ``(L,) float64`` tracklet confidence ``c`` after each step.
        length: ``(L,) int64`` tracklet length ``n`` after each step.
    """

    track_id: int
    frames: np.ndarray
    detection: np.ndarray
    bev: np.ndarray
    confidence: np.ndarray
    length: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def num_detections(self) -> int:
        """How many of its steps are matched detections."""
        return int(np.count_nonzero(self.detection >= 0))


@dataclass(frozen=True)
class TrackingResult:
    """The output of one tracking pass over a log.

    Attributes:
        consistency: per frame, ``(D_t,) float32`` temporal consistency ``m_t`` of each detection.
        track_id: per frame, ``(D_t,) int64`` id of the tracklet each detection joined or started.
        tracklets: every tracklet, ordered by id.
    """

    consistency: list[np.ndarray]
    track_id: list[np.ndarray]
    tracklets: list[Tracklet]
