"""Score finished ``reproduce.py`` runs again on other logs of the same world: nothing retrained.

Each table row of a run folder (``--runs``, a ``benchmarks/reproduce.py --out`` folder with
``SUITE/seed_S/RUN``) is a run's round: its checkpoint detects on ``--logs`` (every frame, no
score threshold), and the row's seed labels (``SEED`` rows) are labelled again on them with the
run's own labeler. Both are scored as ``oyster evaluate`` scores a store
(:func:`oyster.selftrain.evaluate.evaluate_store`, the config's grid region, top 100), and the
rows are aggregated over the seeds as ``reproduce.py`` does (mean ± sample std).

Why: the synthetic config validates on two logs, and one of them (``synth-006``) has a parked ego
and mostly static objects, a composition a small split can have by chance. Logs the runs never saw
(``synth-008`` on, the world's next indices, taken in order and not chosen) measure the same
checkpoints on a larger, fresh sample of the world. The source gets ``--num_logs`` logs; the logs
of the runs' own splits are unchanged by that (each log is drawn from the world seed and its
index).

    python benchmarks/rescore_logs.py --runs runs/r20_all --logs synth-008 ... synth-015 \\
        --num_logs 16 --out runs/r21_rescore

Prints the tables of both suites (per range, as ``reproduce.py``'s) and the paper's claims
(:func:`oyster.selftrain.aggregate.check_claims`) and writes them to ``OUT/rescore.md``; each
row's metrics go to ``OUT/SUITE/seed_S/RUN/round_K.json`` (reused when present, so a killed run
continues where it stopped).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

SPLIT = "rescore"


def run_config(run: Path, logs: list[str], num_logs: int) -> tuple[dict[str, Any], Any]:
    """The run's fit config and settings, with the source widened to ``num_logs`` logs and a
    ``rescore`` split of ``logs``."""
    import yaml

    from oyster.selftrain.config import get_path, resolve_config, set_path

    raw = yaml.safe_load((run / "config.yaml").read_text())
    fit, settings = resolve_config(raw)  # a fresh dict: edited in place below
    options = dict(get_path(fit, "data.init_args.source.options") or {})
    if "num_logs" in options:
        options["num_logs"] = max(int(options["num_logs"]), num_logs)
    set_path(fit, "data.init_args.source.options", options)
    splits = dict(get_path(fit, "data.init_args.splits") or {})
    splits[SPLIT] = list(logs)
    set_path(fit, "data.init_args.splits", splits)
    return fit, settings


_GROUND_TRUTH: dict[str, Any] = {}


def ground_truth(fit: dict[str, Any]) -> Any:
    """The :class:`~oyster.selftrain.evaluate.GroundTruthCache` of the config's source and
    evaluation rule, one per distinct pair: every row of every seed is scored on the same
    frames, which are read (and their ground truth built) once."""
    from oyster.config import evaluated_gt, source_spec
    from oyster.data.sources.base import build_source
    from oyster.selftrain.config import get_path
    from oyster.selftrain.evaluate import GroundTruthCache

    key = json.dumps([get_path(fit, "data.init_args.source"),
                      get_path(fit, "data.init_args.evaluated_gt")], sort_keys=True, default=str)
    if key not in _GROUND_TRUTH:
        _GROUND_TRUTH[key] = GroundTruthCache(build_source(source_spec(fit)), evaluated_gt(fit))
    return _GROUND_TRUTH[key]


def score_store(store: Path, fit: dict[str, Any], logs: list[str]) -> dict[str, float]:
    """``evaluate_store`` of ``store`` on ``logs`` with the config's source and region."""
    from oyster.selftrain.config import get_path
    from oyster.selftrain.evaluate import evaluate_store
    from oyster.structures import Region

    region = Region.coerce(get_path(fit, "data.init_args.grid.region"))
    out = evaluate_store(str(store), logs, ground_truth(fit), region)
    if out is None:
        raise SystemExit(f"rescore_logs: no ground truth on {logs} ({store})")
    return out


def seed_store(work: Path, settings: Any) -> Path:
    """Where the seed labels of a run's labeler go: shared by every run (and seed) with the same
    labeler and parameters, in the ``--out`` folder (``work`` is ``OUT/SUITE/seed_S/RUN``). The
    seed labels do not depend on the run seed (``oyster.selftrain.seed_reuse``)."""
    import hashlib

    key = json.dumps([settings.labeler, dict(settings.labeler_params)], sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:12]
    return work.parents[2] / "seed_labels" / f"{settings.labeler}-{digest}"


def row_metrics(run: Path, k: int, fit: dict[str, Any], settings: Any, logs: list[str],
                work: Path) -> dict[str, float]:
    """Metrics of round ``k``'s detector of ``run`` (``k = SEED``: its seed labeler) on
    ``logs``; the store is written under ``work`` (seed labels: :func:`seed_store`)."""
    from oyster.selftrain import steps
    from oyster.selftrain.baselines import SEED

    store = seed_store(work, settings) if k == SEED else work / f"round_{k}"
    if not store.is_dir():
        store.parent.mkdir(parents=True, exist_ok=True)
        tmp = store.with_name(store.name + ".tmp")
        if k == SEED:
            from oyster.registry import LABELERS

            labeler = LABELERS.build(settings.labeler, **dict(settings.labeler_params))
            steps.seed_labels(labeler, ground_truth(fit).source, logs, tmp, settings.labeler,
                              progress=False, params=dict(settings.labeler_params))
        else:
            ckpt = run / f"round_{k}" / "checkpoints" / "last.ckpt"
            if not ckpt.is_file():
                raise SystemExit(f"rescore_logs: {ckpt} is missing (run not finished?)")
            cfg = steps.round_config(fit, int(fit["seed_everything"]), k, "eval",
                                     work / ".lightning")
            steps.predict_round(cfg, ckpt, tmp, SPLIT, 0.0, k)
        tmp.rename(store)
    return score_store(store, fit, logs)


def main(argv: list[str] | None = None) -> int:
    from oyster.selftrain.aggregate import aggregate, check_claims, claims_markdown, markdown_tables
    from oyster.selftrain.baselines import ABLATION_ROWS, BASELINE_ROWS, FINAL

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", required=True, help="a benchmarks/reproduce.py --out folder")
    ap.add_argument("--logs", nargs="+", required=True, help="the logs to score on")
    ap.add_argument("--num_logs", type=int, default=0,
                    help="give the synthetic source at least this many logs")
    ap.add_argument("--out", required=True, help="folder for the stores, metrics and rescore.md")
    ap.add_argument("--only", nargs="*", default=None, help="rows to score (default: all found)")
    args = ap.parse_args(argv)
    runs, out = Path(args.runs), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"Rescored on {', '.join(args.logs)} (`benchmarks/rescore_logs.py --runs {runs}`, "
             "nothing retrained); mean ± sample std over the seeds, percent.", ""]
    every: list[dict[str, Any]] = []
    for suite, rows in (("baselines", BASELINE_ROWS), ("ablation", ABLATION_ROWS)):
        per_seed: dict[int, list[dict[str, Any]]] = {}
        for sd in sorted(runs.glob(f"{suite}/seed_*"), key=lambda p: int(p.name.split("_")[1])):
            seed = int(sd.name.split("_")[1])
            for row in rows:
                run = sd / row.run
                if (args.only is not None and row.label not in args.only) or not (
                        run / "config.yaml").is_file():
                    continue
                fit, settings = run_config(run, args.logs, args.num_logs)
                k = settings.rounds if row.round == FINAL else row.round
                cache = out / suite / sd.name / row.run / f"round_{k}.json"
                if cache.is_file():
                    m = json.loads(cache.read_text())
                else:
                    print(f"rescore_logs: {suite}/{sd.name}/{row.run} round {k} ({row.label})",
                          file=sys.stderr)
                    m = row_metrics(run.resolve(), k, fit, settings, args.logs,
                                    out / suite / sd.name / row.run)
                    cache.parent.mkdir(parents=True, exist_ok=True)
                    cache.write_text(json.dumps(m))
                per_seed.setdefault(seed, []).append(
                    {"name": row.label, "label": row.label, "run": row.run, "round": k,
                     "metrics": m})
        if not per_seed:
            continue
        table = aggregate(per_seed)
        every += table
        lines += [f"### {suite}", "", markdown_tables(table), ""]
    lines += [claims_markdown(check_claims(every)), ""]
    text = "\n".join(lines)
    print(text)
    (out / "rescore.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
