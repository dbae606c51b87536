"""Place retrieval (uppnet_runtime.places, place_overlap, place_ranking): the polar place
descriptor's yaw and the re-scoring of candidate places on the map's top-down structure raster
recover a known scanner pose, and a far place scores lower."""

from __future__ import annotations

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.place_overlap import best_weighted_overlap, submap_coverage, submap_overlap
from uppnet_runtime.place_ranking import MapPlaces, pose_place_score
from uppnet_runtime.places import (PlaceConfig, align_places, map_places, place_scores,
                                   query_place_descriptor)


def _town(seed: int) -> np.ndarray:
    """A 320 m x 320 m ground plane at 1 m with 60 boxes (walls 3-12 m high) on it."""
    rng = np.random.default_rng(seed)
    g = np.arange(0.0, 320.0, 1.0)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    parts = [np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)]
    for _ in range(60):
        x0, y0 = rng.uniform(10, 300, size=2)
        w, d = rng.uniform(4, 20, size=2)
        h = rng.uniform(3, 12)
        edge = np.arange(0.0, max(w, d), 1.0)
        zs = np.arange(0.0, h, 1.0)
        for xs, ys in ((edge[edge <= w] + x0, np.full((edge <= w).sum(), y0)),
                       (edge[edge <= w] + x0, np.full((edge <= w).sum(), y0 + d)),
                       (np.full((edge <= d).sum(), x0), edge[edge <= d] + y0),
                       (np.full((edge <= d).sum(), x0 + w), edge[edge <= d] + y0)):
            px, pz = np.meshgrid(np.arange(xs.size), zs, indexing="ij")
            parts.append(np.stack([xs[px.ravel()], ys[px.ravel()], pz.ravel()], axis=1))
    return np.concatenate(parts)


def _scan(town: np.ndarray, sensor: np.ndarray, yaw: float, radius: float) -> np.ndarray:
    """The town within ``radius`` of ``sensor`` (2,), in a frame turned by -yaw about it."""
    near = town[np.hypot(town[:, 0] - sensor[0], town[:, 1] - sensor[1]) < radius]
    c, s = np.cos(yaw), np.sin(yaw)
    offset = near[:, :2] - sensor
    local = np.stack([c * offset[:, 0] + s * offset[:, 1], -s * offset[:, 0] + c * offset[:, 1],
                      near[:, 2]], axis=1)
    return local[np.random.default_rng(1).random(local.shape[0]) < 0.7]


@pytest.mark.parametrize("seed,yaw_deg", [(0, 37.0), (1, -121.0), (2, 170.0)])
def test_places_recover_the_scanner_yaw_and_position(seed, yaw_deg):
    config = PlaceConfig(radius=80.0)
    town = _town(seed)
    sensor = np.array([163.0, 151.0])
    yaw = np.deg2rad(yaw_deg)
    query = query_place_descriptor(_scan(town, sensor, yaw, 80.0), np.zeros(2), config)
    place_xy, descriptors, structure, low = map_places(town, config)
    scores, shifts = place_scores(descriptors, query.seen, query.free, config.free_weight)

    nearest = int(np.argmin(np.linalg.norm(place_xy - sensor, axis=1)))
    assert np.linalg.norm(place_xy[nearest] - sensor) <= config.place_stride
    polar_yaw = shifts[nearest] * 2 * np.pi / config.sectors
    assert abs(np.rad2deg(np.angle(np.exp(1j * (polar_yaw - yaw))))) <= 6.0 + 1e-6

    far = int(np.argmax(np.linalg.norm(place_xy - sensor, axis=1) > 100.0))
    aligned, aligned_yaw, aligned_xy = align_places(
        structure, low, place_xy[[nearest, far]],
        np.array([polar_yaw, shifts[far] * 2 * np.pi / config.sectors]), query, config)
    # measured: 0.61-0.72 at the truth (2 m cells re-rasterised after the turn), <= 0.07 far off
    assert aligned[0] > 0.5 and aligned[0] > aligned[1] + 0.4
    assert abs(np.rad2deg(np.angle(np.exp(1j * (aligned_yaw[0] - yaw))))) <= 2.0 + 1e-6
    assert np.linalg.norm(aligned_xy[0] - sensor) <= 1.5 * config.cell

    # the pose's place score: the truth (query -> map: turn by yaw, move to the sensor) scores
    # as its aligned place; 40 m off or 90 deg off it scores far lower
    def pose(turn: float, xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(turn), np.sin(turn)
        return np.array([[c, -s, 0, xy[0]], [s, c, 0, xy[1]], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    places = MapPlaces(place_xy, descriptors, structure, low)
    right = pose_place_score(places, query, pose(yaw, sensor), config)
    assert right > 0.5
    assert pose_place_score(places, query, pose(yaw, sensor + [40.0, 0.0]), config) < right - 0.3
    assert pose_place_score(places, query, pose(yaw + np.pi / 2, sensor), config) < right - 0.3


def test_align_places_handles_no_candidates_and_an_empty_query():
    config = PlaceConfig()
    structure = np.zeros((10, 10), dtype=bool)
    query = query_place_descriptor(np.zeros((5, 3)), np.zeros(2), config)
    assert query.structure_xy.shape == (0, 2) and query.sensor_xy.shape == (2,)
    scores, _, _ = align_places(structure, np.zeros(2), np.zeros((2, 2)), np.zeros(2), query,
                                config)
    assert scores.shape == (2,) and np.all(np.isneginf(scores))
    assert align_places(structure, np.zeros(2), np.zeros((0, 2)), np.zeros(0), query,
                        config)[0].shape == (0,)
    places = MapPlaces(np.zeros((0, 2)), np.zeros((0, 16, 60), bool), structure, np.zeros(2))
    assert pose_place_score(places, query, np.eye(4), config) == -config.free_weight


def test_place_config_refuses_bad_alignment_settings():
    with pytest.raises(UppnetError):
        PlaceConfig(aligned_places=-1)
    with pytest.raises(UppnetError):
        PlaceConfig(align_yaw_step_deg=0.0)
    assert np.allclose(np.rad2deg(PlaceConfig().yaw_offsets()), [-4, -2, 0, 2, 4])
    assert PlaceConfig().shift_cells().shape == (25, 2)


def test_submap_coverage_counts_the_footprint_under_each_pose():
    footprint = np.array([[1.0, 0.0], [3.0, 0.0], [5.0, 0.0], [7.0, 0.0]])
    centers = np.array([[10.0, 10.0], [10.0, 30.0], [100.0, 100.0]])
    # sensor at (10, 24) turned by +90 deg: the points go to (10, 25), (10, 27), (10, 29), (10, 31)
    coverage = submap_coverage(footprint, np.array([np.pi / 2, 0.0]),
                               np.array([[10.0, 24.0], [96.0, 100.0]]), centers, 3.0)
    # (10, 25) lies outside [27, 33]; unturned from (96, 100) all four lie in [97, 103]
    np.testing.assert_allclose(coverage, [[0.0, 0.75, 0.0], [0.0, 0.0, 1.0]], atol=1e-6)


def test_submap_overlap_prefers_the_submap_the_scan_covers():
    from uppnet_runtime.submaps import Submaps

    # an 8 m x 8 m scan footprint (a 1 m grid) about its sensor at (0, 0)
    grid = np.arange(-4.0, 4.5, 1.0)
    footprint = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)
    # map super points on a 2 m grid; submaps of half-size 10 about (0, 0), (6, 0), (40, 0),
    # each holding the super points strictly inside its square (9 x 9 = 81)
    xs = np.arange(-10.0, 52.0, 2.0)
    super_points = np.stack(np.meshgrid(xs, np.arange(-10.0, 11.0, 2.0)), axis=-1).reshape(-1, 2)
    super_points = np.c_[super_points, np.zeros(len(super_points))]
    centers = np.array([[0.0, 0.0], [6.0, 0.0], [40.0, 0.0]])
    members = np.stack([np.flatnonzero(np.all(np.abs(super_points[:, :2] - c) < 10.0, axis=1))
                        for c in centers])
    assert members.shape == (3, 81)
    submaps = Submaps(centers=centers, half_size=10.0, members=members,
                      mask=np.ones(members.shape, bool))
    yaws, sensors = np.array([0.0]), np.array([[0.0, 0.0]])
    coverage = submap_coverage(footprint, yaws, sensors, centers, 10.0)
    np.testing.assert_allclose(coverage, [[1.0, 1.0, 0.0]])       # both hold the whole scan
    overlap = submap_overlap(footprint, yaws, sensors, submaps, super_points, reach=2.5)
    # near the footprint (within 2.5 m): |x|, |y| <= 6 but the corners (+-6, +-6): 45 points
    # of the centred submap, 33 of the one 6 m off (x from -2 to 6), none of the far one
    np.testing.assert_allclose(overlap, [[45 / 81, 33 / 81, 0.0]], atol=1e-6)
    moved = submap_overlap(footprint, np.array([np.pi / 2]), np.array([[40.0, 0.0]]), submaps,
                           super_points, reach=2.5)
    np.testing.assert_allclose(moved, [[0.0, 0.0, 45 / 81]], atol=1e-6)


def test_best_weighted_overlap_equals_the_full_maximum():
    from uppnet_runtime.submaps import Submaps

    rng = np.random.default_rng(5)
    footprint = rng.uniform(-15.0, 15.0, size=(300, 2))
    super_points = np.c_[rng.uniform(-60.0, 60.0, size=(900, 2)), np.zeros(900)]
    centers = np.stack(np.meshgrid(np.arange(-40.0, 41.0, 20.0), np.arange(-40.0, 41.0, 20.0)),
                       axis=-1).reshape(-1, 2)
    inside = np.abs(super_points[None, :, :2] - centers[:, None]) < 20.0
    members = np.full((len(centers), 900), 900)
    mask = np.all(inside, axis=-1)
    for s, row in enumerate(mask):
        members[s, :row.sum()] = np.flatnonzero(row)
    mask = np.arange(900)[None] < mask.sum(axis=1)[:, None]
    submaps = Submaps(centers=centers, half_size=20.0, members=members, mask=mask)
    yaws = rng.uniform(-np.pi, np.pi, size=12)
    sensors = rng.uniform(-40.0, 40.0, size=(12, 2))
    weights = rng.uniform(-0.2, 1.0, size=12)
    full = submap_overlap(footprint, yaws, sensors, submaps, super_points, reach=3.0)
    best, covered = best_weighted_overlap(footprint, yaws, sensors, weights, submaps,
                                          super_points, reach=3.0)
    np.testing.assert_allclose(best, np.max(np.maximum(weights, 0)[:, None] * full, axis=0),
                               atol=1e-6)
    coverage = submap_coverage(footprint, yaws, sensors, centers, 20.0)
    np.testing.assert_array_equal(covered, coverage.max(axis=0) > 0)
    assert (full <= coverage + 1e-6).all() and full.max() > 0.1


def test_registrar_searches_the_example_pair_in_place_order(shipped_example):
    from uppnet_runtime.metrics import rotation_error_deg, translation_error
    from uppnet_runtime.pipeline import Registrar
    from uppnet_runtime.settings import RuntimeConfig
    from uppnet_runtime.submap_proposal import tile_for_query

    model, map_points, scan, truth = shipped_example
    registrar = Registrar(model, threads=1)
    cache = registrar.index_map(map_points)
    outcome = registrar.register_detailed(None, scan, map_cache=cache)
    result = outcome.result
    assert result.registered and "places" in result.timings
    assert rotation_error_deg(result.transformation[:3, :3], truth[:3, :3]) < 1.0
    assert translation_error(result.transformation[:3, 3], truth[:3, 3]) < 0.3

    query = registrar.prepare_query(scan)
    submaps = tile_for_query(cache.cloud, query.cloud, registrar.config.matching)
    ranks = registrar.place_ranking(cache, query, submaps)
    assert ranks is not None and ranks.shape == (submaps.num_submaps,)
    first_round = np.argsort(ranks, kind="stable")[:outcome.rounds[0].tried]
    assert result.submap_index in first_round and len(outcome.rounds) == 1

    learned = Registrar(model, RuntimeConfig(places=None), threads=1)
    assert learned.place_ranking(cache, query, submaps) is None
    other = learned.register(None, scan, map_cache=cache)
    # the learned proposal ranks, but the calibration weighs the pose's place score: measured
    assert learned.manifest.calibration.uses_place_score
    assert other.evidence["winner"]["place_score"] > 0.5
    assert rotation_error_deg(other.transformation[:3, :3], truth[:3, :3]) < 1.0


def test_polar_descriptors_equal_a_cell_by_cell_count():
    from uppnet_runtime.places import polar_descriptors

    config = PlaceConfig(radius=20.0, rings=4, sectors=12)
    rng = np.random.default_rng(5)
    structure = rng.random((40, 30)) < 0.15
    centres = np.array([[0, 0], [20, 15], [39, 29], [5, 25]])
    got = polar_descriptors(structure, centres, config, chunk=3)
    expected = np.zeros_like(got)
    for p, (ci, cj) in enumerate(centres):
        for i, j in np.argwhere(structure):
            dx, dy = (i - ci) * config.cell, (j - cj) * config.cell
            distance = np.hypot(dx, dy)
            if 0 < distance < config.radius:
                ring = int(distance / config.radius * config.rings)
                angle = np.mod(np.arctan2(dy, dx), 2 * np.pi)
                sector = min(int(angle / (2 * np.pi) * config.sectors), config.sectors - 1)
                expected[p, ring, sector] = True
    np.testing.assert_array_equal(got, expected)
    assert got.any() and not got.all()


def test_coarse_stage_keeps_the_true_place_on_a_map_of_many_places():
    town = _town(1)
    sensor, yaw = np.array([163.0, 151.0]), np.deg2rad(-121.0)
    fine = PlaceConfig(radius=80.0, coarse_places=0, aligned_places=8)
    coarse = PlaceConfig(radius=80.0, coarse_places=300, aligned_places=8)
    query = query_place_descriptor(_scan(town, sensor, yaw, 80.0), np.zeros(2), fine)
    places = MapPlaces.build(town, fine)
    assert places.xy.shape[0] > 300                     # the coarse stage runs
    for config in (fine, coarse):
        aligned = places.best_aligned(query, config)
        assert aligned.scores.size == 8 and np.all(np.diff(aligned.scores) <= 0)
        assert np.linalg.norm(aligned.sensors_xy[0] - sensor) <= 1.5 * config.cell
        assert abs(np.rad2deg(np.angle(np.exp(1j * (aligned.yaws[0] - yaw))))) <= 2.0 + 1e-6
    # coarse shifts: every other cell within the reach, 0 included
    assert sorted(map(tuple, PlaceConfig().shift_cells(2).tolist())) == [
        (i, j) for i in (-2, 0, 2) for j in (-2, 0, 2)]
    with pytest.raises(UppnetError):
        PlaceConfig(coarse_cell_stride=0)
