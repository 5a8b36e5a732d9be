"""oyster: unsupervised LiDAR object detection.

OYSTER: Object Discovery via Spatio-Temporal Refinement.

Public names: :class:`Boxes`, :class:`Frame`, :class:`Region`, the errors, and (with the issues
that build them) :class:`LabelStore`. Registries live in :mod:`oyster.registry`.
"""

from oyster.errors import ConfigError, DataError, OutputError, OysterError, RegistryError
from oyster.structures import FULL_RANGE, NEAR_RANGE, Boxes, Frame, Region

__version__ = "0.1.0"


def __getattr__(name: str):
    # LabelStore imports pyarrow: load it on first use so ``import oyster`` stays light.
    if name == "LabelStore":
        from oyster.labelstore import LabelStore

        return LabelStore
    raise AttributeError(f"module 'oyster' has no attribute {name!r}")


__all__ = [
    "Boxes",
    "Frame",
    "Region",
    "LabelStore",
    "FULL_RANGE",
    "NEAR_RANGE",
    "OysterError",
    "DataError",
    "ConfigError",
    "RegistryError",
    "OutputError",
    "__version__",
]
