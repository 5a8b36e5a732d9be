"""The evaluated ground truth (one rule, the paper's) and ``oyster evaluate`` on any label store."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from oyster import Boxes, ConfigError
from oyster.cli import main
from oyster.config import evaluated_gt
from oyster.data.sources.base import count_points_in_boxes
from oyster.groundtruth import PAPER_GROUND_TRUTH, EvaluatedGroundTruth, gt_point_counts
from oyster.labelstore import LabelStore
from oyster.metrics import DetectionMetrics
from oyster.structures import Frame

LABELS = np.array(["vehicle", "pedestrian", "cyclist", "other", "vehicle"], dtype=object)


def _gt(labels=LABELS, **cols):
    n = len(labels)
    return Boxes({"x": 10.0 + 5 * np.arange(n), "y": np.zeros(n), "l": np.full(n, 2.0),
                  "w": np.full(n, 2.0), "yaw": np.zeros(n), "label": labels, **cols})


# -- the rule ---------------------------------------------------------------------------------


def test_paper_rule_counts_vehicle_pedestrian_cyclist_with_a_point():
    counted = PAPER_GROUND_TRUTH.counted(_gt(), num_points=np.array([5, 1, 3, 40, 0]))
    # "other" (a bollard) and the empty vehicle are left out, whatever their points.
    np.testing.assert_array_equal(counted, [True, True, True, False, False])


def test_rule_variants():
    n = np.array([5, 1, 3, 40, 0])
    every = EvaluatedGroundTruth(classes=None, min_points=0)
    assert every.counted(_gt(), n).all()
    np.testing.assert_array_equal(EvaluatedGroundTruth(min_points=4).counted(_gt(), n),
                                  [True, False, False, False, False])
    np.testing.assert_array_equal(EvaluatedGroundTruth(classes=("other",)).counted(_gt(), n),
                                  [False, False, False, True, False])
    # No label column: nothing to leave out by class.
    assert PAPER_GROUND_TRUTH.counted(_gt().with_columns(label=None), None).all()


def test_apply_marks_ignore_and_keeps_every_box():
    gt = _gt(ignore=np.array([True, False, False, False, False]))
    out = PAPER_GROUND_TRUTH.apply(gt, np.array([5, 1, 3, 40, 0]))
    assert len(out) == len(gt)  # ignored, not deleted
    np.testing.assert_array_equal(out.ignore, [True, False, False, True, True])


@pytest.mark.parametrize("bad", [
    {"classes": ["car"]}, {"classes": []}, {"classes": "vehicle"}, {"min_points": -1},
    {"min_points": 1.5}, {"min_pts": 1},
])
def test_rule_rejects_bad_settings(bad):
    with pytest.raises(ConfigError, match="evaluated_gt"):
        EvaluatedGroundTruth.coerce(bad)


def test_config_reads_the_rule():
    assert evaluated_gt({}) == PAPER_GROUND_TRUTH
    cfg = {"data": {"init_args": {"evaluated_gt": {"classes": None, "min_points": 0}}}}
    assert evaluated_gt(cfg) == EvaluatedGroundTruth(classes=None, min_points=0)
    with pytest.raises(ConfigError, match="data.init_args.evaluated_gt"):
        evaluated_gt({"data": {"init_args": {"evaluated_gt": {"classes": ["bus"]}}}})


def test_point_counts_by_hand():
    # Two points in the first box (one of them above it: counted only in BEV), none in the other.
    pts = np.array([[10.0, 0.5, 0.5], [10.5, -0.5, 3.0], [30.0, 9.0, 0.0]], np.float32)
    gt = _gt(labels=np.array(["vehicle", "vehicle"], dtype=object))
    np.testing.assert_array_equal(gt_point_counts(pts, gt), [2, 0])
    gt3 = gt.with_columns(z=np.full(2, 0.75), h=np.full(2, 1.5))
    np.testing.assert_array_equal(gt_point_counts(pts, gt3), [1, 0])
    boxes = np.column_stack([gt3.x, gt3.y, gt3.z, gt3.l, gt3.w, gt3.h, gt3.yaw])
    np.testing.assert_array_equal(gt_point_counts(pts, gt3), count_points_in_boxes(pts, boxes))


def test_targets_use_the_frames_counts_or_compute_them():
    pts = np.array([[10.0, 0.0, 0.0]], np.float32)
    gt = _gt(labels=np.array(["vehicle", "vehicle"], dtype=object))
    frame = Frame(pts, None, 0, np.eye(4), "log", 0, gt)
    np.testing.assert_array_equal(PAPER_GROUND_TRUTH.targets(frame).ignore, [False, True])
    frame.meta["gt_num_points"] = np.array([0, 7])
    np.testing.assert_array_equal(PAPER_GROUND_TRUTH.targets(frame).ignore, [True, False])
    assert PAPER_GROUND_TRUTH.targets(Frame(pts, None, 0, np.eye(4), "log", 0)) is None


def test_a_detection_on_an_ignored_box_is_neither_hit_nor_false_positive():
    gt = PAPER_GROUND_TRUTH.apply(_gt(), np.array([5, 1, 3, 40, 0]))
    # Perfect on the three counted boxes, plus detections on the bollard and the empty box.
    dets = _gt().with_columns(label=None, score=np.array([0.9, 0.8, 0.7, 0.95, 0.99]))
    out = DetectionMetrics().forward([dets], [gt])
    assert float(out["recall@iou0.7"]) == 1.0
    assert float(out["ap@iou0.7"]) == 1.0
    # Without the rule the bollard and the empty box are misses for a VPC-only detector.
    every = EvaluatedGroundTruth(classes=None, min_points=0).apply(_gt(), None)
    vpc = dets[np.array([0, 1, 2])]
    assert float(DetectionMetrics().forward([vpc], [every])["recall@iou0.7"]) == pytest.approx(0.6)


# -- oyster evaluate ----------------------------------------------------------------------------

SYNTH = {"num_logs": 2, "frames_per_log": 3, "seed": 0, "azimuth_step_deg": 1.0,
         "max_range": 40.0}


def _config(tmp_path, source, extra=None, name="cfg.yaml"):
    init = {"source": source, **(extra or {})}
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"data": {"init_args": init}}))
    return path


def _store_from_gt(source, root, keep=None, score=None):
    """A label store holding each frame's ground truth (as a perfect detector would)."""
    store = LabelStore(root)
    for log in source.log_ids():
        boxes = []
        for i in range(source.num_frames(log)):
            b = source.frame(log, i).gt.with_columns(label=None)
            if keep is not None:
                b = b[keep(b)]
            if score is not None:
                b = b.with_columns(score=np.full(len(b), score, np.float32))
            boxes.append(b)
        store.write(log, boxes, timestamps_ns=source.timestamps(log),
                    frame_indices=list(range(len(boxes))), round=0, source="test")
    return store


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from oyster.data.sources import build_source

    root = tmp_path_factory.mktemp("synthetic")
    source = build_source({"name": "synthetic", "options": SYNTH})
    cfg = _config(root, {"name": "synthetic", "options": SYNTH},
                  {"splits": {"train": ["synth-000"], "val": ["synth-001"]}})
    return root, cfg, source


def test_evaluate_perfect_store_scores_one(synthetic, capsys):
    root, cfg, source = synthetic
    _store_from_gt(source, root / "perfect")
    out = root / "perfect.json"
    assert main(["evaluate", "--config", str(cfg), "--labels", str(root / "perfect"),
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    # The 12 keys, overall and for both range buckets.
    assert len(doc["metrics"]) == 36
    overall = {k: v for k, v in doc["metrics"].items() if "/" not in k}
    assert set(overall) == {f"{k}@{c}{t}" for k in ("ap", "recall")
                            for c, ts in (("iou", ("0.3", "0.5", "0.7")),
                                          ("dtc", ("1.5", "1", "0.5"))) for t in ts}
    assert all(v == 1.0 for v in overall.values())
    assert doc["num_gt"] > 0 and doc["logs"] == source.log_ids()
    text = capsys.readouterr().out
    assert "| all | 100.0 |" in text and "| 40-80m |" in text


def test_evaluate_half_the_boxes(synthetic):
    root, cfg, source = synthetic
    # Keep the boxes at x < 20 m: recall is the share of counted ground truth there.
    _store_from_gt(source, root / "near", keep=lambda b: b.x < 20.0, score=0.5)
    doc = _run(cfg, root / "near", root / "near.json", split="val")
    total = near = 0
    for i in range(source.num_frames("synth-001")):
        g = source.frame("synth-001", i).gt.crop((0, 80, -40, 40))
        total += len(g)
        near += int((g.x < 20.0).sum())
    assert doc["logs"] == ["synth-001"] and doc["num_gt"] == total
    assert doc["metrics"]["recall@iou0.5"] == pytest.approx(near / total)
    assert doc["metrics"]["ap@iou0.5"] == pytest.approx(near / total)  # precision 1 throughout


def _run(cfg, labels, out, split=None):
    args = ["evaluate", "--config", str(cfg), "--labels", str(labels), "--out", str(out)]
    assert main(args + (["--split", split] if split else [])) == 0
    return json.loads(out.read_text())


def test_evaluate_refuses_a_store_of_another_source(synthetic, tmp_path, capsys):
    root, cfg, source = synthetic
    other = _config(tmp_path, {"name": "synthetic", "options": {**SYNTH, "frames_per_log": 4}})
    _store_from_gt(source, tmp_path / "s")
    assert main(["evaluate", "--config", str(other), "--labels", str(tmp_path / "s")]) == 1
    assert "3 frames, but the source's log has 4" in capsys.readouterr().err
    assert main(["evaluate", "--config", str(cfg), "--labels", str(tmp_path / "nope")]) == 1
    assert main(["evaluate", "--config", str(cfg), "--labels", str(tmp_path / "s"),
                 "--split", "bogus"]) == 1
    assert "--split 'bogus' is not a split" in capsys.readouterr().err


def test_evaluate_names_a_timestamp_mismatch(synthetic, tmp_path, capsys):
    root, cfg, source = synthetic
    store = LabelStore(tmp_path / "shifted")
    for log in source.log_ids():
        n = source.num_frames(log)
        store.write(log, [Boxes.empty()] * n, timestamps_ns=source.timestamps(log) + 5_000_000_000,
                    frame_indices=list(range(n)), round=0, source="test")
    assert main(["evaluate", "--config", str(cfg), "--labels", str(tmp_path / "shifted")]) == 1
    assert "frame 0: timestamp" in capsys.readouterr().err


def test_datamodule_validation_targets_follow_the_rule():
    from oyster.data.dataset import SweepDataset
    from oyster.data.sources import build_source
    from oyster.data.voxelize import VoxelGrid

    source = build_source({"name": "synthetic", "options": SYNTH})
    grid = VoxelGrid(region=(0.0, 40.0, -20.0, 20.0), bev_step=0.5, num_sweeps=1)
    only_cars = EvaluatedGroundTruth(classes=("vehicle",))
    sample = SweepDataset(source, [("synth-000", 1)], grid, with_gt=True,
                          evaluated_gt=only_cars)[0]
    frame = source.frame("synth-000", 1)
    expect = only_cars.targets(frame).crop(grid.region)
    assert sample.gt == expect and (expect.ignore == (expect.label != "vehicle")).all()


# -- the real Argoverse 2 log ------------------------------------------------------------------


def test_real_av2_perfect_detector_scores_recall_one(av2_sample, tmp_path):
    """A perfect vehicle/pedestrian/cyclist detector on the real AV2 log: recall 1.0 (it scored
    0.73 when bollards, cones and empty boxes counted as ground truth)."""
    from oyster.data.sources import build_source

    spec = {"name": "av2", "root": str(av2_sample)}
    source = build_source(spec)
    log = source.log_ids()[0]
    frames = [source.frame(log, i) for i in range(source.num_frames(log))]
    vpc = {"vehicle", "pedestrian", "cyclist"}
    store = LabelStore(tmp_path / "vpc")
    store.write(log, [f.gt[np.isin(f.gt.label.astype(str), list(vpc))].with_columns(label=None)
                      for f in frames],
                timestamps_ns=source.timestamps(log), frame_indices=[0, 1], round=0,
                source="test")
    doc = _run(_config(tmp_path, spec), tmp_path / "vpc", tmp_path / "m.json")
    recalls = {k: v for k, v in doc["metrics"].items() if k.startswith("recall@") and "/" not in k}
    assert len(recalls) == 6 and all(v == 1.0 for v in recalls.values())
    assert doc["metrics"]["ap@iou0.7"] == 1.0
    # Bollards, cones, signs and empty boxes are in the log and are ignored, not counted.
    in_range = [f.gt.crop((0, 80, -40, 40)) for f in frames]
    counted = sum(int(np.isin(g.label.astype(str), list(vpc)).sum()) for g in in_range)
    assert doc["num_gt_ignored"] > 0
    assert doc["num_gt"] + doc["num_gt_ignored"] == sum(len(g) for g in in_range)
    assert doc["num_gt"] <= counted
    # Every box counted holds a point: the log's num_interior_pts says so.
    for f in frames:
        t = PAPER_GROUND_TRUTH.targets(f)
        assert (f.meta["gt_num_points"][~t.ignore] >= 1).all()

    # The old rule (every class, empty boxes too) is still there, as an option: recall < 1.
    every = _config(tmp_path, spec, {"evaluated_gt": {"classes": None, "min_points": 0}},
                    name="every.yaml")
    old = _run(every, tmp_path / "vpc", tmp_path / "old.json")
    total = sum(len(g) for g in in_range)
    found = sum(int(np.isin(g.label.astype(str), list(vpc)).sum()) for g in in_range)
    assert old["num_gt"] == total
    assert old["metrics"]["recall@iou0.5"] == pytest.approx(found / total)
    assert old["metrics"]["recall@iou0.5"] < 0.9


def test_evaluate_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["evaluate", "--labels", str(tmp_path / "empty")]) == 1
    assert "holds no log" in capsys.readouterr().err
