"""``oyster evaluate``: the paper's AP / recall table for any label store against the ground truth.

Seeds, refined pseudo-labels, a detector's predictions or boxes made by another tool (written with
:class:`oyster.labelstore.LabelStore`) are scored the same way as ``oyster validate`` and
``selftrain`` score theirs: :class:`oyster.metrics.DetectionMetrics` over the source's frames, at
most ``max_detections`` boxes per frame (the highest scoring; boxes without a score count as 1),
boxes flagged ``ignore`` left out, and the ground truth that the evaluation rule leaves out
(``data.init_args.evaluated_gt``: by default the paper's classes, boxes holding a point) ignored.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from oyster.errors import ConfigError, DataError
from oyster.structures import FULL_RANGE, Region


def evaluate(
    labels: str,
    config: str | None = None,
    split: str | None = None,
    out: str | None = None,
    max_detections: int = 100,
) -> dict[str, Any]:
    """Score a label store against the source's ground truth: the paper's table, near and far.

    Prints AP and recall at BEV IoU 0.3 / 0.5 / 0.7 and at ΔDTC 1.5 / 1.0 / 0.5 m, overall and per
    range bucket (0-40 m, 40-80 m), in percent; ``--out`` writes the same numbers as JSON (the keys
    of ``DetectionMetrics``, e.g. ``recall@iou0.5``, fractions in [0, 1], under ``metrics``).
    The evaluation region is the config's ``data.init_args.grid.region`` (default x 0-80 m,
    y ±40 m). Definitions: docs/metrics.md.

    Args:
        labels: label store folder (e.g. runs/NAME/round_2/labels, or oyster predict's output).
        config: experiment config (YAML) naming the data source (default: the built-in synthetic
            world).
        split: score the logs of this split of the config; default: every log of the store.
            Frames or logs of the split missing from the store count as frames without boxes.
        out: also write the results to this JSON file.
        max_detections: boxes per frame kept, highest score first (the paper's 100).

    Returns:
        the JSON document (also printed as a table).
    """
    from oyster.config import evaluated_gt, load_config, source_spec, splits
    from oyster.data.sources.base import SourceSpec, build_source
    from oyster.labelstore import LabelStore
    from oyster.outputs import check_not_input, check_output_file

    if not Path(labels).is_dir():
        raise ConfigError(f"oyster evaluate: --labels {labels!r} is not a folder (a label store)")
    if out is not None:
        check_not_input("oyster evaluate", {"--labels": labels}, {"--out": out})
        check_output_file(out, "--out", "oyster evaluate")
    cfg = load_config(config) if config else {}
    if config:
        # The whole config, as `oyster fit` reads it (an unknown or mistyped key is an error).
        from oyster.selftrain.config import check_config_file

        check_config_file(config)
    spec = source_spec(cfg) if config else SourceSpec()
    source = build_source(spec)
    rule = evaluated_gt(cfg)
    region = _region(cfg)
    store = LabelStore(labels)

    if split is None:
        log_ids = store.logs()
        if not log_ids:
            raise DataError(f"oyster evaluate: label store {labels!r} holds no log")
        unknown = [log for log in log_ids if log not in set(source.log_ids())]
        if unknown:
            raise DataError(f"oyster evaluate: label store {labels!r} has log(s) {unknown[:5]} "
                            f"that the {spec.name} source does not have (wrong --config?)")
    else:
        by_split = splits(cfg, source)
        if split not in by_split:
            raise ConfigError(f"oyster evaluate: --split {split!r} is not a split of the config; "
                              f"splits: {sorted(by_split)}")
        log_ids = by_split[split]
    for log_id in log_ids:
        if store.has(log_id):
            store.check_source(log_id, source)
    missing = [log for log in log_ids if not store.has(log)]
    if missing:
        print(f"oyster evaluate: warning: {len(missing)} log(s) of the split have no labels in "
              f"{labels} and count as frames without boxes: {', '.join(missing[:5])}")

    from oyster.selftrain.evaluate import GroundTruthCache, evaluate_store

    gt = GroundTruthCache(source, rule)
    if not gt.has_gt(log_ids):
        raise DataError(f"oyster evaluate: the {spec.name} source has no ground truth for log "
                        f"{log_ids[0]!r}: nothing to score against")
    results = evaluate_store(labels, log_ids, gt, region, max_detections=max_detections)
    if results is None:
        raise DataError("oyster evaluate: no frame of the chosen logs has ground truth")
    counts = _gt_counts(gt, log_ids, region)
    doc = {
        "labels": str(labels),
        "source": spec.name,
        "split": split,
        "logs": log_ids,
        "region": list(region.as_tuple()),
        "evaluated_gt": {"classes": None if rule.classes is None else list(rule.classes),
                         "min_points": rule.min_points},
        "max_detections": max_detections,
        **counts,
        "metrics": {k: (None if math.isnan(v) else v) for k, v in results.items()},
    }
    print(_table(results, labels, counts))
    if out is not None:
        from oyster.atomic import atomic_write_text

        atomic_write_text(out, json.dumps(doc, indent=2) + "\n")
        print(f"wrote {out}")
    return doc


def _region(cfg: dict[str, Any]) -> Region:
    """The config's grid region (where the detector sees), else the paper's full range."""
    grid = ((cfg.get("data") or {}).get("init_args") or {}).get("grid") or {}
    region = grid.get("region") if isinstance(grid, dict) else None
    if region is None:
        return FULL_RANGE
    try:
        return Region.coerce(region)
    except (DataError, TypeError, ValueError) as exc:
        raise ConfigError(f"config key 'data.init_args.grid.region': {exc}") from exc


def _gt_counts(gt: Any, log_ids: list[str], region: Region) -> dict[str, int]:
    """Frames with ground truth, and ground-truth boxes in ``region`` counted / ignored."""
    frames = counted = ignored = 0
    for log_id in log_ids:
        for g in gt.log(log_id):
            if g is None:
                continue
            frames += 1
            g = g.crop(region)
            n_ign = int(g.ignore.sum()) if g.ignore is not None else 0
            ignored += n_ign
            counted += len(g) - n_ign
    return {"num_frames": frames, "num_gt": counted, "num_gt_ignored": ignored}


def _table(results: dict[str, float], labels: str, counts: dict[str, int]) -> str:
    from oyster.metrics.detection import DEFAULT_BUCKETS, bucket_name
    from oyster.metrics.report import table_header_markdown, table_row_markdown

    lines = [f"oyster evaluate: {labels}: {counts['num_frames']} frames, {counts['num_gt']} "
             f"ground-truth boxes counted, {counts['num_gt_ignored']} ignored (percent)", "",
             table_header_markdown(first="range")]
    lines.append(table_row_markdown(results, "all"))
    for bucket in DEFAULT_BUCKETS:
        lines.append(table_row_markdown(results, bucket_name(bucket), bucket=bucket))
    return "\n".join(lines)
