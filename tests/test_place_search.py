"""The dense top-down search of a small scan (``uppnet_runtime.place_search``): its FFT scores
equal the alignment's own score, and it finds a small scan's place and yaw on a town."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from test_retrieval import _scan, _town
from uppnet_runtime.place_ranking import MapPlaces
from uppnet_runtime.place_search import DenseSearch, dense_candidates, uses_dense_search
from uppnet_runtime.places import PaddedRaster, PlaceConfig, align_on, query_place_descriptor


def _query_terms(query, config):
    return [(query.structure_xy, 1.0 / query.structure_xy.shape[0]),
            (query.free_xy, -config.free_weight / query.free_xy.shape[0])]


def test_dense_scores_equal_the_alignment_score_at_every_cell_centre():
    config = PlaceConfig()
    town = _town(3)
    places = MapPlaces.build(town, config)
    query = query_place_descriptor(_scan(town, np.array([150.0, 170.0]), 0.4, 25.0),
                                   np.zeros(2), config)
    structure = np.asarray(places.structure)
    search = DenseSearch(structure, np.ones(structure.shape, dtype=bool),
                         int(np.ceil(config.radius / config.cell)) + 2)
    yaws = np.deg2rad(np.array([0.0, 23.0, 181.0, 307.0]))   # no exact half-cell ties
    best, best_yaw = search.scores(_query_terms(query, config), yaws, config.cell)
    exact = replace(config, align_reach=0.0, align_yaw_reach_deg=0.0)
    raster = PaddedRaster.of(structure, places.low, config)
    rng = np.random.default_rng(0)
    cells = np.stack([rng.integers(0, structure.shape[0], 40),
                      rng.integers(0, structure.shape[1], 40)], axis=1)
    for cell in cells:
        xy = places.low + (cell + 0.5) * config.cell
        per_yaw = [align_on(raster, xy[None], np.array([yaw]), query, exact)[0][0]
                   for yaw in yaws]
        assert best[cell[0], cell[1]] == pytest.approx(max(per_yaw), abs=1e-5)
        if max(per_yaw) - sorted(per_yaw)[-2] > 1e-4:       # a unique best yaw
            assert best_yaw[cell[0], cell[1]] == int(np.argmax(per_yaw))


@pytest.mark.parametrize("seed,yaw_deg", [(0, 37.0), (1, -121.0), (2, 170.0)])
def test_dense_search_finds_a_small_scans_place_and_yaw(seed, yaw_deg):
    config = PlaceConfig()
    town = _town(seed)
    sensor, yaw = np.array([163.0, 151.0]), np.deg2rad(yaw_deg)
    query = query_place_descriptor(_scan(town, sensor, yaw, 30.0), np.zeros(2), config)
    places = MapPlaces.build(town, config)
    assert uses_dense_search(query.structure_xy, places.structure.shape, config)
    aligned = places.best_aligned(query, config)
    assert np.linalg.norm(aligned.sensors_xy[0] - sensor) <= config.cell * 1.5
    assert abs(np.rad2deg(np.angle(np.exp(1j * (aligned.yaws[0] - yaw))))) <= 6.0
    # a large scan, or a map over the size bound, keeps the polar prefilter
    large = query_place_descriptor(_scan(town, sensor, yaw, 100.0), np.zeros(2), config)
    assert not uses_dense_search(large.structure_xy, places.structure.shape, config)
    assert not uses_dense_search(query.structure_xy, places.structure.shape,
                                 replace(config, dense_max_cells=100))


def test_dense_candidates_are_separated_local_maxima_best_first():
    best = np.full((30, 30), 0.0, dtype=np.float32)
    best[5, 5], best[6, 6], best[20, 8], best[12, 25] = 0.9, 0.95, 0.7, 0.8
    best[0, :] = -np.inf
    cells = dense_candidates(best, 3, separation=3)
    assert cells.tolist() == [[6, 6], [12, 25], [20, 8]]
    assert dense_candidates(np.full((4, 4), -np.inf, np.float32), 3, 2).shape == (0, 2)
