"""The metrics' input checks: thresholds and range buckets (constructor), frames (``update``).

Every message names the frame and the field (``preds[3]['scores'] has 7 entries for 8 boxes``),
so a caller can find the bad input without reading the metric's code.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from torch import Tensor

from oyster.errors import ConfigError, DataError
from oyster.metrics.matching import MAX_BUCKETS, Buckets
from oyster.structures import Boxes

#: The matching criteria: BEV IoU and ΔDTC.
CRITERIA: tuple[str, ...] = ("iou", "dtc")


# --------------------------------------------------------------------------------- validation


def _check_thresholds(thresholds: Mapping[str, Sequence[float]]) -> dict[str, tuple[float, ...]]:
    out: dict[str, tuple[float, ...]] = {}
    for name, ts in thresholds.items():
        if name not in CRITERIA:
            raise ConfigError(f"unknown matching criterion {name!r}; expected one of {CRITERIA}")
        try:
            vals = tuple(float(t) for t in ts)
        except (TypeError, ValueError) as err:
            raise ConfigError(
                f"{name} thresholds must be a sequence of numbers, got {ts!r}"
            ) from err
        if not vals:
            raise ConfigError(f"{name} thresholds must not be empty")
        bad = (
            [t for t in vals if not (0 < t <= 1)]
            if name == "iou"
            else [t for t in vals if not t >= 0]
        )
        if bad:
            want = "in (0, 1]" if name == "iou" else ">= 0 metres"
            raise ConfigError(f"{name} thresholds must be {want}, got {bad}")
        if len({f"{t:g}" for t in vals}) != len(vals):
            raise ConfigError(
                f"{name} thresholds must be distinct (as formatted with :g), got {vals}"
            )
        out[name] = vals
    return out


def _check_buckets(buckets: Sequence[Sequence[float]] | None) -> Buckets:
    if buckets is None:
        return ()
    out = []
    for b in buckets:
        try:
            lo, hi = (float(v) for v in b)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"a bucket is (lo, hi) in metres, got {b!r}") from err
        if not lo < hi:
            raise ConfigError(f"a bucket needs lo < hi, got {b!r}")
        out.append((lo, hi))
    if len(out) > MAX_BUCKETS:
        raise ConfigError(f"at most {MAX_BUCKETS} buckets (one bit each in the state), got "
                          f"{len(out)}")
    return tuple(out)


# ------------------------------------------------------------------------------ input parsing


def _parse_preds(pred: Any, i: int) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 5) float32`` boxes and ``(N,) float32`` scores of frame ``i`` of ``preds``."""
    if isinstance(pred, Boxes):
        if pred.score is None:
            raise DataError(f"preds[{i}]: Boxes without a 'score' column; detections need scores")
        return pred.bev, pred.score
    if not isinstance(pred, Mapping) or "boxes" not in pred or "scores" not in pred:
        raise DataError(
            f"preds[{i}]: expected a dict with 'boxes' (N, 5) and 'scores' (N,), or Boxes with a "
            f"score column; got {_describe(pred)}"
        )
    bev = _bev_array(pred["boxes"], f"preds[{i}]['boxes']")
    scores = _to_numpy(pred["scores"], np.float32).reshape(-1)
    if len(scores) != len(bev):
        raise DataError(f"preds[{i}]['scores'] has {len(scores)} entries for {len(bev)} boxes")
    if not np.all(np.isfinite(scores)):
        raise DataError(f"preds[{i}]['scores'] has a non-finite value")
    return bev, scores


def _parse_target(gt: Any, i: int) -> tuple[np.ndarray, np.ndarray | None]:
    """``(M, 5) float32`` boxes and ``(M,) bool`` ignore flags (or None) of frame ``i``."""
    if isinstance(gt, Boxes):
        return gt.bev, gt.ignore
    if not isinstance(gt, Mapping) or "boxes" not in gt:
        raise DataError(
            f"target[{i}]: expected a dict with 'boxes' (M, 5) or Boxes; got {_describe(gt)}"
        )
    bev = _bev_array(gt["boxes"], f"target[{i}]['boxes']")
    ignore = gt.get("ignore")
    if ignore is not None:
        ignore = _to_numpy(ignore, np.bool_).reshape(-1)
        if len(ignore) != len(bev):
            raise DataError(f"target[{i}]['ignore'] has {len(ignore)} entries for {len(bev)} boxes")
    return bev, ignore


def _bev_array(value: Any, where: str) -> np.ndarray:
    arr = _to_numpy(value, np.float32)
    if arr.size == 0:
        return arr.reshape(0, 5)
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise DataError(f"{where}: expected shape (N, 5) [x, y, l, w, yaw], got {tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{where}: has a non-finite value")
    if np.any(arr[:, 2:4] <= 0):
        raise DataError(f"{where}: box sizes l, w (columns 2, 3) must be > 0 metres")
    return arr


def _to_numpy(value: Any, dtype: Any) -> np.ndarray:
    if isinstance(value, Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=dtype)


def _describe(value: Any) -> str:
    if isinstance(value, Mapping):
        return f"a dict with keys {sorted(map(str, value))}"
    return type(value).__name__
