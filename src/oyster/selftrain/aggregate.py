"""A suite's comparison over several seeds: mean ± std per row and metric, and the paper's claims.

Pure functions over the per-seed rows :func:`~oyster.selftrain.experiments.write_comparison`
returns (``{"name", "label", "run", "round", "metrics"}``, metrics as fractions in [0, 1]).

**The statistic.** For one row and one metric key, take the values x_1 … x_n of the n seeds whose
table has the row: the mean is ``sum(x) / n`` and the spread the *sample* standard deviation
``sqrt(sum((x - mean)²) / (n - 1))`` (ddof = 1: an estimate of the run-to-run spread, not the
standard error of the mean, which is smaller by √n). With n = 1 it is undefined (NaN, shown as a
bare mean). A NaN value in any of the n seeds (no ground truth in a range bucket) makes the cell
``n/a``. A row missing from some seeds' tables is averaged over the seeds that have it, and its
``n`` and ``missing_seeds`` say so; the tables print n on every row.

**The claims** (:func:`check_claims`), all on AP at IoU 0.5 over all ranges:

* every ablation step M_k → M_(k+1) is non-negative within one std:
  ``mean(M_(k+1)) - mean(M_k) >= -sqrt(s_k² + s_(k+1)²)``, the combined std being the standard
  deviation of the difference of one run of each (the two treated as independent);
* OYSTER ≥ 2 × DBSCAN + init-train (the means);
* the order of the paper's Table 1 (PandaSet, and AV2 agrees): DBSCAN < PP score, PP score < PP
  score + init-train, DBSCAN + init-train < PP score + init-train, DBSCAN < MODEST < DBSCAN +
  init-train, PP score < MODEST < PP score + init-train, and OYSTER above every other row; by
  the means, with ``(Δ < 1 std)`` added where the difference is smaller than the combined std
  (the order holds, but within the seed noise).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from oyster.metrics import DEFAULT_BUCKETS
from oyster.metrics.detection import DEFAULT_DTC_THRESHOLDS, DEFAULT_IOU_THRESHOLDS, result_key
from oyster.metrics.report import table_header_markdown

RANGES: tuple[tuple[str, tuple[float, float] | None], ...] = (
    ("all ranges", None),
    *((f"{lo:g}-{hi:g} m", (float(lo), float(hi))) for lo, hi in DEFAULT_BUCKETS),
)

#: The metric the claims are checked on (AP at IoU 0.5, all ranges).
CLAIM_KEY = "ap@iou0.5"


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """``(mean, sample std with ddof=1)`` of ``values``; std NaN for one value, both NaN for none
    or when any value is NaN."""
    xs = [float(v) for v in values]
    if not xs or any(math.isnan(x) for x in xs):
        return math.nan, math.nan
    mean = sum(xs) / len(xs)
    if len(xs) < 2:
        return mean, math.nan
    return mean, math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1))


def combined_std(a: float, b: float) -> float:
    """``sqrt(a² + b²)``: the std of the difference of two independent values; NaN treated as 0
    (one seed: no spread known)."""
    a = 0.0 if math.isnan(a) else a
    b = 0.0 if math.isnan(b) else b
    return math.sqrt(a * a + b * b)


def aggregate(per_seed: Mapping[int, Sequence[Mapping[str, Any]]]) -> list[dict[str, Any]]:
    """One row per label over the seeds' tables (``{seed: rows}``), in the order rows first appear.

    Returns rows ``{"name", "label", "run", "round", "n", "seeds", "missing_seeds", "metrics",
    "std"}``: ``metrics`` the means and ``std`` the sample stds (fractions) of every metric key
    of the row, over the ``n`` seeds listed in ``seeds``.
    """
    order: list[str] = []
    first: dict[str, Mapping[str, Any]] = {}
    values: dict[str, dict[int, Mapping[str, Any]]] = {}
    for seed, rows in per_seed.items():
        for r in rows:
            label = r["label"]
            if label not in first:
                order.append(label)
                first[label] = r
                values[label] = {}
            values[label][int(seed)] = r["metrics"]
    out = []
    all_seeds = [int(s) for s in per_seed]
    for label in order:
        got = values[label]
        keys = sorted({k for m in got.values() for k in m})
        means, stds = {}, {}
        for k in keys:
            # A key absent from one seed's metrics counts as NaN there (n/a), never dropped.
            means[k], stds[k] = mean_std([float(m.get(k, math.nan)) for m in got.values()])
        r0 = first[label]
        out.append({"name": r0.get("name", label), "label": label, "run": r0.get("run", ""),
                    "round": r0.get("round", ""), "n": len(got), "seeds": sorted(got),
                    "missing_seeds": [s for s in all_seeds if s not in got],
                    "metrics": means, "std": stds})
    return out


def cell(mean: float, std: float, digits: int = 1) -> str:
    """A table cell in percent: ``"35.4 ± 2.1"``; ``"35.4"`` without a std (one seed), ``"n/a"``
    without a mean."""
    if math.isnan(mean):
        return "n/a"
    if math.isnan(std):
        return f"{100.0 * mean:.{digits}f}"
    return f"{100.0 * mean:.{digits}f} ± {100.0 * std:.{digits}f}"


def metric_keys(bucket: tuple[float, float] | None = None) -> list[str]:
    """The 12 keys of a table row in the paper's column order (AP@IoU, Recall@IoU, AP@ΔDTC,
    Recall@ΔDTC), of one range bucket or all ranges."""
    return [result_key(kind, crit, t, bucket)
            for crit, ts in (("iou", DEFAULT_IOU_THRESHOLDS), ("dtc", DEFAULT_DTC_THRESHOLDS))
            for kind in ("ap", "recall") for t in ts]


def row_cells(row: Mapping[str, Any], bucket: tuple[float, float] | None = None) -> list[str]:
    """The 12 ``mean ± std`` cells of an aggregated row (``n/a`` for a key it lacks)."""
    return [cell(row["metrics"].get(k, math.nan), row["std"].get(k, math.nan))
            for k in metric_keys(bucket)]


def markdown_tables(rows: Sequence[Mapping[str, Any]], first: str = "method") -> str:
    """One table per range (all, near, far) of aggregated rows, an ``n`` column after the name
    cells (``first`` may name several leading columns: ``"ID | ITR | RD"``)."""
    parts = []
    lead = [c.strip() for c in first.split("|")]
    for title, bucket in RANGES:
        header = table_header_markdown(first="@").splitlines()[0]
        n_metrics = header.count("|") - 2
        parts += [f"**{title}**", "",
                  header.replace("| @ |", "| " + " | ".join([*lead, "n"]) + " |", 1),
                  "| " + " | ".join(["---"] * len(lead) + ["---:"] * (1 + n_metrics)) + " |"]
        for r in rows:
            parts.append(f"| {r['name']} | {r['n']} | " + " | ".join(row_cells(r, bucket)) + " |")
        parts.append("")
    return "\n".join(parts)


def csv_text(rows: Sequence[Mapping[str, Any]]) -> str:
    """Aggregated rows as CSV: ``name, run, round, n, seeds, missing_seeds``, then ``KEY_mean``
    and ``KEY_std`` of every metric key (sorted), in percent (empty: NaN)."""
    keys = sorted({k for r in rows for k in r["metrics"]})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["name", "run", "round", "n", "seeds", "missing_seeds",
                *[f"{k}_{s}" for k in keys for s in ("mean", "std")]])

    def pct(v: float | None) -> str:
        return "" if v is None or math.isnan(v) else f"{100.0 * float(v):.4f}"

    for r in rows:
        vals = [pct(r[part].get(k)) for k in keys for part in ("metrics", "std")]
        w.writerow([r["label"], r["run"], r["round"], r["n"], " ".join(map(str, r["seeds"])),
                    " ".join(map(str, r["missing_seeds"])), *vals])
    return buf.getvalue()


# ----------------------------------------------------------------------------------- claims


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims measured over seeds: ``holds`` None when a row is missing."""

    claim: str
    measured: str
    holds: bool | None
    note: str = ""

    @property
    def verdict(self) -> str:
        if self.holds is None:
            return "n/a"
        return ("yes" if self.holds else "no") + (f" ({self.note})" if self.note else "")


# Row labels, with the ablation row that is the same run where a suite was not run.
_ALIASES: dict[str, tuple[str, ...]] = {
    "OYSTER": ("OYSTER (ours)", "M6"),
    "DBSCAN + init-train": ("DBSCAN + init-train", "M1"),
}
# (lower, higher) pairs of the paper's Table 1 at AP IoU 0.5 (PandaSet; AV2 has the same order):
# DBSCAN < PP score < MODEST < DBSCAN + init-train < PP score + init-train in both (PandaSet
# 1.1 < 2.0 < 7.5 < 12.0 < 14.0, AV2 1.0 < 2.5 < 9.9 < 10.7 < 15.8). DBSCAN + self-train is
# left out: it is above MODEST on PandaSet (12.3) and below it on AV2 (9.1).
TABLE1_ORDER: tuple[tuple[str, str], ...] = (
    ("DBSCAN", "PP score"),
    ("PP score", "PP score + init-train"),
    ("DBSCAN + init-train", "PP score + init-train"),
    ("DBSCAN", "MODEST (1 traversal)"),
    ("MODEST (1 traversal)", "DBSCAN + init-train"),
    ("PP score", "MODEST (1 traversal)"),
    ("MODEST (1 traversal)", "PP score + init-train"),
)
OYSTER_ABOVE: tuple[str, ...] = ("DBSCAN", "DBSCAN + init-train", "DBSCAN + self-train",
                                 "PP score", "PP score + init-train", "MODEST (1 traversal)")


def _find(by_label: Mapping[str, Mapping[str, Any]], name: str) -> Mapping[str, Any] | None:
    for label in _ALIASES.get(name, (name,)):
        if label in by_label:
            return by_label[label]
    return None


def _stat(row: Mapping[str, Any], key: str) -> tuple[float, float, int]:
    return (float(row["metrics"].get(key, math.nan)), float(row["std"].get(key, math.nan)),
            int(row["n"]))


def _ms(mean: float, std: float, n: int) -> str:
    return f"{cell(mean, std)} (n={n})"


def _compare(lo_name: str, hi_name: str, lo: Mapping[str, Any] | None,
             hi: Mapping[str, Any] | None, key: str, tolerant: bool) -> Claim:
    text = (f"{hi_name} ≥ {lo_name} within 1 std" if tolerant else f"{lo_name} < {hi_name}")
    if lo is None or hi is None:
        missing = [n for n, r in ((lo_name, lo), (hi_name, hi)) if r is None]
        return Claim(text, "row missing: " + ", ".join(missing), None)
    (m1, s1, n1), (m2, s2, n2) = _stat(lo, key), _stat(hi, key)
    if math.isnan(m1) or math.isnan(m2):
        return Claim(text, "n/a (no ground truth)", None)
    diff, tol = m2 - m1, combined_std(s1, s2)
    one = n1 < 2 or n2 < 2
    spread = "no std: one seed" if one else f"1 std {100 * tol:.1f}"
    measured = (f"{hi['label']} {_ms(m2, s2, n2)} − {lo['label']} {_ms(m1, s1, n1)} = "
                f"{100 * diff:+.1f} ({spread})")
    if tolerant:
        holds = diff >= -tol
        note = "within 1 std" if holds and diff < 0 else ""
    else:
        holds = diff > 0
        note = "Δ < 1 std" if holds and diff < tol else ""
    if one:
        note = "one seed: no std"
    return Claim(text, measured, holds, note)


def check_claims(rows: Sequence[Mapping[str, Any]], key: str = CLAIM_KEY) -> list[Claim]:
    """The paper's claims (module docstring) on aggregated rows of either suite or both."""
    by_label = {r["label"]: r for r in rows}
    claims = []
    for k in range(1, 6):
        a, b = f"M{k}", f"M{k + 1}"
        claims.append(_compare(a, b, by_label.get(a), by_label.get(b), key, tolerant=True))
    oy, db = _find(by_label, "OYSTER"), _find(by_label, "DBSCAN + init-train")
    text = "OYSTER ≥ 2 × DBSCAN + init-train"
    if oy is None or db is None:
        claims.append(Claim(text, "row missing: " + ", ".join(
            n for n, r in (("OYSTER", oy), ("DBSCAN + init-train", db)) if r is None), None))
    else:
        (mo, so, no), (md, sd, nd) = _stat(oy, key), _stat(db, key)
        ratio = mo / md if md > 0 else math.inf
        claims.append(Claim(
            text, f"{oy['label']} {_ms(mo, so, no)} vs {db['label']} {_ms(md, sd, nd)}: "
                  f"{ratio:.2f}×", bool(mo >= 2.0 * md) if not math.isnan(mo + md) else None))
    for lo, hi in TABLE1_ORDER:
        claims.append(_compare(lo, hi, _find(by_label, lo), _find(by_label, hi), key, False))
    # OYSTER above every other Table 1 row: checked against the best of those present.
    others = [by_label[o] for o in OYSTER_ABOVE if o in by_label
              and not math.isnan(float(by_label[o]["metrics"].get(key, math.nan)))]
    text = "OYSTER above every other row of Table 1"
    if oy is None or not others:
        claims.append(Claim(text, "row missing: " + ("OYSTER" if oy is None else
                                                     "every baseline"), None))
    else:
        best = max(others, key=lambda r: float(r["metrics"][key]))
        c = _compare(best["label"], "OYSTER", best, oy, key, False)
        absent = [o for o in OYSTER_ABOVE if o not in by_label]
        note = "; ".join(x for x in (c.note, "not run: " + ", ".join(absent) if absent else "")
                         if x)
        claims.append(Claim(text, c.measured, c.holds, note))
    return claims


def claims_markdown(claims: Sequence[Claim], key: str = CLAIM_KEY) -> str:
    """The claims as a markdown table: claim / measured / holds?."""
    lines = [f"| claim ({key}, all ranges) | measured (mean ± std, percent) | holds? |",
             "| --- | --- | --- |"]
    lines += [f"| {c.claim} | {c.measured} | {c.verdict} |" for c in claims]
    return "\n".join(lines)


__all__ = ["CLAIM_KEY", "Claim", "aggregate", "cell", "check_claims", "claims_markdown",
           "combined_std", "csv_text", "markdown_tables", "mean_std", "metric_keys", "row_cells"]
