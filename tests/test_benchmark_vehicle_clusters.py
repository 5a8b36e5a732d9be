"""``benchmarks/vehicle_clusters.py``: whether a vehicle comes out of DBSCAN whole."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from _benchmarks import load_benchmark

REPO = Path(__file__).resolve().parents[1]
AV2_LOG = REPO.parent / "shared" / "data" / "av2-sample" / "sensor" / "val"

vc = load_benchmark("vehicle_clusters")


def test_heading_error_is_modulo_half_a_turn():
    assert vc.heading_error_deg(np.radians(10.0), np.radians(-10.0)) == pytest.approx(20.0)
    assert vc.heading_error_deg(np.radians(179.0), 0.0) == pytest.approx(1.0)
    assert vc.heading_error_deg(np.radians(90.0), 0.0) == pytest.approx(90.0)
    assert vc.heading_error_deg(np.radians(-95.0), 0.0) == pytest.approx(85.0)


def test_summary_shares_by_hand():
    v = vc.VehicleCluster
    found = [v(0.8, 1.0, 1.0, 0.9, 2.0),   # whole
             v(0.6, 0.9, 0.5, 0.9, 50.0),  # whole enough, merged, turned
             v(0.4, 0.3, 1.0, 0.9, 10.0),  # a fragment
             v(0.1, 0.9, 1.0, 0.3, 80.0)]  # one short face
    s = vc.summary(found)
    assert s["vehicles"] == 4
    assert (s["IoU >= 0.5"], s["IoU 0.3-0.5"], s["IoU < 0.3"]) == (50.0, 25.0, 25.0)
    assert (s["below: n"], s["below: fragments"], s["below: short view"]) == (2, 50.0, 50.0)
    assert (s["above: merged"], s["above: fragments"]) == (50.0, 0.0)
    assert s["matched >= 0.3: turned > 45 deg"] == pytest.approx(100 / 3)
    assert vc.summary([]) == {"vehicles": 0.0}


def test_synthetic_frame_vehicles_are_consistent():
    from oyster.config import evaluated_gt, load_config, source_spec
    from oyster.data.sources.base import build_source
    from oyster.registry import LABELERS

    cfg = load_config(str(REPO / "configs" / "synthetic.yaml"))
    spec = source_spec(cfg)
    source = build_source(spec.__class__.coerce(
        {"name": spec.name, "options": {**spec.options, "cache_dir": None}}))
    labeler = LABELERS.build("dbscan")
    # synth-006's first frame: a parked ego among parked cars
    found = vc.frame_vehicles(labeler, source.frame("synth-006", 0), evaluated_gt(cfg), 40.0, 30)
    assert len(found) >= 3
    for v in found:
        assert 0.0 <= v.iou <= 1.0 and 0.0 <= v.coverage <= 1.0 and 0.0 <= v.purity <= 1.0
        assert v.view >= 0.0
    assert max(v.iou for v in found) >= 0.5  # some vehicle is found whole


@pytest.mark.skipif(not AV2_LOG.is_dir(), reason="needs ../shared/data/av2-sample")
def test_real_av2_sample_vehicles(tmp_path, capsys):
    cfg = tmp_path / "av2.yaml"
    cfg.write_text(f"""data:
  class_path: oyster.data.OysterDataModule
  init_args:
    source: {{name: av2, root: {AV2_LOG}}}
    grid: {{region: {{x_min: -80.0, x_max: 80.0, y_min: -40.0, y_max: 40.0}}}}
""")
    assert vc.main(["--config", str(cfg), "--region=-80,80,-40,40"]) == 0
    out = capsys.readouterr().out
    # the two annotated sweeps of the shared log: 30 vehicles within 40 m with >= 30 points
    assert "(2 frames): vehicles 30, IoU >= 0.5 47 %" in out
