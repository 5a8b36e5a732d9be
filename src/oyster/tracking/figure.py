"""The tracklets of one log over time in BEV (the paper's Figure 3, for our data).

Every box of every frame is drawn in the *log frame* (the world frame with the ego of the log's
first frame at the origin, x forward), one colour per forward tracklet (:data:`PALETTE`, no greys:
ground truth is light grey): solid outlines for kept boxes, dashed for boxes the short-tracklet
filter ignores, dotted for the extrapolated boxes that fill missed detections; a thin line joins
each tracklet's centres and the ego's path is black.
Headless: builds a ``matplotlib.figure.Figure`` directly (Agg), never pyplot.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from oyster.structures import FULL_RANGE, Boxes, Region
from oyster.tracking.consistency import LogTracks, to_log_frame, track_log

#: Colour of the ground-truth outlines (light grey, drawn under the tracklets).
GROUND_TRUTH_GREY = "#bfbfbf"

#: One colour per forward tracklet, cycled with :data:`PALETTE_STRIDE`: matplotlib's ``tab10``
#: without its grey (``#7f7f7f``), so that no tracklet can be mistaken for ground truth or for the
#: neutral legend entries; every colour is saturated (a test keeps them away from all greys).
PALETTE: tuple[str, ...] = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                            "#e377c2", "#bcbd22", "#17becf")

#: Step through :data:`PALETTE` between consecutive track ids (coprime with its length, so every
#: colour is used): neighbouring ids get clearly different colours.
PALETTE_STRIDE = 4

#: Colour of the legend's line-style entries (kept / ignored / filled-in: the boxes themselves are
#: coloured by tracklet).
_LEGEND_STYLE_COLOR = "0.25"


def tracklet_colors(track_id: np.ndarray | int) -> np.ndarray:
    """``(..., 4)`` RGBA in [0, 1] of track ids (any ints; -1, untracked, gets a colour too)."""
    from matplotlib.colors import to_rgba_array

    rgba = to_rgba_array(PALETTE)
    return rgba[(np.asarray(track_id, np.int64) * PALETTE_STRIDE) % len(PALETTE)]


def _outline(bev: np.ndarray) -> np.ndarray:
    """``(N, 5, 2)`` closed corner polylines of ``(N, 5)`` boxes."""
    from oyster.geometry import box_corners

    c = np.asarray(box_corners(np.asarray(bev, np.float64)))
    return np.concatenate([c, c[:, :1]], axis=1)


def tracklet_figure(
    boxes_per_frame: Sequence[Boxes],
    poses: np.ndarray,
    tracks: LogTracks | None = None,
    gt_per_frame: Sequence[Boxes | None] | None = None,
    every: int = 1,
    title: str = "",
    size_in: float = 9.0,
    region: Region | Sequence[float] = FULL_RANGE,
):
    """Draw a log's tracklets over time.

    Args:
        boxes_per_frame: ``T`` ``Boxes`` in each frame's ego frame, with ``track_id`` (and
            optionally ``ignore``), e.g. the output of :func:`oyster.refine.refine_log`.
        poses: ``(T, 4, 4)`` float64 ``world_from_ego``.
        tracks: the :func:`track_log` result whose forward tracklets give the filled-in boxes
            (computed from ``boxes_per_frame`` if None).
        gt_per_frame: optional ground truth per frame, drawn in light grey
            (:data:`GROUND_TRUTH_GREY`; the part inside ``region`` of each frame's ego frame).
        region: the labelled region, ego frame (default the full range).
        every: draw every ``every``-th frame only (1 = all).
        title: axes title.
        size_in: figure width and height, inches.

    Returns:
        ``matplotlib.figure.Figure`` (Agg canvas).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    poses = np.asarray(poses, np.float64)
    t_total = len(boxes_per_frame)
    if tracks is None:
        tracks = track_log(boxes_per_frame, poses)
    world = to_log_frame(boxes_per_frame, poses)
    shown = np.zeros(t_total, bool)
    shown[:: max(int(every), 1)] = True

    fig = Figure(figsize=(size_in, size_in))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    color = tracklet_colors
    # Legend entries, one per kind of line actually drawn (proxies: a collection of no segments
    # has no colour for the legend to copy, and a tracklet's colour would misrepresent the rest).
    handles: list[Line2D] = []

    def add(segments: list[np.ndarray], colors: list[np.ndarray], label: str,
            **style: object) -> None:
        segs = np.concatenate(segments) if segments else np.zeros((0, 5, 2))
        if not len(segs):
            return
        ax.add_collection(LineCollection(segs, colors=np.concatenate(colors), **style))
        handles.append(Line2D([], [], color=_LEGEND_STYLE_COLOR, linewidth=1.0,
                              linestyle=style.get("linestyles", "solid"), label=label))

    if gt_per_frame is not None:
        # ground truth of the labelled region only (sources may list actors far beyond it)
        gt = [Boxes.empty() if g is None else g.crop(region) for g in gt_per_frame]
        gt_world = to_log_frame(gt, poses)
        segs = [_outline(g) for g, s in zip(gt_world, shown, strict=True) if s and len(g)]
        if segs:
            ax.add_collection(LineCollection(np.concatenate(segs), colors=GROUND_TRUTH_GREY,
                                             linewidths=2.0, zorder=1))
            handles.append(Line2D([], [], color=GROUND_TRUTH_GREY, linewidth=2.0,
                                  label="ground truth"))

    kept, ignored, kept_c, ign_c = [], [], [], []
    for b, bev, s in zip(boxes_per_frame, world, shown, strict=True):
        if not s or not len(b):
            continue
        tid = b.get("track_id", np.full(len(b), -1))
        ign = b.get("ignore", np.zeros(len(b), bool))
        out = _outline(bev)
        kept.append(out[~ign])
        kept_c.append(color(tid[~ign]))
        ignored.append(out[ign])
        ign_c.append(color(tid[ign]))
    add(kept, kept_c, "kept (colour: tracklet)", linewidths=1.0, zorder=3)
    add(ignored, ign_c, "ignored (m̃ < q)", linewidths=1.0, linestyles="dashed", zorder=3)
    filled, filled_c, paths, path_c = [], [], [], []
    for tr in tracks.forward.tracklets:
        gap = (tr.detection < 0) & shown[tr.frames]
        if gap.any():
            filled.append(_outline(tr.bev[gap]))
            filled_c.append(color(np.full(int(gap.sum()), tr.track_id)))
        if len(tr) > 1:
            paths.append(tr.bev[:, :2])
            path_c.append(color(tr.track_id))
    add(filled, filled_c, "filled-in (extrapolated)", linewidths=0.8, linestyles="dotted",
        zorder=2)
    if paths:
        ax.add_collection(LineCollection(paths, colors=path_c, linewidths=0.6, alpha=0.7,
                                         zorder=2))
    if t_total:
        ego = np.linalg.inv(poses[0]) @ poses
        (line,) = ax.plot(ego[:, 0, 3], ego[:, 1, 3], color="k", linewidth=1.5, zorder=4,
                          label="ego path")
        ax.plot(ego[:1, 0, 3], ego[:1, 1, 3], "k^", zorder=4)
        handles.append(line)
    # frame the labels and the ego path (not far-away ground truth)
    pts = [bev[:, :2] for bev, sh in zip(world, shown, strict=True) if sh and len(bev)]
    if t_total:
        pts.append(ego[:, :2, 3])
    if pts:
        allp = np.concatenate(pts)
        lo, hi = allp.min(axis=0) - 5.0, allp.max(axis=0) + 5.0
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    else:
        ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, log frame: ego at the first frame, forward)")
    ax.set_ylabel("y (m, left)")
    n_tracks = len({int(i) for b in boxes_per_frame for i in b.get("track_id", [])})
    ax.set_title(title or f"{t_total} frames, {n_tracks} tracklets")
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=8)
    return fig


def save_tracklet_png(path: str | os.PathLike, boxes_per_frame: Sequence[Boxes],
                      poses: np.ndarray, dpi: int = 150, **kwargs) -> Path:
    """:func:`tracklet_figure` saved as a PNG at ``path`` (atomic write)."""
    from oyster.viz import save_figure

    return save_figure(tracklet_figure(boxes_per_frame, poses, **kwargs), path, dpi=dpi)
