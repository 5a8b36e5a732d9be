"""``oyster check``: a data doctor for a source's logs, run before anything else on new data.

The checks themselves (points, ground, motion, time, poses, ground truth) and their thresholds
are :mod:`oyster.data.diagnostics`; this module runs :func:`~oyster.data.diagnostics.check_log`
on every log of the configured source, prints one block per log and a verdict line, optionally
writes the reports as JSON, and exits non-zero (:class:`CheckFailed`) when a log has an error.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

from oyster.data.diagnostics import (
    DEFAULT_FRAMES,
    GT_NEAR_RANGE_M,
    MIN_SPEED_MPS,
    GTStats,
    LogReport,
    Motion,
    Timing,
    check_log,
    format_seconds,
    thresholds,
)
from oyster.errors import DataError


class CheckFailed(DataError):
    """``oyster check`` found a serious anomaly in at least one log (named in the message)."""


# ---------------------------------------------------------------------------------- printing


def _line(name: str, text: str) -> str:
    return f"  {name:<8} {text}"


def format_report(r: LogReport) -> str:
    """The doctor's block for one log: one line per check, then its findings, then its status."""
    head = f"log {r.log_id}"
    if r.num_frames is not None:
        head += f": {r.num_frames} frames, {len(r.frames_checked)} checked"
    lines = [head]
    if r.points is not None:
        p = r.points
        lines.append(_line("points", f"{p.min:,} / {p.median:,.0f} / {p.max:,} per frame "
                                     "(min / median / max)"))
        lines.append(_line("beams", f"{p.beams} beam ids ({p.beam_min}-{p.beam_max})" if p.beams
                           else "none (beam = -1): ray dropping keeps every point"))
    if r.ground is not None:
        g = r.ground
        if g.height_m is not None and g.tilt_deg is not None:
            lines.append(_line("ground", f"height {g.height_m:+.3f} m, tilt {g.tilt_deg:.2f}° "
                                         f"(median of {g.fitted} of {g.tried} frames; "
                                         f"range {g.height_min_m:+.3f}..{g.height_max_m:+.3f} m)"))
        elif g.tried:
            lines.append(_line("ground", f"no road plane in {g.tried} frames"))
    if r.motion is not None:
        lines.append(_line("motion", _motion_text(r.motion)))
    if r.timing is not None:
        lines.append(_line("time", _timing_text(r.timing)))
    if r.rigid_poses is not None and r.num_frames is not None:
        lines.append(_line("poses", f"{r.rigid_poses} of {r.num_frames} rigid"))
    if r.gt is not None:
        lines.append(_line("gt", _gt_text(r.gt)))
    elif r.points is not None:
        lines.append(_line("gt", "none"))
    for f in r.findings:
        lines.append(f"  {f.severity.upper():<8} {f.check}: {f.message}")
    lines.append(_line("status", {"ok": "ok", "warnings": "warnings",
                                  "errors": "ERRORS"}[r.status]))
    return "\n".join(lines)


def _motion_text(m: Motion) -> str:
    if m.status == "unknown":
        return "unknown (fewer than two frames with increasing timestamps)"
    if m.status == "not moving":
        return (f"not moving (all {m.steps} steps under {MIN_SPEED_MPS} m/s; max "
                f"{m.speed_max_mps:.2f} m/s)")
    what = {"forward": "forward (+x)", "wrong direction": f"along {m.axis}",
            "no direction": "no consistent direction"}[m.status]
    return (f"{what}: heading {m.heading_deg:+.1f}°, climb {m.climb_deg:+.1f}°, speed "
            f"{m.speed_median_mps:.1f} m/s median ({m.speed_max_mps:.1f} max), moving in "
            f"{m.moving_steps} of {m.steps} steps")


def _timing_text(t: Timing) -> str:
    if t.dt_median_s is None:
        return f"{t.num_frames} frame(s), no frame interval"
    order = ("strictly increasing" if not t.non_increasing
             else f"{t.non_increasing} non-increasing step(s)")
    gaps = "no gaps" if not t.gaps else f"{t.gaps} gap(s), longest {format_seconds(t.dt_max_s)}"
    return (f"dt {format_seconds(t.dt_median_s)} median ({1.0 / t.dt_median_s:.1f} Hz), "
            f"{order}, {gaps}")


def _gt_text(g: GTStats) -> str:
    share = f"{100.0 * g.with_points / g.boxes:.0f} %" if g.boxes else "-"
    near = (f"{100.0 * g.near_with_points / g.near:.0f} % of {g.near} within "
            f"{GT_NEAR_RANGE_M:.0f} m" if g.near else f"none within {GT_NEAR_RANGE_M:.0f} m")
    labels = ", ".join(f"{k or '(no label)'} {v}" for k, v in g.labels.items()) or "no boxes"
    return (f"{g.boxes_mean:.1f} boxes per frame (max {g.boxes_max}), {share} hold points "
            f"({near}); {labels}")


def format_verdict(reports: list[LogReport]) -> str:
    """``"N logs checked: X ok, Y with warnings, Z with errors"``."""
    c = Counter(r.status for r in reports)
    noun = "log" if len(reports) == 1 else "logs"
    return (f"{len(reports)} {noun} checked: {c['ok']} ok, {c['warnings']} with warnings, "
            f"{c['errors']} with errors")


# -------------------------------------------------------------------------------------- JSON


def summary(source_name: str, reports: list[LogReport], frames: int) -> dict[str, Any]:
    """The machine-readable report: source, per-log reports, counts by status, thresholds."""
    c = Counter(r.status for r in reports)
    return {"source": source_name, "frames": frames,
            "summary": {"logs": len(reports), "ok": c["ok"], "warnings": c["warnings"],
                        "errors": c["errors"]},
            "thresholds": thresholds(), "logs": [r.to_dict() for r in reports]}


# ---------------------------------------------------------------------------------- command


def check(
    config: str | None = None,
    log: list[str] | None = None,
    frames: int = DEFAULT_FRAMES,
    out: str | None = None,
    progress: bool = True,
) -> list[LogReport]:
    """Check a data source's logs before training: ground at z = 0, ego moving along +x, ...

    For each log: points per frame, beam ids, the road plane's height and tilt (must be 0 and
    level), the direction of the ego's motion in its own frame (must be +x), speed, timestamps
    (strictly increasing, frame interval, gaps), pose rigidity, and ground truth (boxes per frame,
    share holding points, class names). Poses and timestamps are read for every frame, points
    for ``--frames`` evenly spaced ones. Prints one block per log and a verdict line; exits
    non-zero when a log has an error (thresholds: ``oyster.data.diagnostics``, docs/byod.md).

    The data source is the config's ``data.init_args.source`` (with no ``--config``, the built-in
    synthetic world).

    Args:
        config: experiment config (YAML).
        log: log id(s) to check (repeatable; default: every log of the source).
        frames: frames per log whose points are checked, evenly spaced (0: all).
        out: also write the report as JSON to this path.
        progress: show a progress bar over the frames read.

    Returns:
        one :class:`LogReport` per log.
    """
    from oyster.atomic import atomic_write_text
    from oyster.config import load_config, source_spec
    from oyster.data.sources.base import SourceSpec, build_source
    from oyster.outputs import check_output_file

    if out is not None:
        check_output_file(out, "--out", "oyster check")
    if config:
        # The whole config, as `oyster fit` reads it (an unknown or mistyped key is an error).
        from oyster.selftrain.config import check_config_file

        check_config_file(config)
    spec = source_spec(load_config(config)) if config else SourceSpec()
    source = build_source(spec)
    ids = list(log) if log else source.log_ids()
    for log_id in ids:
        source.check_log(log_id)
    each = "all frames" if frames <= 0 else f"up to {frames} frames each"
    print(f"oyster check: {spec.name} source, {len(ids)} log(s), {each}\n")
    reports = []
    for log_id in ids:
        report = check_log(source, log_id, frames=frames, progress=progress)
        print(format_report(report) + "\n", flush=True)
        reports.append(report)
    print(format_verdict(reports))
    if out is not None:
        text = json.dumps(summary(spec.name, reports, frames), indent=2, allow_nan=False)
        print(f"wrote {atomic_write_text(Path(out), text + chr(10))}")
    failed = [r.log_id for r in reports if r.status == "errors"]
    if failed:
        shown = ", ".join(repr(x) for x in failed[:5]) + (", …" if len(failed) > 5 else "")
        raise CheckFailed(f"{len(failed)} of {len(reports)} log(s) have serious problems: "
                          f"{shown} (see the ERROR lines above)")
    return reports
