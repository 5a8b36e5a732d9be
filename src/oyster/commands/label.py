"""``oyster label``: seed pseudo-labels for every frame of a split, written to a label store."""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import re
from collections.abc import Iterator, Mapping
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

import numpy as np

from oyster.errors import ConfigError

# Per-process state of the worker pool (built once per worker by _init_worker).
_WORKER: dict[str, Any] = {}


def parse_shard(shard: str | None) -> tuple[int, int]:
    """``"K/N"`` → ``(K, N)`` with ``0 <= K < N``; None → ``(0, 1)``."""
    if shard is None:
        return 0, 1
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(shard))
    if not m or not 0 <= int(m.group(1)) < int(m.group(2)):
        raise ConfigError(f"--shard must be K/N with 0 <= K < N (e.g. 0/4), got {shard!r}")
    return int(m.group(1)), int(m.group(2))


def die_with_parent(parent_pid: int, poll_s: float = 1.0) -> None:
    """Make this (worker) process end when its parent does, however the parent died.

    On Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` asks the kernel to kill us when the parent
    exits (SIGKILL included); everywhere, a daemon thread also polls the parent's pid and exits
    the process once the parent is gone (we are re-parented). Without this, a killed
    ``oyster label --workers N`` leaves workers writing logs into the store after the command
    died, then sitting idle forever.
    """
    import os
    import signal
    import sys
    import threading
    import time

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watchdog below still works
            pass
    if os.getppid() != parent_pid:  # the parent died before we got here
        os._exit(1)

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(poll_s)

    threading.Thread(target=watch, name="oyster-parent-watchdog", daemon=True).start()


def _init_worker(spec: Any, name: str, params: dict[str, Any], out: str, round_: int,
                 recorded: dict[str, Any], parent_pid: int | None = None) -> None:
    import signal

    from oyster.data.sources.base import build_source

    if parent_pid is not None:
        die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group: the parent alone handles it (it stops the pool).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from oyster.registry import LABELERS

    _WORKER.update(source=build_source(spec), labeler=LABELERS.build(name, **params),
                   out=out, name=name, round=round_, recorded=recorded)


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises ``KeyboardInterrupt`` (as Ctrl-C does), so that a
    terminated ``oyster label`` stops its workers instead of dying and leaving them behind."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued logs and end the workers now (a worker mid-log is killed: its file is
    written atomically, so nothing partial is left)."""
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(timeout=5)
        if p.is_alive():
            p.kill()


def _work(log_id: str) -> tuple[str, int]:
    from oyster.selftrain.steps import seed_labels

    w = _WORKER
    return log_id, seed_labels(w["labeler"], w["source"], [log_id], w["out"], w["name"],
                               w["round"], progress=False, params=w["recorded"])


def _plain(value: Any) -> Any:
    """A constructor default as JSON: a Region as its 4 bounds, a dataclass as a mapping."""
    import dataclasses

    if hasattr(value, "as_tuple"):
        return list(value.as_tuple())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, np.generic):
        return value.item()
    return repr(value)


def recorded_params(labeler: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """The labeler's full constructor arguments, as recorded in the store: its signature's
    defaults overridden by ``params``, as a JSON object (so that ``--params '{"eps": 0.4}'``, the
    default, and no ``--params`` compare equal)."""
    import inspect
    import json

    from oyster.registry import LABELERS

    factory = LABELERS.get(labeler)
    out: dict[str, Any] = {}
    try:
        for p in inspect.signature(factory).parameters.values():
            if p.default is not p.empty and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
                out[p.name] = p.default
    except (TypeError, ValueError):  # no signature to read: the given parameters only
        pass
    out.update(params)
    return json.loads(json.dumps(out, sort_keys=True, default=_plain))


def _state(store: Any, log_id: str, n_frames: int, labeler: str,
           params: dict[str, Any]) -> str:
    """What ``out`` holds for ``log_id``: ``"missing"`` (no readable file covering all its
    frames: label it; a corrupt or partial file is replaced atomically), ``"done"`` (labelled by
    this labeler with these parameters: skip), or a description of the other labeler /
    parameters that made it."""
    from oyster.errors import DataError

    if not store.has(log_id):
        return "missing"
    try:
        info = store.info(log_id)
    except DataError:
        return "missing"  # corrupt or foreign file: label again (the write replaces it atomically)
    if info.num_frames != n_frames:
        return "missing"
    if info.source != labeler:
        return f"labeler {info.source!r}"
    # Files written before the store recorded params cannot tell: trust the labeler's name.
    if info.params is not None and info.params != params:
        diff = sorted(k for k in {*info.params, *params} if info.params.get(k) != params.get(k))
        shown = ", ".join(f"{k}={info.params.get(k)!r} (now {params.get(k)!r})" for k in diff[:4])
        return f"{labeler!r} with other parameters: {shown}{' …' if len(diff) > 4 else ''}"
    return "done"


def label(
    config: str,
    out: str,
    labeler: str = "dbscan",
    split: str | None = "train",
    params: dict[str, Any] | None = None,
    workers: int = 1,
    shard: str | None = None,
    overwrite: bool = False,
    round: int = 0,
) -> dict[str, int]:
    """Seed labels for every frame of a split, one Parquet file per log under ``out``.

    Labels each log of the experiment ``config``'s split with a registered labeler (``dbscan``:
    ground removal + DBSCAN + L-shape boxes; ``pp_score``: the MODEST persistence baseline) and
    writes ``out/{log_id}.parquet`` atomically. Logs already written (readable, with every frame,
    by the same labeler with the same parameters: the store records both) are skipped, so an
    interrupted run resumes where it stopped; a store made with another labeler or parameters is
    refused (naming both), and ``--overwrite true`` relabels. Frames without clusters get empty
    label sets.

    Args:
        config: experiment config (YAML) whose data source and splits are used.
        out: label store folder to write (e.g. runs/NAME/round_0).
        labeler: registered labeler name (dbscan, pp_score).
        split: split of the config to label ("train"); a config without splits has one split,
            "all", used whatever the name; null labels every log of the source.
        params: labeler constructor arguments, e.g. '{"eps": 0.3, "ground_percentile": 30}'.
            They override, key by key, the preset of the config's source (av2:
            ``ground_percentile`` 30) and the config's ``selftrain.labeler_params`` (when
            ``labeler`` is the config's ``selftrain.labeler``), the same settings ``oyster
            selftrain`` labels with (:func:`oyster.selftrain.settings.labeler_params_for`).
        workers: processes labelling logs in parallel.
        shard: "K/N" labels only the logs with position % N == K in the split (0 <= K < N), so
            that N machines can share the work.
        overwrite: relabel logs that already have a label file.
        round: self-training round recorded in the files (0 for seed labels).

    Returns:
        ``{"logs": logs in this shard, "labelled": written now, "skipped": already done,
        "boxes": boxes written now}``.
    """
    from tqdm import tqdm

    from oyster.config import source_spec, splits
    from oyster.data.sources.base import build_source
    from oyster.labelstore import LabelStore
    from oyster.outputs import check_output_dir
    from oyster.registry import LABELERS
    from oyster.selftrain.config import check_config_file
    from oyster.selftrain.settings import labeler_params_for
    from oyster.selftrain.steps import seed_labels

    k, n_shards = parse_shard(shard)
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    check_output_dir(out, "--out", "oyster label")  # before any log is clustered
    spec = source_spec(config)
    # The whole config, as `oyster fit` reads it: an unknown or mistyped key is an error here
    # too, not ignored because labelling reads only the source and the splits.
    check_config_file(config)
    # The source's preset, then the config's selftrain.labeler_params, then --params: the same
    # rule as `oyster selftrain`, so both label a config's data alike.
    params = labeler_params_for(config, labeler, params)
    source = build_source(spec)
    if split is None:
        log_ids = source.log_ids()
    else:
        available = splits(config, source)
        if split not in available and list(available) == ["all"]:
            split = "all"  # the config defines no splits: its one split is every log
        if split not in available:
            raise ConfigError(f"config {config!r} has no split {split!r}; splits: "
                              f"{sorted(available)}")
        log_ids = list(available[split])
    labeler_obj = LABELERS.build(labeler, **params)  # fail early on a bad name or parameter
    recorded = recorded_params(labeler, params)
    mine = [log for i, log in enumerate(log_ids) if i % n_shards == k]
    store = LabelStore(out)
    states = {log: _state(store, log, source.num_frames(log), labeler, recorded) for log in mine}
    other = {log: s for log, s in states.items() if s not in ("missing", "done")}
    if other and not overwrite:
        log, what = next(iter(other.items()))
        raise ConfigError(
            f"oyster label --out {out!r}: {len(other)} log(s) already labelled by {what}, e.g. "
            f"{str(store.path(log))!r}; this run labels with {labeler!r} "
            f"{json.dumps(params, sort_keys=True, default=str)}: pass --overwrite true to "
            "relabel them, or give another --out")
    todo = [log for log in mine if overwrite or states[log] != "done"]
    summary = {"logs": len(mine), "labelled": 0, "skipped": len(mine) - len(todo), "boxes": 0}
    # closed on an error too, so that the error message starts on a line of its own
    with tqdm(total=len(todo), desc=f"label ({labeler})", unit="log") as bar:
        if workers == 1 or len(todo) <= 1:
            for log_id in todo:
                summary["boxes"] += seed_labels(labeler_obj, source, [log_id], out, labeler, round,
                                                progress=True, params=recorded)
                summary["labelled"] += 1
                bar.update()
        else:
            ctx = multiprocessing.get_context("spawn")  # safe with torch/BLAS threads in the parent
            pool = ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx,
                                       initializer=_init_worker,
                                       initargs=(spec, labeler, params, out, round, recorded,
                                                 os.getpid()))
            try:
                with _sigterm_as_interrupt():
                    for fut in as_completed([pool.submit(_work, log_id) for log_id in todo]):
                        _, n_boxes = fut.result()
                        summary["boxes"] += n_boxes
                        summary["labelled"] += 1
                        bar.update()
            except BaseException:
                # Ctrl-C, SIGTERM or a failed log: stop now, not after every queued log. Each
                # file is written atomically, so a log cut short leaves no partial file.
                _stop_pool(pool)
                raise
            pool.shutdown(wait=True)
    print(f"oyster label: {summary['labelled']} log(s) labelled, {summary['skipped']} skipped "
          f"(already in {out}), {summary['boxes']} boxes")
    return summary
