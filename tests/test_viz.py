"""oyster.viz: headless BEV pictures and PR curves."""

from __future__ import annotations

import numpy as np
import pytest

from oyster import Boxes, DataError
from oyster.viz import (
    DETECTION_COLOR,
    GROUND_TRUTH_COLOR,
    bev_figure,
    box_corners,
    pr_curve_figure,
    save_bev_png,
)


def rgba_near(img: np.ndarray, hex_color: str, tol: float = 0.08) -> int:
    rgb = np.array([int(hex_color[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    return int(np.sum(np.all(np.abs(img[..., :3] - rgb) < tol, axis=-1)))


def test_box_corners_hand_computed():
    c = box_corners(np.array([[1.0, 2.0, 4.0, 2.0, np.pi / 2]]))
    np.testing.assert_allclose(c[0], [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)


def test_box_corners_is_the_one_geometry_definition():
    import oyster.geometry

    assert box_corners is oyster.geometry.box_corners


def test_bev_png_has_gt_orange_and_detections_purple(tmp_path):
    import matplotlib.image as mpimg

    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 80, 3000), rng.uniform(-40, 40, 3000),
                           rng.uniform(-0.2, 2, 3000)]).astype(np.float32)
    gt = Boxes.from_bev([[20, 5, 4.5, 1.9, 0.3], [50, -10, 4.5, 1.9, 1.0]])
    det = np.array([[30, 0, 4, 2, -0.5, 0.9]])  # extra columns are ignored
    path = save_bev_png(tmp_path / "sub" / "bev.png", pts, detections=det, ground_truth=gt,
                        title="t")
    assert path.exists() and not list(path.parent.glob(".*"))  # no temp file left behind
    img = mpimg.imread(path)
    assert rgba_near(img, GROUND_TRUTH_COLOR) > 50
    assert rgba_near(img, DETECTION_COLOR) > 20
    empty = save_bev_png(tmp_path / "empty.png", pts)
    assert rgba_near(mpimg.imread(empty), GROUND_TRUTH_COLOR) == 0


def test_ignore_and_axes_reuse():
    from matplotlib.figure import Figure

    fig = Figure()
    ax = fig.add_subplot(1, 2, 1)
    det = Boxes.from_bev([[10, 0, 4, 2, 0], [20, 0, 4, 2, 0]], ignore=[False, True])
    out = bev_figure(np.zeros((0, 3)), detections=det, ignore=np.array([[5, 5, 1, 1, 0]]), ax=ax,
                     region=(0, 40, -20, 20))
    assert out is fig
    styles = [c.get_linestyle() for c in ax.collections[1:]]
    assert any(s[0][1] is not None for s in styles)  # some dashed collections
    assert ax.get_ylim() == (0.0, 40.0)


def test_bad_input():
    with pytest.raises(DataError, match=r"\(N, 5\)"):
        bev_figure(np.zeros((1, 3)), detections=np.zeros((2, 3)))
    with pytest.raises(DataError, match="precision values"):
        pr_curve_figure({"a": (np.zeros(3), np.zeros(2))})


def test_pr_curve_figure():
    fig = pr_curve_figure({"ours": (np.array([1.0, 0.8, 0.5]), np.array([0.1, 0.5, 0.9])),
                           "dbscan": ([1.0, 0.4], [0.2, 0.4])}, title="AP")
    ax = fig.axes[0]
    assert len(ax.lines) == 2 and ax.get_title() == "AP"
    np.testing.assert_allclose(ax.lines[0].get_xdata(), [0.1, 0.5, 0.9])
