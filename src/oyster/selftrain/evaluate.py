"""Scoring label stores against the ground truth of a source (pseudo-labels and detections alike).

A label store with scores (detections) or without meaningful ones (DBSCAN boxes all score 1.0) is
matched frame by frame against the source's ground truth with
:class:`oyster.metrics.DetectionMetrics` (at most 100 boxes per frame, the paper's budget); boxes
flagged ``ignore`` are left out, and so is the ground truth that the evaluation rule ignores
(``oyster.groundtruth``: the paper's classes, boxes with a point). The result is a plain
``{key: float}`` dict (``ap@iou0.5``, ``recall@dtc1/40-80m``, …; NaN where there is no ground
truth), ready for JSON. With ``box_errors=True`` it also holds the size and heading errors of the
boxes matched to ground truth (``box/abs_dl``, ``box/l_lt_w``, …:
:mod:`oyster.metrics.box_error`; metres, degrees and shares, not percentages).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from oyster.groundtruth import PAPER_GROUND_TRUTH, EvaluatedGroundTruth
from oyster.structures import Boxes, Region


class GroundTruthCache:
    """Evaluation targets of a source's frames, loaded once per log (frames are simulated or read,
    which costs far more than matching): the ground truth with ``ignore`` set by ``rule`` on the
    boxes that do not count (:mod:`oyster.groundtruth`)."""

    def __init__(self, source: Any, rule: EvaluatedGroundTruth = PAPER_GROUND_TRUTH) -> None:
        self.source = source
        self.rule = rule
        self._gt: dict[str, list[Boxes | None]] = {}

    def log(self, log_id: str) -> list[Boxes | None]:
        if log_id not in self._gt:
            from tqdm import tqdm

            n = self.source.num_frames(log_id)
            self._gt[log_id] = [
                self.rule.targets(self.source.frame(log_id, i))
                for i in tqdm(range(n), desc=f"ground truth {log_id}", unit="frame", leave=False)
            ]
        return self._gt[log_id]

    def has_gt(self, log_ids: Sequence[str]) -> bool:
        """True if the first frame of the first log has ground truth."""
        if not log_ids:
            return False
        return self.log(log_ids[0])[0] is not None


def evaluate_store(
    store_dir: str,
    log_ids: Sequence[str],
    gt: GroundTruthCache,
    region: Region,
    max_detections: int = 100,
    box_errors: bool = False,
) -> dict[str, float] | None:
    """AP and recall of the boxes in ``store_dir`` on ``log_ids`` (every frame with ground truth).

    Frames missing from the store count as frames without detections. Boxes without a ``score``
    get score 1. Returns None when no frame has ground truth.

    Args:
        box_errors: also the ``box/...`` keys of :class:`oyster.metrics.box_error.BoxErrors`
            (vehicles matched at BEV IoU >= 0.3 in ``region``, the same boxes as the AP).
    """
    from oyster.labelstore import LabelStore
    from oyster.metrics import DetectionMetrics
    from oyster.metrics.box_error import BoxErrors

    store = LabelStore(store_dir)
    # This process reads every frame itself: no sync with other ranks (under DDP rank 0 scores
    # alone, and a sync would wait forever for ranks that are not computing).
    metric = DetectionMetrics(region=region, max_detections=max_detections,
                              sync_on_compute=False)
    sizes = BoxErrors(region=region, max_detections=max_detections) if box_errors else None
    used = False
    for log_id in log_ids:
        truth = gt.log(log_id)
        per_frame: dict[int, Boxes] = {}
        if store.has(log_id):
            indices = store.info(log_id).frame_indices.tolist()
            per_frame = dict(zip(indices, store.read(log_id), strict=True))
        preds, targets = [], []
        for i, g in enumerate(truth):
            if g is None:
                continue
            b = per_frame.get(i, Boxes.empty())
            if len(b) and "ignore" in b:
                b = b[~b.ignore]
            if "score" not in b:
                b = b.with_columns(score=np.ones(len(b), np.float32))
            preds.append(b)
            targets.append(g)
            if sizes is not None:
                sizes.update(b, g)
        if preds:
            metric.update(preds, targets)
            used = True
    if not used:
        return None
    out = {k: float(v) for k, v in metric.compute().items()}
    if sizes is not None:
        out.update(sizes.compute())
    return out


def round_pictures(out: Path, jobs: Sequence[tuple[str, str, Path]], source: Any, k: int,
                   per_job: int, region: Region, score_threshold: float) -> None:
    """BEV pictures (PNG) of ``per_job`` evenly spread frames per job into the folder ``out``.

    Args:
        jobs: ``(what, log_id, store_dir)``: a title word (``"val detections"``: only boxes
            scoring >= ``score_threshold`` are drawn; ``"labels"``), the log and its label store.
            A job whose store lacks the log is skipped.
        source: the data source (points and ground truth of the frames).
        k: the round (in the titles).
    """
    from oyster.labelstore import LabelStore
    from oyster.viz import bev_figure, save_figure

    for what, log_id, store_dir in jobs:
        store = LabelStore(store_dir)
        if not store.has(log_id):
            continue
        indices = store.info(log_id).frame_indices.tolist()
        per_frame = dict(zip(indices, store.read(log_id), strict=True))
        picks = np.unique(np.linspace(0, len(indices) - 1, per_job).round().astype(int))
        for p in picks:
            i = indices[int(p)]
            frame = source.frame(log_id, i)
            dets = per_frame[i]
            if what == "val detections" and len(dets):
                dets = dets[dets.score >= score_threshold]
            fig = bev_figure(frame.points, detections=dets, ground_truth=frame.gt, region=region,
                             title=f"round {k} {what}: {log_id} frame {i}")
            save_figure(fig, out / f"{what.replace(' ', '_')}_{log_id}_{i:04d}.png", dpi=80)
