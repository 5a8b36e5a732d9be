"""LiDAR data sources: the :class:`Source` interface and the built-in sources.

Built-in sources (registered in :data:`oyster.registry.SOURCES`): ``synthetic`` (a ray-cast world,
the default), ``folder`` (oyster's own on-disk format), ``pandaset`` and ``av2``. Build one with
:func:`build_source` from a :class:`SourceSpec`, a mapping or a name.
"""

from oyster.data.sources.av2 import AV2Source
from oyster.data.sources.base import Source, SourceSpec, build_source
from oyster.data.sources.folder import FolderSource, write_gt, write_log
from oyster.data.sources.pandaset import PandaSetSource
from oyster.data.sources.synthetic import SyntheticSource

__all__ = [
    "AV2Source",
    "PandaSetSource",
    "FolderSource",
    "Source",
    "SourceSpec",
    "SyntheticSource",
    "build_source",
    "write_gt",
    "write_log",
]
