"""``benchmarks/vehicle_outline.py``: the box-frame maths, and the outline it measures on the
synthetic world's two car shapes and on the real AV2 sample."""

from __future__ import annotations

import math

import numpy as np

from _benchmarks import load_benchmark
from oyster.data.sources import SyntheticSource


def test_box_frame_by_hand():
    mod = load_benchmark("vehicle_outline")
    # A 4 x 2 x 1.5 m box at (10, 5, 0.75) turned 90°: its front is at +y.
    box = np.array([10.0, 5.0, 0.75, 4.0, 2.0, 1.5, math.pi / 2])
    pts = np.array([[10.0, 7.0, 0.0], [9.0, 5.0, 1.5], [10.0, 5.0, 0.75]])
    u, v, t = mod.box_frame(pts, box)
    np.testing.assert_allclose(u, [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(v, [0.0, 0.5, 0.0], atol=1e-12)  # -x is the car's left
    np.testing.assert_allclose(t, [0.0, 1.0, 0.5], atol=1e-12)


def test_is_car():
    mod = load_benchmark("vehicle_outline")
    assert mod.is_car("vehicle", 4.5, 1.5) and mod.is_car("REGULAR_VEHICLE", 4.5, 1.9)
    assert not mod.is_car("vehicle", 9.0, 3.0)  # a truck
    assert not mod.is_car("PEDESTRIAN", 4.5, 1.5)


def _outline(shape: str):
    mod = load_benchmark("vehicle_outline")
    src = SyntheticSource(num_logs=2, frames_per_log=2, seed=0, vehicle_shape=shape)
    stats = mod.measure(src, src.log_ids(), frames=2)
    assert stats.cars >= 10
    assert "end reach" in mod.report(stats, shape)
    return stats.medians("end")


def test_rounded_cars_ends_fall_off_at_the_corners_cuboid_ones_do_not():
    rounded, cuboid = _outline("rounded"), _outline("cuboid")
    # Middle bands: both reach the box end less the 4 cm inset (and range noise).
    assert np.all(np.abs(rounded[:3] - 0.49) < 0.01) and np.all(np.abs(cuboid[:3] - 0.49) < 0.01)
    # Outer tenth of the width: the rounded corner is ~0.07 l short, the cuboid's is not.
    assert rounded[0] - rounded[4] > 0.05
    assert cuboid[0] - cuboid[4] < 0.02


def test_real_av2_cars_have_rounded_corners(av2_sample):
    # The premise of the rounded template, on real sweeps: the ends of real cars reach less far
    # in the outer tenth of the width than near the centre line.
    from conftest import AV2_SAMPLE_LOG
    from oyster.data.sources import build_source

    mod = load_benchmark("vehicle_outline")
    src = build_source({"name": "av2", "root": str(av2_sample)})
    stats = mod.measure(src, [AV2_SAMPLE_LOG])
    assert stats.cars >= 10
    end = stats.medians("end")
    assert np.all(np.isfinite(end)), end  # every band has cars
    assert end[0] - end[4] > 0.05
