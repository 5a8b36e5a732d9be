"""Assignment of detections to tracklet forecasts: greedy (the paper's) and Hungarian (scipy).

The tracker finds the candidate pairs of one frame, (tracklet, detection) whose centroid distance is
within the gate (5.0 m), with
:func:`oyster.tracking.candidates.candidate_pairs_by_centre_distance` (a dense distance matrix for
a few boxes, a sweep along x for many, so a large frame costs O(pairs) rather than O(K·D)). A
matcher is a function ``(rows, cols, dist, shape, priority) -> (K,) int64``:

* ``rows``, ``cols``: ``(P,) int64`` tracklet and detection index of each candidate pair;
* ``dist``: ``(P,) float64`` their centroid distance, metres (every pair is within the gate);
* ``shape``: ``(K, D)``, the numbers of tracklets and detections;
* ``priority``: ``(K,) int64`` tracklet indices in the order in which they choose (first chooses
  first);

and returns per tracklet the index of its detection or ``-1``. A detection goes to at most one
tracklet; only candidate pairs can be matched. Register another strategy by adding it to
:data:`MATCHERS`, or pass the callable to the tracker. :func:`dense_pairs` turns a ``(K, D)``
distance matrix into this form.

(``greedy_distance_match`` is the tracker's matcher, by centroid distance, tracklets choosing in
priority order; ``oyster.metrics.matching.greedy_match`` is the evaluation's, by IoU or ΔDTC,
detections choosing in score order.)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from oyster.errors import ConfigError

Matcher = Callable[[np.ndarray, np.ndarray, np.ndarray, tuple[int, int], np.ndarray], np.ndarray]


#: Up to this many candidate pairs the greedy matcher walks all of them in one Python loop (a few
#: numpy calls); beyond it, the tracklets no other tracklet competes with are resolved vectorised
#: first and only the contested ones walked. Both give the sequential greedy's answer (measured:
#: the walk alone is as fast up to ~300 pairs, the lock-step tracker's ~25 to ~300 per step).
LOOP_PAIRS = 512


def dense_pairs(dist: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate pairs ``(rows, cols, dist)`` of a ``(K, D)`` distance matrix within the gate."""
    rows, cols = np.nonzero(np.asarray(dist) <= max_distance)
    return rows.astype(np.int64), cols.astype(np.int64), np.asarray(dist)[rows, cols]


def greedy_distance_match(rows: np.ndarray, cols: np.ndarray, dist: np.ndarray,
                          shape: tuple[int, int], priority: np.ndarray) -> np.ndarray:
    """Sequential greedy assignment: each tracklet, in ``priority`` order, takes its nearest
    still-free candidate detection (ties: the lower detection index), or none.

    This is the paper's matcher ("for each existing tracklet ... find the nearest detection ... if
    the closest distance is greater than 5.0 m, the tracklet has no match"), made one-to-one: a
    detection already taken by a tracklet earlier in the order is not available to later ones.

    The result equals the one-tracklet-at-a-time loop: the candidate pairs, sorted by tracklet
    priority, then distance, then detection index, are walked once, a pair taken when both its
    tracklet and its detection are still free. With more than :data:`LOOP_PAIRS` pairs the
    tracklets none of whose candidates is wanted by another tracklet are first resolved at once
    (vectorised: they cannot interfere with anybody), and only the pairs of the others are walked.
    """
    k, d = shape
    out = np.full(k, -1, dtype=np.int64)
    if len(rows) == 0:
        return out
    hr, hc, hd = rows, cols, dist
    if len(rows) > LOOP_PAIRS:
        wanted = np.bincount(cols, minlength=d)
        contested = np.bincount(rows, weights=wanted[cols] >= 2, minlength=k) > 0
        # uncontested tracklets: nearest candidate (ties: lower detection index)
        free = ~contested[rows]
        fr, fc, fd = rows[free], cols[free], dist[free]
        if len(fr):
            order = np.lexsort((fc, fd, fr))
            fr, fc = fr[order], fc[order]
            first = np.empty(len(fr), bool)
            first[0] = True
            np.not_equal(fr[1:], fr[:-1], out=first[1:])
            out[fr[first]] = fc[first]
        if not contested.any():
            return out
        hard = ~free
        hr, hc, hd = rows[hard], cols[hard], dist[hard]
    # the sequential walk: pairs by tracklet priority, then distance, then detection index
    rank = np.empty(k, dtype=np.int64)
    rank[priority] = np.arange(k)
    order = np.lexsort((hc, hd, rank[hr]))
    done: set[int] = set()
    taken: set[int] = set()
    for r, c in zip(hr[order].tolist(), hc[order].tolist(), strict=True):
        if r in done or c in taken:
            continue
        out[r] = c
        done.add(r)
        taken.add(c)
    return out


def hungarian_match(rows: np.ndarray, cols: np.ndarray, dist: np.ndarray, shape: tuple[int, int],
                    priority: np.ndarray) -> np.ndarray:
    """Optimal one-to-one assignment minimising the summed distance (``scipy`` Hungarian).

    Non-candidate pairs cost a constant larger than any sum of candidate distances, so the solution
    first maximises the number of candidate pairs matched, then minimises their summed distance;
    non-candidate pairs in the solution are dropped. ``priority`` is unused (common signature).
    Only the tracklets and detections with a candidate enter the (dense) cost matrix.
    """
    from scipy.optimize import linear_sum_assignment

    k, _ = shape
    out = np.full(k, -1, dtype=np.int64)
    if len(rows) == 0:
        return out
    ur, ri = np.unique(rows, return_inverse=True)
    uc, ci = np.unique(cols, return_inverse=True)
    big = float(dist.max()) * (min(len(ur), len(uc)) + 1) + 1.0
    cost = np.full((len(ur), len(uc)), big)
    ok = np.zeros((len(ur), len(uc)), bool)
    cost[ri, ci] = dist
    ok[ri, ci] = True
    r, c = linear_sum_assignment(cost)
    keep = ok[r, c]
    out[ur[r[keep]]] = uc[c[keep]]
    return out


MATCHERS: dict[str, Matcher] = {"greedy": greedy_distance_match, "hungarian": hungarian_match}

# Matchers whose answer on several independent problems at once (no candidate pair between them)
# is their answers one by one: the tracker may then match all its passes in one call.
# greedy_distance_match is: tracklets interact only through a shared candidate detection. The
# Hungarian solver is called per pass (equal-cost optima could be chosen differently).
SEPARABLE_MATCHERS: frozenset[Matcher] = frozenset({greedy_distance_match})


def get_matcher(matcher: str | Matcher) -> Matcher:
    """A matcher by name (``"greedy"``, ``"hungarian"``) or the callable itself."""
    if callable(matcher):
        return matcher
    try:
        return MATCHERS[matcher]
    except KeyError:
        raise ConfigError(
            f"unknown matching strategy {matcher!r}; known: {sorted(MATCHERS)}"
        ) from None
