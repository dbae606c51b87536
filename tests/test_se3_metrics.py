"""SE(3) helpers and the registration metrics, checked against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.metrics import (
    RegistrationMetrics,
    bounding_box_volume,
    evaluate_registration,
    feature_matching_recall,
    inlier_ratio,
    is_registered,
    point_imbalance,
    registration_recall,
    rotation_error_deg,
    spatial_imbalance,
    summarize_registrations,
    translation_error,
)
from uppnet_runtime.se3 import (
    axis_angle_rotation,
    invert_transform,
    make_transform,
    random_rotation,
    rotation_about_z,
    rotation_angle_deg,
    transform_points,
)


def _unit(vector):
    vector = np.asarray(vector, dtype=np.float64)
    return vector / np.linalg.norm(vector)


# ---- se3 -----------------------------------------------------------------------------------
def test_make_and_invert_transform():
    rng = np.random.default_rng(1)
    for _ in range(20):
        transform = make_transform(random_rotation(rng), rng.normal(scale=30.0, size=3))
        assert transform.dtype == np.float64
        np.testing.assert_allclose(invert_transform(transform) @ transform, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(transform @ invert_transform(transform), np.eye(4), atol=1e-12)
        np.testing.assert_array_equal(transform[3], [0.0, 0.0, 0.0, 1.0])


def test_random_rotation_is_proper_and_bounded():
    rng = np.random.default_rng(2)
    for max_angle in (1.0, 10.0, 180.0):
        for _ in range(50):
            rotation = random_rotation(rng, max_angle_deg=max_angle)
            np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
            assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)
            assert rotation_angle_deg(rotation) <= max_angle + 1e-9
    np.testing.assert_array_equal(random_rotation(5, 30.0), random_rotation(5, 30.0))


def test_rotation_about_z_and_axis_angle():
    yaw = np.deg2rad(90.0)
    np.testing.assert_allclose(rotation_about_z(yaw) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(axis_angle_rotation([0, 0, 5.0], 0.3), rotation_about_z(0.3), atol=1e-15)
    assert rotation_angle_deg(rotation_about_z(np.deg2rad(-37.0))) == pytest.approx(37.0, abs=1e-9)
    with pytest.raises(UppnetError):
        axis_angle_rotation([0.0, 0.0, 0.0], 1.0)


def test_transform_points_values_and_dtype():
    transform = make_transform(rotation_about_z(np.pi / 2), [10.0, -2.0, 0.5])
    points = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 3.0]], dtype=np.float32)
    moved = transform_points(transform, points)
    assert moved.dtype == np.float32
    np.testing.assert_allclose(moved, [[10.0, -1.0, 0.5], [8.0, -2.0, 3.5]], atol=1e-6)
    assert transform_points(transform, points.astype(np.float64)).dtype == np.float64
    back = transform_points(invert_transform(transform), moved.astype(np.float64))
    np.testing.assert_allclose(back, points, atol=1e-6)
    with pytest.raises(UppnetError):
        transform_points(transform, points[:, :2])


# ---- RE / TE / registered ------------------------------------------------------------------
def test_rotation_error_equals_known_angle():
    rng = np.random.default_rng(3)
    for angle_deg in (0.0, 3.0, 45.0, 179.0):
        truth = random_rotation(rng)
        offset = axis_angle_rotation(_unit(rng.normal(size=3)), np.deg2rad(angle_deg))
        estimate = truth @ offset
        assert rotation_error_deg(estimate, truth) == pytest.approx(angle_deg, abs=1e-6)
        assert rotation_error_deg(truth, estimate) == pytest.approx(angle_deg, abs=1e-6)
    # 4x4 transforms are accepted; identical rotations give exactly 0 (cosine clipped to 1)
    transform = make_transform(random_rotation(rng), [1.0, 2.0, 3.0])
    assert rotation_error_deg(transform, transform) == 0.0


def test_translation_error_exact():
    assert translation_error([1.0, 2.0, 3.0], [4.0, 6.0, 3.0]) == 5.0
    a = make_transform(np.eye(3), [0.0, 0.0, 12.0])
    b = make_transform(rotation_about_z(1.0), [0.0, 0.0, 0.0])
    assert translation_error(a, b) == 12.0


def test_registered_thresholds_at_the_boundary():
    truth = make_transform(rotation_about_z(0.4), [5.0, -3.0, 1.0])
    axis = _unit([1.0, 2.0, -0.5])

    def estimate(angle_deg, shift):
        rotation = truth[:3, :3] @ axis_angle_rotation(axis, np.deg2rad(angle_deg))
        return make_transform(rotation, truth[:3, 3] + shift * _unit([0.3, -1.0, 0.2]))

    assert is_registered(estimate(4.99, 1.99), truth)
    assert not is_registered(estimate(5.01, 0.0), truth)
    assert not is_registered(estimate(0.0, 2.01), truth)
    assert not is_registered(estimate(4.0, 2.0 + 1e-9), truth)
    # the criteria are strict: an error exactly equal to the threshold is not registered
    exact = make_transform(truth[:3, :3], truth[:3, 3] + [2.0, 0.0, 0.0])
    assert translation_error(exact, truth) == 2.0
    assert not is_registered(exact, truth)
    assert is_registered(exact, truth, max_te=2.5)
    assert not is_registered(estimate(3.0, 0.0), truth, max_re_deg=2.0)


def test_registration_recall():
    assert registration_recall([True, False, True, True]) == 0.75
    assert registration_recall(np.array([False, False])) == 0.0
    with pytest.raises(UppnetError):
        registration_recall([])


# ---- IR / FMR ------------------------------------------------------------------------------
def test_inlier_ratio_exact_count():
    rng = np.random.default_rng(4)
    truth = make_transform(random_rotation(rng), rng.normal(scale=20.0, size=3))
    src = rng.uniform(-30.0, 30.0, size=(100, 3))
    dst = transform_points(truth, src)
    directions = rng.normal(size=(100, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # 37 inliers at residuals 0.0 .. 0.59 m, 63 outliers at 0.61 m and more
    residuals = np.concatenate([np.linspace(0.0, 0.59, 37), np.linspace(0.61, 30.0, 63)])
    dst = dst + directions * residuals[:, None]
    assert inlier_ratio(src, dst, truth) == pytest.approx(37 / 100, abs=1e-15)
    assert inlier_ratio(src, dst, truth, threshold=0.3) == pytest.approx(
        np.count_nonzero(residuals < 0.3) / 100, abs=1e-15
    )
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), truth) == 0.0
    with pytest.raises(UppnetError):
        inlier_ratio(src, dst[:10], truth)


def test_feature_matching_recall():
    assert feature_matching_recall([0.0, 0.04, 0.06, 0.5]) == 0.5
    assert feature_matching_recall([0.05, 0.051]) == 0.5  # strictly above 5 %
    assert feature_matching_recall([0.2, 0.3], min_ratio=0.25) == 0.5
    with pytest.raises(UppnetError):
        feature_matching_recall([])


# ---- rho_s / rho_p -------------------------------------------------------------------------
def test_imbalance_ratios_match_hand_computation():
    map_points = np.array([[0, 0, 0], [40, 0, 0], [0, 30, 0], [0, 0, 5], [10, 10, 1]], dtype=float)
    query_points = np.array([[1, 1, 1], [11, 6, 3]], dtype=np.float32)
    assert bounding_box_volume(map_points) == 40 * 30 * 5
    assert spatial_imbalance(map_points, query_points) == pytest.approx(6000.0 / (10 * 5 * 2))
    assert point_imbalance(map_points, query_points) == 2.5


def test_zero_volume_box_is_a_clear_error():
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    solid = np.array([[0, 0, 0], [1, 1, 1]], dtype=float)
    with pytest.raises(UppnetError, match="query.*zero volume"):
        spatial_imbalance(solid, flat)
    with pytest.raises(UppnetError, match="map.*zero volume"):
        spatial_imbalance(flat, solid)
    with pytest.raises(UppnetError, match="no points"):
        point_imbalance(solid, np.zeros((0, 3)))


# ---- evaluate / summarise ------------------------------------------------------------------
def test_evaluate_registration_and_summary():
    truth = make_transform(rotation_about_z(0.2), [3.0, 4.0, 0.0])
    good = make_transform(rotation_about_z(0.2 + np.deg2rad(2.0)), [3.0, 4.0, 1.0])
    bad = make_transform(rotation_about_z(0.2), [3.0, 4.0, 9.0])
    src = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [5.0, 5.0, 5.0], [-4.0, 1.0, 0.0]])
    dst = transform_points(truth, src) + np.array([[0, 0, 0.1], [0, 0, 0.5], [0, 0, 0.7], [3, 0, 0]])

    first = evaluate_registration(good, truth, src, dst)
    assert isinstance(first, RegistrationMetrics)
    assert first.rotation_error_deg == pytest.approx(2.0, abs=1e-9)
    assert first.translation_error == pytest.approx(1.0, abs=1e-12)
    assert first.registered and first.inlier_ratio == 0.5
    second = evaluate_registration(bad, truth)
    assert second.translation_error == pytest.approx(9.0) and not second.registered
    assert second.inlier_ratio is None
    with pytest.raises(UppnetError):
        evaluate_registration(good, truth, src_corr=src)

    summary = summarize_registrations([first, second])
    assert summary.num_pairs == 2 and summary.registration_recall == 0.5
    assert summary.mean_rotation_error_deg == pytest.approx(2.0, abs=1e-9)
    assert summary.mean_translation_error == pytest.approx(1.0, abs=1e-12)
    assert summary.mean_inlier_ratio == 0.5 and summary.feature_matching_recall == 1.0
    none_registered = summarize_registrations([second])
    assert none_registered.registration_recall == 0.0
    assert np.isnan(none_registered.mean_rotation_error_deg)
