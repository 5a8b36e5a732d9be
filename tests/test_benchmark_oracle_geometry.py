"""``benchmarks/oracle_geometry.py``: matched training labels take their ground-truth box."""

from __future__ import annotations

import numpy as np

from _benchmarks import load_benchmark
from oyster.labelstore import LabelStore
from oyster.structures import Boxes


def test_replace_matched_by_hand(tmp_path):
    mod = load_benchmark("oracle_geometry")
    short_car = [10.3, 0.0, 3.6, 1.7, 0.05]  # IoU ~0.7 with the car: replaced
    bush = [20.0, 5.0, 1.0, 1.0, 0.0]  # matches nothing: kept
    on_ignored = [30.0, -3.0, 1.0, 0.8, 0.0]  # only an ignored box there: kept
    store = LabelStore(tmp_path / "labels")
    store.write("log", [Boxes.from_bev(np.array([short_car, bush, on_ignored])),
                        Boxes.from_bev(np.zeros((0, 5)))], source="dbscan")
    car = [10.0, 0.0, 4.5, 1.8, 0.0]
    gt = Boxes.from_bev(np.array([car, [30.0, -3.0, 1.0, 0.8, 0.0]])).with_columns(
        ignore=np.array([False, True]))
    changed, total = mod.replace_matched(tmp_path / "labels", lambda log: [gt, None])
    assert (changed, total) == (1, 3)
    got = store.read("log")
    np.testing.assert_allclose(got[0].bev, np.array([car, bush, on_ignored]), atol=1e-6)
    assert len(got[1]) == 0 and store.metadata("log")["source"] == "dbscan"
