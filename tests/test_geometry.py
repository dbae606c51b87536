"""Geometry of the runtime against brute-force references: voxel subsampling, radius neighbours,
the KPConv pyramid, point-to-node grouping and the calibration of neighbour limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.grouping import group_points
from uppnet_runtime.neighbors import calibrate_neighbor_limits, radius_neighbors
from uppnet_runtime.pyramid import Pyramid, build_pyramid
from uppnet_runtime.subsample import voxel_subsample


# --- brute-force references ------------------------------------------------------------------

def reference_voxel_means(points, voxel, features=None):
    """Dict voxel -> mean, walked in sorted key order: (M, 3) float64 [, (M, C) float64]."""
    cells: dict[tuple[int, int, int], list[int]] = {}
    for index, point in enumerate(np.asarray(points, dtype=np.float64)):
        key = tuple(int(c) for c in np.floor(point / voxel))
        cells.setdefault(key, []).append(index)
    keys = sorted(cells)
    means = np.array([np.asarray(points, dtype=np.float64)[cells[k]].mean(axis=0) for k in keys])
    if features is None:
        return keys, means
    feats = np.asarray(features, dtype=np.float64)
    return keys, means, np.array([feats[cells[k]].mean(axis=0) for k in keys])


def pairwise_distances(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=-1))


def reference_radius_neighbors(queries, supports, radius, limit):
    """Full distance matrix; neighbours have distance < radius; nearest first; pad N."""
    distances = pairwise_distances(queries, supports)
    result = np.full((len(queries), limit), len(supports), dtype=np.int64)
    for row, d in enumerate(distances):
        within = np.flatnonzero(d < radius)
        within = within[np.argsort(d[within], kind="stable")][:limit]
        result[row, : within.size] = within
    return result


def assert_neighbors_match(result, queries, supports, radius, limit):
    """Compare with the brute force, tolerant to equidistant supports (a centroid of two points).

    Distances per slot must agree; complete rows must hold the same set; padding must be exact.
    """
    expected = reference_radius_neighbors(queries, supports, radius, limit)
    assert result.shape == expected.shape and result.dtype == np.int64
    distances = np.concatenate([pairwise_distances(queries, supports),
                                np.full((len(queries), 1), np.inf)], axis=1)
    rows = np.arange(len(queries))[:, None]
    np.testing.assert_allclose(distances[rows, result], distances[rows, expected],
                               rtol=0, atol=1e-9)
    np.testing.assert_array_equal(result == len(supports), expected == len(supports))
    complete = (distances[:, :-1] < radius).sum(axis=1) <= limit
    np.testing.assert_array_equal(np.sort(result[complete], axis=1),
                                  np.sort(expected[complete], axis=1))


def random_cloud(rng, count, low, high):
    return rng.uniform(low, high, size=(count, 3)).astype(np.float32)


# --- voxel subsampling -----------------------------------------------------------------------

def test_voxel_subsample_matches_reference_with_negative_coordinates_and_features():
    rng = np.random.default_rng(0)
    points = random_cloud(rng, 4000, (-7.3, -5.0, -2.2), (6.1, 4.5, 1.9))
    features = rng.normal(size=(4000, 2)).astype(np.float32)
    voxel = 0.7
    centroids, mean_features = voxel_subsample(points, voxel, features)
    keys, ref_means, ref_features = reference_voxel_means(points, voxel, features)

    assert centroids.dtype == np.float32 and mean_features.dtype == np.float32
    assert centroids.shape == (len(keys), 3) and mean_features.shape == (len(keys), 2)
    assert len(keys) < 4000  # the voxel really merges points
    np.testing.assert_allclose(centroids, ref_means, rtol=0, atol=2e-6)
    np.testing.assert_allclose(mean_features, ref_features, rtol=0, atol=2e-6)


def test_voxel_subsample_order_is_lexicographic_and_independent_of_input_order():
    rng = np.random.default_rng(1)
    points = random_cloud(rng, 3000, -20.0, 20.0)
    voxel = 2.5
    centroids = voxel_subsample(points, voxel)
    permutation = rng.permutation(len(points))
    shuffled = voxel_subsample(points[permutation], voxel)
    np.testing.assert_allclose(shuffled, centroids, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(voxel_subsample(points, voxel), centroids)

    keys, ref_means = reference_voxel_means(points, voxel)
    assert keys == sorted(keys)
    np.testing.assert_allclose(centroids, ref_means, rtol=0, atol=2e-6)


def test_voxel_subsample_wide_extent_uses_unpackable_keys_correctly():
    # Coordinates spanning 1e6 voxel edges per axis cannot be packed into one int64 key.
    rng = np.random.default_rng(2)
    cells = rng.integers(-1_000_000_000, 1_000_000_000, size=(50, 3)).astype(np.float64)
    points = np.repeat(cells, 4, axis=0) + rng.uniform(0.1, 0.9, size=(200, 3))
    centroids = voxel_subsample(points, 1.0)
    keys, ref_means = reference_voxel_means(points, 1.0)
    assert centroids.shape == (50, 3)
    np.testing.assert_allclose(centroids, ref_means.astype(np.float32), rtol=1e-7, atol=0)
    assert [tuple(k) for k in keys] == sorted(tuple(int(c) for c in np.floor(r)) for r in cells)


@pytest.mark.parametrize("span", [30.0, 3000.0])
def test_voxel_groups_by_table_and_by_sort_are_the_same_numbers(span):
    # span 30: the packed keys cover few cells (ranked by a table of them); span 3000: ~10^10
    # cells for 5000 points (ranked by sorting the keys); both must equal np.unique's inverse
    from uppnet_runtime.subsample import _DENSE_RANK_MIN_CELLS, _voxel_groups

    rng = np.random.default_rng(3)
    points = rng.uniform(-span, span, size=(5000, 3))
    groups, count = _voxel_groups(points, 0.5)
    coords = np.floor(points / 0.5).astype(np.int64)
    _, inverse = np.unique(coords, axis=0, return_inverse=True)
    np.testing.assert_array_equal(groups, inverse.reshape(-1))
    assert count == inverse.max() + 1
    cells = np.prod(coords.max(axis=0) - coords.min(axis=0) + 1, dtype=np.float64)
    assert (cells <= _DENSE_RANK_MIN_CELLS) == (span == 30.0)


def test_voxel_subsample_one_dimensional_features_and_empty_input():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.9], [1.5, 0.0, 0.0]], dtype=np.float32)
    intensity = np.array([1.0, 3.0, 5.0], dtype=np.float32)
    centroids, mean_intensity = voxel_subsample(points, 1.0, intensity)
    np.testing.assert_allclose(centroids, [[0.2, 0.15, 0.5], [1.5, 0.0, 0.0]], atol=1e-7)
    np.testing.assert_allclose(mean_intensity, [2.0, 5.0])
    assert mean_intensity.shape == (2,)

    empty = voxel_subsample(np.zeros((0, 3), dtype=np.float32), 1.0)
    assert empty.shape == (0, 3) and empty.dtype == np.float32


@pytest.mark.parametrize("points, voxel, features, fragment", [
    (np.zeros((4, 2)), 1.0, None, "shape (N, 3)"),
    (np.array([[0.0, np.nan, 0.0]]), 1.0, None, "non-finite"),
    (np.array([[0.0, np.inf, 0.0]]), 1.0, None, "non-finite"),
    (np.zeros((4, 3)), 0.0, None, "positive"),
    (np.zeros((4, 3)), -1.0, None, "positive"),
    (np.zeros((4, 3)), float("nan"), None, "positive"),
    (np.zeros((4, 3)), 1.0, np.zeros((3, 2)), "features must have shape (4, C)"),
    (np.zeros((4, 3)), 1.0, np.full((4, 1), np.nan), "features contain non-finite"),
    (np.full((2, 3), 1e30), 1e-6, None, "too large"),
])
def test_voxel_subsample_rejects_bad_input(points, voxel, features, fragment):
    with pytest.raises(UppnetError) as info:
        voxel_subsample(points, voxel, features)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


# --- radius neighbours -----------------------------------------------------------------------

@pytest.mark.parametrize("limit", [1, 8, 400])
def test_radius_neighbors_matches_brute_force(limit):
    rng = np.random.default_rng(3)
    supports = random_cloud(rng, 2000, (0.0, 0.0, 0.0), (10.0, 10.0, 3.0))
    queries = random_cloud(rng, 400, (-2.0, -2.0, -1.0), (12.0, 12.0, 4.0))
    radius = 1.0
    result = radius_neighbors(queries, supports, radius, limit)
    assert result.dtype == np.int64 and result.shape == (400, limit)
    np.testing.assert_array_equal(result, reference_radius_neighbors(queries, supports, radius, limit))
    assert_neighbors_match(result, queries, supports, radius, limit)

    counts = (pairwise_distances(queries, supports) < radius).sum(axis=1)
    if limit == 400:
        assert counts.max() < limit  # every set is complete: padding count is exact
        np.testing.assert_array_equal((result < len(supports)).sum(axis=1), counts)
    else:
        assert (counts > limit).any()  # some rows really are truncated to the nearest `limit`
        np.testing.assert_array_equal((result < len(supports)).sum(axis=1),
                                      np.minimum(counts, limit))
    assert (counts == 0).any()  # some far queries have no neighbour: a row of pure padding
    np.testing.assert_array_equal(result[counts == 0], len(supports))


def test_radius_neighbors_limit_above_support_count_and_empty_inputs():
    supports = np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.2, 0], [5, 5, 5]], dtype=np.float32)
    queries = np.array([[0, 0, 0], [4.9, 5, 5]], dtype=np.float32)
    result = radius_neighbors(queries, supports, 1.0, 10)
    np.testing.assert_array_equal(result, [[0, 2, 1] + [4] * 7, [3] + [4] * 9])

    empty_queries = radius_neighbors(np.zeros((0, 3)), supports, 1.0, 5)
    assert empty_queries.shape == (0, 5) and empty_queries.dtype == np.int64
    no_supports = radius_neighbors(queries, np.zeros((0, 3)), 1.0, 3)
    np.testing.assert_array_equal(no_supports, np.zeros((2, 3), dtype=np.int64))


def test_radius_neighbors_two_workers_give_the_same_indices():
    rng = np.random.default_rng(4)
    supports = random_cloud(rng, 3000, 0.0, 10.0)
    np.testing.assert_array_equal(radius_neighbors(supports, supports, 1.5, 16, workers=2),
                                  radius_neighbors(supports, supports, 1.5, 16, workers=1))


@pytest.mark.parametrize("radius, limit, fragment", [
    (0.0, 4, "radius"), (-1.0, 4, "radius"), (1.0, 0, "limit"), (1.0, 2.5, "limit"),
])
def test_radius_neighbors_rejects_bad_arguments(radius, limit, fragment):
    with pytest.raises(UppnetError) as info:
        radius_neighbors(np.zeros((2, 3)), np.zeros((2, 3)), radius, limit)
    assert fragment in str(info.value)


# --- pyramid ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pyramid_cloud():
    rng = np.random.default_rng(5)
    return random_cloud(rng, 6000, (-15.0, -15.0, -2.0), (15.0, 15.0, 2.0))


def test_build_pyramid_levels_shapes_and_indices(pyramid_cloud):
    config = ModelConfig().replace(neighbor_limits=(24, 16, 12), pool_limits=(10, 20))
    pyramid = build_pyramid(pyramid_cloud, config)
    pyramid.validate()
    assert pyramid.num_levels == 3
    assert config.geometry.level_voxels == (1.0, 2.0, 4.0)

    expected_levels = [voxel_subsample(pyramid_cloud, 1.0)]
    for voxel in config.geometry.level_voxels[1:]:
        expected_levels.append(voxel_subsample(expected_levels[-1], voxel))
    for level, expected in enumerate(expected_levels):
        np.testing.assert_array_equal(pyramid.points[level], expected)
    assert pyramid.num_points == tuple(len(p) for p in expected_levels)
    assert pyramid.num_points[0] > pyramid.num_points[1] > pyramid.num_points[2] > 1
    assert pyramid.super_points is pyramid.points[-1]

    for level in range(3):
        n = pyramid.num_points[level]
        neighbors = pyramid.neighbors[level]
        assert neighbors.shape == (n, config.geometry.neighbor_limits[level])
        assert neighbors.dtype == np.int64
        assert neighbors.min() >= 0 and neighbors.max() <= n
        assert_neighbors_match(neighbors, pyramid.points[level], pyramid.points[level],
                               config.geometry.level_radii[level], config.geometry.neighbor_limits[level])
        np.testing.assert_array_equal(neighbors[:, 0], np.arange(n))  # itself, at distance 0


def test_build_pyramid_pools_and_upsamples(pyramid_cloud):
    config = ModelConfig().replace(neighbor_limits=(24, 16, 12), pool_limits=(10, 20))
    pyramid = build_pyramid(pyramid_cloud, config, workers=2)
    for level in range(2):
        fine, coarse = pyramid.points[level], pyramid.points[level + 1]
        radius = config.geometry.level_radii[level]
        pools = pyramid.pools[level]
        assert pools.shape == (len(coarse), config.geometry.pool_limits[level]) and pools.dtype == np.int64
        assert pools.min() >= 0 and pools.max() <= len(fine)
        assert_neighbors_match(pools, coarse, fine, radius, config.geometry.pool_limits[level])
        real = pools < len(fine)
        assert real[:, 0].all()  # every coarse point pools at least one fine point
        gathered = np.concatenate([fine, np.zeros((1, 3), np.float32)])[pools]
        distances = np.linalg.norm(gathered - coarse[:, None, :].astype(np.float64), axis=-1)
        assert (distances[real] < radius).all()

        upsamples = pyramid.upsamples[level]
        assert upsamples.shape == (len(fine),) and upsamples.dtype == np.int64
        distances = pairwise_distances(fine, coarse)
        chosen = distances[np.arange(len(fine)), upsamples]
        np.testing.assert_allclose(chosen, distances.min(axis=1), rtol=0, atol=1e-12)
        unique_nearest = np.diff(np.sort(distances, axis=1)[:, :2], axis=1)[:, 0] > 1e-9
        assert unique_nearest.mean() > 0.99
        np.testing.assert_array_equal(upsamples[unique_nearest],
                                      distances.argmin(axis=1)[unique_nearest])


def test_pyramid_validate_rejects_bad_indices_and_build_rejects_empty(pyramid_cloud):
    config = ModelConfig()
    pyramid = build_pyramid(pyramid_cloud[:500], config)
    pyramid.validate()
    broken = pyramid.neighbors[1].copy()
    broken[0, -1] = pyramid.num_points[1] + 1
    corrupted = Pyramid(points=pyramid.points,
                        neighbors=(pyramid.neighbors[0], broken, pyramid.neighbors[2]),
                        pools=pyramid.pools, upsamples=pyramid.upsamples)
    with pytest.raises(UppnetError, match="level 1 neighbours out of range"):
        corrupted.validate()
    bad_upsample = pyramid.upsamples[0].copy()
    bad_upsample[3] = pyramid.num_points[1]  # the padding index is not a valid upsample target
    with pytest.raises(UppnetError, match="level 0 upsamples"):
        Pyramid(points=pyramid.points, neighbors=pyramid.neighbors, pools=pyramid.pools,
                upsamples=(bad_upsample, pyramid.upsamples[1])).validate()
    with pytest.raises(UppnetError, match="empty"):
        build_pyramid(np.zeros((0, 3), np.float32), config)


def test_build_pyramid_on_a_real_kitti_scan(kitti_excerpt):
    scan_path = sorted((kitti_excerpt / "sequences" / "00" / "velodyne").glob("*.bin"))[0]
    points = np.fromfile(scan_path, dtype=np.float32).reshape(-1, 4)[:, :3]
    config = ModelConfig()
    pyramid = build_pyramid(points, config)
    pyramid.validate()
    occupied = np.unique(np.floor(points.astype(np.float64) / config.geometry.voxel), axis=0)
    assert pyramid.num_points[0] == len(occupied)
    sizes = pyramid.num_points
    assert sizes[0] > sizes[1] > sizes[2] > 10


# --- grouping --------------------------------------------------------------------------------

@pytest.mark.parametrize("patch_size", [1, 12, 500])
def test_group_points_matches_brute_force(patch_size):
    rng = np.random.default_rng(6)
    points = random_cloud(rng, 3000, (0.0, 0.0, 0.0), (40.0, 40.0, 4.0))
    super_points = random_cloud(rng, 60, (0.0, 0.0, 0.0), (40.0, 40.0, 4.0))
    super_points[-1] = (500.0, 500.0, 500.0)  # far away: an empty group
    grouping = group_points(points, super_points, patch_size)

    distances = pairwise_distances(points, super_points)
    expected_assignment = distances.argmin(axis=1)
    assert grouping.assignment.dtype == np.int64
    np.testing.assert_array_equal(grouping.assignment, expected_assignment)
    assert grouping.patches.shape == (60, patch_size) and grouping.patches.dtype == np.int64
    assert grouping.mask.shape == (60, patch_size) and grouping.mask.dtype == bool

    group_sizes = np.bincount(expected_assignment, minlength=60)
    assert group_sizes[-1] == 0
    if patch_size == 12:
        assert (group_sizes > patch_size).any() and (group_sizes < patch_size).any()
    np.testing.assert_array_equal(grouping.mask.sum(axis=1), np.minimum(group_sizes, patch_size))
    for node in range(60):
        members = np.flatnonzero(expected_assignment == node)
        members = members[np.argsort(distances[members, node], kind="stable")][:patch_size]
        expected_row = np.full(patch_size, len(points), dtype=np.int64)
        expected_row[: members.size] = members
        np.testing.assert_array_equal(grouping.patches[node], expected_row)
    np.testing.assert_array_equal(grouping.mask, grouping.patches < len(points))


def test_group_points_edge_cases_and_bad_input():
    super_points = np.array([[0, 0, 0], [10, 0, 0]], dtype=np.float32)
    empty = group_points(np.zeros((0, 3), np.float32), super_points, 4)
    assert empty.assignment.shape == (0,)
    np.testing.assert_array_equal(empty.patches, np.zeros((2, 4), dtype=np.int64))
    assert not empty.mask.any()

    points = np.array([[9, 0, 0], [1, 0, 0], [0.5, 0, 0], [20, 0, 0]], dtype=np.float32)
    grouping = group_points(points, super_points, 2)
    np.testing.assert_array_equal(grouping.assignment, [1, 0, 0, 1])
    np.testing.assert_array_equal(grouping.patches, [[2, 1], [0, 3]])

    with pytest.raises(UppnetError, match="super_points is empty"):
        group_points(points, np.zeros((0, 3)), 2)
    with pytest.raises(UppnetError, match="patch_size"):
        group_points(points, super_points, 0)
    with pytest.raises(UppnetError, match="non-finite"):
        group_points(np.array([[np.nan, 0, 0]]), super_points, 2)


# --- calibration of the neighbour limits -----------------------------------------------------

def reference_counts(levels, radii):
    """Brute-force per-level neighbour counts (itself included) and pooling counts (<= r)."""
    neighbor_counts = [(pairwise_distances(p, p) <= r).sum(axis=1) for p, r in zip(levels, radii)]
    pool_counts = [(pairwise_distances(levels[l + 1], levels[l]) <= radii[l]).sum(axis=1)
                   for l in range(len(levels) - 1)]
    return neighbor_counts, pool_counts


@pytest.mark.parametrize("percentile", [50.0, 95.0, 100.0])
def test_calibrate_neighbor_limits_is_the_percentile_of_brute_force_counts(percentile):
    rng = np.random.default_rng(7)
    clouds = [random_cloud(rng, 1500, (-12.0, -12.0, -1.5), (12.0, 12.0, 1.5)),
              random_cloud(rng, 700, (0.0, 0.0, 0.0), (8.0, 20.0, 2.0))]
    config = ModelConfig().replace(voxel=0.8)
    limits = calibrate_neighbor_limits(clouds, config, percentile=percentile)

    per_cloud = []
    for cloud in clouds:
        levels = [voxel_subsample(cloud, config.geometry.level_voxels[0])]
        for voxel in config.geometry.level_voxels[1:]:
            levels.append(voxel_subsample(levels[-1], voxel))
        per_cloud.append(reference_counts(levels, config.geometry.level_radii))
    expected_neighbors = tuple(
        max(1, math.ceil(np.percentile(np.concatenate([c[0][l] for c in per_cloud]), percentile)))
        for l in range(config.geometry.num_levels))
    expected_pools = tuple(
        max(1, math.ceil(np.percentile(np.concatenate([c[1][l] for c in per_cloud]), percentile)))
        for l in range(config.geometry.num_levels - 1))
    assert limits == {"neighbor_limits": expected_neighbors, "pool_limits": expected_pools}
    assert all(isinstance(v, int) and v >= 1 for v in limits["neighbor_limits"] + limits["pool_limits"])
    if percentile == 100.0:
        # With the maximum as the limit, a pyramid built with these limits truncates nothing.
        calibrated = config.replace(neighbor_limits=limits["neighbor_limits"],
                                    pool_limits=limits["pool_limits"])
        pyramid = build_pyramid(clouds[0], calibrated)
        for level in range(config.geometry.num_levels):
            n = pyramid.num_points[level]
            np.testing.assert_array_equal((pyramid.neighbors[level] < n).sum(axis=1),
                                          per_cloud[0][0][level])


def test_calibrate_neighbor_limits_rejects_bad_arguments():
    config = ModelConfig()
    with pytest.raises(UppnetError, match="non-empty list"):
        calibrate_neighbor_limits([], config)
    with pytest.raises(UppnetError, match="percentile"):
        calibrate_neighbor_limits([np.zeros((3, 3))], config, percentile=0.0)
    with pytest.raises(UppnetError, match="cloud 1"):
        calibrate_neighbor_limits([np.zeros((3, 3)), np.zeros((3, 2))], config)


def _tipped_corridor(tilt_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """A corridor 2 m wide and 2.6 m high along x (walls larger than the floor strip), sampled
    every 5 cm, tipped by ``tilt_deg`` about x; (points (N, 3), true up (3,)) in the tipped frame."""
    step = 0.05
    x = np.arange(-10.0, 10.0, step)
    y = np.arange(-1.0, 1.0 + 1e-9, step)
    z = np.arange(0.0, 2.6 + 1e-9, step)
    floor = np.stack(np.meshgrid(x, y, [-1.5]), -1).reshape(-1, 3)
    ceiling = floor + [0.0, 0.0, 2.6]
    walls = [np.stack(np.meshgrid(x, [side], z - 1.5), -1).reshape(-1, 3) for side in (-1.0, 1.0)]
    points = np.vstack([floor, ceiling, *walls])
    angle = np.radians(tilt_deg)
    tip = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(angle), -np.sin(angle)], [0.0, np.sin(angle), np.cos(angle)]])
    return points @ tip.T, tip @ np.array([0.0, 0.0, 1.0])


def test_levelling_with_a_tilt_prior_finds_the_floor_of_a_corridor():
    from uppnet_runtime.local_frame import LevellingCriteria, levelling_rotation

    points, up = _tipped_corridor(20.0)
    def error(rotation):
        return float(np.degrees(np.arccos(np.clip((rotation @ up)[2], -1.0, 1.0))))
    # the largest plane is a wall: by the off-plane rule alone the corridor lies on its side;
    # the default levels it by the floor (an upright rival with 3/4 of the wall's inliers), and
    # without that rule the enclosure (the far wall) keeps the cloud's own z, which the upright
    # structure (walls, floor, ceiling) then turns to the true up
    off_plane_rule = LevellingCriteria(wall_enclosure_ratio=None, ceiling_enclosure_ratio=None,
                                       upright_rival_share=None, structure_band_deg=None)
    assert error(levelling_rotation(points, 0.3, off_plane_rule)) > 60.0
    assert error(levelling_rotation(points, 0.3)) < 2.0
    np.testing.assert_array_equal(levelling_rotation(
        points, 0.3, LevellingCriteria(upright_rival_share=None, structure_band_deg=None)), np.eye(3))
    assert error(levelling_rotation(points, 0.3, LevellingCriteria(upright_rival_share=None))) < 1.0
    assert error(levelling_rotation(points, 0.3, LevellingCriteria(max_tilt_deg=40.0))) < 2.0
    # a plane tipped beyond the prior is no ground: the cloud is left as it is (without the
    # prior it is levelled)
    grid = np.stack(np.meshgrid(np.arange(-5.0, 5.0, 0.1), np.arange(-5.0, 5.0, 0.1), [0.0]), -1).reshape(-1, 3)
    on_its_side = grid[:, [0, 2, 1]] + np.random.default_rng(0).normal(0.0, 0.01, grid.shape)
    np.testing.assert_array_equal(levelling_rotation(on_its_side, 0.3, LevellingCriteria(max_tilt_deg=40.0)),
                                  np.eye(3))
    assert abs(levelling_rotation(on_its_side, 0.3)[2] @ [0.0, 1.0, 0.0]) > 0.99
    with pytest.raises(UppnetError, match="max_tilt_deg"):
        LevellingCriteria(max_tilt_deg=0.0)
    with pytest.raises(UppnetError, match="wall_enclosure_ratio"):
        LevellingCriteria(wall_enclosure_ratio=0.0)


def test_an_enclosed_cloud_is_left_as_it_is_and_an_open_one_is_levelled():
    """A corridor (two walls 2 m apart, a floor and a ceiling) is enclosed; a street (ground,
    a facade 6 m high, a tree) is not, and is levelled to within 2 deg."""
    from uppnet_runtime.local_frame import (LevellingCriteria, enclosure_ratio, largest_plane,
                                            levelling_rotation, plane_sample)

    points, up = _tipped_corridor(20.0)
    criteria = LevellingCriteria()
    def ratio(cloud):
        sample, rng = plane_sample(cloud, 0.3, criteria)
        return enclosure_ratio(sample, rng, largest_plane(sample, rng, 0.3, criteria), 0.3, criteria)
    assert ratio(points) > 0.75
    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(-15, 15, 20000), rng.uniform(-15, 15, 20000), np.zeros(20000)])
    facades = np.column_stack([rng.uniform(-15, 15, 6000), np.full(6000, 8.0), rng.uniform(0, 6, 6000)])
    trees = rng.normal([4.0, -5.0, 4.0], [1.0, 1.0, 1.5], (3000, 3))
    angle = np.radians(20.0)
    tip = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(angle), -np.sin(angle)], [0.0, np.sin(angle), np.cos(angle)]])
    street = np.vstack([ground, facades, trees]) @ tip.T
    assert ratio(street) < 0.3
    levelled_up = levelling_rotation(street, 0.3) @ (tip @ [0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip(levelled_up[2], -1.0, 1.0))) < 2.0


def test_a_room_whose_largest_plane_is_the_ceiling_is_not_turned_upside_down():
    """A room 8 x 6 m and 2.7 m high, tipped by 15 deg, seen as a handheld puck sees it: the whole
    ceiling, a third of the floor. Its largest plane is the ceiling, whose off-plane points lie
    below it; the off-plane rule alone turns the room over, the enclosure (the floor) keeps the
    room's own up."""
    from uppnet_runtime.local_frame import LevellingCriteria, levelling_rotation

    step = 0.1
    ceiling = np.stack(np.meshgrid(np.arange(-4.0, 4.0, step), np.arange(-3.0, 3.0, step), [1.2]), -1).reshape(-1, 3)
    floor = np.stack(np.meshgrid(np.arange(-4.0, -1.3, step), np.arange(-3.0, 3.0, step), [-1.5]), -1).reshape(-1, 3)
    wall = np.stack(np.meshgrid(np.arange(-4.0, 4.0, step), [3.0], np.arange(-1.5, 1.2, step)), -1).reshape(-1, 3)
    points = np.vstack([ceiling, floor, wall]) + np.random.default_rng(2).normal(0.0, 0.01, (1, 3))
    angle = np.radians(15.0)
    tip = np.array([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]])
    points, up = points @ tip.T, tip @ np.array([0.0, 0.0, 1.0])
    def error(rotation):
        return float(np.degrees(np.arccos(np.clip((rotation @ up)[2], -1.0, 1.0))))
    assert error(levelling_rotation(points, 0.3, LevellingCriteria(wall_enclosure_ratio=None,
                                                                   ceiling_enclosure_ratio=None))) > 170.0
    assert error(levelling_rotation(points, 0.3)) < 2.0


def test_the_levelling_report_gives_how_far_each_frame_turned_its_cloud():
    from uppnet_runtime.local_frame import LocalFrame, levelling_report, make_frame

    grid = np.stack(np.meshgrid(np.arange(-5.0, 5.0, 0.1), np.arange(-5.0, 5.0, 0.1), [0.0]), -1).reshape(-1, 3)
    box = np.random.default_rng(3).uniform([-1.0, -1.0, 0.5], [1.0, 1.0, 2.0], (2000, 3))
    angle = np.radians(20.0)
    tip = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(angle), -np.sin(angle)], [0.0, np.sin(angle), np.cos(angle)]])
    report = levelling_report(LocalFrame(), make_frame(np.vstack([grid, box]) @ tip.T, 0.3, True))
    assert report["map_turned_deg"] == 0.0
    assert abs(report["query_turned_deg"] - 20.0) < 0.5


def test_a_wall_larger_than_the_ground_yields_to_it_but_a_tipped_street_still_levels():
    """An upright scan beside a shed wall 8 m high, with a ground strip of 4/5 of the wall's
    inliers: the off-plane rule lays it on its side, the upright rival keeps it within 5 deg. A street
    (ground, one facade) tipped by 90 deg has little upright plane and levels by its ground."""
    from uppnet_runtime.local_frame import LevellingCriteria, levelling_rotation

    rng = np.random.default_rng(4)
    def grid(u, v, w):
        return np.stack(np.meshgrid(u, v, w), -1).reshape(-1, 3)
    wall = grid(np.arange(-15.0, 15.0, 0.3), [6.0], np.arange(-1.7, 6.3, 0.3))
    ground = grid(np.arange(-15.0, 15.0, 0.3), np.arange(-0.4, 6.0, 0.3), [-1.7])
    clutter = rng.uniform([-15.0, -6.0, -1.7], [15.0, 5.0, 1.0], (300, 3))
    shed = np.vstack([wall, ground, clutter]) + rng.normal(0.0, 0.01, (1, 3))
    off_plane_rule = LevellingCriteria(wall_enclosure_ratio=None, ceiling_enclosure_ratio=None,
                                       upright_rival_share=None)
    assert abs(levelling_rotation(shed, 1.0, off_plane_rule)[2] @ [0.0, 0.0, 1.0]) < 0.1
    assert levelling_rotation(shed, 1.0)[2] @ [0.0, 0.0, 1.0] > np.cos(np.radians(5.0))
    street = np.vstack([grid(np.arange(-20.0, 20.0, 0.3), np.arange(-20.0, 20.0, 0.3), [-1.7]),
                        grid(np.arange(-20.0, 20.0, 0.3), [9.0], np.arange(-1.7, 4.3, 0.3))])
    tipped = street[:, [0, 2, 1]] * [1.0, -1.0, 1.0]     # z -> y: the ground now stands upright
    up = np.array([0.0, -1.0, 0.0])
    assert (levelling_rotation(tipped, 1.0) @ up)[2] > np.cos(np.radians(2.0))


def _turned(vector: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
    """``vector`` turned by ``deg`` about unit ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    angle = np.radians(deg)
    return (vector * np.cos(angle) + np.cross(axis, vector) * np.sin(angle)
            + axis * (axis @ vector) * (1.0 - np.cos(angle)))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_the_upright_structure_corrects_a_tipped_floor_estimate():
    """A room corner seen from a tipped puck: two walls at right angles, a floor strip and a
    shelf. Started 8 deg off the true up (a floor plane fitted on a narrow strip), the walls'
    and the floor's normals bring the up axis back within 1 deg; started within 2 deg it is left
    as it was; turned beyond ``structure_max_turn_deg`` it is not trusted."""
    from uppnet_runtime.local_frame import LevellingCriteria, plane_sample, structure_up

    rng = np.random.default_rng(5)
    def grid(u, v, w):
        return np.stack(np.meshgrid(u, v, w), -1).reshape(-1, 3)
    walls = np.vstack([grid(np.arange(-6.0, 6.0, 0.1), [4.0], np.arange(-1.5, 1.2, 0.1)),
                       grid([6.0], np.arange(-4.0, 4.0, 0.1), np.arange(-1.5, 1.2, 0.1))])
    floor = grid(np.arange(-6.0, 6.0, 0.1), np.arange(2.5, 4.0, 0.1), [-1.5])
    shelf = grid(np.arange(0.0, 1.5, 0.1), [-2.0], np.arange(-1.5, 0.5, 0.1))
    points = np.vstack([walls, floor, shelf]) + rng.normal(0.0, 0.01, (walls.shape[0] + floor.shape[0] + shelf.shape[0], 3))
    tip_axis = np.array([1.0, 1.0, 0.0])
    points = np.array([_turned(p, tip_axis, 20.0) for p in points])
    up = _turned(np.array([0.0, 0.0, 1.0]), tip_axis, 20.0)
    criteria = LevellingCriteria()
    sample, _ = plane_sample(points, 0.3, criteria)
    off = _turned(up, np.cross(up, [1.0, 0.0, 0.0]), 8.0)
    assert _angle_deg(structure_up(sample, off, 0.3, criteria), up) < 1.0
    near = _turned(up, np.cross(up, [1.0, 0.0, 0.0]), 1.0)
    np.testing.assert_array_equal(structure_up(sample, near, 0.3, criteria), near)
    far = _turned(up, np.cross(up, [1.0, 0.0, 0.0]), 20.0)
    np.testing.assert_array_equal(structure_up(sample, far, 0.3, LevellingCriteria(structure_max_turn_deg=10.0)), far)
    np.testing.assert_array_equal(structure_up(sample, off, 0.3, LevellingCriteria(structure_band_deg=None)), off)
    with pytest.raises(UppnetError, match="structure_band_deg"):
        LevellingCriteria(structure_band_deg=90.0)
    with pytest.raises(UppnetError, match="structure_max_points"):
        LevellingCriteria(structure_max_points=0)


def test_a_corridor_without_floor_leaves_the_up_axis_as_the_plane_gave_it():
    """Two parallel walls alone do not fix the turn about their normal: the fit is not
    determined and the plane's up axis is kept."""
    from uppnet_runtime.local_frame import LevellingCriteria, plane_sample, structure_up

    def grid(u, v, w):
        return np.stack(np.meshgrid(u, v, w), -1).reshape(-1, 3)
    walls = np.vstack([grid(np.arange(-10.0, 10.0, 0.1), [side], np.arange(0.0, 2.6, 0.1))
                       for side in (-1.0, 1.0)])
    criteria = LevellingCriteria()
    sample, _ = plane_sample(walls, 0.3, criteria)
    start = _turned(np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]), 6.0)
    np.testing.assert_array_equal(structure_up(sample, start, 0.3, criteria), start)
