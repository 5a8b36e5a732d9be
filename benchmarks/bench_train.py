"""Throughput of the detector's data pipeline and of one training step, for two presets.

    python benchmarks/bench_train.py                      # both presets, default workers
    python benchmarks/bench_train.py --presets synthetic --batches 8 --workers 4
    python benchmarks/bench_train.py --no-train           # the data pipeline only
    python benchmarks/bench_train.py --presets paper --precision bf16-mixed --channels-last

Presets:

* ``synthetic``: the data and model of ``configs/synthetic.yaml`` (its ``data`` and ``model``
  sections, when present), training on the grid it trains on.
* ``paper``: the paper's settings: the full-range 512 x 512 x 175 grid, batch 8, ray dropping on,
  the paper's network (``Detector()``), on synthetic Pandar64 sweeps (PandaSet's sensor).

For each preset it measures, in the same run:

1. **data pipeline, CPU path** (the default): samples/s of the training ``DataLoader`` (sweep
   stacking, ray dropping, voxelising, label cropping, collation) with the module's default workers
   and, as a reference, in the main process (``num_workers=0``). Frames come from the synthetic
   source's on-disk cache (``cache_dir``, warmed first), as a real data set is read from disk;
   ``--simulate`` times the ray-casting simulator in the loop instead. Steady state: the first
   batch (worker start-up) is not timed.
2. **data pipeline, device path** (``device_transforms=True``): the same loader whose workers only
   read (points, beams, poses, targets, ray-drop draws), then the transfer and
   ``OysterDataModule.on_after_batch_transfer`` (stacking, ray dropping, voxelising as torch ops)
   on CUDA when present, else on this CPU, in the main process; with the default workers and with
   none. Also the device transforms alone (a loaded batch, transfer + transforms, repeated).
3. **training step**: samples/s of ``DetectorModule`` transfer + network input +
   ``training_step`` + backward + AdamW step, on CUDA when present (else CPU), when
   ``oyster.models`` is available, with the dense input tensor (the reference) and with the
   occupied voxels (``sparse_input``, the CPU default), and their ratio;
   ``--precision bf16-mixed`` runs it under bf16 autocast and ``--channels-last`` in the
   channels-last layout (the model's ``channels_last`` option), and then also times the module's
   default input in both layouts, interleaved, and prints their ratio.
3. **memory**: peak Python-heap allocation of the main process during loading (tracemalloc), the
   peak RSS of the process and of its (worker) children, the sparse batch's size against the dense
   tensor it replaces, and the peak CUDA memory of the training step.

It prints the ratios *device path / CPU path* and *data pipeline rate / training step rate* for
both paths; the target of the latter is >= 2 (the pipeline is never the bottleneck). Run by hand;
never a test.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]


def _synthetic_config() -> tuple[dict[str, Any], dict[str, Any]]:
    """``(data init_args, model init_args)`` of configs/synthetic.yaml ({} where absent)."""
    import yaml

    path = ROOT / "configs" / "synthetic.yaml"
    if not path.is_file():
        return {}, {}
    cfg = yaml.safe_load(path.read_text()) or {}
    data = (cfg.get("data") or {}).get("init_args") or {}
    model = (cfg.get("model") or {}).get("init_args") or {}
    return data, model


def _preset(name: str, frames: int) -> dict[str, Any]:
    from oyster.data.raydrop import RayDrop
    from oyster.data.voxelize import VoxelGrid
    from oyster.structures import Region

    if name == "paper":
        return {
            "source": {"name": "synthetic", "options": {"num_logs": 1, "frames_per_log": frames}},
            "grid": VoxelGrid(),
            "train_region": None,
            "ray_drop": RayDrop(),
            "batch_size": 8,
            "frame_stride": 1,
            "network": None,
        }
    data, model = _synthetic_config()
    source = dict(data.get("source") or {"name": "synthetic"})
    options = dict(source.get("options") or {})
    options.update(num_logs=1, frames_per_log=frames)
    source["options"] = options
    grid = data.get("grid")
    grid = VoxelGrid(**grid) if isinstance(grid, dict) else VoxelGrid()
    region = data.get("train_region")
    ray = data.get("ray_drop")
    return {
        "source": source,
        "grid": grid,
        "train_region": Region.coerce(region) if region is not None else None,
        "ray_drop": RayDrop(**ray) if isinstance(ray, dict) else RayDrop(),
        "batch_size": int(data.get("batch_size", 8)),
        "frame_stride": 1,
        "network": model.get("network"),
    }


def _write_labels(src: Any, root: Path) -> None:
    """Ground truth as stand-in pseudo-labels (the pipeline's cost does not depend on them)."""
    from oyster.labelstore import LabelStore
    from oyster.structures import Boxes

    store = LabelStore(root)
    for log in src.log_ids():
        boxes = [Boxes.from_bev(f.gt.bev) if f.gt is not None else Boxes.empty()
                 for f in src.frames(log)]
        store.write(log, boxes)


def _datamodule(p: dict[str, Any], spec: Any, labels: Path, workers: int | None,
                device_transforms: bool = False) -> Any:
    from oyster.data.datamodule import OysterDataModule

    dm = OysterDataModule(
        spec, labels=str(labels), splits=None, val_split=None, test_split=None,
        train_region=p["train_region"], grid=p["grid"], ray_drop=p["ray_drop"],
        batch_size=p["batch_size"], num_workers=workers, frame_stride=p["frame_stride"],
        device_transforms=device_transforms,
    )
    dm.setup("fit")
    return dm


def heap_peak_mb(dm: Any, batches: int) -> float:
    """Peak Python-heap allocation (tracemalloc, numpy included) while loading ``batches`` batches
    in this process: what one worker needs beyond its source."""
    tracemalloc.start()
    for i, _ in enumerate(dm.train_dataloader()):
        if i + 1 >= batches:
            break
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_loader(dm: Any, batches: int, device: torch.device | None = None) -> dict[str, Any]:
    """Steady-state samples/s over ``batches`` batches after the first, and batch sizes.

    With ``device`` (the device path) each batch is also moved there and put through the data
    module's ``on_after_batch_transfer`` (stacking, ray dropping, voxelising on the device).
    """

    def finish(batch: Any) -> Any:
        if device is None:
            return batch
        return dm.on_after_batch_transfer(batch.to(device), 0)

    loader = dm.train_dataloader()
    it = iter(loader)
    first = finish(next(it))
    if device is not None:
        _sync(device)
    t0 = time.perf_counter()
    n, voxels, done = 0, 0, 0
    while done < batches:
        try:
            batch = finish(next(it))
        except StopIteration:  # short log: start another epoch
            it = iter(loader)
            continue
        n += batch.batch_size
        voxels += len(batch.voxels)
        done += 1
    if device is not None:
        _sync(device)
    dt = time.perf_counter() - t0
    del it, loader
    c, h, w = first.grid.shape
    return {
        "samples_per_s": n / dt,
        "voxels_per_sample": voxels / max(n, 1),
        "sparse_mb_per_sample": voxels / max(n, 1) * 4 * 8 / 2**20,
        "dense_mb_per_sample": c * h * w * 4 / 2**20,
        "first_batch": first,
    }


def time_device_transforms(dm: Any, device: torch.device, repeats: int) -> float:
    """Samples/s of transfer + ``on_after_batch_transfer`` alone, on one loaded raw batch."""
    raw = next(iter(dm.train_dataloader()))
    if device.type == "cuda":
        raw = raw.pin_memory()
    dm.on_after_batch_transfer(raw.to(device), 0)  # warm-up
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        dm.on_after_batch_transfer(raw.to(device), 0)
    _sync(device)
    return repeats * raw.batch_size / (time.perf_counter() - t0)


def timed_steps(step: Any, steps: int, device: torch.device) -> float:
    """Seconds for ``steps`` calls of ``step()`` (CUDA synchronised before and after)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - t0


def time_training(p: dict[str, Any], batch: Any, steps: int, device: torch.device,
                  batch_size: int, precision: str = "32",
                  channels_last: bool = False,
                  sparse_input: bool | None = None) -> dict[str, float] | None:
    """Samples/s of transfer + network input (dense or sparse) + training_step + backward +
    AdamW step."""
    try:
        from oyster.models.detector import DetectorModule
    except ImportError as exc:
        print(f"  training step: skipped ({exc})")
        return None
    import contextlib

    from oyster.data.batch import Sample, collate

    # Re-batch the first samples to the requested training batch size.
    samples = []
    v = batch.voxels.cpu()
    for b in range(min(batch_size, batch.batch_size)):
        samples.append(Sample(voxels=v[v[:, 0] == b][:, 1:], boxes=batch.boxes[b].cpu(),
                              ignore=batch.ignore[b].cpu(), gt=None, grid=batch.grid,
                              meta=batch.meta[b]))
    batch = collate(samples)
    kwargs: dict[str, Any] = {"grid": batch.grid, "channels_last": channels_last,
                              "sparse_input": sparse_input}
    if p["network"] is not None:
        kwargs["network"] = p["network"]
    module = DetectorModule(**kwargs).to(device)
    module.train()
    opt = module.configure_optimizers()
    if isinstance(opt, dict):
        opt = opt["optimizer"]
    elif isinstance(opt, (list, tuple)):
        opt = opt[0][0] if isinstance(opt[0], (list, tuple)) else opt[0]
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def autocast() -> Any:
        if precision == "bf16-mixed":
            return torch.autocast(device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def step() -> None:
        b = module.transfer_batch_to_device(batch, device, 0)
        with autocast():
            loss = module.training_step(b, 0)
        if isinstance(loss, dict):
            loss = loss["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log() without a Trainer
        step()  # warm-up (cuDNN autotune, allocator)
        dt = timed_steps(step, steps, device)
    out = {"samples_per_s": steps * batch.batch_size / dt, "batch_size": batch.batch_size,
           "params_m": sum(x.numel() for x in module.parameters()) / 1e6}
    if device.type == "cuda":
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


def run_preset(name: str, args: argparse.Namespace, tmp: Path) -> None:
    from oyster.data.datamodule import _default_workers
    from oyster.data.sources import SourceSpec, build_source

    p = _preset(name, args.frames)
    options = dict(p["source"].get("options") or {})
    if not args.simulate:
        options["cache_dir"] = str(tmp / f"cache_{name}")
    spec = SourceSpec(p["source"].get("name", "synthetic"), p["source"].get("root"), options)
    src = build_source(spec)
    t0 = time.perf_counter()
    _write_labels(src, tmp / f"labels_{name}")  # also fills the frame cache
    sim_s = (time.perf_counter() - t0) / sum(src.num_frames(lg) for lg in src.log_ids())
    grid = p["grid"] if p["train_region"] is None else p["grid"].with_region(p["train_region"])
    workers = _default_workers() if args.workers is None else args.workers
    print(f"\n== preset {name}: train grid {grid.shape} over {grid.region.as_tuple()}, batch "
          f"{p['batch_size']}, ray drop {'on' if p['ray_drop'].enabled else 'off'}, frames "
          f"{'simulated in the loop' if args.simulate else 'read from the on-disk cache'} "
          f"(simulating one took {sim_s * 1e3:.0f} ms)")

    labels = tmp / f"labels_{name}"
    device = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    ref_dm = _datamodule(p, spec, labels, 0)
    heap = heap_peak_mb(ref_dm, 2)
    runs = {  # (data module, device of the device path or None)
        "cpu-0": (ref_dm, None),
        "cpu-w": (_datamodule(p, spec, labels, workers), None),
        "dev-0": (_datamodule(p, spec, labels, 0, device_transforms=True), device),
        "dev-w": (_datamodule(p, spec, labels, workers, device_transforms=True), device),
    }
    rates: dict[str, list[float]] = {k: [] for k in runs}
    results: dict[str, dict[str, Any]] = {}
    for _ in range(args.repeats):  # interleaved, so drifts of a shared machine hit all alike
        for key, (dm, dev) in runs.items():
            results[key] = time_loader(dm, args.batches, dev)
            rates[key].append(results[key]["samples_per_s"])
    med = {k: statistics.median(v) for k, v in rates.items()}
    alone = statistics.median(time_device_transforms(runs["dev-w"][0], device, args.batches)
                              for _ in range(args.repeats))
    same = _same_batch(results["cpu-0"]["first_batch"], results["dev-0"]["first_batch"])
    main = results["cpu-w"]

    def spread(key: str) -> str:
        return f"(median of {len(rates[key])}: " + ", ".join(f"{r:.1f}" for r in rates[key]) + ")"

    print(f"  data pipeline, CPU path, main process (reference): {med['cpu-0']:8.2f} samples/s "
          f"({1e3 / med['cpu-0']:.0f} ms/sample) {spread('cpu-0')}")
    print(f"  data pipeline, CPU path, {workers} workers (default): {med['cpu-w']:8.2f} samples/s "
          f"({med['cpu-w'] / med['cpu-0']:.2f}x the reference) {spread('cpu-w')}")
    print(f"  data pipeline, device path on {device.type}, main process: {med['dev-0']:8.2f} "
          f"samples/s ({med['dev-0'] / med['cpu-0']:.2f}x the reference) {spread('dev-0')}")
    print(f"  data pipeline, device path on {device.type}, {workers} workers: {med['dev-w']:8.2f} "
          f"samples/s ({med['dev-w'] / med['cpu-w']:.2f}x the CPU path with {workers} workers) "
          f"{spread('dev-w')}")
    print(f"  device transforms alone on {device.type} (transfer + stack + ray drop + voxelise "
          f"of a loaded batch): {alone:8.2f} samples/s")
    print(f"  device path == CPU path on the first batch: {'yes' if same else 'NO'}")
    print(f"  batch size: {main['voxels_per_sample']:.0f} voxels/sample = "
          f"{main['sparse_mb_per_sample']:.1f} MB sparse vs {main['dense_mb_per_sample']:.0f} MB "
          f"dense ({main['dense_mb_per_sample'] / main['sparse_mb_per_sample']:.0f}x smaller)")
    print(f"  memory: pipeline heap peak {heap:.0f} MB per process (tracemalloc, 2 batches); "
          f"peak RSS self "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB, largest child "
          f"{resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f} MB")

    if args.no_train:
        return
    train_bs = p["batch_size"] if device.type == "cuda" else min(p["batch_size"], args.cpu_batch)
    # The network's input as the dense tensor (the reference) and as the occupied voxels (the CPU
    # default, DetectorModule sparse_input), interleaved so a shared machine's drift hits both.
    trains: dict[bool, list[dict[str, float]]] = {False: [], True: []}
    for _ in range(args.repeats if args.train_repeats is None else args.train_repeats):
        for sparse in (False, True):
            tr = time_training(p, main["first_batch"], args.steps, device, train_bs,
                               args.precision, args.channels_last, sparse_input=sparse)
            if tr is None:
                return
            trains[sparse].append(tr)
    rate = {k: statistics.median(t["samples_per_s"] for t in v) for k, v in trains.items()}
    for sparse in (False, True):
        tr = trains[sparse][-1]
        extra = f", CUDA peak {tr['cuda_peak_mb']:.0f} MB" if "cuda_peak_mb" in tr else ""
        print(f"  training step on {device.type}, {'sparse' if sparse else 'dense'} input "
              f"(batch {tr['batch_size']}, {tr['params_m']:.2f} M params, precision "
              f"{args.precision}, channels_last {args.channels_last}): {rate[sparse]:8.2f} "
              f"samples/s (median of {len(trains[sparse])}){extra}")
    print(f"  ratio sparse input / dense input (the reference): {rate[True] / rate[False]:.2f}")
    if args.channels_last:
        # the layout's own effect: the module's default input in the default layout (the
        # reference) and in channels-last, interleaved
        default_sparse = device.type == "cpu"
        layout: dict[bool, list[float]] = {False: [], True: []}
        for _ in range(args.repeats if args.train_repeats is None else args.train_repeats):
            for cl in (False, True):
                tr = time_training(p, main["first_batch"], args.steps, device, train_bs,
                                   args.precision, cl, sparse_input=default_sparse)
                layout[cl].append(tr["samples_per_s"])
        lr = {k: statistics.median(v) for k, v in layout.items()}
        print(f"  ratio channels_last / default layout ({'sparse' if default_sparse else 'dense'} "
              f"input): {lr[True] / lr[False]:.2f} ({lr[False]:.2f} vs {lr[True]:.2f} samples/s)")
    tr = {"samples_per_s": rate[torch.device(device).type == "cpu"]}  # the module's default
    for label, key in (("CPU path", "cpu-w"), ("device path", "dev-w")):
        ratio = med[key] / tr["samples_per_s"]
        verdict = "OK" if ratio >= 2 else "BELOW TARGET"
        print(f"  ratio data pipeline ({label}, {workers} workers) / training step: {ratio:.2f} "
              f"(target >= 2: {verdict})")


def _same_batch(a: Any, b: Any) -> bool:
    """The two paths' batches hold the same voxels, targets and meta."""
    return (a.meta == b.meta and torch.equal(a.voxels.cpu(), b.voxels.cpu())
            and all(torch.equal(x.cpu(), y.cpu()) for x, y in zip(a.boxes, b.boxes, strict=True)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["synthetic", "paper"],
                    choices=["synthetic", "paper"])
    ap.add_argument("--batches", type=int, default=6, help="timed batches per measurement")
    ap.add_argument("--frames", type=int, default=24, help="frames of the benchmark log")
    ap.add_argument("--workers", type=int, default=None, help="default: the module's default")
    ap.add_argument("--steps", type=int, default=2, help="timed training steps")
    ap.add_argument("--cpu-batch", type=int, default=2,
                    help="training batch on CPU (the paper's 8 takes minutes per step)")
    ap.add_argument("--simulate", action="store_true", help="ray-cast frames in the loop")
    ap.add_argument("--no-train", action="store_true", help="skip the training step")
    ap.add_argument("--cpu", action="store_true",
                    help="train and run the device path on CPU even with CUDA")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of each loader timing (median)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads of the main process (default: torch's); 1 keeps the device "
                         "path on a CPU from fighting the loader workers for the cores")
    ap.add_argument("--train-repeats", type=int, default=None,
                    help="repeats of each training-step timing (default: --repeats)")
    ap.add_argument("--precision", default="32", choices=["32", "bf16-mixed"],
                    help="training step precision (bf16-mixed: bf16 autocast)")
    ap.add_argument("--channels-last", action="store_true",
                    help="training step in channels-last layout (DetectorModule channels_last)")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CUDA "
          f"{torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'none'}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.presets:
            run_preset(name, args, Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
