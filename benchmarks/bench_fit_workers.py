"""Wall time of a short CPU fit with the loader workers niced or not (``data.worker_niceness``).

    python benchmarks/bench_fit_workers.py                 # 2 workers, 2 epochs, 3 repeats
    python benchmarks/bench_fit_workers.py --workers 2 --epochs 3 --frames 120 --repeat 5

A fit of the synthetic preset (``configs/synthetic.yaml``'s data and model sections, one synthetic
log of ``--frames`` frames read from an on-disk frame cache, ground truth as stand-in labels, ray
dropping as configured; ``--near``: on the near range, as the bootstrapping round) with Lightning
on the CPU, no validation, no checkpoints. For each
niceness in ``--niceness`` (default 0, the reference, and 10, the data module's default), the
fits alternate, ``--repeat`` times; printed: the median seconds per fit and the ratio
``reference / this`` per repeat (median). The training process uses every core for its intra-op
threads, so the question is what the workers cost it. Run by hand; never a test.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_train  # noqa: E402  (the presets and the data module of the training benchmark)


def timed_fit(p: dict, spec, labels: Path, workers: int, niceness: int, epochs: int) -> float:
    """Seconds of ``Trainer.fit`` (data module set-up and worker start-up included)."""
    import lightning as L

    from oyster.models.detector import DetectorModule

    dm = bench_train._datamodule(p, spec, labels, workers)
    dm.worker_niceness = niceness
    kwargs = {"grid": dm.grid}
    if p["network"] is not None:
        kwargs["network"] = p["network"]
    model = DetectorModule(**kwargs)
    trainer = L.Trainer(accelerator="cpu", devices=1, max_epochs=epochs, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0,
                        num_sanity_val_steps=0)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(model, datamodule=dm)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--niceness", type=int, nargs="+", default=[0, 10])
    ap.add_argument("--near", action="store_true",
                    help="train on the near range only (the bootstrapping round's region)")
    args = ap.parse_args(argv)

    from oyster.data.sources import SourceSpec, build_source

    tmp = Path(tempfile.mkdtemp(prefix="oyster_fit_workers_"))
    p = bench_train._preset("synthetic", args.frames)
    if args.near:
        from oyster.structures import NEAR_RANGE

        p["train_region"] = NEAR_RANGE
    options = dict(p["source"].get("options") or {})
    options["cache_dir"] = str(tmp / "cache")
    spec = SourceSpec(p["source"].get("name", "synthetic"), p["source"].get("root"), options)
    bench_train._write_labels(build_source(spec), tmp / "labels")  # also fills the frame cache
    import torch

    print(f"fit: {args.frames} frames, {'near range' if args.near else 'full range'}, batch "
          f"{p['batch_size']}, {args.epochs} epochs, "
          f"{args.workers} workers, torch threads {torch.get_num_threads()}")
    times: dict[int, list[float]] = {n: [] for n in args.niceness}
    timed_fit(p, spec, tmp / "labels", args.workers, args.niceness[0], 1)  # warm-up
    for _ in range(args.repeat):
        for n in args.niceness:
            times[n].append(timed_fit(p, spec, tmp / "labels", args.workers, n, args.epochs))
    ref = times[args.niceness[0]]
    for n, t in times.items():
        ratio = statistics.median(r / x for r, x in zip(ref, t, strict=True))
        print(f"  worker niceness {n:2d}: median {statistics.median(t):6.1f} s per fit "
              f"({', '.join(f'{x:.1f}' for x in t)}), reference / this {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
