"""Distance to collision (DTC): BEV distance from the ego origin to a box's rectangle.

``dtc(b)`` is the distance from ``(0, 0)`` to the nearest point of the rectangle (0 if the origin is
inside it); ``delta_dtc(a, b)`` is ``|dtc(a)[:, None] - dtc(b)[None, :]|``, the paper's matching
criterion between a detection and a ground-truth box. Numpy or torch in, same kind out.
"""

from __future__ import annotations

import torch

from oyster.geometry._kind import Array, as_tensors, check_boxes, cpu_threads


def dtc_t(bev: torch.Tensor) -> torch.Tensor:
    """Tensor version of :func:`dtc`: ``(N, 5)`` -> ``(N,)``."""
    c, s = torch.cos(bev[:, 4]), torch.sin(bev[:, 4])
    # the origin in the box frame: R^T (0 - centre)
    ox, oy = -(c * bev[:, 0] + s * bev[:, 1]), -(c * bev[:, 1] - s * bev[:, 0])
    gx = (ox.abs() - 0.5 * bev[:, 2]).clamp(min=0.0)
    gy = (oy.abs() - 0.5 * bev[:, 3]).clamp(min=0.0)
    d2 = gx * gx + gy * gy
    # sqrt has an infinite derivative at 0: keep gradients finite for boxes touching the origin
    pos = d2 > 0
    return torch.where(
        pos, torch.sqrt(torch.where(pos, d2, torch.ones_like(d2))), torch.zeros_like(d2)
    )


def dtc(bev: Array) -> Array:
    """Distance to collision of each box.

    Args:
        bev: ``(N, 5)`` boxes [x, y, l, w, yaw] in the ego frame (metres, radians).

    Returns:
        ``(N,)`` metres, same kind and dtype: distance from the ego origin ``(0, 0)`` to the nearest
        point of the box rectangle, 0 when the origin is inside (boundary included).
    """
    kind, (b,) = as_tensors(bev, names=("bev",))
    with cpu_threads(b.device, b.shape[0]):
        return kind.out(dtc_t(check_boxes(b, "bev")))


def delta_dtc(a: Array, b: Array) -> Array:
    """Pairwise DTC difference ``|dtc(a)[i] - dtc(b)[j]|``.

    Args:
        a: ``(N, 5)`` boxes (e.g. detections); b: ``(M, 5)`` boxes (e.g. ground truth).

    Returns:
        ``(N, M)`` metres, same kind as the inputs (torch if either is a tensor).
    """
    kind, (ta, tb) = as_tensors(a, b, names=("a", "b"))
    with cpu_threads(ta.device, ta.shape[0] * tb.shape[0]):
        da, db = dtc_t(check_boxes(ta, "a")), dtc_t(check_boxes(tb, "b"))
        return kind.out((da[:, None] - db[None, :]).abs())
