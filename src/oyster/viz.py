"""Pictures: bird's-eye views of a frame with boxes, and precision-recall curves.

Headless by construction: figures are ``matplotlib.figure.Figure`` objects drawn on an Agg canvas,
never through ``pyplot``'s global state, so this works without a display and from many threads.
Colours follow the paper's figures: detections purple, ground truth orange.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from oyster.atomic import atomic_write
from oyster.errors import DataError
from oyster.structures import FULL_RANGE, Boxes, Region

DETECTION_COLOR = "#8e44ad"  # purple
GROUND_TRUTH_COLOR = "#f39c12"  # orange
IGNORE_COLOR = "#7f8c8d"


def _as_bev(boxes: Boxes | np.ndarray | None, what: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``(N, 5)`` float array from ``Boxes`` or an array; also the ``ignore`` flags if present."""
    if boxes is None:
        return np.zeros((0, 5)), None
    if isinstance(boxes, Boxes):
        return boxes.bev.astype(np.float64), boxes.ignore
    arr = np.asarray(boxes.detach().cpu() if hasattr(boxes, "detach") else boxes, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 5)), None
    if arr.ndim != 2 or arr.shape[1] < 5:
        raise DataError(f"bev_figure: {what} must be Boxes or an (N, 5) array, got {arr.shape}")
    return arr[:, :5], None


def __getattr__(name: str) -> Any:
    # ``oyster.viz.box_corners`` is oyster.geometry.box_corners (the one corner definition),
    # resolved on first use so that importing this module does not import torch.
    if name == "box_corners":
        from oyster.geometry import box_corners

        return box_corners
    raise AttributeError(f"module 'oyster.viz' has no attribute {name!r}")


def _draw_boxes(ax: Any, bev: np.ndarray, color: str, label: str, linestyle: str = "-",
                width: float = 1.2) -> None:
    from matplotlib.collections import LineCollection

    from oyster.geometry import box_corners

    if len(bev) == 0:
        return
    corners = box_corners(bev)  # front-left, rear-left, rear-right, front-right
    # Rectangle outlines plus a heading tick from the centre to the front edge's midpoint.
    loops = np.concatenate([corners, corners[:, :1]], axis=1)
    front = (corners[:, 0] + corners[:, 3]) / 2
    ticks = np.stack([bev[:, :2], front], axis=1)
    ax.add_collection(LineCollection(list(loops), colors=color, linewidths=width,
                                     linestyles=linestyle, label=label))
    ax.add_collection(LineCollection(list(ticks), colors=color, linewidths=width,
                                     linestyles=linestyle))


def bev_figure(
    points: np.ndarray,
    detections: Boxes | np.ndarray | None = None,
    ground_truth: Boxes | np.ndarray | None = None,
    region: Region | Any = FULL_RANGE,
    ax: Any = None,
    title: str | None = None,
    ignore: Boxes | np.ndarray | None = None,
    z_range: tuple[float, float] = (-0.5, 3.0),
    point_size: float = 0.6,
    size_inches: float = 8.0,
) -> Any:
    """A bird's-eye view of a point cloud with boxes; returns the matplotlib ``Figure``.

    Args:
        points: ``(N, >=3)`` ego-frame points (metres); coloured by height ``z`` over ``z_range``.
        detections: predicted boxes, ``Boxes`` or ``(N, 5)`` ``[x, y, l, w, yaw]``; drawn purple.
            Detections flagged ``ignore`` are drawn dashed.
        ground_truth: ground-truth boxes (same forms); drawn orange.
        region: the area shown (``Region`` or ``(x_min, x_max, y_min, y_max)``), ego frame; x
            points up in the picture, y to the left, like looking down from above the car.
        ax: draw into this axes (its figure is returned) instead of a new figure.
        title: axes title.
        ignore: extra boxes drawn dashed grey (e.g. ignored pseudo-labels).
        z_range: colour scale limits, metres.
        point_size: marker size.
        size_inches: size of a new figure.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    region = Region.coerce(region)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, np.shape(points)[-1] if np.ndim(
        points) == 2 else 3)
    if pts.shape[1] < 3:
        raise DataError(f"bev_figure: points must be (N, >=3), got {pts.shape}")
    if ax is None:
        lx, ly = region.size
        fig = Figure(figsize=(size_inches * ly / max(lx, ly) + 0.8, size_inches * lx / max(lx, ly)))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
    else:
        fig = ax.figure
    keep = region.contains(pts[:, :2])
    p = pts[keep]
    # Picture axes: horizontal = -y (left of the car is left in the picture), vertical = x.
    sc = ax.scatter(-p[:, 1], p[:, 0], c=p[:, 2], s=point_size, cmap="viridis",
                    vmin=z_range[0], vmax=z_range[1], linewidths=0, rasterized=True)
    fig.colorbar(sc, ax=ax, fraction=0.04, pad=0.02, label="height z (m)")

    def flip(bev: np.ndarray) -> np.ndarray:
        # (x, y, yaw) → picture coordinates (-y, x); the heading turns by +90°.
        out = bev.copy()
        out[:, 0], out[:, 1] = -bev[:, 1], bev[:, 0]
        out[:, 4] = bev[:, 4] + np.pi / 2
        return out

    gt_bev, _ = _as_bev(ground_truth, "ground_truth")
    _draw_boxes(ax, flip(gt_bev), GROUND_TRUTH_COLOR, f"ground truth ({len(gt_bev)})")
    det_bev, det_ignore = _as_bev(detections, "detections")
    if det_ignore is not None and det_ignore.any():
        _draw_boxes(ax, flip(det_bev[~det_ignore]), DETECTION_COLOR,
                    f"detections ({int((~det_ignore).sum())})")
        _draw_boxes(ax, flip(det_bev[det_ignore]), DETECTION_COLOR,
                    f"ignored ({int(det_ignore.sum())})", linestyle="--")
    else:
        _draw_boxes(ax, flip(det_bev), DETECTION_COLOR, f"detections ({len(det_bev)})")
    ign_bev, _ = _as_bev(ignore, "ignore")
    _draw_boxes(ax, flip(ign_bev), IGNORE_COLOR, f"ignore ({len(ign_bev)})", linestyle="--")

    ax.plot([0], [0], marker="^", color="red", markersize=6, linestyle="none")
    ax.set_xlim(-region.y_max, -region.y_min)
    ax.set_ylim(region.x_min, region.x_max)
    ax.set_aspect("equal")
    ticks = ax.get_xticks()
    ax.set_xticks(ticks)
    ax.set_xticklabels([f"{-t:g}" for t in ticks])
    ax.set_xlim(-region.y_max, -region.y_min)
    ax.set_xlabel("y (m, left is +)")
    ax.set_ylabel("x (m, forward)")
    if len(gt_bev) or len(det_bev) or len(ign_bev):
        ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 150) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temporary file, then rename)."""
    return atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=dpi, bbox_inches="tight"))


def save_bev_png(path: str | os.PathLike, points: np.ndarray, dpi: int = 150,
                 **kwargs: Any) -> Path:
    """:func:`bev_figure` ``(points, **kwargs)`` saved as PNG at ``path`` (atomic write)."""
    return save_figure(bev_figure(points, **kwargs), path, dpi=dpi)


def pr_curve_figure(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    ax: Any = None,
    title: str | None = None,
) -> Any:
    """Precision-recall curves, one line per entry ``name -> (precision, recall)``.

    Args:
        curves: ``(precision (K,), recall (K,))`` arrays in [0, 1] per curve name.
        ax: draw into this axes instead of a new figure.
        title: axes title.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if ax is None:
        fig = Figure(figsize=(5.5, 4.5))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
    else:
        fig = ax.figure
    for name, (precision, recall) in curves.items():
        p = np.asarray(precision, dtype=np.float64).ravel()
        r = np.asarray(recall, dtype=np.float64).ravel()
        if p.shape != r.shape:
            raise DataError(f"pr_curve_figure: curve {name!r} has {len(p)} precision values but "
                            f"{len(r)} recall values")
        ax.plot(r, p, label=name, linewidth=1.5)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(loc="lower left", fontsize=8)
    if title:
        ax.set_title(title)
    return fig
