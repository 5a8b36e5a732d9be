"""Array-kind plumbing shared by the geometry functions: input conversion, backends, CPU threads.

The maths of :mod:`oyster.geometry` is written once, against a small array namespace ``xp`` (the
operations numpy and torch share, see :data:`NUMPY` and :data:`TORCH`). A public function converts
its inputs with :func:`as_arrays`, which picks the backend:

* **numpy** for CPU data that needs no gradient (numpy arrays, CPU tensors without
  ``requires_grad``, or any CPU tensor under ``torch.no_grad``). Numpy runs single-threaded and a
  numpy operation costs ~1 µs against torch's ~2-5 µs, which is what a call on a handful of boxes
  (a tracker step's NMS) is made of. Tensors are viewed as numpy arrays and back, without copies.
* **torch** for CUDA tensors and for CPU tensors that need a gradient (autograd). On the CPU its
  operations run inside :func:`cpu_threads`, which sizes torch's intra-op threads to the work.

:meth:`Kind.out` converts the result back, so numpy in gives numpy out and torch in gives torch out
on the same device and dtype.
"""

from __future__ import annotations

import contextlib
import functools
import types
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from oyster.errors import DataError
from oyster.geometry.pairs import upper_pairs

Array = np.ndarray | torch.Tensor

# Elements per tensor operation that justify one more CPU thread. Below it an operation runs on one
# thread: a parallel region of a few microseconds gains nothing on an idle machine, and when other
# processes keep the cores busy every region waits for a descheduled worker (measured: a 300 x 300
# IoU call went from 36 ms to 2 s). 4 M float32 elements are ~5-10 ms of work per operation.
WORK_PER_THREAD = 1 << 22

_CPU = torch.device("cpu")


@dataclass(frozen=True)
class Kind:
    """How to hand results back: ``numpy`` (True if every input was numpy) and the torch device."""

    numpy: bool
    device: torch.device

    def out(self, x: Array) -> Array:
        """Return ``x`` (an array or a tensor) as the caller's kind.

        Numpy arrays are returned as they are or become CPU tensors sharing memory; tensors become
        detached CPU numpy arrays for a numpy caller.
        """
        if isinstance(x, np.ndarray):
            return x if self.numpy else torch.from_numpy(x).to(self.device)
        if self.numpy:
            return x.detach().cpu().numpy()
        return x


def _float_dtype(t: torch.Tensor) -> torch.dtype:
    # float16/bfloat16 lack CPU kernels and precision for geometry; integers become float64
    if t.dtype in (torch.float32, torch.float64):
        return t.dtype
    if t.dtype in (torch.float16, torch.bfloat16):
        return torch.float32
    return torch.float64


def _numeric_array(value: Any, name: str) -> np.ndarray:
    """``value`` (an array or nested lists) as a numeric numpy array; ``DataError`` naming
    ``name`` otherwise."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise DataError(f"geometry: {name} must be an array or tensor, got {type(value)}") from exc
    if arr.dtype == object or arr.dtype.kind not in "biuf":
        raise DataError(f"geometry: {name} must be numeric, got dtype {arr.dtype}")
    return arr


def as_tensors(*values: Any, names: tuple[str, ...], float_: bool = True) -> tuple[Kind, list]:
    """Convert numpy arrays / tensors / nested lists to tensors on one device and one float dtype.

    The device is that of the first torch input (CPU if none). The float dtype is the promotion of
    the inputs' float dtypes (float32 with float64 gives float64). ``float_=False`` keeps dtypes.
    """
    tensors: list[torch.Tensor] = []
    device: torch.device | None = None
    numpy_kind = True
    for value, name in zip(values, names, strict=True):
        if isinstance(value, torch.Tensor):
            numpy_kind = False
            device = value.device if device is None else device
            tensors.append(value)
            continue
        arr = _numeric_array(value, name)
        tensors.append(torch.from_numpy(np.ascontiguousarray(arr)))
    device = device or _CPU
    tensors = [t.to(device) for t in tensors]
    if float_:
        dtype = _float_dtype(tensors[0])
        for t in tensors[1:]:
            dtype = torch.promote_types(dtype, _float_dtype(t))
        tensors = [t.to(dtype) for t in tensors]
    return Kind(numpy=numpy_kind, device=device), tensors


def needs_torch(*tensors: torch.Tensor) -> bool:
    """Whether tensors must be computed in torch: on a GPU, or needing a gradient."""
    if any(t.device.type != "cpu" for t in tensors):
        return True
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def to_numpy(*tensors: torch.Tensor) -> list[np.ndarray]:
    """CPU tensors as numpy arrays sharing their memory (detached: numpy holds no gradient)."""
    return [t.detach().numpy() for t in tensors]


_NUMPY_KIND = Kind(numpy=True, device=_CPU)


def _np_float_dtype(a: np.ndarray) -> np.dtype:
    # the numpy twin of _float_dtype
    if a.dtype in (np.float32, np.float64):
        return a.dtype
    if a.dtype == np.float16:
        return np.dtype(np.float32)
    return np.dtype(np.float64)


def _as_numpy(values: tuple, names: tuple[str, ...]) -> list[np.ndarray] | None:
    """The inputs as numpy arrays of one promoted float dtype, or None if one is a tensor."""
    arrays = []
    for value, name in zip(values, names, strict=True):
        if isinstance(value, torch.Tensor):
            return None
        arrays.append(_numeric_array(value, name))
    dtypes = [_np_float_dtype(a) for a in arrays]
    dtype = dtypes[0] if all(d == dtypes[0] for d in dtypes) else np.result_type(*dtypes)
    return [a.astype(dtype, copy=False) for a in arrays]


def as_arrays(
    *values: Any, names: tuple[str, ...], grad: bool = True
) -> tuple[Kind, types.SimpleNamespace, list]:
    """Like :func:`as_tensors` (one device, one promoted float dtype), plus the backend.

    Returns ``(kind, xp, arrays)``: ``xp`` is :data:`NUMPY` (and ``arrays`` numpy arrays, sharing
    memory with the inputs where possible) for CPU data without gradient, else :data:`TORCH`
    (``arrays`` tensors). ``grad=False`` (a result without gradient, such as NMS indices) takes
    numpy for every CPU input. All-numpy inputs never touch torch.
    """
    arrays = _as_numpy(values, names)
    if arrays is not None:
        return _NUMPY_KIND, NUMPY, arrays
    kind, tensors = as_tensors(*values, names=names)
    if tensors[0].device.type != "cpu" or (grad and needs_torch(*tensors)):
        return kind, TORCH, tensors
    return kind, NUMPY, to_numpy(*tensors)


@contextlib.contextmanager
def cpu_threads(device: torch.device | str, work: int) -> Iterator[None]:
    """Run torch CPU operations of ``work`` elements each on threads sized to that work.

    ``min(torch.get_num_threads(), work // WORK_PER_THREAD)``, at least one; the previous setting
    is restored on exit (also on error), so nothing changes outside the block. A no-op on a GPU
    device or when no fewer threads are wanted. ``torch.set_num_threads`` costs ~0.2 µs; called from
    a thread other than the main one it only affects that thread (OpenMP's per-thread setting).
    """
    if torch.device(device).type != "cpu":
        yield
        return
    have = torch.get_num_threads()
    want = max(1, min(have, int(work) // WORK_PER_THREAD))
    if want >= have:
        yield
        return
    torch.set_num_threads(want)
    try:
        yield
    finally:
        torch.set_num_threads(have)


def check_boxes(t: Array, name: str) -> Array:
    """Check that ``t`` is ``(N, 5)`` BEV boxes; a ``(0,)`` empty input is read as ``(0, 5)``."""
    if t.ndim == 1 and t.shape[0] == 0:
        return t.reshape(0, 5)
    if t.ndim != 2 or t.shape[1] != 5:
        raise DataError(
            f"geometry: {name} must be BEV boxes of shape (N, 5) [x, y, l, w, yaw], "
            f"got shape {tuple(t.shape)}"
        )
    return t


def check_points(t: Array, name: str) -> Array:
    """Check that ``t`` is ``(P, >=2)`` points (x, y first); ``(0,)`` is read as ``(0, 2)``."""
    if t.ndim == 1 and t.shape[0] == 0:
        return t.reshape(0, 2)
    if t.ndim != 2 or t.shape[1] < 2:
        raise DataError(
            f"geometry: {name} must be points of shape (P, >=2) with x, y first, "
            f"got shape {tuple(t.shape)}"
        )
    return t


# --------------------------------------------------------------------------------- the backends
#
# Only what numpy and torch spell the same way is used directly (arithmetic, comparisons, ``&``,
# ``|``, ``~``, indexing, ``.sum(axis)``, ``.reshape``, ``xp.stack(seq, axis)``, ``xp.where``,
# ``xp.minimum``/``xp.maximum`` on two arrays, ``xp.cos``/``xp.sin``/``xp.abs``); the rest is
# wrapped below. Python scalars in ``where`` and in arithmetic keep the array's dtype in both.
# ``cheap_branch(x)``: whether a Python ``if`` on a value computed from ``x`` is free (no device
# synchronisation), so that work needed only in rare cases can be skipped.


def _np_cos(x: np.ndarray) -> np.ndarray:
    # numpy's float32 cos/sin are off by up to 2 ulp (torch's by 0.5): take them from float64
    if x.dtype == np.float32:
        return np.cos(x.astype(np.float64)).astype(np.float32)
    return np.cos(x)


def _np_sin(x: np.ndarray) -> np.ndarray:
    if x.dtype == np.float32:
        return np.sin(x.astype(np.float64)).astype(np.float32)
    return np.sin(x)


def _np_stack(arrays: Any, axis: int = 0) -> np.ndarray:
    # np.stack costs ~6 µs for 8 small arrays (it is Python code); filling a new array row by row
    # ~2 µs. For arrays of one shape and dtype, as the kernels stack.
    if axis != 0:
        return np.stack(arrays, axis)
    first = arrays[0]
    out = np.empty((len(arrays),) + first.shape, first.dtype)
    for k, x in enumerate(arrays):
        out[k] = x
    return out


@functools.lru_cache(maxsize=8)
def _np_eps(dtype: np.dtype) -> float:
    return float(np.finfo(dtype).eps)


@functools.lru_cache(maxsize=8)
def _torch_eps(dtype: torch.dtype) -> float:
    return float(torch.finfo(dtype).eps)


def _np_argsort_desc(x: np.ndarray) -> np.ndarray:
    return np.argsort(-x, kind="stable")


def _torch_argsort_desc(x: torch.Tensor) -> torch.Tensor:
    return torch.sort(-x, stable=True).indices


def _np_triu_pairs(k: int, like: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return upper_pairs(int(k))


def _torch_triu_pairs(k: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    i, j = torch.triu_indices(k, k, 1, device=like.device)
    return i, j


def _np_nonzero(mask: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(i.astype(np.int64, copy=False) for i in np.nonzero(mask))


NUMPY = types.SimpleNamespace(
    name="numpy",
    cos=_np_cos,
    sin=_np_sin,
    abs=np.abs,
    sqrt=np.sqrt,
    minimum=np.minimum,
    maximum=np.maximum,
    where=np.where,
    stack=_np_stack,
    cat=np.concatenate,
    roll=np.roll,  # (x, shift, axis)
    clip_min=np.maximum,  # (x, python float)
    clip_max=np.minimum,
    rows=lambda a: np.ascontiguousarray(a.T),  # (N, C) -> (C, N) contiguous
    finfo=lambda x: np.finfo(x.dtype),
    eps=lambda x: _np_eps(x.dtype),
    itemsize=lambda x: x.itemsize,
    zeros=lambda shape, like: np.zeros(shape, like.dtype),
    zeros_bool=lambda shape, like: np.zeros(shape, bool),
    constant=lambda values, like: np.asarray(values, like.dtype),
    nonzero=_np_nonzero,
    argsort_desc=_np_argsort_desc,
    triu_pairs=_np_triu_pairs,
    triu_=lambda mask, k: np.triu(mask, k),
    no_grad=contextlib.nullcontext,
    cheap_branch=lambda x: True,
    is_numpy=True,
)

TORCH = types.SimpleNamespace(
    name="torch",
    cos=torch.cos,
    sin=torch.sin,
    abs=torch.abs,
    sqrt=torch.sqrt,
    minimum=torch.minimum,
    maximum=torch.maximum,
    where=torch.where,
    stack=torch.stack,
    cat=torch.cat,
    roll=torch.roll,
    clip_min=lambda x, v: torch.clamp(x, min=v),
    clip_max=lambda x, v: torch.clamp(x, max=v),
    rows=lambda a: a.t().contiguous(),
    finfo=lambda x: torch.finfo(x.dtype),
    eps=lambda x: _torch_eps(x.dtype),
    itemsize=lambda x: x.element_size(),
    zeros=lambda shape, like: torch.zeros(shape, dtype=like.dtype, device=like.device),
    zeros_bool=lambda shape, like: torch.zeros(shape, dtype=torch.bool, device=like.device),
    constant=lambda values, like: torch.tensor(values, dtype=like.dtype, device=like.device),
    nonzero=lambda mask: mask.nonzero(as_tuple=True),
    argsort_desc=_torch_argsort_desc,
    triu_pairs=_torch_triu_pairs,
    triu_=lambda mask, k: mask.triu_(diagonal=k),
    no_grad=torch.no_grad,
    cheap_branch=lambda x: x.device.type == "cpu",
    is_numpy=False,
)


def threads_for(xp: types.SimpleNamespace, like: Array, work: int) -> Any:
    """Context for ``work`` elements per operation: :func:`cpu_threads` for torch, else nothing."""
    if xp.is_numpy:
        return contextlib.nullcontext()
    return cpu_threads(like.device, work)


def on_tensors(fn: Any, *tensors: torch.Tensor) -> Any:
    """``fn(xp, *arrays)`` for tensors in and a tensor out, numpy inside where :func:`needs_torch`
    allows it (the result is then moved back to torch, sharing memory)."""
    if needs_torch(*tensors):
        return fn(TORCH, *tensors)
    out = fn(NUMPY, *to_numpy(*tensors))
    return torch.from_numpy(out) if isinstance(out, np.ndarray) else out


def backend_of(x: Array) -> types.SimpleNamespace:
    """:data:`NUMPY` for a numpy array, :data:`TORCH` for a tensor."""
    return NUMPY if isinstance(x, np.ndarray) else TORCH
