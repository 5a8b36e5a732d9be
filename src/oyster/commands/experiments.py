"""``oyster experiments``: the paper's ablation (M1-M6) or baseline suite, one comparison table."""

from __future__ import annotations

from typing import Any, Literal


def experiments(
    suite: Literal["ablation", "baselines"],
    config: str | None = None,
    out: str = "runs/experiments",
    only: list[str] | None = None,
    preset: str | None = None,
    force_new_round: bool = False,
    seeds: list[int] | None = None,
    seed_labels_from: list[str] | None = None,
    overrides: list[str] | None = None,
) -> list[dict[str, Any]]:
    """Run the ablation or baseline suite and write OUT/comparison.md, .csv and a recall plot.

    ``--suite ablation``: M1-M6 (initial training range 80 vs 40 m, ray dropping, short-tracklet
    filtering, two more self-training rounds, long-tracklet refinement). ``--suite baselines``:
    DBSCAN, DBSCAN + init-train, DBSCAN + self-train, PP score, PP score + init-train, MODEST (one
    traversal) and OYSTER. Each run lives in OUT/RUN and resumes like ``oyster selftrain``. Config
    values are options as in ``oyster selftrain`` and ``oyster fit``: ``--selftrain.q 4`` sets a
    base setting of every run (a run's own settings, e.g. the DBSCAN row's ``rounds: 0``, still
    win), ``--trainer.max_epochs 4`` a fit-config value.

    ``--seeds 0 1 2``: each seed is a whole set of the suite's runs under OUT/seed_S/RUN (the
    run seed seed_everything is S; the data stays the same, the training varies), with its own
    OUT/seed_S/comparison.md; OUT/comparison.md and .csv give each row's mean ± sample std
    (ddof=1) over the seeds and the number of seeds n. Rerunning resumes the first unfinished
    seed. Without --seeds: one set of runs directly under OUT (OUT/RUN), the config's seed.

    Args:
        suite: ablation or baselines.
        config: fit config (YAML) with an optional selftrain: section (the OYSTER settings);
            default configs/synthetic.yaml or the built-in synthetic world.
        out: output folder (one run directory per run, comparison.md, comparison.csv).
        only: rows (e.g. "DBSCAN + init-train") or runs (e.g. dbscan_st) to run; default all.
            Runs are cut to the last round their rows need.
        preset: base selftrain schedule (pandaset, av2, synthetic).
        force_new_round: accept changed configs of existing runs.
        seeds: run seeds, one set of runs each (--seeds 0 1 2, or --seeds '[0, 1, 2]').
        seed_labels_from: earlier --out folders of this suite whose runs may give these runs
            their seed labels (copied when the data, labeler and parameters are the same, e.g.
            another schedule); the runs of this invocation always may.
        overrides: the --SECTION.KEY VALUE options (collected from the command line).
    """
    from oyster.lightning_cli import close_process_group
    from oyster.outputs import check_output_dir
    from oyster.selftrain.cli import load_experiment_config, with_preset
    from oyster.selftrain.experiments import run_suite

    check_output_dir(out, "--out", "oyster experiments")
    cfg = with_preset(load_experiment_config(config), preset)
    try:
        rows = run_suite(suite, cfg, out, only=only, overrides=list(overrides or []),
                         force_new_round=force_new_round, seeds=seeds,
                         seed_labels_from=list(seed_labels_from or []))
    finally:
        close_process_group()
    if rows:
        over = "" if seeds is None else f" (mean ± std over seeds {', '.join(map(str, seeds))})"
        print(f"oyster experiments: {len(rows)} rows{over} -> {out}/comparison.md")
    return rows
