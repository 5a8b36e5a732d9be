"""The paper's online tracker (appendix "Unsupervised Tracking"): one pass per temporal direction.

:meth:`OnlineTracker.track` runs one pass; :meth:`OnlineTracker.track_many` runs several
independent passes (the two directions of a log) in lock-step, in one vectorised state.

State of a tracklet ``j`` (all in one fixed, ego-motion-compensated frame, see
:func:`oyster.tracking.consistency.track_log`): its last two poses ``(x, y, yaw)`` (``p1`` at t−1,
``p0`` at t−2), its size ``(l, w)``, its confidence ``c``, its length ``n`` and its id. The 2-D
velocity of the paper is implicit: ``p1 − p0`` per frame. For every frame:

1. **Forecast**: ``2·p1 − p0`` if the tracklet has at least two past steps, else ``p1``. The heading
   is extrapolated the same way, with the angle difference wrapped to ``[-π, π)``; the size is kept.
2. **Match** detections to forecasts by centroid distance (:mod:`oyster.tracking.matching`;
   greedy by default, tracklets choosing in order of confidence, descending, then length,
   descending, then id), with a gate of ``max_distance`` = 5.0 m.
3. **Update**: a matched tracklet takes the detection's box and ``c ← (w·c + 1.0)/(w + 1)``,
   ``w = Σ_{i=1..n} 0.9^i``; the detection gets ``m_t = n`` (the tracklet's length *before* this
   frame). An unmatched tracklet is grown by the forecast with ``c ← 0.9·c``. An unmatched detection
   starts a tracklet with ``c = 0.9``, ``n = 1`` and gets ``m_t = 0``. Every surviving tracklet's
   length is incremented by one (``count_extrapolated=True``, the paper's "incrementing each
   tracklet's length"), or only on a match (``count_extrapolated=False``).
4. Tracklets with ``c < 0.1`` end; then rotated NMS at IoU 0.1 over all tracklets of the frame
   (matched, extrapolated and new; scores = ``c``) ends the suppressed ones.

A tracklet's output keeps its matched detections and the extrapolated boxes *between* them (the
boxes that fill missed detections); extrapolated steps after its last detection are dropped (they
are forecasts of an object no longer seen).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from oyster.errors import ConfigError
from oyster.registry import TRACKERS
from oyster.tracking.matching import SEPARABLE_MATCHERS, Matcher, get_matcher

TWO_PI = 2.0 * math.pi


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % TWO_PI - math.pi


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


# Columns of the packed tracklet state, one row per live tracklet of any pass. Floats: its box at
# t-1 (x, y, l, w, yaw, as a detection), its confidence c, and its centre and heading at t-2.
# Integers: the pass (group), the frame index and the detection of the last step (-1:
# extrapolated), the id (unique within its pass) and the length n. The first 6 float and all the
# integer columns are what a step records. (No age: a new tracklet has p0 = p1, so its forecast
# is p1 without a test on its age.)
_BOX, _XY, _YAW, _CONF, _XY0, _YAW0 = slice(0, 5), slice(0, 2), 4, 5, slice(6, 8), 8
_NF = 9
_GRP, _FRAME, _DET, _ID, _LEN = 0, 1, 2, 3, 4
_NI = 5
_NREC_F, _NREC_I = 6, 5

# Candidate searches over at most this many (a, b) pairs use the dense distance matrix (a dozen
# numpy operations); larger ones the sweep along x (no K x D matrix).
DENSE_PAIRS = 4096


class OnlineTracker:
    """Online tracking-by-detection with constant-velocity forecasts (one direction per call).

    Args:
        max_distance: matching gate on centroid distance, metres (paper: 5.0).
        new_confidence: confidence of a tracklet started by an unmatched detection (0.9).
        detection_confidence: confidence given to every detection in the update (1.0).
        miss_decay: factor on ``c`` when a tracklet is not matched (0.9).
        history_decay: base of the weight ``w = Σ_{i=1..n} history_decay^i`` (0.9).
        min_confidence: tracklets with ``c`` below this end (0.1).
        nms_iou: IoU threshold of the per-frame NMS over tracklets (0.1); ``None`` disables it.
        count_extrapolated: whether extrapolated steps count in a tracklet's length ``n`` (and
            hence in ``m_t`` and ``w``). True is the paper's reading ("incrementing each
            tracklet's length").
        matcher: ``"greedy"`` (paper), ``"hungarian"``, or a callable (see ``matching``).
    """

    default_matcher = "greedy"

    def __init__(
        self,
        max_distance: float = 5.0,
        new_confidence: float = 0.9,
        detection_confidence: float = 1.0,
        miss_decay: float = 0.9,
        history_decay: float = 0.9,
        min_confidence: float = 0.1,
        nms_iou: float | None = 0.1,
        count_extrapolated: bool = True,
        matcher: str | Matcher | None = None,
    ) -> None:
        if not max_distance > 0:
            raise ConfigError(f"tracker max_distance must be > 0 metres, got {max_distance}")
        for name, v in (("miss_decay", miss_decay), ("history_decay", history_decay)):
            if not 0.0 < v < 1.0:
                raise ConfigError(f"tracker {name} must be in (0, 1), got {v}")
        if nms_iou is not None and not 0.0 <= nms_iou < 1.0:
            raise ConfigError(f"tracker nms_iou must be in [0, 1) or None, got {nms_iou}")
        self.max_distance = float(max_distance)
        self.new_confidence = float(new_confidence)
        self.detection_confidence = float(detection_confidence)
        self.miss_decay = float(miss_decay)
        self.history_decay = float(history_decay)
        self.min_confidence = float(min_confidence)
        self.nms_iou = None if nms_iou is None else float(nms_iou)
        self.count_extrapolated = bool(count_extrapolated)
        self.matcher = get_matcher(self.default_matcher if matcher is None else matcher)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(max_distance={self.max_distance}, "
            f"matcher={getattr(self.matcher, '__name__', self.matcher)}, "
            f"count_extrapolated={self.count_extrapolated})"
        )

    def _weight(self, n: np.ndarray) -> np.ndarray:
        # Σ_{i=1..n} a^i = a (1 − a^n) / (1 − a), the closed form of the paper's sum.
        a = self.history_decay
        return a * (1.0 - a ** n.astype(np.float64)) / (1.0 - a)

    def track(self, frames_bev: Sequence[np.ndarray], frame_ids: Sequence[int] | None = None
              ) -> TrackingResult:
        """Track one direction: frames are processed in the order given.

        Args:
            frames_bev: per frame, ``(D_t, 5)`` float64 detections ``x, y, l, w, yaw`` in one fixed
                frame (metres, radians); ``D_t`` may be 0.
            frame_ids: the frame index recorded for each position (default ``0..T-1``); a backward
                pass gives ``T-1..0`` so tracklets are reported in the log's frame indices
                (monotonic: a tracklet's steps after its last detection in the order given are
                dropped, and its steps are reported in ascending frame index).

        Returns:
            :class:`TrackingResult`, consistency and track ids in the order of ``frames_bev``.
        """
        return self.track_many([frames_bev], [frame_ids])[0]

    def track_many(self, sequences: Sequence[Sequence[np.ndarray]],
                   frame_ids: Sequence[Sequence[int] | None] | None = None
                   ) -> list[TrackingResult]:
        """Track several independent sequences (e.g. both directions of a log) in lock-step.

        The result for each sequence is exactly that of :meth:`track` on it alone. Running them
        together puts the tracklets of all of them in one state, so every step is one set of
        vectorised numpy operations (forecast, candidate search, update, NMS pre-filter) for all
        of them, and a tracker step costs a fixed number of numpy calls (~250), not that number
        per sequence. Candidate pairs, matches and NMS never cross sequences. The built-in greedy
        matcher is called once for all sequences (its answer on independent problems is their
        answers one by one); any other matcher once per sequence.

        Args:
            sequences: per sequence, its frames as in :meth:`track`.
            frame_ids: per sequence, as in :meth:`track` (None: ``0..T-1`` for all).
        """
        frame_ids = [None] * len(sequences) if frame_ids is None else list(frame_ids)
        run = _Lockstep(self, sequences, frame_ids)
        for pos in range(run.steps):
            run.step(pos)
        return run.results()


class _Lockstep:
    """The state of an :class:`OnlineTracker` over several sequences (groups) tracked together.

    Invariant between steps: within a group the rows are in the order a pass over that group alone
    would have them (older tracklets first, new ones in detection order), so that ties in matching
    and NMS are broken as in a single pass. Rows of different groups interleave (new rows are
    appended at the end), which changes nothing: no pair, match or suppression crosses groups.
    """

    def __init__(self, tracker: OnlineTracker, sequences: Sequence[Sequence[np.ndarray]],
                 frame_ids: Sequence[Sequence[int] | None]) -> None:
        self.trk = tracker
        self.seqs = list(sequences)
        self.lengths = [len(seq) for seq in self.seqs]
        self.steps = max(self.lengths, default=0)
        self.frame_ids = [np.arange(t) if ids is None else np.asarray(ids, np.int64)
                          for t, ids in zip(self.lengths, frame_ids, strict=True)]
        # frame index recorded at each position, per group (-1 past a sequence's end)
        self.frame_table = np.full((self.steps, len(self.seqs)), -1, np.int64)
        for g, ids in enumerate(self.frame_ids):
            self.frame_table[:len(ids), g] = ids
        self.f = np.zeros((0, _NF))
        self.i = np.zeros((0, _NI), np.int64)
        self.next_id = np.zeros(len(self.seqs), np.int64)
        self.out_m: list[list[np.ndarray]] = [[] for _ in self.seqs]
        self.out_id: list[list[np.ndarray]] = [[] for _ in self.seqs]
        self.rec_f: list[np.ndarray] = []
        self.rec_i: list[np.ndarray] = []
        self.separable = tracker.matcher in SEPARABLE_MATCHERS
        # w(n) of the confidence update for every length a tracklet can reach (n <= steps)
        self.weights = tracker._weight(np.arange(self.steps + 2))

    def step(self, pos: int) -> None:
        """Forecast, match, update, end weak tracklets and run NMS for position ``pos``."""
        trk = self.trk
        active = [g for g, t in enumerate(self.lengths) if pos < t]
        if any(t == pos for t in self.lengths):  # a sequence has ended: drop its tracklets
            live = np.isin(self.i[:, _GRP], active)
            self.f, self.i = self.f[live], self.i[live]
        dets = [np.asarray(self.seqs[g][pos], dtype=np.float64).reshape(-1, 5) for g in active]
        det_start = [0]
        for d in dets:
            det_start.append(det_start[-1] + len(d))
        single = len(active) == 1
        if single:
            det, det_grp = dets[0], None
        else:  # the groups' detections one after the other; group and index within it
            det = np.concatenate(dets)
            counts = [len(d) for d in dets]
            det_grp = np.asarray(active).repeat(counts)
            det_local = np.concatenate([np.arange(c) for c in counts] + [[-1]])
        n_det = len(det)
        f, iv = self.f, self.i
        k = len(f)
        grp = iv[:, _GRP]

        # 1. forecast: p1 + (p1 - p0), the heading step wrapped; a new tracklet has p0 = p1
        pred_xy = f[:, _XY] - f[:, _XY0]
        pred_xy += f[:, _XY]
        pred_yaw = _wrap(f[:, _YAW] + _wrap(f[:, _YAW] - f[:, _YAW0]))

        # 2. match
        rows, cols, dist = candidate_pairs_by_centre_distance(
            pred_xy, det[:, :2], trk.max_distance, None if single else grp, det_grp)
        ids, length = iv[:, _ID], iv[:, _LEN]
        priority = np.lexsort((ids, -length, -f[:, _CONF]))
        if single or self.separable:
            assign = trk.matcher(rows, cols, dist, (k, n_det), priority)
        else:
            assign = self._match_per_group(rows, cols, dist, priority, active, det_start)

        # 3. update: a matched tracklet takes the detection's box, the others their forecast
        matched = assign >= 0
        mi = matched.nonzero()[0]
        md = assign[mi]
        m = np.zeros(n_det, np.float32)
        m[md] = length[mi]
        tid = np.full(n_det, -1, np.int64)
        tid[md] = ids[mi]
        conf = f[:, _CONF]
        w = self.weights[length[mi]]
        conf[mi] = (w * conf[mi] + trk.detection_confidence) / (w + 1.0)
        conf[~matched] *= trk.miss_decay
        f[:, _XY0] = f[:, _XY]
        f[:, _YAW0] = f[:, _YAW]
        f[:, _XY] = pred_xy
        f[:, _YAW] = pred_yaw
        f[mi, _BOX] = det[md]
        iv[:, _LEN] += 1 if trk.count_extrapolated else matched

        # new tracklets for the unmatched detections
        free = np.ones(n_det, bool)
        free[md] = False
        fi = free.nonzero()[0]
        if single:
            g_new = active[0]
            new_ids = np.arange(self.next_id[g_new], self.next_id[g_new] + len(fi))
            self.next_id[g_new] += len(fi)
        else:
            g_new = det_grp[fi]  # sorted: detections are grouped
            rank = np.arange(len(fi)) - g_new.searchsorted(g_new)
            new_ids = self.next_id[g_new] + rank
            self.next_id += np.bincount(g_new, minlength=len(self.next_id))
        tid[fi] = new_ids
        fn = np.empty((len(fi), _NF))
        fn[:, _BOX] = det[fi]
        fn[:, _CONF] = trk.new_confidence
        fn[:, _XY0] = fn[:, _XY]
        fn[:, _YAW0] = fn[:, _YAW]
        inew = np.empty((len(fi), _NI), np.int64)
        inew[:, _GRP] = g_new
        inew[:, _ID] = new_ids
        inew[:, _LEN] = 1
        f = np.concatenate((f, fn))
        iv = np.concatenate((iv, inew))
        det_row = np.concatenate((assign, fi))  # detection of each row, -1 if extrapolated
        for j, g in enumerate(active):
            self.out_m[g].append(m[det_start[j]:det_start[j + 1]])
            self.out_id[g].append(tid[det_start[j]:det_start[j + 1]])

        # record this step of every tracklet (trailing extrapolations are trimmed at the end)
        if single:
            iv[:, _FRAME] = self.frame_table[pos, active[0]]
            iv[:, _DET] = det_row
        else:  # frame index and detection index within the row's own group (-1 stays -1)
            iv[:, _FRAME] = self.frame_table[pos][iv[:, _GRP]]
            iv[:, _DET] = det_local[det_row]
        # (views: f and iv are this step's own arrays, never written after this point)
        self.rec_f.append(f[:, :_NREC_F])
        self.rec_i.append(iv)

        # 4. end weak tracklets, then NMS over the rest
        keep = (f[:, _CONF] >= trk.min_confidence).nonzero()[0]
        if trk.nms_iou is not None and len(keep) > 1:
            g_keep = None if single else iv[keep, _GRP]
            kept = _nms_keep(f[keep, _BOX], f[keep, _CONF], trk.nms_iou, g_keep)
            if kept is not None:
                keep = keep[kept]
        self.f, self.i = f[keep], iv[keep]

    def _match_per_group(self, rows: np.ndarray, cols: np.ndarray, dist: np.ndarray,
                         priority: np.ndarray, active: list[int], det_start: list[int]
                         ) -> np.ndarray:
        """The matcher called once per group, on that group's tracklets and detections."""
        grp = self.i[:, _GRP]
        assign = np.full(len(grp), -1, np.int64)
        for j, g in enumerate(active):
            mine = np.flatnonzero(grp == g)  # this group's rows, in their order
            local_row = np.full(len(grp), -1, np.int64)
            local_row[mine] = np.arange(len(mine))
            sel = grp[rows] == g
            d0 = det_start[j]
            pr = local_row[priority]
            local = self.trk.matcher(local_row[rows[sel]], cols[sel] - d0, dist[sel],
                                     (len(mine), det_start[j + 1] - d0), pr[pr >= 0])
            assign[mine] = np.where(local >= 0, local + d0, -1)
        return assign

    def results(self) -> list[TrackingResult]:
        """One :class:`TrackingResult` per sequence."""
        if self.rec_f:
            rec_f, rec_i = np.concatenate(self.rec_f), np.concatenate(self.rec_i)
            step = np.arange(len(self.rec_i)).repeat([len(r) for r in self.rec_i])
        else:
            rec_f, rec_i = np.zeros((0, _NREC_F)), np.zeros((0, _NREC_I), np.int64)
            step = np.zeros(0, np.int64)
        # A tracklet keeps its steps up to its last detection in the order of processing (its
        # last in time forward, its first backward); the trailing extrapolations, most records
        # (a false positive's tracklet lives ~20 steps after its one detection), go first.
        grp, tid = rec_i[:, _GRP], rec_i[:, _ID]
        hit = rec_i[:, _DET] >= 0
        last = np.full((len(self.seqs), int(self.next_id.max(initial=0))), -1, np.int64)
        np.maximum.at(last, (grp[hit], tid[hit]), step[hit])
        keep = step <= last[grp, tid]
        rec_f, rec_i = rec_f[keep], rec_i[keep]
        # by group, then id, then ascending frame index (also for a backward pass)
        order = np.lexsort((rec_i[:, _FRAME], rec_i[:, _ID], rec_i[:, _GRP]))
        rec_f, rec_i = rec_f[order], rec_i[order]
        bounds = np.searchsorted(rec_i[:, _GRP], np.arange(len(self.seqs) + 1))
        return [
            TrackingResult(self.out_m[g], self.out_id[g],
                           _collect(rec_f[bounds[g]:bounds[g + 1]], rec_i[bounds[g]:bounds[g + 1]]))
            for g in range(len(self.seqs))
        ]


def candidate_pairs_by_centre_distance(
    a: np.ndarray, b: np.ndarray, radius: float,
    groups_a: np.ndarray | None = None, groups_b: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs of points of ``a`` ``(K, 2)`` and ``b`` ``(D, 2)`` within ``radius`` (metres).

    ``dist = sqrt(dx² + dy²) <= radius``, computed the same way on both paths: a dense ``(K, D)``
    distance matrix for at most :data:`DENSE_PAIRS` pairs, else a sweep along x (``b`` sorted by
    x, each point of ``a`` gets the window ``|Δx| <= radius`` by binary search, and only the pairs
    in those windows have their distance computed: O(K log D + pairs in the band)).

    Args:
        a, b: ``(K, 2)`` and ``(D, 2)`` float64 x, y.
        radius: the gate, metres.
        groups_a, groups_b: optional ``(K,)`` and ``(D,)`` int labels; only pairs with equal labels
            are returned (independent problems searched at once).

    Returns:
        ``(rows, cols, dist)``: ``(P,) int64`` indices into ``a`` and ``b`` and ``(P,) float64``
        distances, sorted by row.
    """
    k, d = len(a), len(b)
    if k == 0 or d == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    if k * d <= DENSE_PAIRS:
        dxy = a[:, None, :] - b[None, :, :]
        dist = np.sqrt((dxy * dxy).sum(axis=2))
        near = dist <= radius
        if groups_a is not None:
            near &= groups_a[:, None] == groups_b[None, :]
        rows, cols = np.nonzero(near)
        return rows, cols, dist[rows, cols]
    return _sweep_pairs(a, b, radius, groups_a, groups_b)


def _sweep_pairs(a: np.ndarray, b: np.ndarray, radius: float,
                 groups_a: np.ndarray | None, groups_b: np.ndarray | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`candidate_pairs_by_centre_distance` by a sweep along x.

    With groups, the sweep key is x shifted by group × :func:`_group_shift`, so one sweep serves
    every group and a window never reaches into another one. The window is slightly widened
    against rounding in the shifted key, so it holds every pair of one group within ``radius``;
    the exact distance test then decides.
    """
    k = len(a)
    if groups_a is None:
        key_a, key_b, win = a[:, 0], b[:, 0], radius
    else:
        shift = _group_shift(a[:, 0], b[:, 0], radius)
        key_a, key_b = a[:, 0] + shift * groups_a, b[:, 0] + shift * groups_b
        win = radius * (1.0 + 1e-9) + 1e-9
    order = key_b.argsort(kind="stable")
    kb = key_b[order]
    lo = kb.searchsorted(key_a - win, side="left")
    counts = kb.searchsorted(key_a + win, side="right") - lo
    end = counts.cumsum()
    rows = np.arange(k, dtype=np.int64).repeat(counts)
    # sorted positions lo[r], lo[r] + 1, ... of each row's window, for all rows at once
    cols = order[np.arange(int(end[-1]), dtype=np.int64) + (lo - end + counts).repeat(counts)]
    d = a[rows] - b[cols]
    dist = np.sqrt((d * d).sum(axis=1))
    keep = dist <= radius  # windows never cross groups (see _group_shift)
    return rows[keep], cols[keep], dist[keep]


def _group_shift(xa: np.ndarray, xb: np.ndarray, radius: float) -> float:
    """Shift of the sweep key per group, metres: beyond 2 max |x| + 4 radius, so that a window of
    one group (``|Δkey| <= radius``, widened a little) never holds a point of another."""
    return 2.0 * max(float(np.abs(xa).max()), float(np.abs(xb).max())) + 4.0 * radius + 1.0


def overlap_candidates(bev: np.ndarray, iou: float, groups: np.ndarray | None = None
                       ) -> np.ndarray:
    """``(P, 2)`` int64 pairs ``i < j`` of boxes whose BEV IoU *may* exceed ``iou``; all others
    cannot.

    A cheap, exact upper bound on the intersection area: box ``j`` lies inside its axis-aligned
    bounding rectangle in box ``i``'s frame, so ``area(i ∩ j) <= area(i ∩ that rectangle)``, an
    axis-aligned overlap; the bound is taken in both frames and the smaller used. Since IoU =
    I / (A_i + A_j − I) grows with I, a pair whose bounded IoU is <= ``iou`` can be left out of NMS.
    The bound is exact for boxes with the same heading (the common case: one lane, one tracklet).

    Args:
        bev: ``(N, 5)`` float64 boxes.
        iou: the NMS threshold.
        groups: optional ``(N,)`` int labels; only pairs within a group are returned.
    """
    n = len(bev)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    # boxes farther apart than the sum of their half-diagonals cannot intersect
    i, j = _pairs_within(bev[:, :2], 0.5 * np.hypot(bev[:, 2], bev[:, 3]), groups)
    if len(i) == 0:
        return np.zeros((0, 2), np.int64)
    # p, q: both orders of every pair at once, so the bound below runs once for both frames
    m = len(i)
    p, q = bev[np.concatenate((i, j))], bev[np.concatenate((j, i))]
    # q's centre and axis-aligned half extents in p's frame, overlap with p's rectangle
    c, s = np.cos(p[:, 4]), np.sin(p[:, 4])
    dx, dy = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
    u, v = c * dx + s * dy, c * dy - s * dx
    phi = q[:, 4] - p[:, 4]
    cp, sp = np.abs(np.cos(phi)), np.abs(np.sin(phi))
    eu = 0.5 * (cp * q[:, 2] + sp * q[:, 3])
    ev = 0.5 * (sp * q[:, 2] + cp * q[:, 3])
    hl, hw = 0.5 * p[:, 2], 0.5 * p[:, 3]
    ou = np.minimum(hl, u + eu) - np.maximum(-hl, u - eu)
    ov = np.minimum(hw, v + ev) - np.maximum(-hw, v - ev)
    bound = np.maximum(ou, 0.0) * np.maximum(ov, 0.0)
    inter = np.minimum(bound[:m], bound[m:])
    union = p[:m, 2] * p[:m, 3] + q[:m, 2] * q[:m, 3] - inter
    # a small relative margin so float rounding in the bound never drops a pair at the threshold
    maybe = inter > iou * union * (1.0 - 1e-9) - 1e-12
    return np.stack([i[maybe], j[maybe]], axis=1)


@functools.lru_cache(maxsize=128)
def _upper_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(n, 1)
    i, j = i.astype(np.int64), j.astype(np.int64)
    i.flags.writeable = j.flags.writeable = False  # shared between calls
    return i, j


def _pairs_within(xy: np.ndarray, reach: np.ndarray, groups: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``i < j`` of points ``(N, 2)`` closer than ``reach[i] + reach[j]`` (and in one group).

    All pairs for a few points, else a sweep along x (window ``2 max(reach)``) that looks only
    forward in x order (each pair once). A conservative filter: pairs at the limit are kept
    whatever the rounding (squared distances, a relative 1e-12).
    """
    n = len(xy)
    dense = n * (n - 1) // 2 <= DENSE_PAIRS // 2
    if dense:
        i, j = _upper_pairs(n)
    else:
        radius = 2.0 * float(reach.max())
        if groups is None:
            key, win = xy[:, 0], radius
        else:  # one sweep for every group, as in _sweep_pairs
            key = xy[:, 0] + _group_shift(xy[:, 0], xy[:, 0], radius) * groups
            win = radius * (1.0 + 1e-9) + 1e-9
        order = key.argsort(kind="stable")
        ks = key[order]
        start = np.arange(1, n + 1)
        counts = ks.searchsorted(ks + win, side="right") - start
        end = counts.cumsum()
        # window of sorted position r: r + 1, ..., r + counts[r]
        a = order[np.arange(n, dtype=np.int64).repeat(counts)]
        b = order[np.arange(int(end[-1]), dtype=np.int64) + (start - end + counts).repeat(counts)]
        i, j = np.minimum(a, b), np.maximum(a, b)
    d = xy[i] - xy[j]
    limit = reach[i] + reach[j]
    keep = (d * d).sum(axis=1) < limit * limit * (1.0 + 1e-12)
    if groups is not None and dense:  # (sweep windows never cross groups)
        keep &= groups[i] == groups[j]
    return i[keep], j[keep]


def _nms_keep(bev: np.ndarray, scores: np.ndarray, iou: float, groups: np.ndarray | None
              ) -> np.ndarray | None:
    """Indices of the boxes kept by rotated NMS at ``iou``, run within each group independently.

    Only boxes in a pair whose IoU may exceed ``iou`` (:func:`overlap_candidates`, pairs within a
    group) can be suppressed or suppress: their exact IoU comes from one
    :func:`oyster.geometry.bev_iou_paired` call and :func:`oyster.geometry.nms.nms_over_pairs`
    walks the score order, which gives what :func:`oyster.geometry.rotated_nms` would give on all
    of them (groups never interact: they share no pair). ``groups``: ``(N,)`` group of each box
    (None: one group). Returns None when every box is kept (no candidate pair).
    """
    pairs = overlap_candidates(bev, iou, groups)
    if len(pairs) == 0:
        return None
    from oyster.geometry import bev_iou_paired
    from oyster.geometry.nms import nms_over_pairs

    pair_iou = bev_iou_paired(bev[pairs[:, 0]], bev[pairs[:, 1]])
    return nms_over_pairs(scores, pairs, pair_iou, iou).nonzero()[0]


def _collect(rec_f: np.ndarray, rec_i: np.ndarray) -> list[Tracklet]:
    """Cut one pass's kept step records, sorted by id and then frame, into tracklets."""
    if len(rec_i) == 0:
        return []
    tid = rec_i[:, _ID]
    # contiguous columns, sliced by every tracklet
    frame, det, n = rec_i[:, _FRAME].copy(), rec_i[:, _DET].copy(), rec_i[:, _LEN].copy()
    bev, conf = np.ascontiguousarray(rec_f[:, :5]), rec_f[:, _CONF].copy()
    new = np.empty(len(tid), bool)
    new[0] = True
    np.not_equal(tid[1:], tid[:-1], out=new[1:])
    starts = new.nonzero()[0]
    ends = np.append(starts[1:], len(tid))
    return [
        Tracklet(t, frame[s:e], det[s:e], bev[s:e], conf[s:e], n[s:e])
        for t, s, e in zip(tid[starts].tolist(), starts.tolist(), ends.tolist(), strict=True)
    ]


@TRACKERS.register("greedy")
class GreedyTracker(OnlineTracker):
    """The paper's tracker: greedy nearest-centroid matching (see :class:`OnlineTracker`)."""

    default_matcher = "greedy"


@TRACKERS.register("hungarian")
class HungarianTracker(OnlineTracker):
    """The same tracker with optimal (Hungarian, scipy) matching instead of greedy."""

    default_matcher = "hungarian"
