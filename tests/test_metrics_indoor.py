"""The indoor metrics (uppnet_runtime.metrics_indoor) against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.metrics_indoor import (IndoorPairMetrics, correspondence_rmse, evaluate_indoor_pair,
                                           ground_truth_correspondences, information_matrix, information_rmse,
                                           rotation_quaternion, summarize_indoor)


def _transform(rotation: np.ndarray, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix


def _about_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


GT = _transform(Rotation.from_euler("xyz", [0.3, -0.7, 1.9]).as_matrix(), [1.0, -2.0, 0.5])
POINTS = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])


def test_quaternion_of_known_rotations():
    assert np.allclose(rotation_quaternion(np.eye(3)), [1, 0, 0, 0])
    half = math.sqrt(0.5)
    assert np.allclose(rotation_quaternion(_about_z(math.pi / 2)), [half, 0, 0, half])
    assert np.allclose(rotation_quaternion(_about_z(-math.pi / 2)), [half, 0, 0, -half])
    assert np.allclose(np.abs(rotation_quaternion(np.diag([1.0, -1.0, -1.0]))), [0, 1, 0, 0])  # 180 deg about x
    for rotation in Rotation.random(50, random_state=3):
        x, y, z, w = rotation.as_quat()
        expected = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        assert np.allclose(rotation_quaternion(rotation.as_matrix()), expected, atol=1e-12)


def test_information_matrix_is_the_sum_of_g_transpose_g():
    points = np.array([[0.5, -1.0, 2.0], [1.5, 0.25, -0.75], [-2.0, 3.0, 1.0]])
    expected = np.zeros((6, 6))
    for x, y, z in points:
        skew = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
        g = np.hstack([np.eye(3), -skew])
        expected += g.T @ g
    info = information_matrix(points)
    assert np.allclose(info, expected)
    assert info[0, 0] == 3


def test_information_rmse_by_hand():
    info = information_matrix(POINTS)  # n = 2, sum of x^2 + y^2 = 5
    # a translation error of 0.1 m along x: e = [0.1, 0, 0, 0, 0, 0], p = 0.01 n / n
    shifted = _transform(np.eye(3), [0.1, 0.0, 0.0])
    assert information_rmse(GT @ shifted, GT, info) == pytest.approx(0.1, abs=1e-12)
    # a rotation error of 0.2 rad about z: e = [0, 0, 0, 0, 0, sin(0.1)], p = sin(0.1)^2 * 5 / 2
    turned = _transform(_about_z(0.2), [0.0, 0.0, 0.0])
    assert information_rmse(GT @ turned, GT, info) == pytest.approx(math.sqrt(2.5) * math.sin(0.1), abs=1e-12)
    assert information_rmse(GT @ turned, GT, info) == pytest.approx(0.157850, abs=1e-6)
    assert information_rmse(GT, GT, info) == pytest.approx(0.0, abs=1e-12)


def test_direct_rmse_by_hand():
    shifted = _transform(np.eye(3), [0.0, 0.3, -0.4])
    assert correspondence_rmse(GT @ shifted, GT, POINTS) == pytest.approx(0.5, abs=1e-12)
    # turning points at radii 1 and 2 by 0.2 rad moves them 2 sin(0.1) r: RMSE = sqrt((4 + 16) / 2) sin(0.1)
    turned = _transform(_about_z(0.2), [0.0, 0.0, 0.0])
    assert correspondence_rmse(GT @ turned, GT, POINTS) == pytest.approx(math.sqrt(10) * math.sin(0.1), abs=1e-12)


def test_evaluate_pair_threshold_and_inlier_ratio():
    info = information_matrix(POINTS)
    near = GT @ _transform(np.eye(3), [0.19, 0.0, 0.0])
    far = GT @ _transform(np.eye(3), [0.0, 0.21, 0.0])
    assert evaluate_indoor_pair(near, GT, information=info).registered
    assert not evaluate_indoor_pair(far, GT, information=info).registered
    assert evaluate_indoor_pair(near, GT, gt_points=POINTS).rmse == pytest.approx(0.19)
    # residuals 0.05, 0.09, 0.11 and 0.3 m at the 0.1 m threshold: 2 of 4 inliers
    src = np.zeros((4, 3)) + [0.2, 0.1, 0.4]
    dst = (GT[:3, :3] @ src.T).T + GT[:3, 3] + np.array([[0.05, 0, 0], [0, 0.09, 0], [0, 0, 0.11], [0.3, 0, 0]])
    result = evaluate_indoor_pair(GT, GT, information=info, src_corr=src, dst_corr=dst)
    assert result.inlier_ratio == pytest.approx(0.5)
    with pytest.raises(UppnetError, match="information matrix"):
        evaluate_indoor_pair(GT, GT)
    with pytest.raises(UppnetError, match=r"\(6, 6\)"):
        information_rmse(GT, GT, np.eye(4))


def test_summary_by_hand():
    pairs = [IndoorPairMetrics(0.05, True, 0.50), IndoorPairMetrics(0.30, False, 0.04),  # scene A
             IndoorPairMetrics(0.10, True, 0.05), IndoorPairMetrics(0.15, True, None),   # scene A
             IndoorPairMetrics(0.50, False, 0.06)]                                        # scene B
    scenes = ["A", "A", "A", "A", "B"]
    counted = [True, True, False, True, True]  # the third is a consecutive pair
    summary = summarize_indoor(pairs, scenes, counted)
    assert summary.num_pairs == 5 and summary.num_counted == 4
    assert summary.registration_recall == pytest.approx(3 / 5)
    assert summary.registration_recall_counted == pytest.approx(2 / 4)
    assert summary.scene_registration_recall == pytest.approx((2 / 3 + 0 / 1) / 2)
    assert summary.mean_inlier_ratio == pytest.approx((0.50 + 0.04 + 0.05 + 0.06) / 4)
    assert summary.feature_matching_recall == pytest.approx(2 / 4)  # IR > 5 %: 0.50 and 0.06


def test_ground_truth_correspondences_are_the_overlap():
    map_points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    move = _transform(np.eye(3), [10.0, 0.0, 0.0])
    query = np.array([[-10.0, 0.0, 0.0], [-9.0, 0.05, 0.0], [-5.0, 0.0, 0.0]])  # the first two overlap
    found = ground_truth_correspondences(map_points, query, move, radius=0.1)
    assert np.allclose(found, query[:2])
    assert ground_truth_correspondences(map_points, query, move, radius=0.1, max_count=1).shape == (1, 3)
