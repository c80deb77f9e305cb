"""The distance engine: clouds, pairs and margins in immutable snapshots, and the query.

The public names live in ``distance_engine``; the indexes and the methods
(``methods/``: fast, paper, fcl, brute) beside it.
"""
from clearance.server.engine.distance_engine import (  # noqa: F401
    DEFAULT_RANGE_M,
    METHODS,
    BatchResult,
    DistanceEngine,
    PairSpec,
    QueryResult,
)
