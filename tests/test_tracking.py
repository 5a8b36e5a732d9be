"""Tests of oyster.tracking: the paper's greedy tracker, Hungarian alternative, bidirectional m̃."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from oyster.errors import ConfigError, DataError
from oyster.geometry import box_corners, invert_rigid, se3_from_xyz_yaw, wrap_angle
from oyster.registry import TRACKERS
from oyster.structures import Boxes
from oyster.tracking import (
    OnlineTracker,
    dense_pairs,
    greedy_distance_match,
    hungarian_match,
    temporal_consistency,
    track_log,
)

TRACKER_NAMES = ["greedy", "hungarian"]


def identity_poses(t: int) -> np.ndarray:
    return np.tile(np.eye(4), (t, 1, 1))


def frames_from_tracks(tracks: list[np.ndarray], t: int) -> list[Boxes]:
    """``tracks``: list of ``(T, 5)`` world boxes (NaN row = not detected) → Boxes per frame."""
    out = []
    for i in range(t):
        rows = [tr[i] for tr in tracks if not np.isnan(tr[i, 0])]
        out.append(Boxes.from_bev(np.array(rows).reshape(-1, 5)))
    return out


def linear_track(start, velocity, t, size=(4.0, 2.0), yaw=None):
    """``(T, 5)`` boxes moving at constant ``velocity`` (metres per frame) from ``start``."""
    k = np.arange(t)[:, None]
    xy = np.asarray(start, float) + k * np.asarray(velocity, float)
    heading = math.atan2(velocity[1], velocity[0]) if yaw is None else yaw
    return np.concatenate([xy, np.tile(size, (t, 1)), np.full((t, 1), heading)], axis=1)


def partition(track_ids: list[np.ndarray]) -> set[frozenset]:
    """The set of groups (frame, box) sharing a track id: identity-free comparison of trackings."""
    groups: dict[int, set] = {}
    for f, ids in enumerate(track_ids):
        for j, tid in enumerate(ids.tolist()):
            groups.setdefault(tid, set()).add((f, j))
    return {frozenset(g) for g in groups.values()}


# ------------------------------------------------------------------------------------ identities


@pytest.mark.parametrize("name", TRACKER_NAMES)
def test_passing_objects_keep_identities(name):
    # A and B pass each other in adjacent lanes at 1.5 m/frame each. At frame 10 the detection
    # nearest to A's last position is B's (1.0 m vs 1.5 m): only the velocity forecast keeps them.
    t = 20
    a = linear_track((-14.25, 0.5), (1.5, 0.0), t, size=(1.0, 0.6))
    b = linear_track((14.25, -0.5), (-1.5, 0.0), t, size=(1.0, 0.6))
    assert np.hypot(*(a[9, :2] - b[10, :2])) < np.hypot(*(a[9, :2] - a[10, :2]))
    frames = frames_from_tracks([a, b], t)
    out = temporal_consistency(frames, identity_poses(t), tracker=name)
    ids_a = {int(f.track_id[np.argmin(np.abs(f.y - 0.5))]) for f in out}
    ids_b = {int(f.track_id[np.argmin(np.abs(f.y + 0.5))]) for f in out}
    assert len(ids_a) == 1 and len(ids_b) == 1 and ids_a != ids_b
    np.testing.assert_array_equal([f.consistency.max() for f in out],
                                  [max(k, t - 1 - k) for k in range(t)])


@pytest.mark.parametrize("name", TRACKER_NAMES)
def test_crossing_paths_keep_identities(name):
    # A goes along +x, B along +y, both through the origin, B two frames after A (4 m apart then);
    # small detection noise (seeded).
    t, rng = 16, np.random.default_rng(0)
    a = linear_track((-10.0, 0.0), (2.0, 0.0), t, size=(1.0, 0.6))
    b = linear_track((0.0, -14.0), (0.0, 2.0), t, size=(1.0, 0.6))
    a[:, :2] += rng.normal(0, 0.05, (t, 2))
    b[:, :2] += rng.normal(0, 0.05, (t, 2))
    tracks = track_log(frames_from_tracks([a, b], t), identity_poses(t), tracker=name)
    assert len(tracks.forward.tracklets) == 2 and len(tracks.backward.tracklets) == 2
    for tr in tracks.forward.tracklets:
        truth = a if abs(tr.bev[0, 0] + 10) < 1 else b
        np.testing.assert_allclose(tr.bev[:, :2], truth[:, :2], atol=1e-9)


def test_one_frame_flicker_is_bridged():
    t, gap = 12, 5
    a = linear_track((0.0, 2.0), (1.0, 0.5), t)
    a_missing = a.copy()
    a_missing[gap] = np.nan
    frames = frames_from_tracks([a_missing], t)
    tracks = track_log(frames, identity_poses(t))
    assert len(tracks.forward.tracklets) == 1
    tr = tracks.forward.tracklets[0]
    np.testing.assert_array_equal(tr.frames, np.arange(t))
    np.testing.assert_array_equal(tr.detection == -1, np.arange(t) == gap)
    # the filled-in box is the constant-velocity forecast: exactly the true box here
    np.testing.assert_allclose(tr.bev[gap], a[gap], atol=1e-6)
    # m_t counts steps, the extrapolated one included: frame k has m = k forward
    fwd = [int(m[0]) for m in tracks.forward.consistency if len(m)]
    assert fwd == [k for k in range(t) if k != gap]
    # the confidence decays once, by 0.9, at the gap
    assert tr.confidence[gap] == pytest.approx(0.9 * tr.confidence[gap - 1])
    # counting matched detections only (the alternative reading) gives one less after the gap
    alt = track_log(frames, identity_poses(t), count_extrapolated=False)
    alt_fwd = [int(m[0]) for m in alt.forward.consistency if len(m)]
    assert alt_fwd == [k if k < gap else k - 1 for k in range(t) if k != gap]


def test_parked_car_seen_from_moving_turning_ego_is_one_tracklet():
    t = 8
    # the ego drives 8 m per frame (beyond the 5 m gate in ego coordinates) while turning
    poses = np.stack([se3_from_xyz_yaw(8.0 * k, 0.3 * k * k, 0.0, 0.05 * k) for k in range(t)])
    car_world = Boxes.from_bev(np.array([[60.0, 8.0, 4.5, 1.9, 0.3]]))
    frames = [car_world.transform(invert_rigid(p)) for p in poses]
    assert np.hypot(frames[1].x - frames[0].x, frames[1].y - frames[0].y) > 5.0
    tracks = track_log(frames, poses)
    assert len(tracks.forward.tracklets) == 1
    tr = tracks.forward.tracklets[0]
    assert tr.num_detections == t
    # it stays still in the log frame (the ego frame of frame 0), where it is at frames[0]'s box
    np.testing.assert_allclose(tr.bev, np.repeat(frames[0].bev.astype(float), t, 0), atol=1e-4)
    assert [float(m[0]) for m in tracks.consistency] == [max(k, t - 1 - k) for k in range(t)]
    # in ego coordinates (wrong poses) the same detections fall apart into one tracklet per frame
    assert len(track_log(frames, identity_poses(t)).forward.tracklets) == t


def test_far_world_coordinates_give_the_same_tracks():
    t = 10
    a = linear_track((0.0, 0.0), (1.2, 0.1), t)
    b = linear_track((10.0, 5.0), (-0.3, 0.8), t)
    frames = frames_from_tracks([a, b], t)
    far = np.stack([se3_from_xyz_yaw(5.0e5, 4.2e6, 30.0, 1.0)] * t)
    near = track_log(frames, identity_poses(t))
    utm = track_log(frames, far)
    assert partition(near.track_id) == partition(utm.track_id)
    for x, y in zip(near.consistency, utm.consistency, strict=True):
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------------- bidirectional passes


@pytest.mark.parametrize("name", TRACKER_NAMES)
def test_forward_and_backward_agree_on_clean_sequence(name):
    t = 15
    tracks = [
        linear_track((-20.0, -10.0), (1.0, 0.2), t),
        linear_track((0.0, 12.0), (0.0, -0.5), t),
        linear_track((25.0, 0.0), (-1.2, 0.0), t),
    ]
    frames = frames_from_tracks(tracks, t)
    lt = track_log(frames, identity_poses(t), tracker=name)
    assert partition(lt.forward.track_id) == partition(lt.backward.track_id)
    assert len(lt.forward.tracklets) == len(lt.backward.tracklets) == 3
    for k in range(t):
        np.testing.assert_array_equal(lt.forward.consistency[k], np.full(3, k))
        np.testing.assert_array_equal(lt.backward.consistency[k], np.full(3, t - 1 - k))
        np.testing.assert_array_equal(lt.consistency[k], np.full(3, max(k, t - 1 - k)))
    fwd = sorted((tr.frames.tolist(), tr.bev.round(6).tolist()) for tr in lt.forward.tracklets)
    bwd = sorted((tr.frames.tolist(), tr.bev.round(6).tolist()) for tr in lt.backward.tracklets)
    assert fwd == bwd


# ---------------------------------------------------------------------------- tracker dynamics


def test_confidence_update_and_termination_hand_computed():
    trk = OnlineTracker()
    box = np.array([[3.0, 4.0, 4.0, 2.0, 0.0]])
    empty = np.zeros((0, 5))
    # detected at 0 and 1: c = 0.9, then (0.9·0.9 + 1)/(0.9 + 1)
    res = trk.track([box, box])
    np.testing.assert_allclose(res.tracklets[0].confidence, [0.9, (0.81 + 1.0) / 1.9])
    # detected at frame 2: w = 0.9 + 0.81 = 1.71
    res = trk.track([box, box, box])
    c1 = (0.81 + 1.0) / 1.9
    assert res.tracklets[0].confidence[2] == pytest.approx((1.71 * c1 + 1.0) / 2.71)
    # a lone detection's tracklet: c = 0.9^(j+1) after j misses, ends once below 0.1 (j = 21)
    seq = [box] + [empty] * 20 + [box]  # back at frame 21: still alive (0.9^21 = 0.109)
    res = trk.track(seq)
    assert len(res.tracklets) == 1 and res.consistency[21][0] == 21
    np.testing.assert_allclose(res.tracklets[0].confidence[:21], 0.9 ** np.arange(1, 22))
    seq = [box] + [empty] * 21 + [box]  # frame 22: ended after frame 21 (0.9^22 = 0.098)
    res = trk.track(seq)
    assert len(res.tracklets) == 2 and res.consistency[22][0] == 0


def test_nms_over_tracklets_ends_the_duplicate():
    t = 10
    a = linear_track((0.0, 0.0), (1.0, 0.0), t)
    dup = np.full_like(a, np.nan)
    dup[5] = a[5] + [0.5, 0.0, 0.0, 0.0, 0.0]  # IoU 7/9 with the true box
    lt = track_log(frames_from_tracks([a, dup], t), identity_poses(t))
    lengths = sorted(len(tr) for tr in lt.forward.tracklets)
    assert lengths == [1, t]  # the duplicate's tracklet (c = 0.9 < ~0.99) was suppressed at once
    assert sorted(lt.consistency[5].tolist()) == [0.0, 5.0]


def test_nms_disabled_keeps_the_duplicate_alive():
    t = 10
    a = linear_track((0.0, 0.0), (1.0, 0.0), t)
    dup = np.full_like(a, np.nan)
    dup[5] = a[5] + [0.5, 0.0, 0.0, 0.0, 0.0]
    trk = OnlineTracker(nms_iou=None)
    lt = track_log(frames_from_tracks([a, dup], t), identity_poses(t), tracker=trk)
    # not suppressed, the duplicate's tracklet survives, but keeps only its own detection
    assert sorted(tr.num_detections for tr in lt.forward.tracklets) == [1, t]


def test_heading_extrapolation_wraps_across_pi():
    trk = OnlineTracker()
    yaws = [math.pi - 0.1, -math.pi + 0.1]  # +0.2 rad per frame across the ±π seam
    frames = [np.array([[k * 1.0, 0.0, 4.0, 2.0, y]]) for k, y in enumerate(yaws)]
    frames.append(np.zeros((0, 5)))
    frames.append(np.array([[3.0, 0.0, 4.0, 2.0, -math.pi + 0.5]]))
    tr = trk.track(frames).tracklets[0]
    assert tr.detection.tolist() == [0, 0, -1, 0]
    assert tr.bev[2, 4] == pytest.approx(-math.pi + 0.3)
    np.testing.assert_allclose(tr.bev[2, :2], [2.0, 0.0])


@pytest.mark.parametrize("renamed", [(2.0, 4.0, 0.1 + math.pi / 2), (4.0, 2.0, 0.1 - math.pi),
                                     (2.0, 4.0, 0.1 - math.pi / 2)])
def test_sides_swapped_or_heading_flipped_is_no_turn_to_extrapolate(renamed):
    """A detection written the other way round one frame later (l < w with the yaw turned by 90°,
    or the yaw turned by 180°) is the same rectangle: the filled-in box of the next (missed)
    frame is that rectangle moved on, not one turned by another quarter or half turn."""
    trk = OnlineTracker(nms_iou=None)
    l, w, yaw = renamed
    frames = [np.array([[0.0, 0.0, 4.0, 2.0, 0.1]]), np.array([[1.0, 0.0, l, w, yaw]]),
              np.zeros((0, 5)), np.array([[3.0, 0.0, 4.0, 2.0, 0.1]])]
    tr = trk.track(frames).tracklets[0]
    assert tr.detection.tolist() == [0, 0, -1, 0]
    filled = tr.bev[2]
    np.testing.assert_allclose(filled[:2], [2.0, 0.0])
    np.testing.assert_allclose(filled[2:4], [l, w])
    assert filled[4] == pytest.approx(wrap_angle(yaw))  # the last box's heading, no turn added
    corners = box_corners(tr.bev[1:3])  # same rectangle, moved by 1 m along x
    np.testing.assert_allclose(corners[1] - corners[0], np.tile([1.0, 0.0], (4, 1)), atol=1e-9)


def test_unmatched_beyond_gate_starts_new_tracklet():
    box = np.array([[0.0, 0.0, 4.0, 2.0, 0.0]])
    far = box + [5.01, 0, 0, 0, 0]
    near = box + [4.99, 0, 0, 0, 0]
    assert OnlineTracker().track([box, far]).consistency[1].tolist() == [0.0]
    assert OnlineTracker().track([box, near]).consistency[1].tolist() == [1.0]


# ------------------------------------------------------------------------------ empty frames


@pytest.mark.parametrize("name", TRACKER_NAMES)
@pytest.mark.parametrize("empty_at", [(), (0,), (0, 1), (4,), (8, 9), (0, 4, 9), tuple(range(10))])
def test_empty_frames_anywhere(name, empty_at):
    t = 10
    a = linear_track((0.0, 0.0), (1.0, 0.0), t)
    a[list(empty_at)] = np.nan
    frames = frames_from_tracks([a], t)
    out = temporal_consistency(frames, identity_poses(t), tracker=name)
    assert len(out) == t
    for k, b in enumerate(out):
        assert len(b) == (0 if k in empty_at else 1)
        assert b.track_id.dtype == np.int64 and b.consistency.dtype == np.float32
    ids = {int(i) for b in out for i in b.track_id}
    assert len(ids) == (0 if len(empty_at) == t else 1)  # gaps of ≤ 21 frames are bridged


def test_zero_frames_and_all_empty():
    assert temporal_consistency([], np.zeros((0, 4, 4))) == []
    lt = track_log([Boxes.empty()] * 3, identity_poses(3))
    assert lt.forward.tracklets == [] and [len(m) for m in lt.consistency] == [0, 0, 0]


# ------------------------------------------------------------------------------- matching


def _greedy_reference(dist, priority, gate):
    out = np.full(dist.shape[0], -1)
    free = np.ones(dist.shape[1], bool)
    for j in priority:
        cand = np.flatnonzero(free & (dist[j] <= gate))
        if len(cand):
            best = cand[np.argmin(dist[j, cand])]
            out[j], free[best] = best, False
    return out


@pytest.mark.parametrize("loop_pairs", [0, 10**9], ids=["vectorised-first", "loop-only"])
@pytest.mark.parametrize("seed", range(40))
def test_greedy_distance_match_equals_sequential_loop(seed, loop_pairs, monkeypatch):
    # both paths of the matcher: uncontested tracklets resolved vectorised, or every pair walked
    monkeypatch.setattr("oyster.tracking.matching.LOOP_PAIRS", loop_pairs)
    rng = np.random.default_rng(seed)
    k, d = rng.integers(0, 9, 2) if seed < 30 else rng.integers(10, 30, 2)
    # few distinct values so that many tracklets want the same detection
    dist = rng.integers(0, 8, (k, d)).astype(float) + rng.uniform(0, 1e-3, (k, d))
    priority = rng.permutation(k)
    got = greedy_distance_match(*dense_pairs(dist, 5.0), dist.shape, priority)
    np.testing.assert_array_equal(got, _greedy_reference(dist, priority, 5.0))


@pytest.mark.parametrize("seed", range(25))
def test_hungarian_match_is_optimal_among_gated_assignments(seed):
    rng = np.random.default_rng(100 + seed)
    k, d = (int(v) for v in rng.integers(1, 6, 2))
    dist = rng.uniform(0, 8, (k, d))
    got = hungarian_match(*dense_pairs(dist, 5.0), dist.shape, np.arange(k))
    pairs = [(j, int(i)) for j, i in enumerate(got) if i >= 0]
    assert all(dist[j, i] <= 5.0 for j, i in pairs)
    assert len({i for _, i in pairs}) == len(pairs)
    # brute force: most gated pairs first, then least total distance
    best = (0, 0.0)
    for perm in itertools.permutations(range(max(k, d)), k):
        sel = [(j, i) for j, i in enumerate(perm) if i < d and dist[j, i] <= 5.0]
        key = (len(sel), -sum(dist[j, i] for j, i in sel))
        best = max(best, key)
    assert len(pairs) == best[0]
    assert sum(dist[j, i] for j, i in pairs) == pytest.approx(-best[1])


# ------------------------------------------------------------------------------- registry, errors


def test_registry_builds_both_trackers():
    g = TRACKERS.build("greedy", max_distance=3.0)
    h = TRACKERS.build("hungarian")
    assert g.matcher is greedy_distance_match and g.max_distance == 3.0
    assert h.matcher is hungarian_match


def test_bad_parameters_and_inputs_raise_clear_errors():
    with pytest.raises(ConfigError, match="max_distance"):
        OnlineTracker(max_distance=0)
    with pytest.raises(ConfigError, match="matching strategy"):
        OnlineTracker(matcher="nearest")
    with pytest.raises(ConfigError, match="greedy"):
        temporal_consistency([Boxes.empty()], identity_poses(1), tracker="greedy", gate=3)
    with pytest.raises(DataError, match="2 frames of boxes but 1 poses"):
        temporal_consistency([Boxes.empty()] * 2, identity_poses(1))
    bad = identity_poses(2)
    bad[1, 0, 0] = 2.0
    with pytest.raises(DataError, match="log 'L7', frame 1"):
        track_log([Boxes.empty()] * 2, bad, log_id="L7")


# ------------------------------------------------------------------------ NMS candidate bound


@pytest.mark.parametrize("seed", range(6))
def test_overlap_candidates_never_miss_a_pair_above_threshold(seed):
    from oyster.geometry import bev_iou
    from oyster.tracking.greedy import overlap_candidates

    rng = np.random.default_rng(seed)
    n = 150
    bev = np.column_stack([rng.uniform(0, 25, (n, 2)), rng.uniform(0.5, 6, n),
                           rng.uniform(0.3, 2.5, n), rng.uniform(-math.pi, math.pi, n)])
    bev[: n // 3, 4] = 0.3  # many boxes with one heading: the bound is exact for them
    for t in (0.0, 0.1, 0.5):
        iou = np.asarray(bev_iou(bev, bev))
        want = {(i, j) for i, j in zip(*np.nonzero(iou > t), strict=True) if i < j}
        got = {tuple(p) for p in overlap_candidates(bev, t).tolist()}
        assert want <= got
        same = np.zeros(n, bool)
        same[: n // 3] = True
        # aligned pairs: the bound is the true intersection, so no false candidates among them
        extra = {(i, j) for i, j in got - want if same[i] and same[j]}
        assert all(iou[i, j] >= t - 1e-5 for i, j in extra)


@pytest.mark.parametrize("seed", range(4))
def test_overlap_bound_on_floats_equals_the_vectorised_bound(seed, monkeypatch):
    """The few-pairs path (Python floats) and the vectorised one give the same candidates."""
    from oyster.geometry import bev_iou
    from oyster.tracking import candidates

    rng = np.random.default_rng(100 + seed)
    for trial in range(40):
        n = int(rng.integers(2, 12))
        bev = np.column_stack([rng.uniform(0, 8, (n, 2)), rng.uniform(0.5, 6, n),
                               rng.uniform(0.3, 2.5, n), rng.uniform(-4, 4, n)])
        if trial % 3 == 0:
            bev[:, 4] = 0.25  # one heading: the bound is exact
        for t in (0.0, 0.1, 0.5):
            monkeypatch.setattr(candidates, "SCALAR_PAIRS", 10**9)
            few = candidates.overlap_candidates(bev, t)
            monkeypatch.setattr(candidates, "SCALAR_PAIRS", -1)
            vec = candidates.overlap_candidates(bev, t)
            np.testing.assert_array_equal(few, vec)
            iou = np.asarray(bev_iou(bev, bev))
            want = {(i, j) for i, j in zip(*np.nonzero(iou > t), strict=True) if i < j}
            assert want <= {tuple(p) for p in few.tolist()}


def test_sparse_and_dense_candidate_pairs_agree():
    from oyster.tracking.greedy import candidate_pairs_by_centre_distance

    rng = np.random.default_rng(5)
    a, b = rng.uniform(0, 60, (120, 2)), rng.uniform(0, 60, (90, 2))  # sweep path
    rows, cols, dist = candidate_pairs_by_centre_distance(a, b, 5.0)
    want = dense_pairs(np.hypot(*(a[:, None] - b[None]).transpose(2, 0, 1)), 5.0)
    got = sorted(zip(rows.tolist(), cols.tolist(), np.round(dist, 9).tolist(), strict=True))
    ref = sorted(zip(want[0].tolist(), want[1].tolist(), np.round(want[2], 9).tolist(),
                     strict=True))
    assert got == ref


def _noisy_scene(seed: int, t: int = 25) -> list[np.ndarray]:
    """Objects with missed detections, duplicates (NMS work) and false positives."""
    rng = np.random.default_rng(seed)
    n = 12
    start, vel = rng.uniform(-30, 30, (n, 2)), rng.normal(0, 0.7, (n, 2))
    out = []
    for k in range(t):
        xy = start + k * vel + rng.normal(0, 0.15, (n, 2))
        bev = np.column_stack([xy, np.full(n, 4.0), np.full(n, 1.8), rng.uniform(-3, 3, n)])
        bev = bev[rng.random(n) < 0.85]
        dup = bev[: 2] + [0.6, 0.3, 0.0, 0.0, 0.1]
        fp = np.column_stack([rng.uniform(-30, 30, (3, 2)), np.ones((3, 2)), np.zeros(3)])
        out.append(np.concatenate([bev, dup, fp]))
    return out


@pytest.mark.parametrize("name", TRACKER_NAMES)
def test_lockstep_passes_equal_separate_passes(name):
    trk = TRACKERS.build(name)
    a, b = _noisy_scene(0), _noisy_scene(1, t=17)
    together = trk.track_many([a, b[::-1]], [None, np.arange(17)[::-1]])
    alone = [trk.track(a), trk.track(b[::-1], np.arange(17)[::-1])]
    for x, y in zip(together, alone, strict=True):
        for u, v in zip(x.consistency + x.track_id, y.consistency + y.track_id, strict=True):
            np.testing.assert_array_equal(u, v)
        assert len(x.tracklets) == len(y.tracklets)
        for p, q in zip(x.tracklets, y.tracklets, strict=True):
            np.testing.assert_array_equal(p.frames, q.frames)
            np.testing.assert_array_equal(p.bev, q.bev)
    # the scene does exercise NMS: some tracklets were ended by it
    no_nms = OnlineTracker(nms_iou=None, matcher=name).track(a)
    assert len(no_nms.tracklets) != len(alone[0].tracklets) or any(
        len(p) != len(q) for p, q in zip(no_nms.tracklets, alone[0].tracklets, strict=True))


def test_grouped_candidate_pairs_equal_one_search_per_group():
    from oyster.tracking import greedy

    rng = np.random.default_rng(6)
    for k, d in ((40, 12), (300, 80)):  # dense and sweep paths
        a, b = rng.uniform(-30, 30, (k, 2)), rng.uniform(-30, 30, (d, 2))
        ga, gb = rng.integers(0, 3, k), rng.integers(0, 3, d)
        rows, cols, dist = greedy.candidate_pairs_by_centre_distance(a, b, 5.0, ga, gb)
        assert (np.diff(rows) >= 0).all()  # sorted by row
        want = set()
        for g in range(3):
            ia, ib = np.flatnonzero(ga == g), np.flatnonzero(gb == g)
            r, c, _ = greedy.candidate_pairs_by_centre_distance(a[ia], b[ib], 5.0)
            want |= set(zip(ia[r].tolist(), ib[c].tolist(), strict=True))
        assert set(zip(rows.tolist(), cols.tolist(), strict=True)) == want
        np.testing.assert_allclose(dist, np.hypot(*(a[rows] - b[cols]).T), rtol=1e-15)


@pytest.mark.parametrize("n", [5, 60, 400])  # all pairs / sweep
def test_pairs_within_reach_equal_brute_force(n):
    from oyster.tracking.greedy import _pairs_within

    rng = np.random.default_rng(n)
    xy = rng.uniform(-50, 50, (n, 2))
    reach = rng.uniform(0.5, 4.0, n)
    groups = rng.integers(0, 2, n)
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    for g in (None, groups):
        near = d < reach[:, None] + reach[None, :]
        if g is not None:
            near &= g[:, None] == g[None, :]
        want = set(zip(*np.nonzero(np.triu(near, 1)), strict=True))
        i, j = _pairs_within(xy, reach, g)
        assert (i < j).all() and set(zip(i.tolist(), j.tolist(), strict=True)) == want


@pytest.mark.parametrize("name", TRACKER_NAMES)
def test_lockstep_of_three_sequences_of_different_lengths(name):
    trk = TRACKERS.build(name)
    seqs = [_noisy_scene(3, t=9), _noisy_scene(4, t=20)[::-1], [], _noisy_scene(5, t=1)]
    ids = [None, np.arange(20)[::-1], None, None]
    together = trk.track_many(seqs, ids)
    for seq, fid, x in zip(seqs, ids, together, strict=True):
        y = trk.track(seq, fid)
        assert len(x.consistency) == len(seq)
        for u, v in zip(x.consistency + x.track_id, y.consistency + y.track_id, strict=True):
            np.testing.assert_array_equal(u, v)
        assert [(p.track_id, p.frames.tolist()) for p in x.tracklets] == [
            (q.track_id, q.frames.tolist()) for q in y.tracklets]


def test_log_frame_in_one_pass_equals_frame_by_frame():
    from oyster.geometry.transforms import se2_from_se3, wrap_angle
    from oyster.tracking.consistency import to_log_frame

    rng = np.random.default_rng(8)
    poses = np.stack([se3_from_xyz_yaw(*rng.uniform(-1e3, 1e3, 3), rng.uniform(-4, 4))
                      for _ in range(6)])
    frames = [Boxes.from_bev(np.column_stack([rng.uniform(-50, 50, (m, 2)), np.full((m, 2), 2.0),
                                              rng.uniform(-3, 3, m)]).reshape(-1, 5))
              for m in (3, 0, 5, 1, 0, 4)]
    got = to_log_frame(frames, poses)
    inv0 = invert_rigid(poses[0])
    for boxes, pose, out in zip(frames, poses, got, strict=True):
        se2 = se2_from_se3(inv0 @ pose)
        bev = boxes.bev.astype(np.float64)
        xy = bev[:, :2] @ se2[:2, :2].T + se2[:2, 2]
        yaw = wrap_angle(bev[:, 4] + np.arctan2(se2[1, 0], se2[0, 0]))
        np.testing.assert_allclose(out, np.column_stack([xy, bev[:, 2:4], yaw]), atol=1e-9)


def test_batched_rigidity_check_equals_is_rigid():
    from oyster.geometry.transforms import is_rigid
    from oyster.tracking.consistency import _rigid_poses

    rng = np.random.default_rng(9)
    poses = np.stack([se3_from_xyz_yaw(*rng.uniform(-10, 10, 3), rng.uniform(-3, 3))
                      for _ in range(12)])
    poses[1, 0, 0] += 1e-3  # not orthonormal
    poses[2, 0, 0] += 1e-5  # within tolerance
    poses[3, 3, 2] = 0.5  # bad bottom row
    poses[4, 1, 3] = np.nan
    poses[5, :3, :3] *= -1.0  # det -1
    poses[6, 2, 3] = 1e7  # far away is fine
    np.testing.assert_array_equal(_rigid_poses(poses), [is_rigid(p) for p in poses])
    assert _rigid_poses(np.zeros((0, 4, 4))).shape == (0,)


@pytest.mark.parametrize("name", TRACKER_NAMES)
def test_track_logs_equals_track_log_per_log(name):
    from oyster.tracking import track_log, track_logs

    rng = np.random.default_rng(8)
    logs = []
    for seed, t in ((10, 14), (11, 25), (12, 0), (13, 1)):  # different lengths, an empty log
        frames = [Boxes.from_bev(b) for b in _noisy_scene(seed, t=t)]
        poses = np.array([se3_from_xyz_yaw(rng.normal(0, 50), rng.normal(0, 50), 0.0,
                                           rng.uniform(-3, 3)) for _ in range(t)]
                         ).reshape(t, 4, 4)
        logs.append((frames, poses))
    together = track_logs(logs, name, log_ids=["a", "b", "c", "d"])
    for (frames, poses), x in zip(logs, together, strict=True):
        y = track_log(frames, poses, name)
        for u, v in zip(x.consistency + x.track_id, y.consistency + y.track_id, strict=True):
            np.testing.assert_array_equal(u, v)
        np.testing.assert_array_equal(x.world_from_log, y.world_from_log)
        for res_x, res_y in ((x.forward, y.forward), (x.backward, y.backward)):
            assert [(p.track_id, p.frames.tolist()) for p in res_x.tracklets] == [
                (q.track_id, q.frames.tolist()) for q in res_y.tracklets]
            for p, q in zip(res_x.tracklets, res_y.tracklets, strict=True):
                np.testing.assert_array_equal(p.bev, q.bev)
    with pytest.raises(DataError, match="2 logs but 1 log ids"):
        track_logs(logs[:2], name, log_ids=["a"])
