"""A map's places and the ranking of its submaps by them, and the place score of a pose.

``MapPlaces`` holds a map's candidate places, their polar descriptors and the structure raster
(built once per map, possibly memory-mapped from an index). For a query it keeps the places of
best polar score, aligns them on the raster (``MapPlaces.best_aligned`` -> ``AlignedPlaces``),
and scores each submap by the best aligned place's score times the overlap that place's pose
gives the submap (``MapPlaces.submap_scores``; submaps no aligned pose touches fall back to the
best polar score of the places in their core, ``submap_scores``). ``place_ranks`` turns those
scores into the search order; ``pose_place_score`` scores one given pose on the raster (the
verification's top-down consistency check).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from uppnet_runtime.place_overlap import best_weighted_overlap
from uppnet_runtime.place_search import DenseSearch, dense_candidates, uses_dense_search
from uppnet_runtime.places import (PaddedRaster, PlaceConfig, QueryPlace, align_on, map_places,
                                   place_scores)
from uppnet_runtime.submaps import Submaps


def submap_scores(place_xy: np.ndarray, scores: np.ndarray, centers: np.ndarray,
                  half_size: float) -> np.ndarray:
    """(S,) float32 score of each submap: the best score of the places (P, 2) in its core, the
    square of half-size v/2 about its centre (S, 2) (with 50% overlap the cores tile the plane,
    and a query standing in the core lies well inside the submap); -inf for a core without
    places."""
    from scipy.spatial import cKDTree

    best = np.full(centers.shape[0], -np.inf, dtype=np.float32)
    if place_xy.shape[0] == 0:
        return best
    found = cKDTree(np.asarray(centers, dtype=np.float64)).query(
        np.asarray(place_xy, dtype=np.float64), k=1, p=np.inf)
    gaps, owner = np.asarray(found[0]), np.asarray(found[1])
    inside = gaps <= 0.5 * half_size + 1e-9
    np.maximum.at(best, owner[inside], np.asarray(scores, dtype=np.float32)[inside])
    return best


@dataclass(frozen=True, eq=False)
class MapPlaces:
    """A map's candidate places and the raster they come from (``map_places``), possibly
    memory-mapped: xy (P, 2) float64, descriptors (P, R, S) bool, structure (H, W) bool with its
    corner low (2,) float64."""

    xy: np.ndarray
    descriptors: np.ndarray
    structure: np.ndarray
    low: np.ndarray
    _padded: dict = field(default_factory=dict, repr=False)
    _dense: dict = field(default_factory=dict, repr=False)

    @classmethod
    def build(cls, points: np.ndarray, config: PlaceConfig = PlaceConfig()) -> "MapPlaces":
        """From the map's level-0 points (N, 3) in its levelled frame."""
        return cls(*map_places(points, config))

    def align(self, places_xy: np.ndarray, yaws: np.ndarray, query: QueryPlace,
              config: PlaceConfig = PlaceConfig(), raster_config: PlaceConfig | None = None,
              shift_step: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``align_places`` on this map's raster, padded once per ``raster_config`` (None:
        ``config``) and kept; shifts every ``shift_step``-th cell."""
        raster_config = config if raster_config is None else raster_config
        if raster_config not in self._padded:
            self._padded[raster_config] = PaddedRaster.of(np.asarray(self.structure), self.low,
                                                          raster_config)
        return align_on(self._padded[raster_config], places_xy, yaws, query, config,
                        shift_step)

    def best_aligned(self, query: QueryPlace, config: PlaceConfig = PlaceConfig()
                     ) -> "AlignedPlaces":
        """The ``config.aligned_places`` candidate places for the query, re-scored on the
        raster (``align_places``), best aligned score first: those of best polar score
        (``place_scores``), or for a small query those of the dense search (``dense_places``)."""
        scores, shifts = place_scores(self.descriptors, query.seen, query.free,
                                      config.free_weight)
        count = min(config.aligned_places, scores.size)
        if count == 0:
            return AlignedPlaces(scores, np.zeros(0, np.float32), np.zeros(0), np.zeros((0, 2)))
        if uses_dense_search(query.structure_xy, self.structure.shape, config):
            xy, yaws = self.dense_places(query, config, count)
        else:
            xy, yaws = self._polar_places(scores, shifts, query, config, count)
        aligned, aligned_yaws, aligned_xy = self.align(xy, yaws, query, config)
        order = np.argsort(-aligned, kind="stable")
        return AlignedPlaces(scores, aligned[order], aligned_yaws[order], aligned_xy[order])

    def _polar_places(self, scores: np.ndarray, shifts: np.ndarray, query: QueryPlace,
                      config: PlaceConfig, count: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``count`` places of best polar score (``scores`` (P,), best sector ``shifts``
        (P,)): (M, 2) float64 x-y and (M,) float64 polar yaws (rad); on a map of more than
        ``coarse_places`` places, the best of that many after a coarse alignment."""
        # the coarse stage only where it cuts: on maps of more places than coarse_places
        wide = config.coarse_places if scores.size > config.coarse_places else 0
        chosen = np.argpartition(-scores, max(count, wide) - 1)[:max(count, wide)]
        yaws = shifts[chosen] * (2.0 * np.pi / config.sectors)
        if wide > count:                                  # the coarse stage keeps ``count``
            stride = config.coarse_cell_stride
            sparse = replace(query, structure_xy=query.structure_xy[::stride],
                             free_xy=query.free_xy[::stride])
            coarse = replace(config, align_yaw_step_deg=config.coarse_yaw_step_deg)
            rough = self.align(self.xy[chosen], yaws, sparse, coarse, config,
                               shift_step=config.coarse_shift_cells)[0]
            kept = np.argsort(-rough, kind="stable")[:count]
            chosen, yaws = chosen[kept], yaws[kept]
        return np.asarray(self.xy)[chosen], yaws

    def dense_places(self, query: QueryPlace, config: PlaceConfig, count: int
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The ``count`` best places of a dense search (``uppnet_runtime.place_search``) for
        a small query: (M, 2) float64 sensor x-y at cell centres and (M,) float64 yaws (rad)."""
        key = (config.cell, config.align_reach, config.radius)
        if key not in self._dense:                     # the map's FFT, once per raster setting
            self._dense[key] = DenseSearch(np.asarray(self.structure),
                                           self._standing_cells(config),
                                           int(np.ceil(config.radius / config.cell)) + 2)
        search = self._dense[key]
        yaws = np.deg2rad(np.arange(0.0, 360.0, config.dense_yaw_step_deg))
        terms = [(query.structure_xy, 1.0 / query.structure_xy.shape[0])]
        if query.free_xy.shape[0] and config.free_weight:
            terms.append((query.free_xy, -config.free_weight / query.free_xy.shape[0]))
        best, best_yaw = search.scores(terms, yaws, config.cell)
        separation = max(1, int(round(config.place_stride / config.cell)))
        cells = dense_candidates(best, count, separation)
        return (np.asarray(self.low) + (cells + 0.5) * config.cell,
                yaws[best_yaw[cells[:, 0], cells[:, 1]]])

    def _standing_cells(self, config: PlaceConfig) -> np.ndarray:
        """(H, W) bool the raster cells within ``align_reach`` of a place: where the aligned
        search lets a sensor stand."""
        from scipy.ndimage import binary_dilation

        shape = np.asarray(self.structure).shape
        cells = np.floor((np.asarray(self.xy) - np.asarray(self.low)) / config.cell).astype(
            np.int64)
        inside = np.all((cells >= 0) & (cells < shape), axis=1)
        standing = np.zeros(shape, dtype=bool)
        standing[cells[inside, 0], cells[inside, 1]] = True
        reach = int(np.floor(config.align_reach / config.cell + 1e-9))
        return binary_dilation(standing, np.ones((2 * reach + 1,) * 2, dtype=bool)) \
            if reach else standing

    def submap_scores(self, query: QueryPlace, submaps: Submaps, super_points: np.ndarray,
                      config: PlaceConfig = PlaceConfig(),
                      aligned: "AlignedPlaces | None" = None) -> np.ndarray:
        """(S,) float32 score of each of the ``submaps`` (members indexing the map's
        ``super_points`` (P, 3)) for the query (``query_place_descriptor`` with the same
        ``config``); higher is better.

        Every place gets its polar score (``place_scores``) and a submap the best score of the
        places in its core (``submap_scores``). The ``aligned_places`` best places are then
        re-scored on the raster (``best_aligned``; pass ``aligned`` when already computed); a
        submap that an aligned place's pose puts part of the query in scores
        2 + free_weight + the best, over those places, of the aligned score times the overlap
        that pose gives it (``submap_overlap``): > 1, above every polar-only submap (polar
        scores are <= 1).
        """
        aligned = self.best_aligned(query, config) if aligned is None else aligned
        similarity = submap_scores(self.xy, aligned.polar_scores, submaps.centers,
                                   submaps.half_size)
        if aligned.scores.size == 0:
            return similarity
        verified, covered = best_weighted_overlap(query.footprint_xy, aligned.yaws,
                                                  aligned.sensors_xy, aligned.scores, submaps,
                                                  super_points, config.overlap_reach)
        offset = 2.0 + config.free_weight
        return np.where(covered, offset + verified, similarity).astype(np.float32)


@dataclass(frozen=True, eq=False)
class AlignedPlaces:
    """A query's candidate places on a map after ``align_places`` (``MapPlaces.best_aligned``).

    polar_scores: (P,) float32 every place's polar score. scores: (M,) float32 the aligned
    places' scores, best first; yaws: (M,) float64 the query's yaw there (rad, query -> map,
    both levelled); sensors_xy: (M, 2) float64 where the query's sensor lands on the map.
    """

    polar_scores: np.ndarray
    scores: np.ndarray
    yaws: np.ndarray
    sensors_xy: np.ndarray


def place_ranks(places: MapPlaces, query: QueryPlace, submaps: Submaps,
                super_points: np.ndarray, config: PlaceConfig = PlaceConfig(),
                aligned: AlignedPlaces | None = None) -> np.ndarray | None:
    """(S,) float64 ranks of the submaps (members indexing ``super_points`` (P, 3); smaller
    first: the negated ``MapPlaces.submap_scores``; a submap without any place last), or None
    when no submap has a place (no open ground in the map: nothing to rank by)."""
    scores = places.submap_scores(query, submaps, super_points, config, aligned)
    if not np.isfinite(scores).any():
        return None
    return -np.where(np.isfinite(scores), scores, -1e9).astype(np.float64)


def pose_place_score(places: MapPlaces, query: QueryPlace, transformation: np.ndarray,
                     config: PlaceConfig = PlaceConfig()) -> float:
    """The top-down consistency of a pose: ``align_places``'s score of the query (its cells
    around its sensor at ``query.sensor_xy``) placed by ``transformation`` (4, 4, query ->
    map, both levelled local frames) on the map's structure raster, with no search around it.
    A right pose scores about as its place does; a look-alike that fools the 3D checks scores
    low, as its layout out to the sensor's range differs (docs/design.md has the scores
    measured); -free_weight, the lowest score, for a scan without structure cells."""
    transformation = np.asarray(transformation, dtype=np.float64)
    sensor = transformation[:2, :2] @ query.sensor_xy + transformation[:2, 3]
    yaw = math.atan2(transformation[1, 0], transformation[0, 0])
    exact = replace(config, align_reach=0.0, align_yaw_reach_deg=0.0)
    score, _, _ = places.align(sensor[None], np.array([yaw]), query, exact, config)
    # a scan without structure cells has nothing to place: the lowest score a pose can get
    return float(score[0]) if np.isfinite(score[0]) else -float(config.free_weight)
