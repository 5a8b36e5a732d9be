"""``oyster show --labels STORE``: a label store's boxes over the frame."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgba

from oyster.cli import main
from oyster.commands.show import frame_labels, show_figure
from oyster.errors import DataError
from oyster.labelstore import LabelStore
from oyster.structures import Boxes
from oyster.viz import DETECTION_COLOR


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A simulated log of 2 frames, its config, and a store with labels for frames 1 only."""
    tmp = tmp_path_factory.mktemp("show")
    sim = tmp / "sim"
    assert main(["simulate", "--out", str(sim), "--logs", "1", "--frames", "2",
                 "--options", '{"azimuth_step_deg": 1.0}']) == 0
    cfg = tmp / "c.yaml"
    cfg.write_text(f"data:\n  init_args:\n    source: {{name: folder, root: {sim}}}\n")
    store = tmp / "labels"
    boxes = Boxes.from_bev(np.array([[10.0, 2.0, 4.0, 2.0, 0.1], [20.0, -5.0, 4.5, 1.9, 0.0],
                                     [30.0, 8.0, 1.0, 1.0, 0.0]]), score=[0.9, 0.8, 0.5])
    boxes = boxes.with_columns(ignore=np.array([False, False, True]))
    LabelStore(store).write("synth-000", [boxes], frame_indices=[1], round=0, source="dbscan")
    return str(cfg), str(store)


def _box_outlines(fig, dashed: bool) -> int:
    """Rectangles drawn in the detection colour (solid or dashed) in the figure's first axes."""
    want = np.array(to_rgba(DETECTION_COLOR))
    n = 0
    for c in fig.axes[0].collections:
        if not isinstance(c, LineCollection) or not len(c.get_segments()):
            continue
        if not np.allclose(c.get_colors()[0], want):
            continue
        is_dashed = c.get_linestyles()[0][1] is not None
        segs = [s for s in c.get_segments() if len(s) == 5]  # closed outlines, not heading ticks
        n += len(segs) if is_dashed == dashed else 0
    return n


def test_store_boxes_drawn_over_the_frame(world):
    cfg, store = world
    fig = show_figure(cfg, "synth-000", 1, labels=store)
    assert _box_outlines(fig, dashed=False) == 2 and _box_outlines(fig, dashed=True) == 1
    title = fig.axes[0].get_title()
    assert "3 label boxes (1 ignored, dashed)" in title and "from labels" in title
    # without --labels: no purple boxes
    plain = show_figure(cfg, "synth-000", 1)
    assert _box_outlines(plain, False) == _box_outlines(plain, True) == 0


def test_show_labels_writes_the_png(world, tmp_path):
    import matplotlib.image as mpimg

    cfg, store = world
    png = tmp_path / "bev.png"
    # no --log: the store's first log
    assert main(["show", "--config", cfg, "--frame", "1", "--labels", store, "--out",
                 str(png)]) == 0
    assert mpimg.imread(png).shape[0] > 300


def test_store_without_the_log_or_frame(world, tmp_path, capsys):
    cfg, store = world
    with pytest.raises(DataError, match=r"log 'synth-000' has no labels for frame 0 .*\[1\]"):
        frame_labels(store, "synth-000", 0)
    with pytest.raises(DataError, match=r"no labels for log 'synth-001' \(its logs: "
                                        r"\['synth-000'\]\)"):
        frame_labels(store, "synth-001", 0)
    with pytest.raises(DataError, match="holds no label files"):
        frame_labels(str(tmp_path / "empty"), "synth-000", 0)
    assert main(["show", "--config", cfg, "--log", "synth-000", "--frame", "0", "--labels",
                 store, "--out", str(tmp_path / "x.png")]) == 1
    err = capsys.readouterr().err
    assert "no labels for frame 0" in err and store in err
    assert not (tmp_path / "x.png").exists()
