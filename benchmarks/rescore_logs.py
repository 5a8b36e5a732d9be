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
row's metrics go to ``OUT/SUITE/seed_S/RUN/round_K.json`` with the logs they were scored on (reused
when the logs are the same, so a killed run continues where it stopped). A store is completed log
by log: asked for more logs, an invocation detects (or labels) only the logs the row's store
lacks, and ``--reuse`` links the files other rescoring folders of the same runs already hold
(stores are per log, ``LOG.parquet``; detection and seed labelling are deterministic per log):

    python benchmarks/rescore_logs.py --runs runs/r20_all --logs synth-006 ... synth-023 \\
        --num_logs 24 --out runs/r22_all --reuse runs/r21_rescore runs/r22_more
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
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


def link_reused(store: Path, out: Path, reuse: list[Path], logs: list[str]) -> None:
    """Hard-link (copy across file systems) into ``store`` the files of ``logs`` that an earlier
    rescoring folder of ``reuse`` holds at the same place (``store`` relative to ``out``)."""
    import os
    import shutil

    from oyster.labelstore import LabelStore

    rel = store.relative_to(out)
    for log in sorted(set(logs) - set(LabelStore(store).logs())):
        for folder in reuse:
            src = LabelStore(folder / rel).path(log)
            if src.is_file():
                store.mkdir(parents=True, exist_ok=True)
                dst = store / src.name
                try:
                    os.link(src, dst)
                except OSError:
                    shutil.copy2(src, dst)
                break


def fill_store(store: Path, run: Path, k: int, fit: dict[str, Any], settings: Any,
               logs: list[str], work: Path) -> None:
    """Label (``k = SEED``: the run's seed labeler) or detect (round ``k``'s checkpoint) the logs
    of ``logs`` that ``store`` lacks, and move their files in; every log gets a file (frames
    without boxes are written empty), so a finished log is never done twice."""
    from oyster.labelstore import LabelStore
    from oyster.selftrain import steps
    from oyster.selftrain.baselines import SEED
    from oyster.selftrain.config import get_path, set_path

    missing = sorted(set(logs) - set(LabelStore(store).logs()))
    if not missing:
        return
    tmp = store.with_name(store.name + ".tmp")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)  # a killed invocation's partial files
    tmp.parent.mkdir(parents=True, exist_ok=True)
    if k == SEED:
        from oyster.registry import LABELERS

        labeler = LABELERS.build(settings.labeler, **dict(settings.labeler_params))
        steps.seed_labels(labeler, ground_truth(fit).source, missing, tmp, settings.labeler,
                          progress=False, params=dict(settings.labeler_params))
    else:
        ckpt = run / f"round_{k}" / "checkpoints" / "last.ckpt"
        if not ckpt.is_file():
            raise SystemExit(f"rescore_logs: {ckpt} is missing (run not finished?)")
        cfg = steps.round_config(fit, int(fit["seed_everything"]), k, "eval", work / ".lightning")
        splits = dict(get_path(cfg, "data.init_args.splits") or {})
        splits[SPLIT] = missing
        set_path(cfg, "data.init_args.splits", splits)
        steps.predict_round(cfg, ckpt, tmp, SPLIT, 0.0, k)
        steps.complete_store(tmp, ground_truth(fit).source, missing, k)
    store.mkdir(parents=True, exist_ok=True)
    for f in sorted(tmp.iterdir()):
        f.rename(store / f.name)
    tmp.rmdir()


def run_rows(runs: Path, only: list[str] | None = None) -> Iterator[tuple[str, Path, Any, Path]]:
    """``(suite, seed folder, row, run folder)`` of every table row (``--only``: those labels)
    whose run a ``reproduce.py --out`` folder holds (``SUITE/seed_S/RUN/config.yaml``), suites
    in table order, seeds in numeric order."""
    from oyster.selftrain.baselines import ABLATION_ROWS, BASELINE_ROWS

    for suite, rows in (("baselines", BASELINE_ROWS), ("ablation", ABLATION_ROWS)):
        for sd in sorted(runs.glob(f"{suite}/seed_*"), key=lambda p: int(p.name.split("_")[1])):
            for row in rows:
                run = sd / row.run
                if (only is None or row.label in only) and (run / "config.yaml").is_file():
                    yield suite, sd, row, run


def row_round(row: Any, settings: Any) -> int:
    """The round a table row reads (its run's last for ``FINAL``; ``SEED`` for seed labels)."""
    from oyster.selftrain.baselines import FINAL

    return settings.rounds if row.round == FINAL else row.round


def row_store(work: Path, settings: Any, k: int) -> Path:
    """The store of round ``k`` of the run rescored in ``work`` (``OUT/SUITE/seed_S/RUN``):
    ``work/round_K``, or for ``k = SEED`` the shared :func:`seed_store`."""
    from oyster.selftrain.baselines import SEED

    return seed_store(work, settings) if k == SEED else work / f"round_{k}"


def row_metrics(run: Path, k: int, fit: dict[str, Any], settings: Any, logs: list[str],
                work: Path, reuse: list[Path] | None = None) -> dict[str, float]:
    """Metrics of round ``k``'s detector of ``run`` (``k = SEED``: its seed labeler) on
    ``logs``; the store (:func:`row_store`) is filled with the logs it lacks: first from the
    same place in the ``reuse`` folders, then computed."""
    store = row_store(work, settings, k)
    if reuse:
        link_reused(store, work.parents[2], reuse, logs)
    fill_store(store, run, k, fit, settings, logs, work)
    return score_store(store, fit, logs)


def cached_metrics(path: Path, logs: list[str]) -> dict[str, float] | None:
    """The metrics stored at ``path`` if they were scored on exactly ``logs``, else None."""
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    if data.get("logs") != sorted(logs):
        return None  # scored on other logs (or the earlier format without the log list)
    return data["metrics"]


def main(argv: list[str] | None = None) -> int:
    from oyster.selftrain.aggregate import aggregate, check_claims, claims_markdown, markdown_tables

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", required=True, help="a benchmarks/reproduce.py --out folder")
    ap.add_argument("--logs", nargs="+", required=True, help="the logs to score on")
    ap.add_argument("--num_logs", type=int, default=0,
                    help="give the synthetic source at least this many logs")
    ap.add_argument("--out", required=True, help="folder for the stores, metrics and rescore.md")
    ap.add_argument("--only", nargs="*", default=None, help="rows to score (default: all found)")
    ap.add_argument("--reuse", nargs="*", default=[],
                    help="earlier --out folders of the same runs: their stores' files of the "
                         "logs asked for are linked, not computed again")
    args = ap.parse_args(argv)
    runs, out = Path(args.runs), Path(args.out)
    reuse = [Path(r) for r in args.reuse]
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"Rescored on {', '.join(args.logs)} (`benchmarks/rescore_logs.py --runs {runs}`, "
             "nothing retrained); mean ± sample std over the seeds, percent.", ""]
    every: list[dict[str, Any]] = []
    per_suite: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for suite, sd, row, run in run_rows(runs, args.only):
        fit, settings = run_config(run, args.logs, args.num_logs)
        k = row_round(row, settings)
        cache = out / suite / sd.name / row.run / f"round_{k}.json"
        m = cached_metrics(cache, args.logs)
        if m is None:
            print(f"rescore_logs: {suite}/{sd.name}/{row.run} round {k} ({row.label})",
                  file=sys.stderr)
            m = row_metrics(run.resolve(), k, fit, settings, args.logs,
                            out / suite / sd.name / row.run, reuse)
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps({"logs": sorted(args.logs), "metrics": m}))
        per_suite.setdefault(suite, {}).setdefault(int(sd.name.split("_")[1]), []).append(
            {"name": row.label, "label": row.label, "run": row.run, "round": k, "metrics": m})
    for suite, per_seed in per_suite.items():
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
