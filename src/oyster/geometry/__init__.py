"""Box geometry: corners, point-in-box, rotated BEV IoU, distance to collision, rotated NMS.

Every function accepts numpy arrays or torch tensors (CPU or CUDA, float32 or float64) of BEV boxes
``(N, 5) [x, y, l, w, yaw]`` and returns the same kind. Definitions: ``docs/geometry.md``.

The box functions are written once against an array namespace and run in numpy (CPU data without
gradient) or torch (CUDA, autograd); see :mod:`oyster.geometry._kind`. They are imported on first
use so that ``import oyster`` (which needs only the numpy transforms below) does not pay for
importing torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from oyster.geometry.transforms import (
    invert_rigid,
    is_rigid,
    se2_from_se3,
    se3_from_quaternion,
    se3_from_xyz_yaw,
    transform_points,
    wrap_angle,
)

# public name -> submodule defining it (loaded lazily by __getattr__)
_LAZY = {
    "box_corners": "boxes",
    "points_in_boxes": "boxes",
    "points_in_boxes_index": "boxes",
    "aligned_iou": "iou",
    "bev_iou": "iou",
    "bev_iou_paired": "iou",
    "intersection_area_paired": "iou",
    "polygon_area": "iou",
    "bev_giou_paired": "enclosing",
    "enclosing_area_paired": "enclosing",
    "delta_dtc": "distance",
    "dtc": "distance",
    "rotated_nms": "nms",
}

if TYPE_CHECKING:  # static analysers and IDEs see the real objects
    from oyster.geometry.boxes import box_corners, points_in_boxes, points_in_boxes_index
    from oyster.geometry.distance import delta_dtc, dtc
    from oyster.geometry.enclosing import bev_giou_paired, enclosing_area_paired
    from oyster.geometry.iou import (
        aligned_iou,
        bev_iou,
        bev_iou_paired,
        intersection_area_paired,
        polygon_area,
    )
    from oyster.geometry.nms import rotated_nms


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'oyster.geometry' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"oyster.geometry.{module}"), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "aligned_iou",
    "bev_giou_paired",
    "bev_iou",
    "bev_iou_paired",
    "box_corners",
    "delta_dtc",
    "dtc",
    "enclosing_area_paired",
    "intersection_area_paired",
    "invert_rigid",
    "is_rigid",
    "points_in_boxes",
    "points_in_boxes_index",
    "polygon_area",
    "rotated_nms",
    "se2_from_se3",
    "se3_from_quaternion",
    "se3_from_xyz_yaw",
    "transform_points",
    "wrap_angle",
]
