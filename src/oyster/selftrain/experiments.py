"""``run_suite``: the ablation or baseline suite as resumable runs and one comparison table.

``out/`` holds one run directory per run of the suite (``out/m1``, ``out/oyster``…, each resumable
like ``oyster selftrain``), and ``comparison.md`` / ``comparison.csv`` (one row per method in the
paper's format, all ranges then near and far) and ``recall_vs_round.png`` (the detectors' recall on
the validation split after each round, one line per run).

With ``seeds`` (``oyster experiments --seeds 0 1 2``) each seed is a whole set of the suite's
runs under ``out/seed_<s>/`` (``out/seed_1/m4_m6``…; the run seed ``seed_everything`` is ``s``,
everything else the same), with that seed's own ``comparison.md`` / ``.csv`` / plot, and
``out/comparison.md`` / ``.csv`` give each row's mean ± sample std over the seeds
(:mod:`oyster.selftrain.aggregate`). The seeds run one after another; running the command again
resumes at the first unfinished step of the first unfinished seed.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from oyster.atomic import atomic_write_text
from oyster.errors import ConfigError, DataError
from oyster.selftrain import aggregate
from oyster.selftrain.baselines import FINAL, SEED, SUITES, Row, Run
from oyster.selftrain.report import csv_text, markdown_tables, recall_vs_round_png, round_metrics


def plan(suite: str, only: Sequence[str] | None, base_rounds: int) -> tuple[list[Run], list[Row]]:
    """The runs and rows of ``suite`` restricted to the rows ``only`` (labels, or run names).

    A run's ``rounds`` is cut to the last round its selected rows read, so asking for
    ``DBSCAN + init-train`` alone trains one round.
    """
    if suite not in SUITES:
        raise ConfigError(f"oyster experiments: unknown suite {suite!r}; suites: "
                          f"{', '.join(SUITES)}")
    runs, rows = SUITES[suite]
    chosen = list(rows)
    if only:
        wanted = {w.strip().lower() for w in only}
        chosen = [r for r in rows if r.label.lower() in wanted or r.run.lower() in wanted]
        if not chosen:
            raise ConfigError(f"oyster experiments: --only {list(only)} matches no row of suite "
                              f"{suite!r}; rows: {[r.label for r in rows]}; runs: "
                              f"{[r.name for r in runs]}")
    out_runs = []
    for run in runs:
        mine = [r for r in chosen if r.run == run.name]
        if not mine:
            continue
        rounds = run.settings.get("rounds", base_rounds)
        if all(r.round != FINAL for r in mine):
            rounds = min(rounds, max(max(r.round for r in mine), 0))
        out_runs.append(Run(run.name, {**run.settings, "rounds": rounds}))
    return out_runs, chosen


def seed_dir(out: str | Path, seed: int) -> Path:
    """The folder of one seed's runs: ``out/seed_<seed>``."""
    return Path(out) / f"seed_{int(seed)}"


def check_seeds(seeds: Sequence[int], overrides: Sequence[str] = ()) -> list[int]:
    """``seeds`` as a list of distinct non-negative ints (a ``ConfigError`` otherwise, and when
    ``overrides`` also set ``--seed_everything``: the seeds are the run seeds)."""
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ConfigError(f"oyster experiments: --seeds takes non-negative integers, got "
                              f"{s!r} in {list(seeds)}")
        out.append(int(s))
    if not out:
        raise ConfigError("oyster experiments: --seeds needs at least one seed (e.g. --seeds 0 1 "
                          "2); leave it out for the single-run layout")
    dupes = sorted({s for s in out if out.count(s) > 1})
    if dupes:
        raise ConfigError(f"oyster experiments: --seeds lists {dupes} more than once: {out}")
    if any(str(t).split("=", 1)[0] == "--seed_everything" for t in overrides):
        raise ConfigError("oyster experiments: give --seeds or --seed_everything, not both "
                          "(each seed of --seeds is the run's seed_everything)")
    return out


def run_suite(
    suite: str,
    config: Mapping[str, Any],
    out: str | Path,
    only: Sequence[str] | None = None,
    settings: Mapping[str, Any] | None = None,
    force_new_round: bool = False,
    overrides: Sequence[str] = (),
    seeds: Sequence[int] | None = None,
    seed_labels_from: Sequence[str | Path] = (),
) -> list[dict[str, Any]]:
    """Run (or resume) every run of ``suite`` under ``out`` and write the comparison table.

    Args:
        config: the fit config mapping (with an optional ``selftrain`` section: the base settings
            every run starts from, e.g. the dataset's schedule for the OYSTER row).
        settings: more base settings over the config's section (a mapping of its keys).
        overrides: ``oyster fit``-style options (``--selftrain.q 4``, ``--trainer.max_epochs 4``)
            over both; each run's own settings still win.
        seeds: run seeds (``seed_everything``): each is a whole set of runs under
            ``out/seed_<s>``, and ``out/comparison.*`` aggregates them. None: one set of runs
            directly under ``out`` with the config's seed (the single-run layout).
        seed_labels_from: earlier output folders (of this suite, either layout) whose runs may
            give this call's runs their seed labels, as this call's earlier runs do
            (:func:`oyster.selftrain.seed_reuse.seed_label_donor` checks that the data, labeler
            and parameters are the same), e.g. a second schedule over the same data.
    Returns:
        the table rows ``{"name", "run", "round", "metrics", ...cells}``; with ``seeds`` the
        aggregated rows (:func:`oyster.selftrain.aggregate.aggregate`: ``metrics`` the means,
        ``std``, ``n``).
    """
    from oyster.selftrain.config import resolve_config
    from oyster.selftrain.loop import SelfTrainingLoop

    out = Path(out)
    if seeds is not None:
        seeds = check_seeds(seeds, overrides)
    cfg0 = copy.deepcopy(dict(config))
    cfg0["selftrain"] = {**dict(config.get("selftrain") or {}), **dict(settings or {})}
    # The base config and settings, every override applied and checked once.
    fit, base_settings = resolve_config(cfg0, overrides)
    base = base_settings.to_dict()
    runs, rows = plan(suite, only, base_settings.rounds)
    lead = True
    # Donors of seed labels (same labeler, data): the given folders' runs, then this call's.
    earlier: list[Path] = [state.parent for folder in seed_labels_from
                           for pattern in ("*/state.json", "seed_*/*/state.json")
                           for state in sorted(Path(folder).glob(pattern))]
    for seed in seeds if seeds is not None else [None]:
        where = out if seed is None else seed_dir(out, seed)
        for run in runs:
            cfg = copy.deepcopy(fit)
            if seed is not None:
                # The run seed only: the data (the synthetic world's own seed, the seed
                # labeler's parameters) stays the same, the training varies.
                cfg["seed_everything"] = seed
            cfg["selftrain"] = {**base, **run.settings}
            # One cache for the suite (PP scores do not depend on the run), and the seed labels
            # of an earlier run with the same labeler and data copied, not computed again.
            loop = SelfTrainingLoop(cfg, where / run.name, force_new_round=force_new_round,
                                    cache_dir=out / "cache", seed_labels_from=list(earlier))
            earlier.append(where / run.name)
            lead = loop.process_rank().is_zero
            if lead:
                at = "" if seed is None else f"seed {seed}, "
                print(f"oyster experiments: {at}run {run.name} "
                      f"({run.settings or 'base settings'})")
            loop.run()
    if not lead:  # a rank > 0 of a DDP run: rank 0 writes the table
        return []
    if seeds is None:
        return write_comparison(out, suite, rows, runs)
    return write_seed_comparison(out, suite, rows, runs, seeds)


def _metrics_of(out: Path, row: Row, rounds: Mapping[str, int]) -> dict[str, float] | None:
    per_round = {int(m["round"]): m for m in round_metrics(out / row.run)}
    if row.round == SEED:
        return (per_round.get(0) or {}).get("seed_val")
    k = rounds[row.run] if row.round == FINAL else row.round
    return (per_round.get(k) or {}).get("detector_val")


def write_comparison(out: Path, suite: str, rows: Sequence[Row],
                     runs: Sequence[Run]) -> list[dict[str, Any]]:
    """``comparison.md`` / ``comparison.csv`` / ``recall_vs_round.png`` from the runs' metrics."""
    rounds = {}
    for run in runs:
        state = json.loads((out / run.name / "state.json").read_text(encoding="utf-8"))
        rounds[run.name] = int(state["config"]["selftrain"]["rounds"])
    table: list[dict[str, Any]] = []
    missing = []
    for row in rows:
        m = _metrics_of(out, row, rounds)
        if m is None:
            missing.append(row.label)
            continue
        # Extra leading columns (the ablation flags) ride in the name cell: "M3 | 40 | ✓ | · …".
        name = " | ".join([row.label, *(v or "·" for v in row.cells.values())])
        table.append({"name": name, "label": row.label, "run": row.run,
                      "round": rounds[row.run] if row.round == FINAL else row.round,
                      "metrics": m})
    if not table:
        raise DataError(f"oyster experiments: no metrics under {out} (no ground truth in the "
                        "validation split?)")
    first = "method"
    if rows and rows[0].cells:
        first = "ID | " + " | ".join(rows[0].cells)
    md = [f"# {suite}: comparison", "",
          "Detector metrics on the validation split, percent (the paper's format). Seed-label rows "
          "score the raw labels (all 1.0: no ranking).", "", markdown_tables(table, first=first)]
    if missing:
        md.append(f"Rows without metrics (no ground truth?): {', '.join(missing)}")
    atomic_write_text(out / "comparison.md", "\n".join(md) + "\n")
    atomic_write_text(out / "comparison.csv", csv_text(
        [{**r, "name": r["label"]} for r in table], extra=("run", "round")))
    series = {}
    for run in runs:
        pts = []
        for m in round_metrics(out / run.name):
            k = int(m["round"])
            if k == 0 and m.get("seed_val"):
                pts.append((-1, m["seed_val"]))
            if m.get("detector_val"):
                pts.append((k, m["detector_val"]))
        series[run.name] = sorted(pts, key=lambda p: p[0])
    recall_vs_round_png(out / "recall_vs_round.png", series,
                        title=f"{suite}: recall after each round (round -1: seed labels)")
    return table


def write_seed_comparison(out: str | Path, suite: str, rows: Sequence[Row], runs: Sequence[Run],
                          seeds: Sequence[int]) -> list[dict[str, Any]]:
    """Each seed's ``out/seed_<s>/comparison.*`` (:func:`write_comparison`), then
    ``out/comparison.md`` / ``.csv``: every row's mean ± sample std (ddof=1) over the seeds, with
    the number of seeds n. Returns the aggregated rows."""
    out = Path(out)
    per_seed = {int(s): write_comparison(seed_dir(out, s), suite, rows, runs) for s in seeds}
    table = aggregate.aggregate(per_seed)
    first = "method"
    if rows and rows[0].cells:
        first = "ID | " + " | ".join(rows[0].cells)
    listed = ", ".join(map(str, per_seed))
    md = [f"# {suite}: comparison over {len(per_seed)} seeds ({listed})", "",
          "Detector metrics on the validation split, percent (the paper's format): each cell is "
          "the mean ± the sample standard deviation (ddof = 1: the run-to-run spread, not the "
          "error of the mean) over the n seeds that have the row; a bare mean when n = 1. The "
          "seed is the runs' `seed_everything` (weight init, data order, augmentation and ray "
          "dropping, target assignment); the data (the synthetic world, the seed labels) is the "
          "same for every seed, so seed-label rows have std 0.", "",
          "Per-seed tables: " + ", ".join(f"[seed_{s}](seed_{s}/comparison.md)"
                                          for s in per_seed) + ".", "",
          aggregate.markdown_tables(table, first=first)]
    short = [r for r in table if r["missing_seeds"]]
    if short:
        md.append("Rows over fewer seeds than run (no metrics in the others): " + "; ".join(
            f"{r['label']} n={r['n']} of {len(per_seed)} (missing seeds "
            f"{', '.join(map(str, r['missing_seeds']))})" for r in short))
        md.append("")
    absent = [r.label for r in rows if r.label not in {t["label"] for t in table}]
    if absent:
        md += [f"Rows without metrics in every seed (no ground truth?): {', '.join(absent)}", ""]
    claims = [c for c in aggregate.check_claims(table) if c.holds is not None]
    if claims:
        md += ["## The paper's claims this suite can check", "",
               aggregate.claims_markdown(claims), ""]
    atomic_write_text(out / "comparison.md", "\n".join(md).rstrip("\n") + "\n")
    atomic_write_text(out / "comparison.csv", aggregate.csv_text(table))
    return table
