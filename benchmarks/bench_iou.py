"""Rotated BEV IoU speed and accuracy: ``oyster.geometry`` against shapely, idle and under load.

Run by hand: ``python benchmarks/bench_iou.py [--pairs 20000] [--scene 300] [--repeat 5]
[--load-seconds 120] [--no-load] [--device cuda]``.

Every number is a ratio to a reference timed in the same run, interleaved with it (the development
machine is shared: absolute times move by 2x from one minute to the next), repeated ``--repeat``
times; the median of the per-repeat ratios is printed, with the median time of ours.

Cases, for float64 and float32 input (numpy arrays, the library's default backend on the CPU):

* ``paired, all overlapping``: ``bev_iou_paired`` on ``--pairs`` pairs that all overlap (car-sized
  boxes, the second a copy moved by ~0.5 m and turned by ~0.3 rad), against shapely's vectorised
  ``intersection`` + ``area`` on prebuilt polygons. No pre-filter can help here.
* ``matrix N x N scene``: ``bev_iou`` on a scene of ``--scene`` car-like boxes over 80 m x 80 m
  and as many jittered "detections" (pre-filter + kernel), against shapely on all N^2 pairs.
* ``ref: torch, default threads``: the same kernel through torch on CPU tensors with torch's own
  thread count and 65536-pair chunks, i.e. without the thread sizing of ``oyster.geometry`` (what
  the library did before): the row that collapses under load.
* ``NMS of 10 boxes``: one ``rotated_nms`` call (a tracker step's), against the same NMS through
  torch (the reference is the slower one here, so the ratio is torch / ours).

All of it twice: idle, and with a competing load of one busy process per core (numpy matmul loops,
one BLAS thread each, ended after ``--load-seconds`` at the latest), started by
:func:`competing_load`. Accuracy: the largest ``|ours - shapely|`` of each dtype.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import numpy as np
import shapely
import torch

from oyster.geometry import bev_iou, bev_iou_paired, box_corners, rotated_nms
from oyster.geometry._kind import NUMPY, TORCH
from oyster.geometry.iou import _intersection_kernel
from oyster.geometry.nms import _nms

_BUSY = """
import sys, time
import numpy as np
end = time.monotonic() + float(sys.argv[1])
a = np.random.default_rng(0).random((256, 256))
while time.monotonic() < end:
    a = a @ a
    a /= np.abs(a).max()
"""


@contextlib.contextmanager
def competing_load(seconds: float, processes: int | None = None) -> Iterator[int]:
    """Keep every core busy: ``processes`` (default one per core) numpy matmul loops.

    Each loop uses one BLAS thread and ends by itself after ``seconds`` (a bound in case this
    process dies); all are terminated when the block exits. Yields the number of processes.
    """
    n = processes or os.cpu_count() or 1
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, "-c", _BUSY, str(seconds)], env=env)
             for _ in range(n)]
    try:
        time.sleep(0.5)  # let them start spinning
        yield n
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait()


def scene(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    gt = np.column_stack(
        (
            rng.uniform(0.0, 80.0, n),
            rng.uniform(-40.0, 40.0, n),
            rng.normal(4.5, 0.5, n).clip(3.0, 6.5),
            rng.normal(1.9, 0.2, n).clip(1.4, 2.6),
            rng.uniform(-np.pi, np.pi, n),
        )
    )
    det = gt + np.column_stack(
        (rng.normal(0.0, 0.5, (n, 2)), rng.normal(0.0, 0.2, (n, 2)), rng.normal(0.0, 0.1, n))
    )
    return gt, det


def overlapping_pairs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs of car-sized boxes that overlap (every one of them, in practice)."""
    a, _ = scene(rng, n)
    b = a + np.column_stack(
        (rng.normal(0.0, 0.5, (n, 2)), np.zeros((n, 2)), rng.normal(0.0, 0.3, n))
    )
    return a, b


def shapely_matrix(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    inter = shapely.area(shapely.intersection(pa[:, None], pb[None, :]))
    union = shapely.area(pa)[:, None] + shapely.area(pb)[None, :] - inter
    return inter / union


def shapely_paired(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    inter = shapely.area(shapely.intersection(pa, pb))
    return inter / (shapely.area(pa) + shapely.area(pb) - inter)


def polygons(bev: np.ndarray) -> np.ndarray:
    return shapely.polygons(box_corners(np.asarray(bev, dtype=np.float64)))


def _seconds(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def ratio(ours: Callable[[], object], ref: Callable[[], object], repeat: int
          ) -> tuple[float, float]:
    """Median over ``repeat`` interleaved runs of ``t_ref / t_ours``, and the median ``t_ours``."""
    ours(), ref()  # warm up
    ratios, times = [], []
    for _ in range(repeat):
        t_ref = _seconds(ref)
        t_ours = _seconds(ours)
        ratios.append(t_ref / t_ours)
        times.append(t_ours)
    return float(np.median(ratios)), float(np.median(times))


def torch_default_threads(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The IoU kernel through torch on the CPU without thread sizing, in 65536-pair chunks."""
    with torch.no_grad():
        return torch.cat([_intersection_kernel(TORCH, a[i:i + 65536], b[i:i + 65536], True)
                          for i in range(0, len(a), 65536)])


def run_cases(args: argparse.Namespace, condition: str) -> None:
    rng = np.random.default_rng(0)
    a, b = overlapping_pairs(rng, args.pairs)
    qa, qb = polygons(a), polygons(b)
    gt, det = scene(rng, args.scene)
    pa, pb = polygons(gt), polygons(det)
    for dtype in (np.float64, np.float32):
        name = np.dtype(dtype).name
        a_, b_, g_, d_ = (x.astype(dtype) for x in (a, b, gt, det))
        ta, tb = torch.from_numpy(a_), torch.from_numpy(b_)
        rows = [
            (f"paired, all overlapping ({args.pairs})", lambda a_=a_, b_=b_: bev_iou_paired(a_, b_),
             lambda: shapely_paired(qa, qb)),
            (f"matrix {args.scene} x {args.scene} scene", lambda g_=g_, d_=d_: bev_iou(g_, d_),
             lambda: shapely_matrix(pa, pb)),
            ("  ref: torch, default threads", lambda ta=ta, tb=tb: torch_default_threads(ta, tb),
             lambda: shapely_paired(qa, qb)),
        ]
        for label, ours, ref in rows:
            r, t = ratio(ours, ref, args.repeat)
            print(f"{condition:<7} {name:<8} {label:<36} {1e3 * t:9.2f} ms {r:9.1f}x shapely")
    # a tracker step's NMS: ten boxes, a few overlapping
    bev = np.concatenate([gt[:6], gt[:4] + [0.3, 0.2, 0.0, 0.0, 0.05]])
    scores = rng.uniform(size=10)
    tb_, ts_ = torch.from_numpy(bev), torch.from_numpy(scores)
    r, t = ratio(lambda: rotated_nms(bev, scores, 0.1),
                 lambda: _nms(TORCH, tb_, ts_, 0.1, None, None), 20 * args.repeat)
    print(f"{condition:<7} {'float64':<8} {'NMS of 10 boxes (ref: torch)':<36} {1e6 * t:9.1f} us"
          f" {r:9.1f}x torch")
    assert _nms(NUMPY, bev, scores, 0.1, None, None).tolist() == rotated_nms(
        bev, scores, 0.1).tolist()


def accuracy(args: argparse.Namespace) -> None:
    rng = np.random.default_rng(1)
    a, b = overlapping_pairs(rng, args.pairs)
    gt, det = scene(rng, args.scene)
    ref_p = shapely_paired(polygons(a), polygons(b))
    ref_m = shapely_matrix(polygons(gt), polygons(det))
    for dtype in (np.float64, np.float32):
        err_p = np.abs(bev_iou_paired(a.astype(dtype), b.astype(dtype)) - ref_p).max()
        err_m = np.abs(bev_iou(gt.astype(dtype), det.astype(dtype)) - ref_m).max()
        print(f"accuracy {np.dtype(dtype).name}: max |ours - shapely| = {err_p:.1e} "
              f"(overlapping pairs), {err_m:.1e} (scene)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=20_000, help="all-overlapping pairs")
    parser.add_argument("--scene", type=int, default=300, help="boxes per side of the scene")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--load-seconds", type=float, default=180.0,
                        help="upper bound on the competing load's life")
    parser.add_argument("--no-load", action="store_true", help="idle measurements only")
    parser.add_argument("--device", default="cpu", help="also time float32 on this device")
    args = parser.parse_args()
    print(f"torch {torch.__version__} ({torch.get_num_threads()} intra-op threads, not changed),"
          f" shapely {shapely.__version__}, {os.cpu_count()} cores; median of {args.repeat}")
    print(f"{'load':<7} {'dtype':<8} {'case':<36} {'ours':>12} {'ratio':>10}")
    run_cases(args, "idle")
    if not args.no_load:
        with competing_load(args.load_seconds) as n:
            run_cases(args, f"load{n}")
    if args.device != "cpu":
        a, b = overlapping_pairs(np.random.default_rng(2), args.pairs)
        ta = torch.tensor(a, dtype=torch.float32, device=args.device)
        tb = torch.tensor(b, dtype=torch.float32, device=args.device)
        qa, qb = polygons(a), polygons(b)

        def on_device() -> None:
            bev_iou_paired(ta, tb)
            torch.cuda.synchronize()

        r, t = ratio(on_device, lambda: shapely_paired(qa, qb), args.repeat)
        print(f"{'idle':<7} {'float32':<8} {args.device + ' paired, all overlapping':<36} "
              f"{1e3 * t:9.2f} ms {r:9.1f}x shapely")
    accuracy(args)


if __name__ == "__main__":
    main()
