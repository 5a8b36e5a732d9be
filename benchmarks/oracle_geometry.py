"""Diagnostic: init-train on seed labels whose matched boxes take their ground-truth geometry.

Does a labeler's init-train row lose at IoU 0.5 because of *where* its boxes are (coverage) or
because of *how exact* they are (geometry)? This runs the baselines' init-train (``oyster
selftrain`` round 0 with the plain settings of ``oyster.selftrain.baselines``: no tracking, full
range, no ray dropping) once on a labeler's seed labels with every training label that matches
a counted ground-truth box (BEV IoU >= 0.3, greedy one-to-one,
:func:`oyster.metrics.box_error.match_by_iou`) replaced by that box (x, y, l, w, yaw), and the
other labels (background, fragments left unmatched) kept. ``--plain`` leaves the labels as they
are (the reference run, same code and threads). A GT-using oracle: for analysis only, never a
method. The run's ``report.md`` scores the detector as usual; its "seed labels" rows are the
labeler's own (validation split, untouched) and its "round 0 targets" row the replaced ones.

Example (issue 17; one thread, as ``docs/results.md``)::

    OMP_NUM_THREADS=1 python benchmarks/oracle_geometry.py pp_score runs/oracle_pp
    OMP_NUM_THREADS=1 python benchmarks/oracle_geometry.py pp_score runs/plain_pp --plain

``--seed_labels_from RUN`` copies the seed labels of an earlier run (same data and labeler)
instead of labelling again; any other ``--KEY VALUE`` is an ``oyster fit``-style override.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

PLAIN_SETTINGS = {"tracking": False, "short_filter": False, "long_refine": "never",
                  "initial_range": None, "ray_drop": False, "rounds": 0}


def replace_matched(store_root: Path, gt_of_log, iou: float = 0.3) -> tuple[int, int]:
    """Rewrite every log of the label store at ``store_root`` with matched boxes set to their GT.

    ``gt_of_log(log_id)`` gives one ground-truth ``Boxes`` (with ``ignore``) or None per frame
    index. The file's rows are rewritten in place (same order, metadata and other columns).
    Returns (labels replaced, labels in all).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from oyster.labelstore import LabelStore
    from oyster.metrics.box_error import match_by_iou

    store = LabelStore(store_root)
    names = ("x", "y", "l", "w", "yaw")
    changed = total = 0
    for log in store.logs():
        gt = gt_of_log(log)
        table = store.read_table(log)
        row_frame = table.column("frame").to_numpy()
        cols = np.stack([table.column(k).to_numpy().astype(np.float32) for k in names], axis=1)
        total += len(cols)
        for frame in np.unique(row_frame).tolist():
            if gt[frame] is None:
                continue
            rows = np.flatnonzero(row_frame == frame)
            g = gt[frame][~gt[frame].ignore]
            match = match_by_iou(cols[rows], np.ones(len(rows)), g.bev, iou)
            hit = match >= 0
            cols[rows[hit]] = g.bev[match[hit]]
            changed += int(hit.sum())
        for j, k in enumerate(names):
            table = table.set_column(table.column_names.index(k), k,
                                     pa.array(cols[:, j], table.schema.field(k).type))
        pq.write_table(table, store.path(log))
    return changed, total


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("labeler", help="seed labeler (dbscan, pp_score)")
    ap.add_argument("run_dir", help="run directory (created, or resumed)")
    ap.add_argument("--config", default="configs/synthetic.yaml")
    ap.add_argument("--plain", action="store_true", help="keep the labels (the reference run)")
    ap.add_argument("--seed_labels_from", nargs="*", default=[],
                    help="earlier runs whose seed labels to copy")
    args, overrides = ap.parse_known_args(argv)

    from oyster.config import load_config
    from oyster.selftrain.loop import SelfTrainingLoop

    loop: SelfTrainingLoop | None = None
    marker = Path(args.run_dir) / "oracle_geometry.txt"

    def replace() -> None:
        assert loop is not None
        changed, total = replace_matched(loop.run_dir.root / "round_0" / "labels", loop.gt.log)
        text = f"{changed} of {total} training labels set to their ground-truth box"
        marker.write_text(text + "\n")
        print(f"oracle_geometry: {text}", flush=True)

    def hook(label: str) -> None:
        if label == "round_0/seed" and not args.plain:
            replace()

    loop = SelfTrainingLoop(load_config(args.config), args.run_dir,
                            settings={**PLAIN_SETTINGS, "labeler": args.labeler}, hook=hook,
                            overrides=overrides, seed_labels_from=args.seed_labels_from)
    state = Path(args.run_dir) / "state.json"
    if not args.plain and state.is_file() and not marker.is_file() \
            and "round_0/seed" in json.loads(state.read_text()).get("completed", []):
        replace()  # resumed after the seed step, before the labels were replaced
    loop.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
