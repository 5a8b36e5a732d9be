"""oyster.data: sweep stacking, ray dropping, voxelisation and the LightningDataModule.

The numpy-only parts are imported here; :class:`OysterDataModule` (torch, Lightning) is imported on
first access, so ``import oyster.data.sources`` stays cheap. Note that ``oyster.data.voxelize`` is
the *function*; import the module's other names with ``from oyster.data.voxelize import ...``.
"""

from __future__ import annotations

from typing import Any

from oyster.data.raydrop import RayDrop, RayDropParams
from oyster.data.sweeps import stack_sweeps, sweep_indices
from oyster.data.voxelize import VoxelGrid, densify, voxelize

_LAZY = {
    "OysterDataModule": "oyster.data.datamodule",
    "SweepDataset": "oyster.data.dataset",
    "collate": "oyster.data.batch",
}

__all__ = [
    "OysterDataModule",
    "RayDrop",
    "RayDropParams",
    "SweepDataset",
    "VoxelGrid",
    "collate",
    "densify",
    "stack_sweeps",
    "sweep_indices",
    "voxelize",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'oyster.data' has no attribute {name!r}")
