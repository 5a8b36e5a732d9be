"""The paper's Table 1 order log by log: which orderings follow how much of a log moves.

A pooled score over a few logs hides what a log is made of. MODEST keeps moving objects only
(``docs/labelers.md``), so its rows should rise with the share of a log's objects that move, and
the orderings that involve it should flip at some share. This script measures that on the stores
``benchmarks/rescore_logs.py`` already wrote (nothing predicted or retrained): each row's store
is scored on each log alone (``evaluate_store``, the config's region, top 100), the seeds are
averaged per log, and for each ordering "lower < higher" of the paper the per-log difference
``AP(higher) − AP(lower)`` (AP at IoU 0.5, all ranges, points) is fitted against the log's moving
share by least squares. The fit is read at the mean share of the logs and at ``--at``, a moving
share measured elsewhere (the real AV2 sample's 30.8 %, ``benchmarks/moving_share.py``).

A log's moving share is ``moving_share.py``'s: counted ground-truth boxes (the evaluation's rule,
ignored boxes left out, centre in the region) whose track's world-frame centre moves faster than
``--moving-speed`` (0.5 m/s). The ego's own path length is printed beside it (a parked ego sees
the same static objects all log long).

    python benchmarks/per_log_claims.py --runs runs/r20_all \\
        --rescored runs/r21_rescore runs/r22_more --num_logs 24 --out runs/r22_per_log

Writes ``OUT/per_log.md`` (per-log table, per-ordering fits), ``OUT/per_log.csv`` and
``OUT/per_log.png`` (one panel per ordering whose two rows were rescored: the logs, the fit,
``--at``); each store's per-log metrics are kept in ``OUT/metrics/`` and the logs' facts in
``OUT/log_facts.json``, and reused. Not a test: run by hand.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

#: A log whose ego moves less than this over the whole log (metres) is drawn as "ego parked".
PARKED_PATH_M = 1.0

#: The metric compared: the claims' (AP at IoU 0.5, all ranges).
KEY = "ap@iou0.5"


def orderings() -> tuple[tuple[str, str], ...]:
    """The orderings checked, ``(lower, higher)``: the claims' Table 1 pairs
    (:data:`oyster.selftrain.aggregate.TABLE1_ORDER`)."""
    from oyster.selftrain.aggregate import TABLE1_ORDER

    return tuple(TABLE1_ORDER)


@dataclass(frozen=True)
class Store:
    """One row's label store of one seed in a rescore_logs folder, and the run it came from."""

    suite: str
    seed: int
    label: str
    path: Path
    run: Path


def find_stores(runs: Path, rescored: Path) -> Iterator[Store]:
    """Every row's store that ``rescore_logs.py --runs runs --out rescored`` wrote."""
    from rescore_logs import row_round, row_store, run_config, run_rows

    for suite, sd, row, run in run_rows(runs):
        _, settings = run_config(run, [], 0)
        path = row_store(rescored / suite / sd.name / row.run, settings, row_round(row, settings))
        if path.is_dir():
            yield Store(suite, int(sd.name.split("_")[1]), row.label, path, run)


def per_log_metrics(store: Store, logs: Sequence[str], num_logs: int,
                    cache: Path) -> dict[str, dict[str, float]]:
    """``{log: metrics}`` of ``store`` scored on each log alone (``rescore_logs.score_store``);
    kept in ``cache`` (JSON)."""
    from rescore_logs import run_config, score_store

    done = json.loads(cache.read_text()) if cache.is_file() else {}
    todo = [log for log in logs if log not in done]
    if todo:
        fit, _ = run_config(store.run, list(logs), num_logs)
        for log in todo:
            done[log] = score_store(store.path, fit, [log])
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(done, sort_keys=True))
    return {log: done[log] for log in logs}


def log_facts(run: Path, logs: Sequence[str], num_logs: int, speed: float
              ) -> dict[str, dict[str, float]]:
    """Per log: ``boxes`` (counted), ``moving`` (share in [0, 1]) and ``ego_path_m`` (the ego's
    path length over the log, metres)."""
    from moving_share import log_moving
    from rescore_logs import ground_truth, run_config

    from oyster.selftrain.config import get_path
    from oyster.structures import Region

    fit, _ = run_config(run, list(logs), num_logs)
    region = Region.coerce(get_path(fit, "data.init_args.grid.region"))
    gt = ground_truth(fit)
    out = {}
    for log in logs:
        n, moving = log_moving(gt.source, gt, log, region, speed)
        xy = np.asarray(gt.source.poses(log))[:, :2, 3]
        path = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0
        out[log] = {"boxes": n, "moving": moving / n if n else math.nan, "ego_path_m": path}
    return out


@dataclass(frozen=True)
class LineFit:
    """Least-squares line ``y = intercept + slope · x`` over ``n`` points, with the residual
    standard deviation ``s`` (ddof 2) and the points' ``x`` mean and spread ``sxx``."""

    slope: float
    intercept: float
    s: float
    n: int
    x_mean: float
    sxx: float

    def at(self, x: float) -> tuple[float, float]:
        """The fitted mean at ``x`` and its standard error
        ``s · sqrt(1/n + (x − x̄)² / Sxx)``."""
        se = self.s * math.sqrt(1.0 / self.n + (x - self.x_mean) ** 2 / self.sxx)
        return self.intercept + self.slope * x, se

    @property
    def slope_se(self) -> float:
        return self.s / math.sqrt(self.sxx)

    def crossing(self) -> float:
        """The ``x`` where the line is 0 (NaN for a flat line)."""
        return -self.intercept / self.slope if self.slope else math.nan


def fit_line(x: Sequence[float], y: Sequence[float]) -> LineFit:
    """Ordinary least squares of ``y`` on ``x`` (at least 3 points, ``x`` not all equal)."""
    xs, ys = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(xs) < 3 or np.ptp(xs) == 0:
        raise ValueError(f"fit_line: need 3 or more points with distinct x, got {len(xs)}")
    xm, ym = xs.mean(), ys.mean()
    sxx = float(((xs - xm) ** 2).sum())
    slope = float(((xs - xm) * (ys - ym)).sum() / sxx)
    intercept = float(ym - slope * xm)
    resid = ys - (intercept + slope * xs)
    s = math.sqrt(float((resid ** 2).sum()) / (len(xs) - 2))
    return LineFit(slope, intercept, s, len(xs), float(xm), sxx)


def seed_mean(per_seed: dict[int, dict[str, float]], key: str, seeds: int) -> float:
    """The mean over seeds of one row's ``key`` on one log: NaN unless all ``seeds`` seeds
    scored it (a log rescored for some seeds only is left out, not averaged over fewer)."""
    vals = [m.get(key, math.nan) for m in per_seed.values()]
    return float(np.mean(vals)) if vals and len(vals) == seeds else math.nan


def ordering_fits(ap_of: dict[str, dict[str, float]], moving: dict[str, float]
                  ) -> tuple[dict[tuple[str, str], dict[str, float]],
                             dict[tuple[str, str], LineFit]]:
    """Per ordering ``(lower, higher)`` of :func:`orderings` whose rows are both in ``ap_of``
    (``{label: {log: AP}}``): ``{log: AP(higher) − AP(lower)}`` over the logs both rows have, and
    the line fitted to those differences against ``moving`` (``{log: share}``) where there are 3
    logs or more with distinct shares."""
    diffs: dict[tuple[str, str], dict[str, float]] = {}
    fits: dict[tuple[str, str], LineFit] = {}
    for lo, hi in orderings():
        if lo not in ap_of or hi not in ap_of:
            continue
        both = sorted(g for g in ap_of[lo] if g in ap_of[hi] and g in moving)
        diffs[(lo, hi)] = {g: ap_of[hi][g] - ap_of[lo][g] for g in both}
        x = [moving[g] for g in both]
        if len(both) >= 3 and np.ptp(x) > 0:
            fits[(lo, hi)] = fit_line(x, [diffs[(lo, hi)][g] for g in both])
    return diffs, fits


def write_figure(path: Path, facts: dict[str, dict[str, float]],
                 diffs: dict[tuple[str, str], dict[str, float]],
                 fits: dict[tuple[str, str], LineFit], at: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = list(diffs)
    if not pairs:
        return
    cols = min(3, len(pairs))
    rows = math.ceil(len(pairs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for ax, pair in zip(axes.flat, pairs, strict=False):
        logs = sorted(diffs[pair])
        x = np.array([100 * facts[g]["moving"] for g in logs])
        y = np.array([diffs[pair][g] for g in logs])
        parked = np.array([facts[g]["ego_path_m"] < PARKED_PATH_M for g in logs], bool)
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.scatter(x[~parked], y[~parked], s=18, color="tab:blue", zorder=3, label="ego drives")
        if parked.any():
            ax.scatter(x[parked], y[parked], s=22, facecolors="none", edgecolors="tab:blue",
                       zorder=3, label="ego parked")
        if pair in fits:
            xx = np.linspace(0.0, 100.0, 50)
            ax.plot(xx, [fits[pair].at(v / 100)[0] for v in xx], color="tab:orange")
        ax.axvline(100 * at, color="tab:red", ls="--", lw=0.9, label=f"{100 * at:.1f} %")
        ax.set_title(f"{pair[1]}\n− {pair[0]}", fontsize=8)
        ax.set_xlabel("moving share of the log's boxes (%)", fontsize=8)
        ax.set_ylabel("Δ AP@IoU0.5 (points)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(pairs):]:
        ax.axis("off")
    fig.suptitle("Paper's order 'lower < higher' per log: above 0 it holds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _num(v: float) -> str:
    return "–" if math.isnan(v) else f"{v:.1f}"


def main(argv: list[str] | None = None) -> int:
    from oyster.labelstore import LabelStore

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", required=True, help="the benchmarks/reproduce.py --out folder")
    ap.add_argument("--rescored", nargs="+", required=True,
                    help="benchmarks/rescore_logs.py --out folders of those runs")
    ap.add_argument("--num_logs", type=int, default=0,
                    help="give the synthetic source at least this many logs (as rescore_logs)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--at", type=float, default=0.308,
                    help="a moving share to read the fits at (default 0.308: the real AV2 "
                         "sample, benchmarks/moving_share.py)")
    ap.add_argument("--moving-speed", type=float, default=0.5, help="m/s (default 0.5)")
    args = ap.parse_args(argv)
    runs, out = Path(args.runs), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    # label → log → seed → metrics, over every rescored folder
    table: dict[str, dict[str, dict[int, dict[str, float]]]] = {}
    a_run: Path | None = None
    for folder in map(Path, args.rescored):
        for st in find_stores(runs, folder):
            logs = LabelStore(st.path).logs()
            rel = st.path.relative_to(folder)
            # a seed-label store is shared by the seeds: one cache file, scored once
            cache = out / "metrics" / folder.name / rel.with_name(f"{rel.name}.json")
            print(f"per_log_claims: {folder.name}/{rel} (seed {st.seed}, {st.label}): "
                  f"{len(logs)} logs", file=sys.stderr)
            for log, m in per_log_metrics(st, logs, args.num_logs, cache).items():
                table.setdefault(st.label, {}).setdefault(log, {})[st.seed] = m
            a_run = a_run or st.run
    if a_run is None:
        raise SystemExit(f"per_log_claims: no rescored stores of {runs} in {args.rescored}")
    logs = sorted({g for by_log in table.values() for g in by_log})
    facts_file = out / "log_facts.json"
    facts = json.loads(facts_file.read_text()) if facts_file.is_file() else {}
    missing = [g for g in logs if g not in facts]
    if missing:
        facts.update(log_facts(a_run, missing, args.num_logs, args.moving_speed))
        facts_file.write_text(json.dumps(facts, sort_keys=True))

    labels = list(table)
    n_seeds = {lab: max(len(s) for s in table[lab].values()) for lab in labels}
    ap_of = {lab: {g: v for g in table[lab]
                   if not math.isnan(v := 100 * seed_mean(table[lab][g], KEY, n_seeds[lab]))}
             for lab in labels}
    diffs, fits = ordering_fits(ap_of, {g: facts[g]["moving"] for g in logs})
    # The same fits without the logs whose ego is parked: a parked ego sees one scene all log
    # long, a second way a log can favour or hurt a row besides its moving share.
    _, fits_driving = ordering_fits(ap_of, {g: facts[g]["moving"] for g in logs
                                            if facts[g]["ego_path_m"] >= PARKED_PATH_M})
    n_driving = sum(facts[g]["ego_path_m"] >= PARKED_PATH_M for g in logs)

    with (out / "per_log.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["log", "boxes", "moving", "ego_path_m", *labels])
        for g in logs:
            w.writerow([g, facts[g]["boxes"], f"{facts[g]['moving']:.4f}",
                        f"{facts[g]['ego_path_m']:.1f}",
                        *(f"{ap_of[lab].get(g, math.nan):.2f}" for lab in labels)])
    lines = [f"AP@IoU 0.5 (all ranges, percent) per log, mean over {max(n_seeds.values())} "
             "seeds (– : not rescored on the log for every seed); "
             f"`benchmarks/per_log_claims.py --runs {runs} --rescored "
             f"{' '.join(args.rescored)}`.", "",
             "| log | boxes | moving | ego path m | " + " | ".join(labels) + " |",
             "| --- | ---: | ---: | ---: | " + " | ".join("---:" for _ in labels) + " |"]
    for g in sorted(logs, key=lambda g: facts[g]["moving"]):
        f = facts[g]
        lines.append(f"| {g} | {f['boxes']} | {100 * f['moving']:.1f} % | "
                     f"{f['ego_path_m']:.0f} | "
                     + " | ".join(_num(ap_of[lab].get(g, math.nan)) for lab in labels) + " |")
    shares = np.array([facts[g]["moving"] for g in logs])
    lines += ["", f"Per ordering `lower < higher`: the per-log difference higher − lower (points) "
              f"fitted against the moving share (least squares over the logs; ± one standard "
              f"error of the fitted mean); logs' mean share {100 * shares.mean():.1f} %.", "",
              "| ordering | logs where it holds | slope per 10 % moving | at the logs' mean "
              f"share | at {100 * args.at:.1f} % moving | Δ = 0 at | at {100 * args.at:.1f} % "
              f"moving, the {n_driving} logs whose ego drives |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for (lo, hi), d in diffs.items():
        held = sum(v > 0 for v in d.values())
        if (lo, hi) not in fits:
            lines.append(f"| {lo} < {hi} | {held} / {len(d)} | n/a | n/a | n/a | n/a | n/a |")
            continue
        ft = fits[(lo, hi)]
        (mid, mid_se), (at, at_se) = ft.at(float(shares.mean())), ft.at(args.at)
        cross = ft.crossing()
        cross_s = f"{100 * cross:.0f} %" if 0.0 <= cross <= 1.0 else "outside 0-100 %"
        drv = fits_driving.get((lo, hi))
        drv_s = "n/a" if drv is None else "{:+.1f} ± {:.1f}".format(*drv.at(args.at))
        lines.append(f"| {lo} < {hi} | {held} / {len(d)} | {ft.slope / 10:+.1f} ± "
                     f"{ft.slope_se / 10:.1f} | {mid:+.1f} ± {mid_se:.1f} | {at:+.1f} ± "
                     f"{at_se:.1f} | {cross_s} | {drv_s} |")
    text = "\n".join(lines)
    (out / "per_log.md").write_text(text + "\n")
    write_figure(out / "per_log.png", facts, diffs, fits, args.at)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
