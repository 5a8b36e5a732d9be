"""The tracklet picture (``oyster.tracking.figure``): legends of partial pictures, its palette."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
from matplotlib.colors import to_rgb

from oyster.refine import refine_log
from oyster.structures import Boxes
from oyster.tracking.figure import (
    GROUND_TRUTH_GREY,
    PALETTE,
    PALETTE_STRIDE,
    tracklet_colors,
    tracklet_figure,
)


def _car(t: int) -> list[Boxes]:
    return [Boxes.from_bev(np.array([[10.0 + 0.5 * k, 2.0, 4.0, 2.0, 0.0]]), score=[0.9])
            for k in range(t)]


def _legend(fig) -> list[str]:
    legend = fig.axes[0].get_legend()
    return [] if legend is None else [t.get_text() for t in legend.get_texts()]


def test_every_box_ignored_draws_without_a_kept_entry():
    """Regression: an IndexError in the legend when no box of the drawn log was kept (a log of 4
    frames: m̃ <= 3 < q = 6)."""
    poses = np.tile(np.eye(4), (4, 1, 1))
    refined = refine_log(_car(4), poses)
    assert all(b.ignore.all() for b in refined)
    fig = tracklet_figure(refined, poses)
    assert _legend(fig) == ["ignored (m̃ < q)", "ego path"]
    fig.canvas.draw()


def test_kept_ignored_and_ground_truth_entries():
    poses = np.tile(np.eye(4), (8, 1, 1))
    boxes = _car(8)
    boxes[3] = Boxes.concatenate([boxes[3], Boxes.from_bev(np.array([[30.0, -9, 1, 1, 0]]),
                                                           [0.5])])
    refined = refine_log(boxes, poses)
    gt = [Boxes.from_bev(b.bev[:1]) for b in boxes]
    fig = tracklet_figure(refined, poses, gt_per_frame=gt)
    assert _legend(fig) == ["ground truth", "kept (colour: tracklet)", "ignored (m̃ < q)",
                            "ego path"]
    fig.canvas.draw()


@pytest.mark.parametrize("t", [0, 3])
def test_no_boxes_at_all(t):
    poses = np.tile(np.eye(4), (t, 1, 1)).reshape(t, 4, 4)
    fig = tracklet_figure([Boxes.empty(["score"]) for _ in range(t)], poses)
    assert _legend(fig) == ([] if t == 0 else ["ego path"])
    fig.canvas.draw()


# ---------------------------------------------------------------------------------- palette


def test_palette_has_no_grey_and_nothing_like_the_ground_truth():
    """No tracklet colour may be taken for the ground truth's grey, nor for any grey."""
    grey = np.array(to_rgb(GROUND_TRUTH_GREY))
    assert np.ptp(grey) == 0.0  # the ground truth is a pure grey
    for c in PALETTE:
        rgb = np.array(to_rgb(c))
        chroma = rgb.max() - rgb.min()  # 0 for every grey: the distance to the grey axis
        assert chroma >= 0.25, (c, chroma)
        assert colorsys.rgb_to_hsv(*rgb)[1] >= 0.4, c
        assert np.linalg.norm(rgb - grey) >= 0.3, c


def test_palette_colours_distinct_and_all_used():
    rgb = np.array([to_rgb(c) for c in PALETTE])
    d = np.linalg.norm(rgb[:, None] - rgb[None], axis=-1)
    assert d[~np.eye(len(rgb), dtype=bool)].min() > 0.2
    assert np.gcd(PALETTE_STRIDE, len(PALETTE)) == 1
    ids = np.arange(len(PALETTE))
    got = tracklet_colors(ids)[:, :3]
    assert len(np.unique(got.round(6), axis=0)) == len(PALETTE)
    # consecutive ids never share a colour; untracked boxes (-1) get a palette colour too
    assert not np.allclose(got[0], got[1])
    assert any(np.allclose(tracklet_colors(-1)[:3], r) for r in rgb)
