"""Labelling one log with any seed labeler (the protocols are :class:`oyster.protocols.Labeler`
and :class:`oyster.protocols.LogLabeler`).

A labeler turns one frame into boxes. One that needs neighbouring frames (PP-score) also has
``label_log``, which labels a whole log at once. Every command that labels (``oyster label``,
``oyster selftrain``'s seed step, the callback form) goes through :func:`label_log`, so a plug-in
labeler registered in :data:`oyster.registry.LABELERS` works in all of them alike::

    from oyster.registry import LABELERS

    @LABELERS.register("lowest_points")
    class LowestPoints:
        def __init__(self, size: float = 2.0) -> None: ...
        def __call__(self, frame: Frame) -> Boxes: ...
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from oyster.errors import DataError
from oyster.protocols import Labeler, LogLabeler
from oyster.structures import Boxes

if TYPE_CHECKING:
    from oyster.data.sources.base import Source


def label_log(labeler: Labeler, source: Source, log_id: str,
              progress: bool = False) -> list[Boxes]:
    """Seed boxes of every frame of ``log_id``: ``labeler.label_log`` for a :class:`LogLabeler`,
    else ``labeler(frame)`` frame by frame (with a progress bar when ``progress``).

    Raises ``DataError`` naming the labeler, the log and the frame when a labeler returns
    something other than one ``Boxes`` per frame.
    """
    name = type(labeler).__name__
    n = source.num_frames(log_id)
    if isinstance(labeler, LogLabeler):
        out = list(labeler.label_log(source, log_id, progress=progress))
        if len(out) != n:
            raise DataError(f"labeler {name}.label_log returned {len(out)} frames for log "
                            f"{log_id!r}, which has {n}")
    else:
        from tqdm import tqdm

        out = [labeler(source.frame(log_id, i))
               for i in tqdm(range(n), desc=f"seed labels {log_id}", unit="frame",
                             disable=not progress, leave=False)]
    for i, boxes in enumerate(out):
        if not isinstance(boxes, Boxes):
            raise DataError(f"labeler {name} returned {type(boxes).__name__} for log {log_id!r}, "
                            f"frame {i}; a labeler returns oyster.Boxes")
    return out


__all__ = ["Labeler", "LogLabeler", "label_log"]
