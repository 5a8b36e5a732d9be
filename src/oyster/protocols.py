"""What each kind of pluggable component is: the protocols of the registries' entries.

A component is registered by name in its registry (:mod:`oyster.registry`) and built with the
parameters a config gives (``LABELERS.build("dbscan", eps=0.3)``). The registries hold factories
(usually classes); what the factory returns must follow the protocol of its kind:

==============  ==============================  ==================================================
registry        protocol                        used by
==============  ==============================  ==================================================
``SOURCES``     :class:`oyster.data.sources.    every command that reads data
                base.Source` (an ABC)
``LABELERS``    :class:`Labeler`, optionally    ``oyster label``, ``selftrain``'s seed step
                :class:`LogLabeler`
``TRACKERS``    :class:`Tracker`                ``oyster refine``, ``selftrain``'s refine step
``REFINERS``    :class:`Refiner`                the same, after tracking
``DETECTORS``   an ``nn.Module`` like           ``DetectorModule(network=...)``
                :class:`oyster.models.Detector`
==============  ==============================  ==================================================

A user's component needs no packaging: ``oyster --import mypkg.module COMMAND ...`` or a config's
top-level ``imports: [mypkg.module]`` imports the module, whose decorators register it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from oyster.data.sources.base import Source
    from oyster.structures import Boxes, Frame


@runtime_checkable
class Labeler(Protocol):
    """Seed boxes for one frame: ``labeler(frame) -> Boxes`` (ego frame, ``score`` optional)."""

    def __call__(self, frame: Frame) -> Boxes: ...


@runtime_checkable
class LogLabeler(Labeler, Protocol):
    """A labeler that needs several frames: ``label_log`` labels a whole log at once.

    ``label_log(source, log_id, progress)`` returns one ``Boxes`` per frame of the log, in time
    order; ``progress`` asks for a progress bar (it may be ignored).
    """

    def label_log(self, source: Source, log_id: str,
                  progress: bool = False) -> Sequence[Boxes]: ...


@runtime_checkable
class Tracker(Protocol):
    """One online tracking pass over a log (``oyster.tracking`` runs it forwards and backwards).

    ``track(frames_bev)`` takes per frame the ``(D_t, 5)`` BEV boxes ``[x, y, l, w, yaw]`` in one
    fixed log frame (metres, radians), and returns a result with per-frame ``consistency``
    (``(D_t,) float32``) and ``track_id`` (``(D_t,) int64``) lists, like
    :class:`oyster.tracking.types.TrackingResult`.
    """

    def track(self, frames_bev: Sequence[np.ndarray], *args: Any, **kwargs: Any) -> Any: ...


@runtime_checkable
class Refiner(Protocol):
    """A pass over one log's tracked pseudo-labels: ``refiner(boxes_per_frame) -> boxes_per_frame``.

    It receives one ``Boxes`` per frame with ``track_id`` and ``consistency`` filled and returns
    the same number of frames (it may change, flag ``ignore`` or drop boxes).
    """

    def __call__(self, boxes_per_frame: Sequence[Boxes]) -> list[Boxes]: ...


__all__ = ["Labeler", "LogLabeler", "Refiner", "Tracker"]
