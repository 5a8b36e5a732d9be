"""PP scores kept on disk, so that each frame's persistence scores are computed once per run.

The PP score of a frame (:meth:`oyster.labelers.pp_score.PPScoreLabeler.scores`, ~0.6 s for a
100k-point frame on one core) depends only on the data and on the score's own parameters (window,
radius, count cap, region, ground fit), not on the round. MODEST's baseline needs it three times
per training frame (the seed labels, then the persistence filter of rounds 1 and 2), and a run
over several seeds needs the same scores in every seed. With a :class:`ScoreCache` the first use
writes them and the others read them back.

Layout: ``<root>/<key>/<log_id>/<frame index, 6 digits>.npy``, one ``(M,) float32`` array per
frame: the scores of its non-ground region-of-interest points in the order of
:meth:`~oyster.labelers.pp_score.PPScoreLabeler.non_ground`. ``key`` is a hash of the score
parameters and of the cache's ``context`` (the data source's config, so that one root can serve
runs on different data); ``<root>/<key>/key.json`` records what it hashes. Files are written
atomically (:func:`oyster.atomic.atomic_write`); a file whose length does not match the frame's
points is ignored and rewritten.

Scores are float32 on disk and float32-rounded in memory whether or not a cache is used
(:meth:`~oyster.labelers.pp_score.PPScoreLabeler.scores`), so a run with a cold cache, a warm
cache or none at all computes the same labels.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from oyster.atomic import atomic_write, atomic_write_text

#: Bumped when the meaning of a cached file changes (older folders are then simply not used).
FORMAT_VERSION = 1


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))


class ScoreCache:
    """PP scores of frames under ``root`` (see the module doc).

    Args:
        root: the cache folder (created on first write).
        context: what else the scores depend on, e.g. the data source config; part of the key.
    """

    def __init__(self, root: str | os.PathLike[str], context: Mapping[str, Any] | None = None
                 ) -> None:
        self.root = Path(root)
        self.context = dict(context or {})
        self._folders: dict[str, Path] = {}

    def __repr__(self) -> str:
        return f"ScoreCache({str(self.root)!r})"

    def _key_text(self, params: Mapping[str, Any]) -> str:
        """What the key hashes (and ``key.json`` records), as canonical JSON."""
        return _canonical({"format": FORMAT_VERSION, "params": dict(params),
                           "context": self.context})

    def folder(self, params: Mapping[str, Any]) -> Path:
        """The folder of the scores computed with ``params`` (the labeler's score parameters)."""
        text = self._key_text(params)
        if text not in self._folders:
            key = hashlib.sha1(text.encode()).hexdigest()[:16]
            self._folders[text] = self.root / key
        return self._folders[text]

    def path(self, params: Mapping[str, Any], log_id: str, index: int) -> Path:
        """The file of frame ``index`` of ``log_id``."""
        return self.folder(params) / str(log_id) / f"{int(index):06d}.npy"

    def load(self, params: Mapping[str, Any], log_id: str, index: int, num_points: int
             ) -> np.ndarray | None:
        """``(num_points,) float64`` cached scores, or None (absent, unreadable, or of another
        length: the frame's points are not the ones they were computed for)."""
        p = self.path(params, log_id, index)
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError):
            return None
        if arr.ndim != 1 or len(arr) != int(num_points):
            return None
        return arr.astype(np.float64)

    def save(self, params: Mapping[str, Any], log_id: str, index: int, scores: np.ndarray) -> None:
        """Write the scores of one frame (atomically; float32)."""
        folder = self.folder(params)
        key_file = folder / "key.json"
        if not key_file.exists():
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write_text(key_file, self._key_text(params) + "\n")
        arr = np.asarray(scores, dtype=np.float32)
        atomic_write(self.path(params, log_id, index),
                     lambda f: np.save(f, arr, allow_pickle=False))

    def get_or_compute(self, params: Mapping[str, Any], log_id: str, index: int,
                       num_points: int, compute: Callable[[], np.ndarray]) -> np.ndarray:
        """The cached scores of a frame, else ``compute()`` (then saved)."""
        hit = self.load(params, log_id, index, num_points)
        if hit is not None:
            return hit
        scores = np.asarray(compute(), dtype=np.float64)
        self.save(params, log_id, index, scores)
        return scores


__all__ = ["FORMAT_VERSION", "ScoreCache"]
