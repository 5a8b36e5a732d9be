"""The ``dbscan`` labeler: the paper's seed labels (and the DBSCAN baseline).

Per frame: crop to the region of interest, remove the ground (:mod:`oyster.labelers.ground`),
cluster the rest with exact DBSCAN (:mod:`oyster.labelers.cluster`), fit an L-shape box per cluster
(:mod:`oyster.labelers.boxfit`), drop boxes with BEV area < 0.4 m² or a side > 15 m. Score 1.0.

Example::

    labeler = LABELERS.build("dbscan")          # paper defaults
    boxes = labeler(frame)                       # Boxes with z, h, score
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from oyster._arrays import take_rows
from oyster.errors import ConfigError
from oyster.labelers.boxes import boxes_from_clusters, empty_boxes
from oyster.labelers.boxfit import CRITERIA
from oyster.labelers.cluster import cluster_labels, dbscan
from oyster.labelers.ground import fit_ground
from oyster.registry import LABELERS
from oyster.structures import FULL_RANGE, Boxes, Frame, Region


@LABELERS.register("dbscan")
class DBSCANLabeler:
    """Seed boxes from ground removal + DBSCAN + L-shape fitting.

    Args:
        region: region of interest ``(x_min, x_max, y_min, y_max)`` metres (default full range).
        eps: DBSCAN radius, metres (both passes).
        min_samples: DBSCAN core threshold, self included (both passes).
        ground_percentile: height percentile of the non-outlier points below which the ground
            plane is fitted (50; 30 for AV2).
        ground_min_points: the paper's RANSAC "minimum sample size": each round fits at least
            this many points (see :func:`oyster.labelers.ground.fit_ground`).
        ransac_trials: RANSAC hypotheses per round.
        ransac_threshold: RANSAC inlier band, metres.
        ground_offset: offset added to the final ground plane, metres (< 0: conservative).
        ground_margin: points up to this height above the offset plane are ground, metres.
        criterion: L-shape criterion, ``"area"``, ``"closeness"`` or ``"variance"``.
        heading_step_deg: L-shape heading search step, degrees.
        min_area: minimum BEV box area, m².
        max_size: maximum box length or width, metres.
        seed: RANSAC seed.
    """

    def __init__(
        self,
        region: Region | Sequence[float] = FULL_RANGE,
        eps: float = 0.4,
        min_samples: int = 8,
        ground_percentile: float = 50.0,
        ground_min_points: int = 1000,
        ransac_trials: int = 200,
        ransac_threshold: float = 0.1,
        ground_offset: float = -0.05,
        ground_margin: float = 0.3,
        criterion: str = "closeness",
        heading_step_deg: float = 1.0,
        min_area: float = 0.4,
        max_size: float = 15.0,
        seed: int = 0,
    ) -> None:
        if criterion not in CRITERIA:
            raise ConfigError(f"dbscan labeler: criterion must be one of {CRITERIA}, "
                              f"got {criterion!r}")
        if not 0 <= ground_percentile <= 100:
            raise ConfigError(f"dbscan labeler: ground_percentile must be in [0, 100], "
                              f"got {ground_percentile}")
        self.region = Region.coerce(region)
        self.eps, self.min_samples = float(eps), int(min_samples)
        self.ground_kwargs = dict(
            eps=self.eps, min_samples=self.min_samples, percentile=float(ground_percentile),
            min_points=int(ground_min_points), ransac_trials=int(ransac_trials),
            ransac_threshold=float(ransac_threshold), offset=float(ground_offset),
            margin=float(ground_margin), seed=int(seed),
        )
        self.criterion = criterion
        self.heading_step = math.radians(heading_step_deg)
        self.min_area, self.max_size = float(min_area), float(max_size)

    def __repr__(self) -> str:
        return f"DBSCANLabeler(region={self.region.as_tuple()}, eps={self.eps}, " \
               f"min_samples={self.min_samples}, criterion={self.criterion!r})"

    def __call__(self, frame: Frame) -> Boxes:
        """Seed boxes of one frame (``Boxes`` with ``z``, ``h``, ``score``; possibly empty)."""
        return self.label_points(frame.points, context=frame.where)

    def cluster_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, object]:
        """``(kept_points (M, 3) float64, labels (M,) int64, GroundFit)`` after crop and ground."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = take_rows(pts, self.region.contains(pts))
        ground = fit_ground(pts, **self.ground_kwargs)
        kept = take_rows(pts, ground.non_ground)
        # The second pass reuses the first pass's neighbour searches (exact; see
        # Neighbourhood.subset): only points whose status the removed ground could change are
        # searched again.
        if ground.first_pass is None:
            return kept, dbscan(kept, self.eps, self.min_samples), ground
        labels = cluster_labels(ground.first_pass.subset(ground.non_ground))
        return kept, labels, ground

    def label_points(self, points: np.ndarray, context: str = "") -> Boxes:
        """Seed boxes of ``(N, 3)`` ego-frame points."""
        if len(points) == 0:
            return empty_boxes()
        kept, labels, ground = self.cluster_points(points)
        if len(kept) == 0:
            return empty_boxes()
        return self.cluster_boxes(kept, labels, ground, context=context)

    def cluster_boxes(self, kept: np.ndarray, labels: np.ndarray, ground: object,
                      context: str = "") -> Boxes:
        """The boxes of :meth:`cluster_points`' result: one L-shape fit per cluster that passes
        the size filters (``min_area``, ``max_size``), with this labeler's criterion."""
        return boxes_from_clusters(
            kept, labels, ground_height=ground.height, criterion=self.criterion,
            heading_step=self.heading_step, min_area=self.min_area, max_size=self.max_size,
            context=context,
        )


__all__ = ["DBSCANLabeler"]
