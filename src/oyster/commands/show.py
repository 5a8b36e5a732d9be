"""``oyster show``: a bird's-eye-view picture of one frame with its ground truth (and labels)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from oyster.errors import ConfigError, DataError

REGIONS = {
    "full": (0.0, 80.0, -40.0, 40.0),
    "near": (0.0, 40.0, -20.0, 20.0),
    "around": (-80.0, 80.0, -80.0, 80.0),
}


def frame_labels(labels: str, log_id: str, frame: int) -> Any:
    """The boxes a label store holds for one frame: ``Boxes`` (ego frame, with the store's
    optional columns, e.g. ``score``, ``track_id``, ``ignore``).

    Args:
        labels: label store folder (seeds, refined labels or detections).
        log_id: the log.
        frame: frame index in the log (the source's numbering, as the store's ``frame_indices``).

    Raises:
        DataError: naming the store, the log and the frame, when the store has no file for the
            log or the file has no such frame.
    """
    from oyster.labelstore import LabelStore

    store = LabelStore(labels)
    if not store.has(log_id):
        logs = store.logs()
        what = f"its logs: {logs[:10]}{' …' if len(logs) > 10 else ''}" if logs else (
            "it holds no label files (*.parquet)")
        raise DataError(f"oyster show --labels {labels!r}: no labels for log {log_id!r} ({what})")
    frames = store.info(log_id).frame_indices.tolist()
    if int(frame) not in frames:
        shown = (f"{len(frames)} frames, {frames[0]}..{frames[-1]}" if frames else "no frames")
        raise DataError(f"oyster show --labels {labels!r}: log {log_id!r} has no labels for frame "
                        f"{frame} ({str(store.path(log_id))!r} holds {shown}: {frames[:20]}"
                        f"{' …' if len(frames) > 20 else ''})")
    return store.read(log_id)[frames.index(int(frame))]


def show_figure(
    config: str | None = None,
    log: str | None = None,
    frame: int = 0,
    region: str = "full",
    gt: bool = True,
    labels: str | None = None,
) -> Any:
    """The figure :func:`show` writes: one frame in BEV, its ground truth and a store's labels.

    Args: as :func:`show`.

    Returns:
        ``matplotlib.figure.Figure`` (Agg canvas).
    """
    from oyster.config import load_config, source_spec
    from oyster.data.sources.base import SourceSpec, build_source
    from oyster.viz import bev_figure

    if region not in REGIONS:
        raise ConfigError(f"oyster show: --region must be one of {sorted(REGIONS)}, got {region!r}")
    if config:
        # The whole config, as `oyster fit` reads it (an unknown or mistyped key is an error).
        from oyster.selftrain.config import check_config_file

        check_config_file(config)
    spec = source_spec(load_config(config)) if config else SourceSpec()
    source = build_source(spec)
    if log is not None:
        log_id = log
    elif labels is not None:
        from oyster.labelstore import LabelStore

        # the store's first log the source has (a store may hold one split only)
        known = set(source.log_ids())
        log_id = next((x for x in LabelStore(labels).logs() if x in known), source.log_ids()[0])
    else:
        log_id = source.log_ids()[0]
    f = source.frame(log_id, frame)
    n_gt = 0 if f.gt is None else len(f.gt)
    title = f"{spec.name} · log {log_id} · frame {frame} · {len(f)} points · {n_gt} GT boxes"
    boxes = None
    if labels is not None:
        boxes = frame_labels(labels, log_id, frame)
        n_ign = int(boxes.ignore.sum()) if boxes.ignore is not None else 0
        title += f"\n{len(boxes)} label boxes" + (f" ({n_ign} ignored, dashed)" if n_ign else "")
        title += f" from {Path(labels).name or labels}"
    return bev_figure(f.points, detections=boxes, ground_truth=f.gt if gt else None,
                      region=REGIONS[region], title=title)


def show(
    config: str | None = None,
    log: str | None = None,
    frame: int = 0,
    out: str = "bev.png",
    region: str = "full",
    gt: bool = True,
    labels: str | None = None,
) -> Path:
    """Draw one frame in bird's-eye view: points coloured by height, ground truth in orange.

    The data source is the config's ``data.init_args.source`` (with no ``--config``, the built-in
    synthetic world). ``--labels STORE`` also draws the boxes a label store holds for the frame
    (seed labels, refined labels or detections) in the detection colour (purple), those flagged
    ``ignore`` dashed, with their count in the title.

    Args:
        config: experiment config (YAML).
        log: log id (default: the source's first log; with ``labels``, the store's first log).
        frame: frame index in the log.
        out: output PNG path.
        region: ``full`` (x 0-80 m, y ±40 m), ``near`` (0-40 m, ±20 m) or ``around`` (±80 m).
        gt: draw the ground-truth boxes.
        labels: a label store folder whose boxes of this frame are drawn too.

    Returns:
        the PNG path.
    """
    from oyster.outputs import check_output_file
    from oyster.viz import save_figure

    check_output_file(out, "--out", "oyster show")
    path = save_figure(show_figure(config, log, frame, region, gt, labels), out)
    print(f"wrote {path}")
    return path
