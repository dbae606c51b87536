"""RANSAC and Kabsch: exact and noisy recovery under heavy outliers, determinism, degenerate input."""

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.ransac import RansacCriteria, RansacResult, kabsch, ransac_rigid


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def rotation_error_deg(rotation: np.ndarray, expected: np.ndarray) -> float:
    cosine = (np.trace(rotation.T @ expected) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def correspondences(count: int, outlier_fraction: float, noise: float, seed: int):
    """Scene points (60 x 60 x 5 m) and their images under a random T; outliers match random
    scene points. Returns src (K, 3), dst (K, 3), T (4, 4), inlier labels (K,) bool."""
    rng = np.random.default_rng(seed)
    rotation, translation = random_rotation(rng), rng.uniform(-30.0, 30.0, 3)
    src = rng.uniform([0.0, 0.0, 0.0], [60.0, 60.0, 5.0], size=(count, 3))
    num_inliers = round(count * (1.0 - outlier_fraction))
    matched = src.copy()
    matched[num_inliers:] = rng.uniform([0.0, 0.0, 0.0], [60.0, 60.0, 5.0], size=(count - num_inliers, 3))
    dst = matched @ rotation.T + translation + rng.normal(0.0, noise, size=(count, 3))
    is_inlier = np.arange(count) < num_inliers
    order = rng.permutation(count)
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rotation, translation
    return src[order], dst[order], transform, is_inlier[order]


def test_exact_recovery_with_90_percent_outliers():
    src, dst, expected, is_inlier = correspondences(1000, 0.9, noise=0.0, seed=1)
    result = ransac_rigid(src, dst, RansacCriteria(seed=3))
    assert isinstance(result, RansacResult)
    assert rotation_error_deg(result.transformation[:3, :3], expected[:3, :3]) < 0.01
    assert np.linalg.norm(result.transformation[:3, 3] - expected[:3, 3]) < 1e-3
    np.testing.assert_array_equal(result.inliers, is_inlier)
    assert result.inlier_count == 100
    assert result.inlier_ratio == pytest.approx(0.1)
    # the bound for w = 0.1 at 0.9999 is ~9,200 hypotheses: early exit well before 20,000
    assert result.iterations < 12000


def test_noisy_recovery_with_95_percent_outliers():
    src, dst, expected, is_inlier = correspondences(5000, 0.95, noise=0.025, seed=2)
    # the 0.9999 bound for w = 0.05 is ~73,700 hypotheses; 60,000 still find an all-inlier set
    # with probability 1 - exp(-60000 * 0.05^3) > 0.999
    result = ransac_rigid(src, dst, RansacCriteria(max_iterations=60000, seed=4))
    assert rotation_error_deg(result.transformation[:3, :3], expected[:3, :3]) < 1.0
    assert np.linalg.norm(result.transformation[:3, 3] - expected[:3, 3]) < 0.1
    assert result.inliers[is_inlier].mean() >= 0.99
    assert result.inlier_count <= 260  # 250 inliers plus the odd outlier near its true match
    assert result.iterations == 60000


def test_same_seed_same_result_and_other_seed_same_answer():
    src, dst, expected, _ = correspondences(800, 0.8, noise=0.02, seed=3)
    criteria = RansacCriteria(seed=9)
    first, second = ransac_rigid(src, dst, criteria), ransac_rigid(src, dst, criteria)
    np.testing.assert_array_equal(first.transformation, second.transformation)
    np.testing.assert_array_equal(first.inliers, second.inliers)
    assert first.iterations == second.iterations and first.inlier_count == second.inlier_count
    other = ransac_rigid(src, dst, RansacCriteria(seed=10))
    assert rotation_error_deg(other.transformation[:3, :3], expected[:3, :3]) < 0.5
    assert rotation_error_deg(first.transformation[:3, :3], expected[:3, :3]) < 0.5


def test_kabsch_exact_on_noise_free_data():
    src, dst, expected, _ = correspondences(50, 0.0, noise=0.0, seed=4)
    np.testing.assert_allclose(kabsch(src, dst), expected, atol=1e-9)
    weights = np.random.default_rng(0).uniform(0.1, 2.0, 50)
    np.testing.assert_allclose(kabsch(src, dst, weights), expected, atol=1e-9)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(40, 3))
    mirrored = src * np.array([-1.0, 1.0, 1.0])
    transform = kabsch(src, mirrored)
    assert np.linalg.det(transform[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(transform[:3, :3] @ transform[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(transform[3], [0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("count", [0, 1, 2])
def test_fewer_than_three_correspondences_give_identity(count):
    points = np.arange(count * 3, dtype=np.float64).reshape(count, 3)
    result = ransac_rigid(points, points + 1.0)
    np.testing.assert_array_equal(result.transformation, np.eye(4))
    assert result.inlier_count == 0 and result.inlier_ratio == 0.0
    assert result.inliers.shape == (count,) and not result.inliers.any()


def test_collinear_correspondences_are_skipped():
    line = np.outer(np.arange(20.0), [1.0, 2.0, 0.5])
    result = ransac_rigid(line, line + [3.0, 0.0, 0.0], RansacCriteria(max_iterations=500))
    np.testing.assert_array_equal(result.transformation, np.eye(4))
    assert result.inlier_count == 0 and result.iterations == 500


def test_bad_input_raises_uppnet_error():
    with pytest.raises(UppnetError):
        ransac_rigid(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(UppnetError):
        kabsch(np.zeros((5, 2)), np.zeros((5, 2)))
    with pytest.raises(UppnetError):
        kabsch(np.zeros((3, 3)), np.zeros((3, 3)), weights=np.zeros(3))
    with pytest.raises(UppnetError):
        RansacCriteria(confidence=1.0)
