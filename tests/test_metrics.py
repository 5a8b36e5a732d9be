"""Tests of oyster.metrics: hand-computed cases, properties, and a slow independent reference.

The reference (``reference_metrics``) is written from the definitions in docs/metrics.md with plain
Python loops and shapely polygons for IoU and distance-to-collision; it shares no code with
``oyster.metrics`` or ``oyster.geometry``.
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch
from shapely.geometry import Point, Polygon

from oyster import Boxes, ConfigError, DataError, Region
from oyster.metrics import (
    DetectionMetrics,
    DTCAveragePrecision,
    DTCRecall,
    IoUAveragePrecision,
    IoURecall,
    average_precision,
    precision_recall_curve,
    recall,
)
from oyster.metrics.matching import assign_buckets, greedy_match, select_detections

# ------------------------------------------------------------------------------------ helpers


def box(x, y, l=4.0, w=2.0, yaw=0.0):
    return [x, y, l, w, yaw]


def pred(boxes, scores):
    return {
        "boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 5),
        "scores": torch.tensor(scores, dtype=torch.float32),
    }


def gt(boxes, ignore=None):
    out = {"boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 5)}
    if ignore is not None:
        out["ignore"] = torch.tensor(ignore, dtype=torch.bool)
    return out


def run(preds, targets, **kwargs):
    metric = DetectionMetrics(**kwargs)
    metric.update(preds, targets)
    return {k: float(v) for k, v in metric.compute().items()}


# --------------------------------------------------------------------- the slow reference


def _polygon(b):
    x, y, l, w, yaw = (float(v) for v in b)
    c, s = math.cos(yaw), math.sin(yaw)
    pts = []
    for dx, dy in ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2)):
        pts.append((x + c * dx - s * dy, y + s * dx + c * dy))
    return Polygon(pts)


def _ref_iou(a, b):
    pa, pb = _polygon(a), _polygon(b)
    inter = pa.intersection(pb).area
    union = pa.area + pb.area - inter
    return inter / union if union > 0 else 0.0


def _ref_dtc(b):
    return Point(0.0, 0.0).distance(_polygon(b))  # 0 when the origin is inside


def _ref_bucket(x, buckets):
    for i, (lo, hi) in enumerate(buckets):
        if lo <= x < hi or (i == len(buckets) - 1 and x == hi):
            return i
    return -1


def _ref_ap(pairs, num_gt, interpolation):
    """pairs: list of (score, is_tp) without ignored detections."""
    if num_gt == 0:
        return float("nan")
    pairs = sorted(pairs, key=lambda p: -p[0])
    points = []  # (precision, recall) at each distinct score
    tp = n = 0
    for k, (s, hit) in enumerate(pairs):
        tp += hit
        n += 1
        if k == len(pairs) - 1 or pairs[k + 1][0] != s:
            points.append((tp / n, tp / num_gt))
    if interpolation == "all":
        area, prev = 0.0, 0.0
        for k, (_, r) in enumerate(points):
            best = max(p for p, _ in points[k:])
            area += (r - prev) * best
            prev = r
        return area
    total = 0.0
    for k in range(101):
        r = k / 100
        cands = [p for p, rr in points if rr >= r]
        total += max(cands) if cands else 0.0
    return total / 101


def reference_metrics(
    preds,
    targets,
    iou_ts=(0.3, 0.5, 0.7),
    dtc_ts=(1.5, 1.0, 0.5),
    max_det=100,
    region=(0, 80, -40, 40),
    buckets=((0, 40), (40, 80)),
    interpolation="all",
):
    """Plain-Python, shapely-based AP and recall per the definitions (slow, obviously correct)."""
    x0, x1, y0, y1 = region

    def inside(b):
        return x0 <= b[0] <= x1 and y0 <= b[1] <= y1

    crit = [("iou", t) for t in iou_ts] + [("dtc", t) for t in dtc_ts]
    records = {c: [] for c in crit}  # (score, outcome, bucket)
    n_gt = [0] * (1 + len(buckets))
    for p, g in zip(preds, targets, strict=True):
        dets = [
            (list(map(float, b)), float(s)) for b, s in zip(p["boxes"], p["scores"], strict=True)
        ]
        dets = [d for d in dets if inside(d[0])]
        order = sorted(range(len(dets)), key=lambda i: -dets[i][1])[:max_det]
        dets = [dets[i] for i in order]
        ign = g.get("ignore", [False] * len(g["boxes"]))
        gts = [(list(map(float, b)), bool(f)) for b, f in zip(g["boxes"], ign, strict=True)]
        gts = [q for q in gts if inside(q[0])]
        for b, f in gts:
            if not f:
                n_gt[0] += 1
                k = _ref_bucket(b[0], buckets)
                if k >= 0:
                    n_gt[1 + k] += 1
        iou = [[_ref_iou(d[0], q[0]) for q in gts] for d in dets]
        ddtc = [[abs(_ref_dtc(d[0]) - _ref_dtc(q[0])) for q in gts] for d in dets]
        for c in crit:
            kind, t = c
            taken = [False] * len(gts)
            for i, (b, s) in enumerate(dets):
                best = None
                for want_ignored in (False, True):  # a non-ignored box first
                    for j, (_, f) in enumerate(gts):
                        if taken[j] or f != want_ignored or iou[i][j] <= 0:
                            continue
                        ok = iou[i][j] >= t if kind == "iou" else ddtc[i][j] <= t
                        if ok and (best is None or iou[i][j] > iou[i][best]):
                            best = j
                    if best is not None:
                        break
                if best is None:
                    records[c].append((s, 0, _ref_bucket(b[0], buckets)))
                else:
                    taken[best] = True
                    outcome = -1 if gts[best][1] else 1
                    records[c].append((s, outcome, _ref_bucket(gts[best][0][0], buckets)))
    out = {}
    for kind in ("iou", "dtc"):
        for what in ("ap", "recall"):
            for c in crit:
                if c[0] != kind:
                    continue
                groups = [(f"{what}@{kind}{c[1]:g}", None, n_gt[0])]
                groups += [
                    (f"{what}@{kind}{c[1]:g}/{lo:g}-{hi:g}m", k, n_gt[1 + k])
                    for k, (lo, hi) in enumerate(buckets)
                ]
                for key, k, n in groups:
                    rec = [r for r in records[c] if r[1] != -1 and (k is None or r[2] == k)]
                    if what == "ap":
                        out[key] = _ref_ap([(s, o == 1) for s, o, _ in rec], n, interpolation)
                    else:
                        out[key] = sum(o == 1 for _, o, _ in rec) / n if n else float("nan")
    return out


def random_frames(rng, n_frames, n_gt=(0, 12), n_det=(0, 40), ignore_rate=0.1, tie_decimals=None):
    """Ground truth scattered over (and slightly beyond) the full range; detections are jittered
    copies of it (some duplicated) plus random false positives. Scores optionally rounded (ties).
    """
    preds, targets = [], []
    for _ in range(n_frames):
        m = int(rng.integers(*n_gt, endpoint=True))
        g = np.column_stack(
            [
                rng.uniform(-5, 85, m),
                rng.uniform(-45, 45, m),
                rng.uniform(0.6, 6, m),
                rng.uniform(0.6, 2.5, m),
                rng.uniform(-np.pi, np.pi, m),
            ]
        )
        n = int(rng.integers(*n_det, endpoint=True))
        n_copy = min(n, int(rng.integers(0, 2 * m + 1))) if m else 0
        copies = g[rng.integers(0, m, n_copy)] if m else np.zeros((0, 5))
        copies = copies + rng.normal(0, [0.6, 0.6, 0.4, 0.2, 0.2], copies.shape)
        copies[:, 2:4] = np.abs(copies[:, 2:4]) + 0.2
        fp = np.column_stack(
            [
                rng.uniform(-5, 85, n - n_copy),
                rng.uniform(-45, 45, n - n_copy),
                rng.uniform(0.6, 6, n - n_copy),
                rng.uniform(0.6, 2.5, n - n_copy),
                rng.uniform(-np.pi, np.pi, n - n_copy),
            ]
        )
        d = np.concatenate([copies, fp])[rng.permutation(n)]
        s = rng.random(n)
        if tie_decimals is not None:
            s = np.round(s, tie_decimals)
        preds.append(
            {
                "boxes": torch.tensor(d, dtype=torch.float32),
                "scores": torch.tensor(s, dtype=torch.float32),
            }
        )
        targets.append(
            {
                "boxes": torch.tensor(g, dtype=torch.float32),
                "ignore": torch.tensor(rng.random(m) < ignore_rate),
            }
        )
    return preds, targets


def assert_results_equal(a, b, atol=1e-6):
    assert a.keys() == b.keys()
    for k in a:
        if math.isnan(a[k]) or math.isnan(b[k]):
            assert math.isnan(a[k]) and math.isnan(b[k]), k
        else:
            assert a[k] == pytest.approx(b[k], abs=atol), k


# --------------------------------------------------------------------------- hand cases


GT3 = [box(10, 0), box(30, 5, yaw=0.5), box(60, -10, 4.5, 1.8, -1.0)]


def test_perfect_detections_give_ap_and_recall_one():
    r = run([pred(GT3, [0.9, 0.8, 0.7])], [gt(GT3)])
    assert (
        len(r) == 2 * 2 * 3 * 3
    )  # {ap, recall} x {iou, dtc} x 3 thresholds x (overall + 2 buckets)
    assert all(v == pytest.approx(1.0) for v in r.values()), r


def test_false_positive_ranked_first_halves_ap():
    # one GT; a FP (no overlap) at 0.9, the TP at 0.8: P = (0, 1/2), R = (0, 1) -> AP = 1/2
    r = run([pred([box(50, 20), box(10, 0)], [0.9, 0.8])], [gt([box(10, 0)])])
    for key in ("ap@iou0.5", "ap@iou0.7", "ap@dtc0.5"):
        assert r[key] == pytest.approx(0.5)
    assert r["recall@iou0.7"] == 1.0 and r["recall@dtc0.5"] == 1.0
    r101 = run(
        [pred([box(50, 20), box(10, 0)], [0.9, 0.8])], [gt([box(10, 0)])], interpolation="101"
    )
    assert r101["ap@iou0.5"] == pytest.approx(0.5)


def test_tp_fp_tp_all_point_interpolation():
    # 2 GT; TP 0.9, FP 0.8, TP 0.7: P = (1, 1/2, 2/3), R = (1/2, 1/2, 1)
    # all-point: 1/2 * 1 + 1/2 * 2/3 = 5/6
    # 101-point: 51 points at 1, 50 at 2/3 -> (51 + 100/3) / 101
    dets = [box(10, 0), box(50, 30), box(30, 5, yaw=0.5)]
    targets = [gt([box(10, 0), box(30, 5, yaw=0.5)])]
    r = run([pred(dets, [0.9, 0.8, 0.7])], targets)
    assert r["ap@iou0.5"] == pytest.approx(5 / 6)
    r101 = run([pred(dets, [0.9, 0.8, 0.7])], targets, interpolation="101")
    assert r101["ap@iou0.5"] == pytest.approx((51 + 50 * 2 / 3) / 101)


def test_duplicate_detection_is_a_false_positive():
    # GT 4 x 2 at x = 10. A: shifted by 1 m along x, IoU = (4 - 1) / (4 + 1) = 0.6, score 0.9.
    # B: exact, score 0.8. At IoU 0.5, A takes the GT and B is a duplicate (FP): AP 1, recall 1.
    # At IoU 0.7, A is not eligible (FP) and B matches: P = (0, 1/2) -> AP 1/2.
    r = run([pred([box(11, 0), box(10, 0)], [0.9, 0.8])], [gt([box(10, 0)])])
    assert r["ap@iou0.5"] == pytest.approx(1.0) and r["recall@iou0.5"] == 1.0
    assert r["ap@iou0.7"] == pytest.approx(0.5) and r["recall@iou0.7"] == 1.0
    # DTC(A) = 9, DTC(GT) = 8: ΔDTC 1.0 -> A matches at 1.5 and 1.0, not at 0.5
    assert r["ap@dtc1"] == pytest.approx(1.0)
    assert r["ap@dtc0.5"] == pytest.approx(0.5)
    m = IoURecall()
    m.update([pred([box(10, 0), box(10, 0)], [0.9, 0.8])], [gt([box(10, 0)])])
    assert float(m.compute()["recall@iou0.5"]) == 1.0  # two detections, one GT: recall 1, not 2


def test_adjacent_lane_close_in_dtc_but_no_overlap_does_not_match():
    # GT A at (20, 0): x in [18, 22], y in [-1, 1], DTC 18. GT B in the adjacent lane at (19, 3.5):
    # x in [17, 21], y in [2.5, 4.5], DTC = hypot(17, 2.5) = 17.18.
    # Detection at (19.2, 0): DTC 17.2, ΔDTC 0.8 to A (overlap 3.2 x 2, IoU 6.4 / 9.6 = 2/3) and
    # 0.017 to B (no overlap).
    det = [box(19.2, 0)]
    targets = [gt([box(20, 0), box(19, 3.5)])]
    r = run([pred(det, [0.9])], targets)
    assert r["recall@dtc0.5"] == 0.0  # B is within 0.5 m but does not overlap; A is 0.8 m off
    assert r["recall@dtc1"] == 0.5 and r["recall@dtc1.5"] == 0.5  # matched to A
    assert r["recall@iou0.5"] == 0.5 and r["recall@iou0.7"] == 0.0  # IoU 2/3
    # The reference agrees, and a matcher without the overlap guard would have matched B.
    assert_results_equal(r, reference_metrics([pred(det, [0.9])], targets))


def test_detection_beyond_the_budget_is_not_counted():
    # max_detections 2: of three true positives only the top two count; the detection outside the
    # region (x < 0) has the highest score but is dropped before the budget, so it takes no slot.
    dets = [box(-5, 0), box(10, 0), box(30, 5, yaw=0.5), box(60, -10, 4.5, 1.8, -1.0)]
    r = run([pred(dets, [1.0, 0.9, 0.8, 0.7])], [gt(GT3)], max_detections=2)
    assert r["recall@iou0.5"] == pytest.approx(2 / 3)
    assert r["ap@iou0.5"] == pytest.approx(2 / 3)  # P = (1, 1), R = (1/3, 2/3)
    assert r["recall@iou0.5/40-80m"] == 0.0  # the cut detection was the far one


def test_equal_scores_within_a_frame_keep_the_earlier_detection():
    dets = [box(10, 0), box(30, 5, yaw=0.5)]
    r = run([pred(dets, [0.5, 0.5])], [gt(GT3)], max_detections=1)
    assert r["recall@iou0.5/0-40m"] == 0.5  # the first one (GT at x=10 of the 2 in 0-40 m) kept
    order, kept = select_detections(
        np.ones((2, 4, 2)),
        np.array([[0.2, 0.5, 0.5, 0.9]] * 2),
        np.array([[True] * 4, [True, True, False, False]]),
        Region(0, 2, 0, 2),
        3,
    )
    assert order[0].tolist() == [3, 1, 2] and kept[0].all()
    assert order[1, :2].tolist() == [1, 0] and kept[1].tolist() == [True, True, False]


def test_empty_frames():
    # frame 1: one GT, its TP at 0.5; frame 2: no GT, a FP at 0.9; frame 3: one GT, no detections;
    # frame 4: nothing. P = (0, 1/2), R = (0, 1/2): AP = 1/4, recall = 1/2.
    preds = [
        pred([box(10, 0)], [0.5]),
        pred([box(20, 0)], [0.9]),
        {"boxes": torch.zeros(0, 5), "scores": torch.zeros(0)},
        {"boxes": torch.zeros(0), "scores": torch.zeros(0)},
    ]
    targets = [
        gt([box(10, 0)]),
        {"boxes": torch.zeros(0, 5)},
        gt([box(50, 0)]),
        {"boxes": torch.zeros(0, 5)},
    ]
    r = run(preds, targets)
    assert r["ap@iou0.5"] == pytest.approx(0.25) and r["recall@iou0.5"] == 0.5
    assert r["ap@iou0.5/40-80m"] == 0.0 and r["recall@iou0.5/40-80m"] == 0.0
    assert r["ap@dtc1.5/0-40m"] == pytest.approx(0.5)
    # no ground truth at all: AP and recall are undefined (NaN), detections or not
    r = run(preds[1:2] + preds[3:], targets[1:2] + targets[3:])
    assert all(math.isnan(v) for v in r.values())
    # no update at all
    metric = DetectionMetrics()
    with pytest.warns(UserWarning):
        r = metric.compute()
    assert all(math.isnan(float(v)) for v in r.values())


def test_ignored_ground_truth_neither_counts_nor_makes_a_false_positive():
    # GT 0 is ignored. Detection on it (0.9) is dropped from AP; detection on GT 1 is a TP.
    dets = [box(10, 0), box(30, 5, yaw=0.5)]
    targets = [gt(GT3[:2], ignore=[True, False])]
    r = run([pred(dets, [0.9, 0.8])], targets)
    assert r["ap@iou0.5"] == pytest.approx(1.0) and r["recall@iou0.5"] == 1.0
    # A detection that overlaps both a counted and an ignored box takes the counted one even if
    # its IoU with the ignored box is higher.
    targets = [gt([box(10, 0), box(10.8, 0)], ignore=[True, False])]
    r = run([pred([box(10, 0)], [0.9])], targets)
    assert r["recall@iou0.5"] == 1.0
    # Boxes input with an ``ignore`` column does the same
    metric = IoUAveragePrecision()
    metric.update(
        [Boxes.from_bev(np.array(dets), score=[0.9, 0.8])],
        [Boxes.from_bev(np.array(GT3[:2]), ignore=[True, False])],
    )
    assert float(metric.compute()["ap@iou0.5"]) == pytest.approx(1.0)


def test_buckets_use_the_matched_ground_truth_or_the_detection_centre():
    # A detection at x = 39 matched to a GT at x = 40.5 counts for 40-80 m; a FP at x = 10 counts
    # for 0-40 m; the edges: x = 40 is in the second bucket and x = 80 (the far edge) in the last.
    dets = [box(39, 0), box(10, 20)]
    targets = [gt([box(40.5, 0)])]
    r = run([pred(dets, [0.9, 0.8])], targets)
    assert r["recall@iou0.3/40-80m"] == 1.0 and r["ap@iou0.3/40-80m"] == 1.0
    assert math.isnan(r["recall@iou0.3/0-40m"]) and math.isnan(r["ap@iou0.3/0-40m"])
    assert assign_buckets(
        np.array([0, 39.99, 40, 79.9, 80, 80.1, -1.0]), ((0, 40), (40, 80))
    ).tolist() == [0, 0, 1, 1, 1, -1, -1]
    r = run([pred([box(80, 0)], [0.9])], [gt([box(80, 0)])], buckets=None)
    assert set(r) == {k for k in r if "/" not in k} and r["recall@iou0.7"] == 1.0


def test_region_crops_by_centre():
    region = (0, 40, -20, 20)
    dets = [box(10, 0), box(50, 0)]
    r = run(
        [pred(dets, [0.9, 0.8])],
        [gt([box(10, 0), box(50, 0), box(30, 25)])],
        region=region,
        buckets=((0, 20), (20, 40)),
    )
    assert r["ap@iou0.5"] == 1.0 and r["recall@iou0.5"] == 1.0
    assert math.isnan(r["recall@iou0.5/20-40m"])


def test_worked_example_of_the_docs():
    # docs/metrics.md, "Worked example"
    from oyster.metrics.report import table_row_markdown

    preds = [
        pred([box(10.4, 0), box(50, 20), box(51.2, 3)], [0.9, 0.8, 0.6]),
        pred([box(30, -5.5)], [0.7]),
    ]
    targets = [gt([box(10, 0), box(50, 3)]), gt([box(30, -5)])]
    r = run(preds, targets)
    expected = {
        "ap@iou0.5": 5 / 6, "recall@iou0.5": 1.0, "ap@iou0.3": 5 / 6, "ap@dtc1.5": 5 / 6,
        "ap@iou0.7": 1 / 3, "recall@iou0.7": 1 / 3,
        "ap@dtc1": 5 / 9, "ap@dtc0.5": 5 / 9, "recall@dtc1": 2 / 3, "recall@dtc0.5": 2 / 3,
        "ap@iou0.5/0-40m": 1.0, "recall@iou0.5/0-40m": 1.0, "ap@iou0.5/40-80m": 0.5,
    }  # fmt: skip
    for k, v in expected.items():
        assert r[k] == pytest.approx(v, abs=1e-6), k
    assert run(preds, targets, interpolation="101")["ap@iou0.5"] == pytest.approx(
        (34 + 67 * 0.75) / 101
    )
    row = (
        "| example | 83.3 | 83.3 | 33.3 | 100.0 | 100.0 | 33.3 "
        "| 83.3 | 55.6 | 55.6 | 100.0 | 66.7 | 66.7 |"
    )
    assert table_row_markdown(r, "example") == row


def test_greedy_match_hand_case():
    # Two detections (descending score) both overlapping GT 0 best; the first takes it, the second
    # falls back to GT 1; under a stricter mask, only pairs with affinity >= 0.6 count.
    aff = np.array([[0.9, 0.5], [0.8, 0.7]])
    eligible = np.stack([aff >= 0.3, aff >= 0.75])
    assert greedy_match(aff, eligible).tolist() == [[0, 1], [0, -1]]
    assert greedy_match(aff, eligible, preferred=np.array([False, True])).tolist() == [
        [1, 0],
        [0, -1],
    ]
    assert greedy_match(np.zeros((0, 3)), np.zeros((2, 0, 3), bool)).shape == (2, 0)


def test_single_metrics_agree_with_the_collection():
    preds, targets = random_frames(np.random.default_rng(1), 6)
    both = run(preds, targets)
    for cls in (IoUAveragePrecision, IoURecall, DTCAveragePrecision, DTCRecall):
        m = cls()
        m.update(preds, targets)
        r = {k: float(v) for k, v in m.compute().items()}
        kind = "ap" if "Precision" in cls.__name__ else "recall"
        crit = "iou" if cls.__name__.startswith("IoU") else "dtc"
        assert r and all(k.startswith(f"{kind}@{crit}") for k in r)
        assert_results_equal(r, {k: both[k] for k in r}, atol=0)
    m = DTCRecall(thresholds=(2.0,), buckets=None)
    m.update(preds, targets)
    assert list(m.compute()) == ["recall@dtc2"]


def test_torchmetrics_collection_shares_state_and_flattens_keys():
    from torchmetrics import MetricCollection

    preds, targets = random_frames(np.random.default_rng(3), 10)
    mc = MetricCollection([IoUAveragePrecision(), IoURecall(), DTCAveragePrecision(), DTCRecall()])
    mc.update(preds[:5], targets[:5])
    mc.update(preds[5:], targets[5:])
    # torchmetrics finds that the two IoU metrics (and the two ΔDTC ones) hold the same state
    assert sorted(map(sorted, mc.compute_groups.values())) == [
        ["DTCAveragePrecision", "DTCRecall"], ["IoUAveragePrecision", "IoURecall"]]  # fmt: skip
    r = {k: float(v) for k, v in mc.compute().items()}
    assert_results_equal(r, run(preds, targets), atol=0)


def test_boxes_inputs_equal_dict_inputs():
    preds, targets = random_frames(np.random.default_rng(2), 4, ignore_rate=0.0)
    as_boxes_p = [Boxes.from_bev(p["boxes"], score=p["scores"]) for p in preds]
    as_boxes_t = [Boxes.from_bev(t["boxes"]) for t in targets]
    m = DetectionMetrics()
    m.update(as_boxes_p, as_boxes_t)
    assert_results_equal({k: float(v) for k, v in m.compute().items()}, run(preds, targets), 0)


def test_input_errors_name_the_frame_and_field():
    m = DetectionMetrics()
    with pytest.raises(DataError, match=r"preds\[1\]\['boxes'\].*\(N, 5\)"):
        m.update(
            [pred([box(1, 0)], [0.5]), {"boxes": torch.zeros(2, 7), "scores": torch.zeros(2)}],
            [gt([]), gt([])],
        )
    with pytest.raises(DataError, match=r"preds\[0\]\['scores'\]"):
        m.update([pred([box(1, 0)], [0.5, 0.2])], [gt([])])
    with pytest.raises(DataError, match="2 frames.*1"):
        m.update([pred([], []), pred([], [])], [gt([])])
    with pytest.raises(DataError, match=r"target\[0\]"):
        m.update([pred([], [])], [torch.zeros(0, 5)])
    with pytest.raises(DataError, match="score"):
        m.update([Boxes.from_bev(np.array([box(1, 0)]))], [gt([])])
    for bad in (
        {"iou_thresholds": (0.0,)},
        {"dtc_thresholds": ()},
        {"max_detections": 0},
        {"region": (1, 0, 0, 1)},
        {"buckets": ((40, 0),)},
        {"interpolation": "11"},
        {"iou_thresholds": (0.5, 0.5)},
    ):
        with pytest.raises(ConfigError):
            DetectionMetrics(**bad)


# ----------------------------------------------------------------------------- functional


def test_functional_curve_groups_tied_scores():
    # scores 0.9 (TP), 0.5 (FP), 0.5 (TP): two operating points
    p, r, t = precision_recall_curve(
        torch.tensor([0.5, 0.9, 0.5]), torch.tensor([False, True, True]), 4
    )
    assert t.tolist() == pytest.approx([0.9, 0.5])
    assert p.tolist() == pytest.approx([1.0, 2 / 3]) and r.tolist() == pytest.approx([0.25, 0.5])
    assert float(
        average_precision(torch.tensor([0.5, 0.9, 0.5]), torch.tensor([False, True, True]), 4)
    ) == pytest.approx(0.25 * 1 + 0.25 * 2 / 3)
    assert float(average_precision(torch.zeros(0), torch.zeros(0, dtype=torch.bool), 3)) == 0.0
    assert math.isnan(float(average_precision(torch.ones(2), torch.ones(2, dtype=torch.bool), 0)))
    assert float(recall(torch.tensor([True, False, True]), 4)) == 0.5
    with pytest.raises(ValueError):
        average_precision(torch.ones(1), torch.ones(1, dtype=torch.bool), 1, "11")


def test_tied_scores_across_frames_do_not_depend_on_frame_order():
    frames = [
        (pred([box(10, 0)], [0.5]), gt([box(10, 0)])),
        (pred([box(20, 10)], [0.5]), gt([box(30, 0)])),
    ]
    a = run([f[0] for f in frames], [f[1] for f in frames])
    b = run([f[0] for f in frames[::-1]], [f[1] for f in frames[::-1]])
    assert_results_equal(a, b, atol=0)
    assert a["ap@iou0.5"] == pytest.approx(0.25)  # one point: P = 1/2, R = 1/2


# ----------------------------------------------------------------------------- properties


@pytest.mark.parametrize("seed", range(4))
def test_shuffling_frames_and_detections_changes_nothing(seed):
    rng = np.random.default_rng(100 + seed)
    preds, targets = random_frames(rng, 8)
    base = run(preds, targets, max_detections=15)
    perm = rng.permutation(len(preds))
    shuffled_p, shuffled_t = [], []
    for i in perm:
        k = rng.permutation(len(preds[i]["scores"]))
        j = rng.permutation(len(targets[i]["boxes"]))
        shuffled_p.append({"boxes": preds[i]["boxes"][k], "scores": preds[i]["scores"][k]})
        shuffled_t.append({"boxes": targets[i]["boxes"][j], "ignore": targets[i]["ignore"][j]})
    assert_results_equal(base, run(shuffled_p, shuffled_t, max_detections=15), atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_detections_below_the_budget_cut_change_nothing(seed):
    rng = np.random.default_rng(200 + seed)
    preds, targets = random_frames(rng, 6, n_det=(5, 30))
    budget = 5
    base = run(preds, targets, max_detections=budget)
    extended = []
    for p, t in zip(preds, targets, strict=True):
        # a copy of every ground-truth box (which would be TPs) scored below the budget's cut
        s = p["scores"]
        inside = (p["boxes"][:, 0] >= 0) & (p["boxes"][:, 0] <= 80) & (p["boxes"][:, 1].abs() <= 40)
        cut = (
            float(torch.sort(s[inside], descending=True).values[budget - 1])
            if inside.sum() >= budget
            else None
        )
        if cut is None:
            extended.append(p)
            continue
        extra = t["boxes"]
        extended.append(
            {
                "boxes": torch.cat([p["boxes"], extra]),
                "scores": torch.cat([s, torch.full((len(extra),), cut * 0.5)]),
            }
        )
    assert_results_equal(base, run(extended, targets, max_detections=budget), atol=0)


@pytest.mark.parametrize("seed", range(3))
def test_ap_and_recall_lie_in_unit_interval(seed):
    preds, targets = random_frames(np.random.default_rng(300 + seed), 10)
    for interpolation in ("all", "101"):
        r = run(preds, targets, interpolation=interpolation)
        assert all(0.0 <= v <= 1.0 for v in r.values() if not math.isnan(v)), r


# ---------------------------------------------------------------------------- reference


@pytest.mark.parametrize(
    ("seed", "kwargs"),
    [
        (0, {}),
        (1, {"interpolation": "101"}),
        (2, {"max_detections": 7}),
        (3, {"region": (0, 40, -20, 20), "buckets": ((0, 20), (20, 40)), "tie": 1}),
        (4, {"iou_thresholds": (0.1, 0.6), "dtc_thresholds": (2.0, 0.25), "tie": 2}),
    ],
)
def test_agrees_with_the_slow_reference(seed, kwargs):
    kwargs = dict(kwargs)
    tie = kwargs.pop("tie", None)
    preds, targets = random_frames(np.random.default_rng(seed), 25, tie_decimals=tie)
    ours = run(preds, targets, **kwargs)
    ref_kwargs = {
        "iou_ts": kwargs.get("iou_thresholds", (0.3, 0.5, 0.7)),
        "dtc_ts": kwargs.get("dtc_thresholds", (1.5, 1.0, 0.5)),
        "max_det": kwargs.get("max_detections", 100),
        "region": kwargs.get("region", (0, 80, -40, 40)),
        "buckets": kwargs.get("buckets", ((0, 40), (40, 80))),
        "interpolation": kwargs.get("interpolation", "all"),
    }
    ref = reference_metrics(preds, targets, **ref_kwargs)
    assert_results_equal(ours, ref, atol=1e-6)
    # the data really exercise the metric: some but not all detections match
    t = ref_kwargs["iou_ts"][0]
    assert 0.05 < ours[f"recall@iou{t:g}"] < 1.0 and ours[f"ap@iou{t:g}"] > 0.01


# ----------------------------------------------------------------- state: batches, pickling


def test_batch_and_accumulated_updates_agree():
    preds, targets = random_frames(np.random.default_rng(7), 9)
    once = run(preds, targets)
    m = DetectionMetrics()
    for i in range(0, 9, 2):
        m.update(preds[i : i + 2], targets[i : i + 2])
    assert_results_equal(once, {k: float(v) for k, v in m.compute().items()}, atol=0)
    # forward() returns the batch's results and accumulates as update() does
    m = DetectionMetrics()
    batch = m(preds[:3], targets[:3])
    assert_results_equal(batch, run(preds[:3], targets[:3]), atol=0)
    m(preds[3:], targets[3:])
    assert_results_equal(once, {k: float(v) for k, v in m.compute().items()}, atol=0)
    m.reset()
    m.update(preds[:1], targets[:1])
    assert_results_equal(run(preds[:1], targets[:1]), {k: float(v) for k, v in m.compute().items()})


def test_more_frames_than_one_chunk_in_one_update():
    # match_frames pads and matches CHUNK_FRAMES frames at a time; one big update (several chunks,
    # frames of very different sizes padded together) equals frame-by-frame updates.
    preds, targets = random_frames(np.random.default_rng(11), 70, n_det=(0, 60))
    m = DetectionMetrics(max_detections=25)
    for p, t in zip(preds, targets, strict=True):
        m.update([p], [t])
    assert_results_equal(
        run(preds, targets, max_detections=25),
        {k: float(v) for k, v in m.compute().items()},
        atol=0,
    )


def test_pickling_round_trip_keeps_state():
    preds, targets = random_frames(np.random.default_rng(8), 6)
    m = DetectionMetrics(max_detections=20)
    m.update(preds[:3], targets[:3])
    clone = pickle.loads(pickle.dumps(m))
    assert_results_equal(
        {k: float(v) for k, v in m.compute().items()},
        {k: float(v) for k, v in clone.compute().items()},
        atol=0,
    )
    clone.update(preds[3:], targets[3:])
    assert_results_equal(
        {k: float(v) for k, v in clone.compute().items()},
        run(preds, targets, max_detections=20),
        atol=0,
    )


def test_state_memory_is_per_detection_kept():
    preds, targets = random_frames(np.random.default_rng(9), 5, n_det=(30, 40))
    m = DetectionMetrics(max_detections=10)
    m.update(preds, targets)
    scores, outcome, bucket = m.records("dtc")
    assert scores.shape == (50,) and outcome.shape == (50, 3) and bucket.shape == (50, 3)
    assert outcome.dtype == torch.int8 and m.num_gt.shape == (3,)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_inputs_and_states_equal_cpu():
    preds, targets = random_frames(np.random.default_rng(12), 6)
    m = DetectionMetrics().to("cuda")
    m.update(
        [{k: v.cuda() for k, v in p.items()} for p in preds],
        [{k: v.cuda() for k, v in t.items()} for t in targets],
    )
    out = m.compute()
    assert all(v.device.type == "cuda" for v in out.values())
    assert_results_equal({k: float(v) for k, v in out.items()}, run(preds, targets), atol=1e-6)


def test_region_none_counts_boxes_behind_the_ego():
    """The default crops to the paper's 0-80 m forward region: a box behind the ego is dropped;
    region=None keeps it (360° data)."""
    gt = [{"boxes": np.array([[-10.0, 0.0, 4.0, 2.0, 0.0], [10.0, 0.0, 4.0, 2.0, 0.0]])}]
    det = [{"boxes": np.array([[10.0, 0.0, 4.0, 2.0, 0.0]]), "scores": np.array([0.9])}]
    assert float(IoURecall(thresholds=[0.5])(det, gt)["recall@iou0.5"]) == 1.0
    assert float(IoURecall(thresholds=[0.5], region=None)(det, gt)["recall@iou0.5"]) == 0.5


def test_plot_draws_the_precision_recall_curves():
    metric = DetectionMetrics()
    gt = [{"boxes": np.array([[10.0, 0.0, 4.0, 2.0, 0.0], [30.0, 5.0, 4.0, 2.0, 0.3]])}]
    det = [{"boxes": np.array([[10.2, 0.0, 4.0, 2.0, 0.0], [50.0, 0.0, 4.0, 2.0, 0.0]]),
            "scores": np.array([0.9, 0.8])}]
    metric.update(det, gt)
    fig = metric.plot(title="toy")
    assert len(fig.axes) == 2  # one panel per criterion
    assert all(len(ax.lines) == 3 for ax in fig.axes)  # one line per threshold
