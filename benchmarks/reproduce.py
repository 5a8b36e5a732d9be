"""Reproduction report: the paper's baseline and ablation suites on the synthetic default.

    python benchmarks/reproduce.py                  # configs/synthetic.yaml (hours on a CPU)
    python benchmarks/reproduce.py --quick          # a reduced world and schedule (minutes)
    python benchmarks/reproduce.py --suites ablation --trainer.max_epochs 4
    python benchmarks/reproduce.py --seeds 0 1 2    # three seeds: mean ± std, the claims table
    python benchmarks/reproduce.py --only M3 "OYSTER (ours)"   # some rows only

Runs ``oyster experiments --suite baselines`` and ``--suite ablation`` (resumable run directories
under ``--out``; running the command again continues a killed run and only rewrites the report)
and writes ``--doc`` (default ``<out>/results.md``; pass ``--doc docs/results.md`` to publish, as
the page's own regenerate command does: a diagnostic run must not overwrite the curated page) with:

* the paper's Table 1 (baselines) and Table 3 (ablation M1-M6) filled with our numbers, each row
  next to the paper's PandaSet number (a different data set: the shapes compare, the values do
  not);
* the near (0-40 m) / far (40-80 m) breakdown, next to the paper's range table (M1-M3);
* metric against round of the OYSTER run (the paper's iteration figure), ``docs/results/*.png``;
* a strip of BEV pictures of the same training frame's pseudo-labels, round by round (the paper's
  Figure 4 for our data);
* the paper's claims checked on our numbers (``oyster.selftrain.aggregate.check_claims``);
* the schedule (rounds, epochs per round, seeds; whether it is reduced from the config's), the
  hardware, the wall time and the command that regenerates the page.

With ``--seeds S ...`` each suite runs once per seed (``out/<suite>/seed_<s>/<run>``, the data the
same, the training seeded by ``s``) and every cell is the mean ± sample std (ddof=1) over the
seeds, with the number of seeds n per row.

Not a test: run by hand.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shlex
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

# The paper's PandaSet numbers (percent), columns: AP@IoU 0.3/0.5/0.7, Recall@IoU 0.3/0.5/0.7,
# AP@ΔDTC 1.5/1.0/0.5 m, Recall@ΔDTC 1.5/1.0/0.5 m; all classes, 0-80 m.
PAPER_TABLE1: dict[str, tuple[float, ...]] = {  # "Comparison against state-of-the-art"
    "DBSCAN": (3.5, 1.1, 0.3, 28.6, 15.9, 8.3, 10.9, 9.9, 8.0, 50.9, 48.3, 43.1),
    "DBSCAN + init-train": (21.6, 12.0, 6.4, 42.0, 26.0, 13.8, 41.3, 39.3, 34.2, 71.8, 69.4, 62.1),
    "DBSCAN + self-train": (20.1, 12.3, 6.3, 42.2, 26.1, 13.5, 39.2, 37.4, 30.1, 71.8, 69.4, 61.4),
    "PP score": (6.4, 2.0, 0.4, 32.8, 18.7, 8.8, 14.0, 12.2, 9.2, 48.5, 45.0, 38.9),
    "PP score + init-train": (28.4, 14.0, 4.9, 47.4, 26.6, 12.5, 42.2, 38.9, 31.7, 69.5, 66.0,
                              57.5),
    "MODEST (1 traversal)": (22.8, 7.5, 2.8, 49.7, 28.9, 14.9, 38.8, 36.4, 30.2, 70.2, 66.9,
                             59.0),
    "OYSTER (ours)": (43.5, 29.5, 18.1, 62.8, 44.8, 28.1, 51.8, 48.8, 41.1, 75.7, 72.3, 63.7),
}
PAPER_TABLE3: dict[str, tuple[float, ...]] = {  # "Ablation study"
    "M1": (21.6, 12.0, 6.4, 42.0, 26.0, 13.8, 41.3, 39.3, 34.2, 71.8, 69.4, 62.1),
    "M2": (23.2, 13.0, 5.3, 42.9, 25.7, 12.8, 41.8, 39.5, 33.9, 72.0, 69.5, 62.1),
    "M3": (26.6, 14.5, 4.1, 44.6, 24.5, 10.0, 46.1, 43.4, 36.5, 72.0, 69.0, 60.8),
    "M4": (32.3, 17.8, 7.5, 51.6, 31.9, 15.4, 48.7, 46.1, 40.3, 74.1, 71.4, 64.6),
    "M5": (43.5, 26.2, 13.2, 58.6, 38.4, 20.6, 55.2, 52.3, 45.2, 77.1, 73.9, 65.7),
    "M6": (43.5, 29.5, 18.1, 62.8, 44.8, 28.1, 51.8, 48.8, 41.1, 75.7, 72.3, 63.7),
}
PAPER_RANGES: dict[str, dict[str, tuple[float, ...]]] = {  # "Ablation study with ranges"
    "0-40 m": {
        "M1": (39.7, 23.9, 12.7, 62.7, 43.6, 25.1, 52.8, 50.6, 45.4, 79.5, 77.1, 70.7),
        "M2": (42.7, 25.6, 10.6, 64.5, 43.1, 22.8, 55.1, 52.7, 46.7, 80.4, 78.0, 71.5),
        "M3": (44.0, 27.0, 7.6, 61.7, 39.1, 17.0, 56.7, 54.1, 47.0, 77.5, 74.8, 67.4),
    },
    "40-80 m": {
        "M1": (2.1, 0.3, 0.0, 19.5, 7.4, 2.0, 25.0, 23.5, 18.7, 61.6, 59.1, 51.1),
        "M2": (2.5, 0.5, 0.1, 19.5, 7.2, 2.2, 22.7, 20.7, 16.1, 61.0, 58.2, 50.2),
        "M3": (6.7, 1.3, 0.3, 25.8, 9.1, 2.6, 30.7, 28.2, 22.0, 64.3, 61.1, 52.0),
    },
}
BUCKETS = {"all ranges": None, "0-40 m": (0.0, 40.0), "40-80 m": (40.0, 80.0)}

# --quick: a reduced world and schedule that shows every row in minutes on a CPU. The numbers
# are then a pipeline check, not a result.
QUICK_CHANGES = {
    "data.init_args.source.options.num_logs": 4,
    "data.init_args.source.options.frames_per_log": 12,
    "data.init_args.source.options.azimuth_step_deg": 0.4,
    "data.init_args.splits.train": ["synth-000", "synth-001", "synth-002"],
    "data.init_args.splits.val": ["synth-003"],
    "data.init_args.grid.bev_step": 0.625,
    "trainer.max_epochs": 2,
    "trainer.enable_progress_bar": False,
    "selftrain.bev_pictures": 1,
}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The script's options; config values as ``oyster fit`` spells them (``--trainer.max_epochs
    4``, ``--selftrain.q 4``) are collected in ``overrides``."""
    from oyster.selftrain.config import split_overrides

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "synthetic.yaml"))
    p.add_argument("--out", default=str(ROOT / "runs" / "reproduce"))
    p.add_argument("--doc", default=None,
                   help="the page to write, its pictures in a results/ folder beside it "
                        "(default: <out>/results.md)")
    p.add_argument("--suites", nargs="+", default=["baselines", "ablation"],
                   choices=["baselines", "ablation"])
    p.add_argument("--quick", action="store_true", help="reduced world and schedule (minutes)")
    p.add_argument("--only", nargs="+", default=None,
                   help="rows to run and show (labels or run names, as `oyster experiments "
                        "--only`); default: every row of each suite")
    p.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="run seeds: each suite once per seed, cells mean ± std over them")
    p.add_argument("--force_new_round", action="store_true",
                   help="accept a changed config of existing runs (e.g. more --selftrain.rounds): "
                        "it applies from each run's first incomplete round, as `oyster selftrain "
                        "--force_new_round true`")
    p.add_argument("--seed_labels_from", nargs="+", default=[],
                   help="earlier --out folders (either suite) whose runs may give these runs "
                        "their seed labels (same data, labeler, parameters; e.g. another schedule)")
    own, overrides = split_overrides(list(sys.argv[1:] if argv is None else argv))
    args = p.parse_args(own)
    args.overrides = overrides
    return args


def experiment_config(args: argparse.Namespace) -> dict[str, Any]:
    from oyster.selftrain.cli import load_experiment_config
    from oyster.selftrain.config import set_path

    cfg = load_experiment_config(args.config)
    if args.quick:
        for key, value in QUICK_CHANGES.items():
            set_path(cfg, key, value)
    return cfg


def run_suites(args: argparse.Namespace, cfg: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Run (or resume) each suite; returns ``{suite: {"rows": [...], "wall_s": float}}``.

    Wall time accumulates over invocations in ``out/<suite>/wall_time.jsonl`` (a resumed run adds
    its share, :func:`record_wall_time`), so the report states the total compute of the numbers
    it shows.
    """
    from oyster.selftrain.experiments import run_suite

    out = Path(args.out)
    results = {}
    for suite in args.suites:
        t0 = time.perf_counter()
        only = None
        if getattr(args, "only", None):
            only = [w for w in args.only if _suite_has(suite, w)]
            if not only:
                continue  # no row of this suite asked for
        rows = run_suite(suite, cfg, out / suite, only=only, overrides=args.overrides,
                         seeds=getattr(args, "seeds", None),
                         force_new_round=getattr(args, "force_new_round", False),
                         # any suite's runs may donate (the loop compares the seed inputs)
                         seed_labels_from=[Path(d) / name
                                           for d in getattr(args, "seed_labels_from", [])
                                           for name in ("baselines", "ablation")])
        results[suite] = {"rows": rows,
                          "wall_s": record_wall_time(out / suite, time.perf_counter() - t0)}
    return results


def record_wall_time(folder: Path, elapsed_s: float) -> float:
    """Add one invocation's seconds to ``folder/wall_time.jsonl``; returns the folder's total.

    One appended line per invocation (a single small ``O_APPEND`` write), so invocations that
    share an ``--out`` and finish together both count, where a read-modify-write of one total
    lost one of them. A ``wall_time.json`` total of an older layout is counted once as well.
    """
    folder.mkdir(parents=True, exist_ok=True)
    line = json.dumps({"wall_s": elapsed_s, "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    with open(folder / "wall_time.jsonl", "a", encoding="utf-8") as f:
        f.write(line + "\n")
    legacy = folder / "wall_time.json"
    total = json.loads(legacy.read_text())["wall_s"] if legacy.is_file() else 0.0
    for text in (folder / "wall_time.jsonl").read_text(encoding="utf-8").splitlines():
        if text.strip():
            total += json.loads(text)["wall_s"]
    return total


def _suite_has(suite: str, wanted: str) -> bool:
    """Whether ``wanted`` (a row label or run name, any case) is in ``suite``."""
    from oyster.selftrain.baselines import SUITES

    runs, rows = SUITES[suite]
    w = wanted.strip().lower()
    return any(r.label.lower() == w or r.run.lower() == w for r in rows)


# ------------------------------------------------------------------------------- the report


def _cells(values: Sequence[float]) -> str:
    return " | ".join(f"{v:.1f}" for v in values)


def side_by_side(rows: Sequence[Mapping[str, Any]], paper: Mapping[str, Sequence[float]],
                 bucket: tuple[float, float] | None, flags: bool = False) -> str:
    """A markdown table: per method, our synthetic row, then the paper's PandaSet row if any.

    ``flags``: the ablation's ITR / RD / SRef / ST2 / LRef columns after the ID. Rows aggregated
    over seeds (with ``std`` and ``n``) get an ``n`` column and ``mean ± std`` cells.
    """
    from oyster.metrics.report import table_header_markdown, table_row_markdown
    from oyster.selftrain.aggregate import row_cells
    from oyster.selftrain.baselines import ABLATION_ROWS

    seeded = any("std" in r for r in rows)
    marks = {r.label: " | ".join(v or "·" for v in r.cells.values()) for r in ABLATION_ROWS}
    firsts = ["ID", "ITR", "RD", "SRef", "ST2", "LRef", "data"] if flags else ["method", "data"]
    if seeded:
        firsts.append("n")
    names = table_header_markdown(first="@").splitlines()[0]
    n_metrics = names.count("|") - 2
    lines = [names.replace("| @ |", "| " + " | ".join(firsts) + " |", 1),
             "| " + " | ".join(["---"] * (len(firsts) - seeded) + ["---:"] * (n_metrics + seeded))
             + " |"]
    for r in rows:
        label = r["label"]
        name = f"{label} | {marks[label]}" if flags and label in marks else label
        if seeded:
            lines.append(f"| {name} | synthetic (ours) | {r['n']} | "
                         + " | ".join(row_cells(r, bucket)) + " |")
        else:
            lines.append(table_row_markdown(r["metrics"], f"{name} | synthetic (ours)",
                                            bucket=bucket))
        if label in paper:
            lines.append(f"| {name} | *PandaSet (paper)* | " + ("— | " if seeded else "")
                         + f"{_cells(paper[label])} |")
    return "\n".join(lines)


#: The other metrics the claims are also checked on (the paper's tables report them all; AP at
#: IoU 0.5, ``CLAIM_KEY``, is the headline).
SECONDARY_CLAIM_KEYS = ("ap@iou0.3", "ap@dtc1")


def claims(results: Mapping[str, Mapping[str, Any]], key: str | None = None) -> list[Any]:
    """The paper's claims (``oyster.selftrain.aggregate.check_claims``, on ``key``, default AP at
    IoU 0.5) on the rows of every suite run; single-seed rows count as one seed each (no std:
    tolerance 0)."""
    from oyster.selftrain.aggregate import CLAIM_KEY, aggregate, check_claims

    rows = []
    for r in results.values():
        got = list(r["rows"])
        rows += got if any("std" in x for x in got) else aggregate({0: got})
    return check_claims(rows, key or CLAIM_KEY)


def suite_dirs(out: Path, suite: str, seeds: Sequence[int] | None) -> list[Path]:
    """The folders holding a suite's run directories: ``out/<suite>``, or one per seed."""
    if seeds is None:
        return [out / suite]
    return [out / suite / f"seed_{s}" for s in seeds]


def oyster_run_dir(out: Path, seeds: Sequence[int] | None = None) -> Path | None:
    """The full OYSTER run of either suite (baselines' ``oyster``, ablation's ``m4_m6``); with
    seeds, the first seed's."""
    for suite, run in (("baselines", "oyster"), ("ablation", "m4_m6")):
        for where in suite_dirs(out, suite, seeds)[:1]:
            if (where / run / "state.json").is_file():
                return where / run
    return None


def metric_vs_round(run: Path, path: Path) -> Path | None:
    """AP and recall (IoU 0.5, ΔDTC 1 m) of the run's detector per round (the paper's Fig. 6)."""
    from oyster.selftrain.report import recall_vs_round_png, round_metrics

    det, lab = [], []
    for m in round_metrics(run):
        if m.get("detector_val"):
            det.append((int(m["round"]), m["detector_val"]))
        if m.get("labels_train"):
            lab.append((int(m["round"]), m["labels_train"]))
    if not det:
        return None
    keys = ("ap@iou0.5", "recall@iou0.5", "ap@dtc1", "recall@dtc1")
    return recall_vs_round_png(path, {"detector (val split)": det,
                                      "pseudo-labels (train split)": lab}, keys=keys,
                               title="OYSTER run: metric vs round (round 0 = initial training)")


def bev_strip(run: Path, path: Path) -> Path | None:
    """The same training frame's pseudo-label picture of every round, side by side."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.image import imread

    from oyster.viz import save_figure

    per_round: dict[int, dict[str, Path]] = {}
    k = 0
    while (run / f"round_{k}").is_dir():
        pics = sorted((run / f"round_{k}" / "bev").glob("labels_*.png"))
        if pics:
            per_round[k] = {p.name: p for p in pics}
        k += 1
    if not per_round:
        return None
    common = sorted(set.intersection(*(set(v) for v in per_round.values())))
    if not common:
        return None
    name = common[0]
    rounds = sorted(per_round)
    fig = Figure(figsize=(4.0 * len(rounds), 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    for ax, r in zip(fig.subplots(1, len(rounds), squeeze=False)[0], rounds, strict=True):
        ax.imshow(imread(per_round[r][name]))
        ax.set_title("seed labels" if r == 0 else f"labels of round {r} (from round {r - 1})")
        ax.axis("off")
    fig.suptitle(f"Pseudo-labels (purple) and ground truth (orange), {name[len('labels_'):-4]}")
    return save_figure(fig, path, dpi=100)


def hardware() -> str:
    import lightning
    import torch

    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:
        cpus = os.cpu_count() or 1
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return (f"{platform.machine()} {platform.processor() or platform.system()}, {cpus} CPU "
            f"cores available, GPU: {gpu}; Python {platform.python_version()}, torch "
            f"{torch.__version__}, lightning {lightning.__version__}")


def step_minutes(suite_dir: Path) -> dict[str, float]:
    """Minutes of compute behind each run of a suite: the sum of its steps' seconds in
    ``state.json`` (also for a run made by an earlier command, which the wall time of this
    invocation does not include). Runs of seed folders are named ``seed_<s>/<run>``."""
    out = {}
    for state in sorted([*suite_dir.glob("*/state.json"), *suite_dir.glob("seed_*/*/state.json")]):
        seconds = json.loads(state.read_text()).get("seconds", {})
        out[state.parent.relative_to(suite_dir).as_posix()] = sum(seconds.values()) / 60
    return out


def schedule(args: argparse.Namespace) -> str:
    """Which schedule the numbers come from: rounds and epochs per round as run, against the
    config file's own (a reduced schedule, by ``--quick`` or overrides, says so), and the seeds."""
    from oyster.selftrain.cli import load_experiment_config
    from oyster.selftrain.config import resolve_config

    def of(cfg: Mapping[str, Any], overrides: Sequence[str]) -> tuple[int, Any]:
        fit, settings = resolve_config(cfg, overrides)
        return settings.rounds, fit.get("trainer", {}).get("max_epochs")

    rounds, epochs = of(experiment_config(args), args.overrides)
    rounds0, epochs0 = of(load_experiment_config(args.config), [])
    seeds = getattr(args, "seeds", None)
    text = (f"epochs per round {epochs} (`trainer.max_epochs`), self-training rounds after the "
            f"initial training {rounds} for the OYSTER row (M4-M6: 3, the DBSCAN and MODEST "
            "baselines: 2, as in the paper)")
    if (rounds, epochs) == (rounds0, epochs0):
        text += ": the config's own schedule"
    else:
        how = " and ".join(x for x in ("`--quick`" if args.quick else "",
                                       "the overrides" if args.overrides else "") if x)
        kind = ("**a reduced schedule**" if rounds <= rounds0 and (epochs or 0) <= (epochs0 or 0)
                else "**not the config's schedule**")
        text += f": {kind}, set by {how} (the config's own: {epochs0} epochs, {rounds0} rounds)"
    text += (f"; seeds {', '.join(map(str, seeds))} (`seed_everything`), mean ± sample std "
             "(ddof = 1) over them" if seeds else "; one seed (the config's `seed_everything`)")
    return text


def docs_link(doc: Path, target: str) -> str:
    """A markdown link from the page ``doc`` to ``docs/<target>`` (``page.md#anchor``), relative
    to wherever the page is written: ``docs/results.md`` links ``metrics.md``, a page in
    ``runs/x/`` links ``../../docs/metrics.md``."""
    page, _, anchor = target.partition("#")
    rel = Path(os.path.relpath(ROOT / "docs" / page, Path(doc).resolve().parent)).as_posix()
    return f"[{page}]({rel}{'#' + anchor if anchor else ''})"


def write_report(args: argparse.Namespace, results: Mapping[str, Mapping[str, Any]],
                 argv: Sequence[str]) -> Path:
    from oyster.selftrain.state import atomic_write_text

    doc = Path(args.doc) if args.doc else Path(args.out) / "results.md"
    link = functools.partial(docs_link, doc)
    assets = doc.parent / "results"
    assets.mkdir(parents=True, exist_ok=True)
    out = Path(args.out)
    command = "python benchmarks/reproduce.py" + "".join(f" {shlex.quote(a)}" for a in argv)
    total = sum(r["wall_s"] for r in results.values())
    config = Path(args.config)
    config = config.resolve().relative_to(ROOT) if config.resolve().is_relative_to(ROOT) else config
    data = f"config `{config}`"
    if args.quick:
        data += (" reduced by `--quick` (4 logs x 12 frames, 0.625 m voxels, 2 epochs per "
                 "round: a pipeline check, not a result)")
    if args.overrides:
        data += ", overrides `" + " ".join(args.overrides) + "`"
    walls = ", ".join(f"{s} {r['wall_s'] / 60:.1f} min" for s, r in results.items())
    seeds = getattr(args, "seeds", None)
    lines = [
        "# Results: the paper's tables on the synthetic default",
        "",
        "Generated by `benchmarks/reproduce.py`; regenerate with",
        "",
        f"    {command}",
        "",
        f"Data: {data}. Metrics in percent on the validation split, all classes, BEV, top 100 "
        f"detections per frame ({link('metrics.md')}); seed-label rows score the raw labels.",
        "",
        f"Schedule: {schedule(args)}.",
        "",
        "> **Different data sets.** Rows marked *PandaSet (paper)* are the numbers printed in the "
        "OYSTER paper for PandaSet. Ours are on a simulated Pandar64 world: compare the shape "
        "(which method beats which, how rounds help), not the values.",
        "",
        f"Hardware: {hardware()}. Wall time of the invocations: {walls} (total "
        f"{total / 60:.1f} min).",
        "",
    ]
    for suite in results:
        per_run = step_minutes(out / suite)
        if per_run:
            lines += [f"Compute per run ({suite}, the steps' seconds in each `state.json`): "
                      + ", ".join(f"`{name}` {m:.1f} min" for name, m in per_run.items()) + ".",
                      ""]
    if seeds:
        lines += [f"**{len(seeds)} seeds.** Each cell of ours is the mean ± the sample standard "
                  "deviation (ddof = 1, the run-to-run spread) over the n seeds that have the row "
                  "(column n); each seed is a full set of the suite's runs with that "
                  "`seed_everything` (weight init, data order, augmentation and ray dropping, "
                  "target assignment vary; the synthetic world and the seed labels are the same "
                  "for every seed, so the raw seed-label rows have std 0). Per-seed tables: "
                  "`<out>/<suite>/seed_<s>/comparison.md`.", ""]
    elif not args.quick:
        lines += ["What these numbers show and where they differ from the paper (one seed): "
                  + link("selftrain.md#measured-on-the-synthetic-default-cpu") + ".", ""]
    if args.quick:
        lines += [
            "> **Reading a `--quick` page.** Each detector sees 36 frames for 2 epochs: it learns "
            "too little to score boxes above the 0.4 pseudo-label threshold, so the trained rows "
            "are near zero and the self-training rounds start from (almost) empty labels (see the "
            "BEV strip). This page shows that every stage of both suites runs end to end and how "
            "the report looks; it says nothing about the method. Run without `--quick` (the "
            "synthetic default: 6 x 50 training frames, 10 epochs per round, 17 trainings; hours "
            "on a CPU, a GPU recommended) for results.",
            "",
        ]
    if "baselines" in results:
        lines += ["## Table 1: comparison with the baselines (0-80 m)", "",
                  side_by_side(results["baselines"]["rows"], PAPER_TABLE1, None), ""]
    if "ablation" in results:
        lines += ["## Table 3: ablation M1-M6 (0-80 m)", "",
                  "ITR = initial training range (m), RD = ray dropping, SRef = tracking + short "
                  "tracklet filtering, ST2 = two more self-training rounds, LRef = long tracklet "
                  f"refinement ({link('selftrain.md')}).", "",
                  side_by_side(results["ablation"]["rows"], PAPER_TABLE3, None, flags=True), ""]
    from oyster.selftrain.aggregate import claims_markdown

    lines += ["## The paper's claims on our numbers", "",
              "AP at IoU 0.5, all ranges. An ablation step holds when M(k+1) - M(k) ≥ -sqrt(s(k)² "
              "+ s(k+1)²) (non-negative within one combined std); an order holds by the means, "
              "marked Δ < 1 std when the difference is within the combined std; OYSTER ≥ 2 × "
              f"DBSCAN + init-train by the means ({link('selftrain.md#several-seeds')}). "
              + ("" if seeds else "One seed: no std, every tolerance is 0."), "",
              claims_markdown(claims(results)), ""]
    for key in SECONDARY_CLAIM_KEYS:
        lines += [f"The same claims on {key} (all ranges):", "",
                  claims_markdown(claims(results, key), key), ""]
    lines += ["## Near (0-40 m) / far (40-80 m) breakdown", "",
              "The paper gives M1-M3 by range (its appendix); every row of ours is shown.", ""]
    for title, bucket in BUCKETS.items():
        if bucket is None:
            continue
        for suite, paper, flags in (("ablation", PAPER_RANGES[title], True),
                                    ("baselines", {}, False)):
            if suite in results:
                lines += [f"**{suite}, {title}**", "",
                          side_by_side(results[suite]["rows"], paper, bucket, flags), ""]
    run = oyster_run_dir(out, seeds)
    if run is not None:
        plot = metric_vs_round(run, assets / "metric_vs_round.png")
        strip = bev_strip(run, assets / "bev_rounds.png")
        lines += ["## Metric vs round (the OYSTER run)", "",
                  f"![metric vs round](results/{plot.name})" if plot else "(no metrics)", ""]
        lines += ["## Pseudo-labels round by round (the paper's Figure 4 for our data)", "",
                  f"![labels by round](results/{strip.name})" if strip else
                  "(no BEV pictures: `selftrain.bev_pictures` was 0)", ""]
        shown = run.resolve().relative_to(ROOT) if run.resolve().is_relative_to(ROOT) else run
        lines += [f"Run directory: `{shown}` (its `report.md` has every round's tables)"
                  + ("; the first seed's: the pictures and curves show one seed" if seeds else "")
                  + ".", ""]
    for suite in results:
        src = suite_dirs(out, suite, seeds)[0] / "recall_vs_round.png"
        if src.is_file():
            shutil.copyfile(src, assets / f"{suite}_recall_vs_round.png")
            lines += [f"![{suite}: recall vs round](results/{suite}_recall_vs_round.png)", ""]
    atomic_write_text(doc, "\n".join(lines))
    return doc


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    cfg = experiment_config(args)
    results = run_suites(args, cfg)
    doc = write_report(args, results, argv)
    print(f"reproduce: wrote {doc}")
    for suite, r in results.items():
        print(f"  {suite}: {len(r['rows'])} rows, {r['wall_s'] / 60:.1f} min")
    from oyster.selftrain.aggregate import claims_markdown

    print(claims_markdown(claims(results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
