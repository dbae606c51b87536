"""RANSAC and Kabsch: exact and noisy recovery under heavy outliers, determinism, degenerate input."""

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.ransac import (RansacCriteria, RansacResult, _all_inlier_probability,
                                   _guided_triples, _non_degenerate, _rigid_consistent, _usable,
                                   _weighted_triples, kabsch,
                                   ransac_rigid)

UNIFORM_PLAIN = dict(sample_power=0.0, rigidity_check=False, local_optimisation=False,
                     guided_candidates=0)
INDEPENDENT = dict(guided_candidates=0)       # the three of a minimal set drawn independently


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
    result = ransac_rigid(src, dst, RansacCriteria(max_iterations=60000, seed=4, **INDEPENDENT))
    assert rotation_error_deg(result.transformation[:3, :3], expected[:3, :3]) < 1.0
    assert np.linalg.norm(result.transformation[:3, 3] - expected[:3, 3]) < 0.1
    assert result.inliers[is_inlier].mean() >= 0.99
    assert result.inlier_count <= 260  # 250 inliers plus the odd outlier near its true match
    assert result.iterations == 60000


def informative_scores(is_inlier: np.ndarray, seed: int) -> np.ndarray:
    """Matching probabilities that favour the inliers without separating them: inliers uniform
    in [0.2, 1], outliers in [0, 0.6]."""
    rng = np.random.default_rng(seed)
    return np.where(is_inlier, rng.uniform(0.2, 1.0, is_inlier.shape),
                    rng.uniform(0.0, 0.6, is_inlier.shape))


def test_sampling_by_score_recovers_95_percent_outliers_with_far_fewer_hypotheses():
    src, dst, expected, is_inlier = correspondences(5000, 0.95, noise=0.025, seed=2)
    scores = informative_scores(is_inlier, seed=11)
    result = ransac_rigid(src, dst, RansacCriteria(seed=4, **INDEPENDENT), scores=scores)
    assert rotation_error_deg(result.transformation[:3, :3], expected[:3, :3]) < 1.0
    assert np.linalg.norm(result.transformation[:3, 3] - expected[:3, 3]) < 0.1
    assert result.inliers[is_inlier].mean() >= 0.99
    # uniform sampling needs the full 60,000 here (test above; its bound is ~73,700); by score,
    # p^2 puts ~15% of the sampling weight on the inliers: the bound is ~2,600 draws
    assert result.iterations <= 5000
    uniform = ransac_rigid(src, dst, RansacCriteria(seed=4, **UNIFORM_PLAIN), scores=scores)
    assert uniform.iterations == 20000 and result.iterations < uniform.iterations / 4


def test_guided_draws_recover_98_percent_outliers_that_independent_draws_miss():
    """At a 2% inlier share (a small scan's) three independent draws are all inliers once in
    125,000, so 20,000 draws mostly miss; the guided search after them finds it every time
    within its own limit."""
    found = {0: 0, 64: 0}
    for seed in range(5):
        src, dst, expected, is_inlier = correspondences(2000, 0.98, noise=0.025, seed=20 + seed)
        for guided in found:
            result = ransac_rigid(src, dst, RansacCriteria(seed=seed, guided_candidates=guided))
            right = rotation_error_deg(result.transformation[:3, :3], expected[:3, :3]) < 1.0 \
                and np.linalg.norm(result.transformation[:3, 3] - expected[:3, 3]) < 0.1
            found[guided] += right
            if guided:
                assert right and result.inliers[is_inlier].mean() >= 0.95
                assert 20000 < result.iterations <= 20000 + RansacCriteria().guided_max_iterations
    assert found[64] == 5 and found[0] <= 2


def test_no_guided_search_where_the_independent_draws_meet_their_bound():
    src, dst, _, _ = correspondences(1000, 0.9, noise=0.0, seed=1)
    guided = ransac_rigid(src, dst, RansacCriteria(seed=3, guided_candidates=64))
    independent = ransac_rigid(src, dst, RansacCriteria(seed=3, **INDEPENDENT))
    assert guided.iterations == independent.iterations < 20000
    np.testing.assert_array_equal(guided.transformation, independent.transformation)


def test_guided_triples_are_distinct_and_pairwise_rigid():
    src, dst, _, _ = correspondences(2000, 0.9, noise=0.0, seed=5)
    criteria = RansacCriteria(guided_candidates=64)
    triples = _guided_triples(np.random.default_rng(0), (src.T.copy(), dst.T.copy()), None, 4096,
                              criteria)
    assert 0 < len(triples) <= 4096
    np.testing.assert_array_less(0, np.diff(np.sort(triples, axis=1), axis=1))   # distinct
    assert np.all(_rigid_consistent(src[triples], dst[triples], 2 * criteria.threshold))


def test_weighted_sampling_bound_is_the_probability_of_three_distinct_inliers():
    rng = np.random.default_rng(12)
    weights = rng.uniform(0.0, 1.0, 40) ** 3     # skewed: repeated indices are common
    inliers = rng.random(40) < 0.6
    draws = 200_000
    triples = _weighted_triples(rng, np.cumsum(weights), draws)
    observed = np.count_nonzero(inliers[triples].all(axis=1)) / draws
    expected = _all_inlier_probability(inliers, weights)                       # ~0.1
    assert observed == pytest.approx(expected, rel=0.03)
    share = weights[inliers].sum() / weights.sum()
    assert expected < share ** 3    # the draws that repeat an index are not counted
    np.testing.assert_array_less(0, np.diff(np.sort(triples, axis=1), axis=1))   # distinct
    assert _all_inlier_probability(inliers, None) == pytest.approx(inliers.mean() ** 3)


def test_rigidity_check_keeps_every_set_of_inliers():
    """Three correspondences whose residuals are all below the threshold pass the 2 x threshold
    length check (so the bound's all-inlier draws are never skipped); a far outlier fails it."""
    rng = np.random.default_rng(13)
    threshold = 0.6
    src = rng.uniform(-30, 30, size=(20000, 3, 3))
    offsets = rng.normal(size=(20000, 3, 3))
    offsets *= threshold * rng.uniform(0, 0.999, (20000, 3, 1)) / np.linalg.norm(offsets, axis=2,
                                                                                 keepdims=True)
    assert np.all(_rigid_consistent(src, src + offsets, 2 * threshold))
    sides = np.linalg.norm(src - np.roll(src, 1, axis=1), axis=2).min(axis=1)
    wide = src[sides > 2 * threshold]
    assert not np.any(_rigid_consistent(wide, 2.0 * wide, 2 * threshold))  # lengths doubled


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


def test_the_model_folder_turns_the_guided_search_on():
    from uppnet_runtime.config import PoseConfig
    from uppnet_runtime.pose import ransac_criteria

    assert ransac_criteria(PoseConfig()).guided_candidates == 0        # the shipped models
    criteria = ransac_criteria(PoseConfig(ransac_guided_candidates=64), seed=7)
    assert criteria.guided_candidates == 64 and criteria.seed == 7


def test_usable_checks_rigidity_first_and_keeps_the_same_sets():
    """``_usable`` tests non-degeneracy only on the rigidly consistent sets: the same (B,) mask
    as every check on every set, on sets with collinear, repeated and rigid triangles."""
    rng = np.random.default_rng(5)
    src = rng.normal(size=(600, 3, 3)) * 10.0
    src[::5, 2] = 0.5 * (src[::5, 0] + src[::5, 1])               # collinear
    src[1::7, 1] = src[1::7, 0]                                    # a repeated vertex
    dst = src + rng.normal(size=src.shape) * 0.2                   # mostly rigid
    dst[::3] = rng.normal(size=dst[::3].shape) * 10.0              # a third of them not
    criteria = RansacCriteria()
    expected = _non_degenerate(src, criteria.collinearity_tolerance) & \
        _non_degenerate(dst, criteria.collinearity_tolerance) & \
        _rigid_consistent(src, dst, 2 * criteria.threshold)
    usable = _usable(src, dst, criteria)
    np.testing.assert_array_equal(usable, expected)
    assert 100 < np.count_nonzero(usable) < 500
    assert not usable[::5].any() and not usable[1::7].any()
