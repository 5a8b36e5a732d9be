"""The paper's online tracker (appendix "Unsupervised Tracking"): one pass per temporal direction.

:meth:`OnlineTracker.track` runs one pass; :meth:`OnlineTracker.track_many` runs several
independent passes (the two directions of a log) in lock-step, in one vectorised state.

State of a tracklet ``j`` (all in one fixed, ego-motion-compensated frame, see
:func:`oyster.tracking.consistency.track_log`): its last two poses ``(x, y, yaw)`` (``p1`` at t−1,
``p0`` at t−2), its size ``(l, w)``, its confidence ``c``, its length ``n`` and its id. The 2-D
velocity of the paper is implicit: ``p1 − p0`` per frame. For every frame:

1. **Forecast**: ``2·p1 − p0`` if the tracklet has at least two past steps, else ``p1``. The heading
   is extrapolated the same way, with the angle difference taken as the rectangle's turn, wrapped
   to ``[-π/4, π/4)`` (a detection whose sides are named the other way, ``l < w`` with the yaw
   turned by 90°, or whose yaw flipped by 180°, is the same rectangle: no turn); the size is kept.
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

import math
from collections.abc import Sequence

import numpy as np

from oyster._arrays import run_starts, take_rows
from oyster.errors import ConfigError
from oyster.registry import TRACKERS
from oyster.tracking.candidates import DENSE_PAIRS as DENSE_PAIRS
from oyster.tracking.candidates import _nms_keep, candidate_pairs_by_centre_distance
from oyster.tracking.candidates import _pairs_within as _pairs_within
from oyster.tracking.candidates import overlap_candidates as overlap_candidates
from oyster.tracking.matching import SEPARABLE_MATCHERS, Matcher, get_matcher
from oyster.tracking.types import TrackingResult, Tracklet

TWO_PI = 2.0 * math.pi


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % TWO_PI - math.pi


def _turn(a: np.ndarray) -> np.ndarray:
    """A heading step as the turn of the rectangle: wrapped to ``[-π/4, π/4)``. A box given as
    ``(w, l, yaw ± π/2)`` or ``(l, w, yaw + π)`` one frame after ``(l, w, yaw)`` is the same
    rectangle, not a quarter or half turn to extrapolate."""
    return (a + 0.25 * math.pi) % (0.5 * math.pi) - 0.25 * math.pi


# Rows of the packed tracklet state, one column per live tracklet of any pass. Floats: its box at
# t-1 (x, y, l, w, yaw, as a detection), its confidence c, and its centre and heading at t-2.
# Integers: the pass (group), the frame index and the detection of the last step (-1:
# extrapolated), the id (unique within its pass) and the length n. The first 6 float and all the
# integer rows are what a step records. (No age: a new tracklet has p0 = p1, so its forecast is
# p1 without a test on its age.) One row per quantity rather than one column: a step works on
# whole quantities (the centres, the confidences), which are then contiguous, and a numpy
# operation on a strided column of a (K, 9) array costs 3-8x more (4 vs 1 µs at K = 200).
_BOX, _XY, _YAW, _CONF, _XY0, _YAW0 = slice(0, 5), slice(0, 2), 4, 5, slice(6, 8), 8
_NF = 9
_GRP, _FRAME, _DET, _ID, _LEN = 0, 1, 2, 3, 4
_NI = 5
_NREC_F, _NREC_I = 6, 5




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
        # per position: the groups still running, and whether a group ended just before it
        self.active = [[g for g, t in enumerate(self.lengths) if pos < t]
                       for pos in range(self.steps)]
        self.ended = [pos in self.lengths for pos in range(self.steps)]
        self.f = np.zeros((_NF, 0))
        self.i = np.zeros((_NI, 0), np.int64)
        self.next_id = np.zeros(len(self.seqs), np.int64)
        self.out_m: list[list[np.ndarray]] = [[] for _ in self.seqs]
        self.out_id: list[list[np.ndarray]] = [[] for _ in self.seqs]
        self.rec_f: list[np.ndarray] = []
        self.rec_i: list[np.ndarray] = []
        self.separable = tracker.matcher in SEPARABLE_MATCHERS
        # w(n) of the confidence update for every length a tracklet can reach (n <= steps)
        self.weights = tracker._weight(np.arange(self.steps + 2))
        self._stack_detections()

    def _stack_detections(self) -> None:
        """Every position's detections, once for the whole run: per position the active groups'
        detections one after the other, then one sentinel row, in one array, with each row's
        group and index within its group (-1 for the sentinel). A step then slices them instead
        of concatenating per group (fewer numpy calls per step)."""
        blocks: list[np.ndarray] = []
        groups: list[int] = []
        counts: list[int] = []
        self._det_start: list[list[int]] = []  # per position: the groups' starts and the end
        self._det_offset = [0]  # per position: its first row in the stacked arrays
        for pos in range(self.steps):
            starts = [0]
            for g, t in enumerate(self.lengths):
                if pos < t:
                    d = np.asarray(self.seqs[g][pos], dtype=np.float64).reshape(-1, 5)
                    blocks.append(d)
                    groups.append(g)
                    counts.append(len(d))
                    starts.append(starts[-1] + len(d))
            blocks.append(np.zeros((1, 5)))  # sentinel
            groups.append(-1)
            counts.append(1)
            self._det_start.append(starts)
            self._det_offset.append(self._det_offset[-1] + starts[-1] + 1)
        counts_a = np.asarray(counts, np.int64)
        # one row per box parameter, (5, total): x, y, l, w, yaw (as the state, see _BOX)
        self._det_rows = np.ascontiguousarray(
            (np.concatenate(blocks) if blocks else np.zeros((0, 5))).T)
        self._grp_all = np.repeat(np.asarray(groups, np.int64), counts_a)
        first = np.repeat(np.cumsum(counts_a) - counts_a, counts_a)
        self._local_all = np.arange(len(self._grp_all)) - first
        self._local_all[self._grp_all < 0] = -1

    def step(self, pos: int) -> None:
        """Forecast, match, update, end weak tracklets and run NMS for position ``pos``."""
        trk = self.trk
        active = self.active[pos]
        if self.ended[pos]:  # a sequence has ended: drop its tracklets
            live = np.isin(self.i[_GRP], active).nonzero()[0]
            self.f, self.i = self.f.take(live, axis=1), self.i.take(live, axis=1)
        # the groups' detections one after the other; group and index within it (stacked once)
        det_start = self._det_start[pos]
        o0 = self._det_offset[pos]
        n_det = det_start[-1]
        det_rows = self._det_rows[:, o0:o0 + n_det]
        single = len(active) == 1
        det_grp = None if single else self._grp_all[o0:o0 + n_det]
        det_local = self._local_all[o0:o0 + n_det + 1]  # ends with the sentinel's -1
        f, iv = self.f, self.i
        k = f.shape[1]
        grp = iv[_GRP]

        # 1. forecast: p1 + (p1 - p0), the heading step as the rectangle's turn; a new tracklet
        #    has p0 = p1
        pred_xy = f[_XY] - f[_XY0]
        pred_xy += f[_XY]
        pred_yaw = _wrap(f[_YAW] + _turn(f[_YAW] - f[_YAW0]))

        # 2. match
        rows, cols, dist = candidate_pairs_by_centre_distance(
            pred_xy.T, det_rows[_XY].T, trk.max_distance, None if single else grp, det_grp)
        ids, length = iv[_ID], iv[_LEN]
        priority = np.lexsort((ids, -length, -f[_CONF]))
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
        conf = f[_CONF]
        w = self.weights[length[mi]]
        conf[mi] = (w * conf[mi] + trk.detection_confidence) / (w + 1.0)
        conf[~matched] *= trk.miss_decay
        f[_XY0] = f[_XY]
        f[_YAW0] = f[_YAW]
        f[_XY] = pred_xy
        f[_YAW] = pred_yaw
        f[_BOX, mi] = det_rows[:, md]
        iv[_LEN] += 1 if trk.count_extrapolated else matched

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
        fn = np.empty((_NF, len(fi)))
        fn[_BOX] = det_rows[:, fi]
        fn[_CONF] = trk.new_confidence
        fn[_XY0] = fn[_XY]
        fn[_YAW0] = fn[_YAW]
        inew = np.empty((_NI, len(fi)), np.int64)
        inew[_GRP] = g_new
        inew[_ID] = new_ids
        inew[_LEN] = 1
        f = np.concatenate((f, fn), axis=1)
        iv = np.concatenate((iv, inew), axis=1)
        det_row = np.concatenate((assign, fi))  # detection of each row, -1 if extrapolated
        for j, g in enumerate(active):
            self.out_m[g].append(m[det_start[j]:det_start[j + 1]])
            self.out_id[g].append(tid[det_start[j]:det_start[j + 1]])

        # record this step of every tracklet (trailing extrapolations are trimmed at the end)
        if single:
            iv[_FRAME] = self.frame_table[pos, active[0]]
            iv[_DET] = det_row
        else:  # frame index and detection index within the row's own group (-1 stays -1)
            iv[_FRAME] = self.frame_table[pos][iv[_GRP]]
            iv[_DET] = det_local[det_row]
        # (views: f and iv are this step's own arrays, never written after this point)
        self.rec_f.append(f[:_NREC_F])
        self.rec_i.append(iv)

        # 4. end weak tracklets, then NMS over the rest
        keep = (f[_CONF] >= trk.min_confidence).nonzero()[0]
        if trk.nms_iou is not None and len(keep) > 1:
            g_keep = None if single else iv[_GRP].take(keep)
            # (n, 5) boxes as a view of contiguous (5, n) rows: the bound reads them as columns
            kept = _nms_keep(f[_BOX].take(keep, axis=1).T, f[_CONF].take(keep), trk.nms_iou,
                             g_keep)
            if kept is not None:
                keep = keep[kept]
        self.f, self.i = f.take(keep, axis=1), iv.take(keep, axis=1)

    def _match_per_group(self, rows: np.ndarray, cols: np.ndarray, dist: np.ndarray,
                         priority: np.ndarray, active: list[int], det_start: list[int]
                         ) -> np.ndarray:
        """The matcher called once per group, on that group's tracklets and detections."""
        grp = self.i[_GRP]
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
        if self.rec_f:  # one row per record from here on
            rec_f = np.ascontiguousarray(np.concatenate(self.rec_f, axis=1).T)
            rec_i = np.ascontiguousarray(np.concatenate(self.rec_i, axis=1).T)
            step = np.arange(len(self.rec_i)).repeat([r.shape[1] for r in self.rec_i])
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
        rec_f, rec_i = take_rows(rec_f, keep), take_rows(rec_i, keep)
        # by group, then id, then ascending frame index (also for a backward pass), as one int64
        # key: one argsort instead of a three-key lexsort
        frame = rec_i[:, _FRAME]
        f0 = int(frame.min(initial=0))
        key = rec_i[:, _GRP] * (int(self.next_id.max(initial=0)) + 1)
        key += rec_i[:, _ID]
        key *= int(frame.max(initial=0)) - f0 + 1
        key += frame - f0
        order = np.argsort(key, kind="stable")
        rec_f, rec_i = take_rows(rec_f, order), take_rows(rec_i, order)
        bounds = np.searchsorted(rec_i[:, _GRP], np.arange(len(self.seqs) + 1))
        return [
            TrackingResult(self.out_m[g], self.out_id[g],
                           _collect(rec_f[bounds[g]:bounds[g + 1]], rec_i[bounds[g]:bounds[g + 1]]))
            for g in range(len(self.seqs))
        ]


def _collect(rec_f: np.ndarray, rec_i: np.ndarray) -> list[Tracklet]:
    """Cut one pass's kept step records, sorted by id and then frame, into tracklets."""
    if len(rec_i) == 0:
        return []
    tid = rec_i[:, _ID]
    # contiguous columns, sliced by every tracklet
    frame, det, n = rec_i[:, _FRAME].copy(), rec_i[:, _DET].copy(), rec_i[:, _LEN].copy()
    bev, conf = np.ascontiguousarray(rec_f[:, :5]), rec_f[:, _CONF].copy()
    starts = run_starts(tid).nonzero()[0]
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
