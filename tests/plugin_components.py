"""A plug-in package as a user would write it: one labeler, one tracker, one refiner.

Imported by ``oyster --import plugin_components ...`` or a config's ``imports:`` key in
``tests/test_plugins.py``; nothing here is installed or packaged.
"""

from __future__ import annotations

import numpy as np

from oyster.registry import LABELERS, REFINERS, TRACKERS
from oyster.structures import Boxes, Frame
from oyster.tracking.greedy import GreedyTracker

CALLS: dict[str, int] = {"labeler": 0, "tracker": 0, "refiner": 0}


@LABELERS.register("test_oracle")
class OracleLabeler:
    """The frame's ground truth as seed boxes, each ``grow`` metres longer (a test labeler)."""

    def __init__(self, grow: float = 0.0) -> None:
        self.grow = float(grow)

    def __call__(self, frame: Frame) -> Boxes:
        CALLS["labeler"] += 1
        gt = frame.gt if frame.gt is not None else Boxes.empty()
        return Boxes.from_bev(gt.bev + np.array([0, 0, self.grow, 0, 0], np.float32))


@TRACKERS.register("test_counting")
class CountingTracker:
    """The paper's tracker behind the bare :class:`oyster.protocols.Tracker` protocol (only
    ``track``), counting its calls, with one parameter of its own."""

    def __init__(self, tag: str = "", **kwargs: object) -> None:
        self.tag = tag
        self.inner = GreedyTracker(**kwargs)

    def track(self, frames_bev: list[np.ndarray], frame_ids: object = None) -> object:
        CALLS["tracker"] += 1
        return self.inner.track(frames_bev, frame_ids)


@REFINERS.register("test_halve_width")
class HalveWidth:
    """Multiply every box's width by ``factor`` (a refiner: per-frame Boxes in, out)."""

    def __init__(self, factor: float = 0.5) -> None:
        self.factor = float(factor)

    def __call__(self, boxes_per_frame: list[Boxes]) -> list[Boxes]:
        CALLS["refiner"] += 1
        return [b.with_columns(w=b.w * self.factor) if len(b) else b for b in boxes_per_frame]
