"""Unsupervised tracking: the paper's online tracker and bidirectional temporal consistency.

``temporal_consistency(boxes_per_frame, poses)`` gives every box its m̃ and track id;
``track_log`` also returns the tracklets (with the boxes that fill missed detections). Trackers are
registered in ``oyster.registry.TRACKERS`` as ``greedy`` (the paper's) and ``hungarian``.
Definitions and every choice where the paper is silent: ``docs/tracking.md``.
"""

from oyster.tracking.consistency import (
    LogTracks,
    attach_tracks,
    build_tracker,
    filled_in_boxes,
    temporal_consistency,
    to_log_frame,
    track_log,
    track_logs,
    with_filled_in,
)
from oyster.tracking.greedy import (
    GreedyTracker,
    HungarianTracker,
    OnlineTracker,
    TrackingResult,
    Tracklet,
)
from oyster.tracking.matching import (
    MATCHERS,
    dense_pairs,
    greedy_distance_match,
    hungarian_match,
)

__all__ = [
    "GreedyTracker",
    "HungarianTracker",
    "LogTracks",
    "MATCHERS",
    "attach_tracks",
    "OnlineTracker",
    "TrackingResult",
    "Tracklet",
    "build_tracker",
    "filled_in_boxes",
    "dense_pairs",
    "greedy_distance_match",
    "hungarian_match",
    "temporal_consistency",
    "to_log_frame",
    "track_log",
    "track_logs",
    "with_filled_in",
]
