"""Ranking a map's submaps for a query (docs/architecture.md, step 2): by the top-down place
match (``uppnet_runtime.places``; the default), by a map index's retrieval, or, when neither
applies, by the paper's learned proposal inside the matcher.

``QueryPlaces`` is the query's place match against one map: it ranks the submaps, gives the
place rounds their aligned places and gives the verification each pose's place score.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uppnet_runtime.map_cache import MapCache
from uppnet_runtime.place_ranking import AlignedPlaces, MapPlaces, place_ranks, pose_place_score
from uppnet_runtime.places import PlaceConfig, QueryPlace, query_place_descriptor
from uppnet_runtime.submaps import Submaps

__all__ = ["QueryPlaces", "SubmapRanking", "query_places"]


@dataclass(frozen=True, eq=False)
class QueryPlaces:
    """The query seen from above against a map's places.

    map_places: the map's places (MapCache.places or MapIndex.places). query: the query's
    place descriptor. config: the place settings. aligned: the best aligned places once
    computed (None: not yet; ``aligned_places`` computes them).
    """

    map_places: MapPlaces
    query: QueryPlace
    config: PlaceConfig
    aligned: AlignedPlaces | None = None

    def aligned_places(self) -> AlignedPlaces:
        """The ``config.aligned_places`` best aligned places, best first."""
        if self.aligned is not None:
            return self.aligned
        return self.map_places.best_aligned(self.query, self.config)

    def rank(self, submaps: Submaps, super_points: np.ndarray) -> tuple["QueryPlaces", np.ndarray]:
        """(this with its aligned places, (S,) float64 ranks of the submaps, smaller first): a
        submap scores the best aligned place's score times the top-down overlap that place's
        pose gives it (``uppnet_runtime.place_ranking.place_ranks``; members index the map's
        ``super_points`` (P, 3))."""
        placed = replace(self, aligned=self.aligned_places())
        return placed, place_ranks(self.map_places, self.query, submaps, super_points,
                                   self.config, placed.aligned)

    def score(self, transformation: np.ndarray) -> float:
        """The top-down place score of the (4, 4) query -> map pose (local frames)."""
        return pose_place_score(self.map_places, self.query, transformation, self.config)


def query_places(map_places: MapPlaces, query_points: np.ndarray, sensor_xy: np.ndarray,
                 config: PlaceConfig, descriptor: QueryPlace | None = None) -> QueryPlaces:
    """The QueryPlaces of a query's level-0 points (Q, 3) seen from ``sensor_xy`` (2,), both in
    its levelled local frame (``descriptor``: one already computed, e.g. by an index's
    retrieval)."""
    if descriptor is None:
        descriptor = query_place_descriptor(query_points, sensor_xy, config)
    return QueryPlaces(map_places=map_places, query=descriptor, config=config)


@dataclass(frozen=True, eq=False)
class SubmapRanking:
    """The map side a query is matched against and the order of its submaps.

    map_cache: the map (an index's local map when one was retrieved). submaps: the tiling (None:
    tiled at the query's extent by the matcher). ranked: (S,) float ranks, smaller first (None:
    the learned proposal ranks). retrieval: the index's Retrieval (None without an index).
    places: the query's place match (None when the places are not measured).
    """

    map_cache: MapCache
    submaps: Submaps | None = None
    ranked: np.ndarray | None = None
    retrieval: object | None = None
    places: QueryPlaces | None = None
