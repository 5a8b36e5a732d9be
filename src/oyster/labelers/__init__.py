"""Seed labelers: ground removal, fast exact DBSCAN, L-shape box fitting, and the registered
``dbscan`` and ``pp_score`` labelers (``LABELERS.build(name, **params)``).

Importing this package registers the labelers; the building blocks live in
:mod:`oyster.labelers.cluster` (on :mod:`oyster.labelers.neighbourhood` and
:mod:`oyster.labelers.grid`), :mod:`oyster.labelers.ground`, :mod:`oyster.labelers.boxfit`.
"""

from oyster.labelers.dbscan import DBSCANLabeler
from oyster.labelers.pp_score import PPScoreLabeler

__all__ = ["DBSCANLabeler", "PPScoreLabeler"]
