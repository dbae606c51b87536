"""The final point-to-plane ICP and the map cache file format (torch-free)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.map_cache import (CACHE_FORMAT, MapCache, is_map_cache, load_map_cache,
                                      points_sha256)
from uppnet_runtime.metrics import rotation_error_deg, translation_error
from uppnet_runtime.prepared_cloud import CloudFeatures, prepare_cloud
from uppnet_runtime.refine import IcpCriteria, map_normals, refine_point_to_plane
from uppnet_runtime.se3 import make_transform, rotation_about_z, transform_points


def corner_scene(rng: np.random.Generator) -> np.ndarray:
    """A floor and three walls (x = 0, y = 0, x = 30) sampled every ~0.2 m: (N, 3) float32."""
    floor = np.column_stack([rng.uniform(0, 30, 20000), rng.uniform(0, 30, 20000),
                             np.zeros(20000)])
    wall_x = np.column_stack([np.zeros(6000), rng.uniform(0, 30, 6000), rng.uniform(0, 6, 6000)])
    wall_y = np.column_stack([rng.uniform(0, 30, 6000), np.zeros(6000), rng.uniform(0, 6, 6000)])
    wall_far = np.column_stack([np.full(6000, 30.0), rng.uniform(0, 30, 6000),
                                rng.uniform(0, 6, 6000)])
    return np.concatenate([floor, wall_x, wall_y, wall_far]).astype(np.float32)


def test_icp_polishes_a_nearby_pose():
    rng = np.random.default_rng(0)
    config = ModelConfig()
    scene = corner_scene(rng)
    truth = make_transform(rotation_about_z(np.deg2rad(25.0)), np.array([3.0, -2.0, 0.5]))
    query = transform_points(np.linalg.inv(truth), scene[rng.choice(len(scene), 8000)])
    coarse = make_transform(rotation_about_z(np.deg2rad(26.5)), np.array([3.3, -1.8, 0.45]))
    report = refine_point_to_plane(query, scene, map_normals(scene, config), coarse, config,
                                   IcpCriteria(max_iterations=50))
    assert report.accepted
    assert report.fitness_after >= report.fitness_before
    assert report.rmse_after < 0.05
    assert rotation_error_deg(report.transformation[:3, :3], truth[:3, :3]) < 0.05
    assert translation_error(report.transformation[:3, 3], truth[:3, 3]) < 0.02
    assert set(report.to_dict()) == {"transformation", "fitness_before", "fitness_after",
                                     "rmse_before", "rmse_after", "accepted", "seconds"}


def test_icp_on_every_fourth_point_lands_where_the_full_icp_does_and_reports_all_points():
    rng = np.random.default_rng(4)
    config = ModelConfig()
    scene = corner_scene(rng)
    normals = map_normals(scene, config)
    truth = make_transform(rotation_about_z(np.deg2rad(-40.0)), np.array([1.0, 2.0, -0.3]))
    query = transform_points(np.linalg.inv(truth), scene[rng.choice(len(scene), 8000)])
    coarse = make_transform(rotation_about_z(np.deg2rad(-38.0)), np.array([1.4, 1.7, -0.2]))
    full = refine_point_to_plane(query, scene, normals, coarse, config, IcpCriteria())
    strided = refine_point_to_plane(query, scene, normals, coarse, config,
                                    IcpCriteria(source_stride=4))
    assert strided.accepted and full.accepted
    assert rotation_error_deg(strided.transformation[:3, :3], truth[:3, :3]) < 0.1
    assert translation_error(strided.transformation[:3, 3], truth[:3, 3]) < 0.03
    assert strided.fitness_before == full.fitness_before   # both measured on all 8000 points
    from scipy.spatial import cKDTree

    moved = transform_points(strided.transformation, query)
    near = cKDTree(scene).query(moved, distance_upper_bound=IcpCriteria().distance_voxels)[0]
    assert strided.fitness_after == pytest.approx(np.isfinite(near).mean(), abs=1e-12)
    with pytest.raises(UppnetError, match="source_stride"):
        IcpCriteria(source_stride=0)


def test_map_normals_are_unit_and_vertical_on_the_floor():
    rng = np.random.default_rng(1)
    scene = corner_scene(rng)
    normals = map_normals(scene, ModelConfig())
    assert normals.shape == scene.shape and normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    interior_floor = (scene[:, 2] == 0) & (np.abs(scene[:, :2] - 15).max(axis=1) < 10)
    assert np.all(np.abs(normals[interior_floor, 2]) > 0.99)


@pytest.fixture
def cache() -> MapCache:
    rng = np.random.default_rng(2)
    points = rng.uniform(-30, 30, (3000, 3)).astype(np.float32)
    cloud = prepare_cloud(points, ModelConfig())
    num_points, num_super = cloud.points.shape[0], cloud.super_points.shape[0]
    features = CloudFeatures(
        point_features=rng.normal(size=(num_points, 32)).astype(np.float32),
        super_features=rng.normal(size=(num_super, 64)).astype(np.float32),
        neighbor_features=rng.normal(size=(num_super, 32)).astype(np.float32))
    return MapCache(cloud=dataclasses.replace(cloud, features=features),
                    normals=np.zeros((num_points, 3), np.float32),
                    model_fingerprint="a" * 64, points_sha256=points_sha256(points),
                    source_sha256="b" * 64, scale=0.5)


def test_map_cache_round_trip(cache: MapCache, tmp_path):
    path = cache.save(tmp_path / "sub" / "map.cache")
    assert path.name == "map.cache" and is_map_cache(path)  # no ".npz" appended
    loaded = load_map_cache(path)
    assert (loaded.model_fingerprint, loaded.points_sha256, loaded.source_sha256, loaded.scale) \
        == (cache.model_fingerprint, cache.points_sha256, cache.source_sha256, 0.5)
    assert loaded.cloud.pyramid.num_levels == cache.cloud.pyramid.num_levels
    for level in range(cache.cloud.pyramid.num_levels):
        np.testing.assert_array_equal(loaded.cloud.pyramid.points[level],
                                      cache.cloud.pyramid.points[level])
        np.testing.assert_array_equal(loaded.cloud.pyramid.neighbors[level],
                                      cache.cloud.pyramid.neighbors[level])
    for name in ("point_features", "super_features", "neighbor_features"):
        np.testing.assert_array_equal(getattr(loaded.cloud.computed, name),
                                      getattr(cache.cloud.computed, name))
    np.testing.assert_array_equal(loaded.cloud.patches, cache.cloud.patches)
    np.testing.assert_array_equal(loaded.cloud.grouping.assignment, cache.cloud.grouping.assignment)
    assert loaded.cloud.patches.dtype == np.int64 and loaded.cloud.patch_mask.dtype == bool
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no partial file left


def test_map_cache_saves_its_places_and_a_loaded_cache_does_not_build_them(cache: MapCache,
                                                                        tmp_path, monkeypatch):
    from uppnet_runtime.place_ranking import MapPlaces
    from uppnet_runtime.places import PlaceConfig

    config, other = PlaceConfig(), PlaceConfig(cell=4.0)
    built = cache.places(config), cache.places(other)
    path = cache.with_source("c" * 64, 2.0).save(tmp_path / "map.cache")   # the copy keeps them

    def refuse(*args, **kwargs):
        raise AssertionError("places built again")

    monkeypatch.setattr(MapPlaces, "build", refuse)
    loaded = load_map_cache(path)
    for places, wanted in zip((loaded.places(config), loaded.places(other)), built):
        for name in ("xy", "descriptors", "structure", "low"):
            np.testing.assert_array_equal(getattr(places, name), getattr(wanted, name))
            assert getattr(places, name).dtype == getattr(wanted, name).dtype
    assert loaded.places(other).structure.shape != loaded.places(config).structure.shape
    with pytest.raises(AssertionError, match="built again"):
        loaded.places(PlaceConfig(rings=3))          # a key it was not saved with

    with np.load(path) as archive:
        values = dict(archive)
    values["places_1_key"] = np.array("[1.0, oops")
    broken = tmp_path / "broken.cache"
    with open(broken, "wb") as handle:
        np.savez(handle, **values)
    with pytest.raises(UppnetError, match="map cache is inconsistent") as info:
        load_map_cache(broken)
    assert str(broken) in str(info.value) and "\n" not in str(info.value)


def test_points_hash_sees_one_changed_coordinate():
    points = np.zeros((10, 3), np.float32)
    changed = points.copy()
    changed[4, 1] = 1e-3
    assert points_sha256(points) != points_sha256(changed)
    assert points_sha256(points) == points_sha256(points.astype(np.float64))


def test_bad_cache_files_are_one_line_errors(cache: MapCache, tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    plain = tmp_path / "array.npy"
    np.save(plain, np.zeros(3))
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, format=np.array("something else"))
    newer = tmp_path / "newer.npz"
    cache.save(newer)
    with np.load(newer) as archive:
        values = dict(archive)
    values["version"] = np.array(99)
    with open(newer, "wb") as handle:
        np.savez(handle, **values)
    cases = {text: "unreadable as an .npz archive", plain: "a plain .npy array",
             foreign: f"no format {CACHE_FORMAT!r}", newer: "version 99 is not supported",
             tmp_path / "missing.npz": "map cache not found"}
    for path, expected in cases.items():
        with pytest.raises(UppnetError) as info:
            load_map_cache(path)
        assert expected in str(info.value) and str(path) in str(info.value)
        assert "\n" not in str(info.value)
        assert not is_map_cache(path)


def test_icp_recovers_a_known_perturbation_in_survey_coordinates():
    """Same scene shifted to UTM-like coordinates: the centred linearisation loses nothing."""
    rng = np.random.default_rng(3)
    config = ModelConfig()
    survey = np.array([512_000.0, 5_402_000.0, 100.0])
    scene = corner_scene(rng).astype(np.float64) + survey
    truth = make_transform(rotation_about_z(np.deg2rad(-10.0)), survey + np.array([1.0, 2.0, 0.0]))
    query = transform_points(np.linalg.inv(truth), scene[rng.choice(len(scene), 6000)])
    perturbation = make_transform(rotation_about_z(np.deg2rad(1.0)), np.array([0.3, -0.2, 0.1]))
    coarse = truth @ perturbation  # about the scan origin (at the sensor, not the UTM origin)
    report = refine_point_to_plane(query, scene, map_normals(scene, config), coarse, config,
                                   IcpCriteria(max_iterations=50))
    assert report.fitness_before > 0.5 and report.fitness_after > 0.99
    assert report.accepted and report.rmse_after < 0.05
    assert rotation_error_deg(report.transformation[:3, :3], truth[:3, :3]) < 0.05
    assert translation_error(report.transformation[:3, 3], truth[:3, 3]) < 0.02


def test_icp_without_correspondences_keeps_the_start_and_isolated_normals_default_up():
    config = ModelConfig()
    target = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 100.0, 0.0]])
    normals = map_normals(target, config)
    np.testing.assert_array_equal(normals, np.tile([0.0, 0.0, 1.0], (3, 1)))
    start = make_transform(np.eye(3), np.array([50.0, 50.0, 50.0]))
    report = refine_point_to_plane(target, target, normals, start, config)
    assert report.fitness_before == report.fitness_after == 0.0
    np.testing.assert_array_equal(report.transformation, start)
    with pytest.raises(UppnetError, match="normal_max_neighbors"):
        IcpCriteria(normal_max_neighbors=2)


def test_icp_with_a_given_target_tree_equals_its_own_and_refuses_another():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(3)
    config = ModelConfig()
    scene = corner_scene(rng)
    truth = make_transform(rotation_about_z(np.deg2rad(10.0)), np.array([1.0, 0.5, 0.0]))
    query = transform_points(np.linalg.inv(truth), scene[rng.choice(len(scene), 4000)])
    coarse = make_transform(rotation_about_z(np.deg2rad(11.0)), np.array([1.2, 0.4, 0.05]))
    normals = map_normals(scene, config)
    own = refine_point_to_plane(query, scene, normals, coarse, config)
    given = refine_point_to_plane(query, scene, normals, coarse, config,
                                  target_tree=cKDTree(np.asarray(scene, np.float64)))
    assert np.array_equal(own.transformation, given.transformation)
    with pytest.raises(UppnetError, match="target tree holds"):
        refine_point_to_plane(query, scene, normals, coarse, config,
                              target_tree=cKDTree(scene[:100]))
