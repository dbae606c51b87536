"""Candidates by top-k and structured matching (spatial compatibility, coherence and count rules)."""

import numpy as np
import pytest

from uppnet_runtime.correspondences import (
    CompatibilityCriteria,
    mean_coherence,
    spatial_compatibility,
    structured_filter,
    topk_candidates,
)
from uppnet_runtime import correspondences
from uppnet_runtime.errors import UppnetError

INLIER, REPEATED, RANDOM = 0, 1, 2
TAU = 1.0  # ModelConfig.point_compatibility
NOISE_SIGMA = 0.02


def rotation_about_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def outdoor_correspondences(count: int, inlier_fraction: float, repeat_shifts: list, seed: int,
                            repeated_share: float = 0.5):
    """Correspondences in a 60 m x 60 m x 5 m scene, seen through a random pose (yaw + shift).

    inliers: (p, T p + noise). ``repeated_share`` of the outliers (default half) come from a
    repeated structure: their matched point is the image of p in a copy of the scene shifted by one
    of ``repeat_shifts`` (a street of identical structures), so each shift gives a group of
    mutually consistent outliers. The rest match random scene points. Returns src (K, 3), dst (K, 3), labels (K,).
    """
    rng = np.random.default_rng(seed)
    scene = rng.uniform([0.0, 0.0, 0.0], [60.0, 60.0, 5.0], size=(4 * count, 3))
    rotation, translation = rotation_about_z(rng.uniform(-np.pi, np.pi)), rng.uniform(-20.0, 20.0, 3)
    num_inliers = round(count * inlier_fraction)
    num_repeated = round((count - num_inliers) * repeated_share)
    labels = np.full(count, RANDOM)
    labels[:num_inliers] = INLIER
    labels[num_inliers:num_inliers + num_repeated] = REPEATED
    src = scene[rng.choice(len(scene), count, replace=False)]
    matched = src.copy()
    repeated = labels == REPEATED
    shifts = np.asarray(repeat_shifts, dtype=np.float64)
    matched[repeated] += shifts[np.arange(num_repeated) % len(shifts)]
    random = labels == RANDOM
    matched[random] = scene[rng.choice(len(scene), int(random.sum()))]
    dst = matched @ rotation.T + translation + rng.normal(0.0, NOISE_SIGMA, size=(count, 3))
    order = rng.permutation(count)
    return src[order], dst[order], labels[order]


def test_coherence_filter_rejects_repeated_structure_and_random_outliers():
    # 70% outliers: 35% from a repeated structure (copies at -12, -6, +6, +12 m along x, each
    # a consistent group of 8.75%), 35% random. The inliers (30%) are the largest consistent group.
    shifts = [[-12.0, 0, 0], [-6.0, 0, 0], [6.0, 0, 0], [12.0, 0, 0]]
    src, dst, labels = outdoor_correspondences(2000, 0.3, shifts, seed=5)
    keep = structured_filter(src, dst, TAU)
    assert keep.dtype == bool and keep.shape == (2000,)
    assert keep[labels == INLIER].mean() >= 0.95
    assert (~keep[labels != INLIER]).mean() >= 0.90
    assert (~keep[labels == REPEATED]).mean() >= 0.90


def test_a_consistent_group_larger_than_the_inliers_is_kept_too():
    """The mean rule cannot tell a bigger repeated-structure group from the inliers: a single
    copy shifted by 6 m holding 35% of the correspondences (inliers 30%) survives. This pins the
    limitation down; it is why the pipeline relies on RANSAC after structured matching."""
    src, dst, labels = outdoor_correspondences(1000, 0.3, [[6.0, 0, 0]], seed=6)
    keep = structured_filter(src, dst, TAU)
    assert keep[labels == INLIER].all()
    assert keep[labels == REPEATED].mean() >= 0.95
    assert (~keep[labels == RANDOM]).mean() >= 0.90


def test_count_mode_on_inliers_among_random_outliers():
    src, dst, labels = outdoor_correspondences(600, 0.3, [[6.0, 0, 0]], seed=8, repeated_share=0.0)
    assert not (labels == REPEATED).any()
    keep = structured_filter(src, dst, TAU, mode="count")
    assert keep[labels == INLIER].mean() >= 0.95
    assert (~keep[labels == RANDOM]).mean() >= 0.90


def test_count_mode_exact_on_a_toy_set():
    # c0..c2 agree (identity), c3 is alone: counts 2, 2, 2, 0 (0 or 1 for c3) -> mean < 2
    src = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [5, 5, 5]])
    dst = src.copy()
    dst[3] = [40.0, -30, 7]
    compat = spatial_compatibility(src, dst, TAU)
    counts = compat.sum(axis=1) - 1
    assert counts[:3].min() >= 2 and counts[3] <= 1
    np.testing.assert_array_equal(structured_filter(src, dst, TAU, mode="count"), [True, True, True, False])
    np.testing.assert_array_equal(structured_filter(src, dst, TAU, mode="coherence"), [True, True, True, False])


def test_compatibility_matches_a_brute_force_loop():
    rng = np.random.default_rng(2)
    src = rng.uniform(0, 20, size=(60, 3))
    dst = src + rng.normal(0, 0.8, size=(60, 3))
    expected = np.zeros((60, 60), dtype=bool)
    for i in range(60):
        for j in range(60):
            change = abs(np.linalg.norm(src[i] - src[j]) - np.linalg.norm(dst[i] - dst[j]))
            expected[i, j] = change < TAU
    compat = spatial_compatibility(src, dst, TAU, CompatibilityCriteria(block_rows=7))
    np.testing.assert_array_equal(compat, expected)
    assert compat.diagonal().all()
    assert 0 < compat.mean() < 1


def test_mean_coherence_equals_the_row_mean_of_c_times_c():
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 20, size=(150, 3))
    dst = src + rng.normal(0, 1.0, size=(150, 3))
    compat = spatial_compatibility(src, dst, TAU)
    coherence = compat.astype(np.float64) @ compat.astype(np.float64)
    np.testing.assert_array_equal(mean_coherence(compat, CompatibilityCriteria(block_rows=16)), coherence.sum(axis=1))
    keep = structured_filter(src, dst, TAU)
    row_means = coherence.mean(axis=1)
    np.testing.assert_array_equal(keep, row_means >= row_means.mean() - 1e-9)


def _far_spread_pairs(seed: int, count: int = 1500):
    """Correspondences on a 600 m map-sized spread (half consistent, half random)."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-300, 300, size=(count, 3)) * [1.0, 1.0, 0.05]
    dst = src + rng.normal(0, 0.5, size=src.shape)
    dst[count // 2:] = rng.uniform(-300, 300, size=(count - count // 2, 3)) * [1.0, 1.0, 0.05]
    return src, dst


@pytest.mark.parametrize("seed", [4, 5, 6, 7, 8])
def test_compatibility_far_from_the_centre_against_float64(seed):
    """The float32 products against float64 distances far from the centre: a handful of
    entries per million of C flipped (module docstring: about 4 in 10^6 at tau = 1 m)."""
    src, dst = _far_spread_pairs(seed)
    exact = np.abs(np.linalg.norm(src[:, None] - src[None], axis=2)
                   - np.linalg.norm(dst[:, None] - dst[None], axis=2)) < TAU
    np.fill_diagonal(exact, True)
    compat = spatial_compatibility(src, dst, TAU)
    assert (compat != exact).sum() <= 40        # of 2.25 million entries
    coherence = exact.astype(np.int64) @ exact.astype(np.int64)
    flipped = (structured_filter(src, dst, TAU) != (coherence.sum(axis=1) * len(src)
                                                     >= coherence.sum())).sum()
    assert flipped <= 2


@pytest.mark.parametrize("seed", [3, 6, 7])
def test_compatibility_is_symmetric_and_the_same_for_every_block_size(seed):
    """Seeds 3, 6 and 7 hold entries whose (i, j) and (j, i) products round differently."""
    src, dst = _far_spread_pairs(seed, count=1000)
    reference = spatial_compatibility(src, dst, TAU, CompatibilityCriteria(block_rows=1000))
    assert (reference == reference.T).all()
    for criteria in (CompatibilityCriteria(), CompatibilityCriteria(block_rows=7),
                     CompatibilityCriteria(block_rows=300, workers=2)):
        np.testing.assert_array_equal(spatial_compatibility(src, dst, TAU, criteria), reference)


@pytest.mark.parametrize("mode", ["coherence", "count"])
def test_threads_and_block_sizes_give_the_same_answer(mode):
    src, dst, _ = outdoor_correspondences(1200, 0.3, [[6.0, 0, 0]], seed=9)
    single = structured_filter(src, dst, TAU, mode, CompatibilityCriteria(block_rows=1200))
    for criteria in (CompatibilityCriteria(block_rows=64, workers=2),
                     CompatibilityCriteria(block_rows=100, workers=3),
                     CompatibilityCriteria(block_rows=1, workers=1)):
        np.testing.assert_array_equal(structured_filter(src, dst, TAU, mode, criteria), single)
    compat = spatial_compatibility(src, dst, TAU, CompatibilityCriteria(block_rows=64, workers=2))
    np.testing.assert_array_equal(compat, spatial_compatibility(src, dst, TAU))
    np.testing.assert_array_equal(mean_coherence(compat, CompatibilityCriteria(workers=2)),
                                  mean_coherence(compat))


@pytest.mark.parametrize("seed", [3, 6, 9])
def test_filter_from_the_upper_blocks_equals_the_full_matrix_rule(seed):
    """structured_filter scores from the upper triangle's blocks alone; the keep mask must be
    the one of the full symmetric C (spatial_compatibility), its totals (mean_coherence) and
    its row sums, for every block size, including entries whose two products round apart."""
    src, dst = _far_spread_pairs(seed, count=900)
    compat = spatial_compatibility(src, dst, TAU)
    coherence = np.rint(mean_coherence(compat)).astype(np.int64)
    others = compat.sum(axis=1).astype(np.int64) - 1
    expected = {"coherence": len(src) * coherence >= coherence.sum(),
                "count": len(src) * others >= others.sum()}
    assert 0 < expected["coherence"].sum() < len(src)
    for mode, keep in expected.items():
        for criteria in (CompatibilityCriteria(), CompatibilityCriteria(block_rows=7),
                         CompatibilityCriteria(block_rows=300, workers=2)):
            np.testing.assert_array_equal(structured_filter(src, dst, TAU, mode, criteria), keep)


def test_concurrent_filters_leave_blas_as_it_was():
    """Several threads inside threaded structured filters at once: BLAS is held to one thread
    while any is inside and is back to its own setting when the last leaves."""
    from concurrent.futures import ThreadPoolExecutor

    from threadpoolctl import threadpool_info

    def blas_threads():
        return sorted(info["num_threads"] for info in threadpool_info()
                      if info["user_api"] == "blas")

    before = blas_threads()
    src, dst, _ = outdoor_correspondences(800, 0.3, [[6.0, 0, 0]], seed=10)
    expected = structured_filter(src, dst, TAU)
    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(lambda _: structured_filter(
            src, dst, TAU, criteria=CompatibilityCriteria(block_rows=50, workers=2)), range(8)))
    for answer in answers:
        np.testing.assert_array_equal(answer, expected)
    assert blas_threads() == before


@pytest.mark.parametrize("field,value", [("block_rows", 0), ("workers", 0), ("workers", 1.5),
                                         ("workers", True), ("workers", None),
                                         ("block_rows", float("nan"))])
def test_compatibility_criteria_rejects_bad_values(field, value):
    with pytest.raises(UppnetError, match=field):
        CompatibilityCriteria(**{field: value})


@pytest.mark.parametrize("count", [4096, 4097])
def test_mean_coherence_is_exact_at_the_float32_limit(count):
    """K = 4096 (float32 products: every total K^2 = 2^24 is still exact) and K = 4097 (float64),
    on the densest matrix, against integer arithmetic; one row cleared to vary the totals."""
    compat = np.ones((count, count), dtype=bool)
    compat[0, 1:] = compat[1:, 0] = False
    degree = compat.sum(axis=0).astype(np.int64)
    expected = compat.astype(np.int64) @ degree
    np.testing.assert_array_equal(mean_coherence(compat), expected)


@pytest.mark.parametrize("mode", ["coherence", "count"])
def test_tiny_sets(mode):
    assert structured_filter(np.zeros((0, 3)), np.zeros((0, 3)), TAU, mode).shape == (0,)
    one = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(structured_filter(one, one + 5, TAU, mode), [True])
    two_src = np.array([[0.0, 0, 0], [3.0, 0, 0]])
    agreeing, disagreeing = two_src + 1.0, np.array([[0.0, 0, 0], [30.0, 0, 0]])
    np.testing.assert_array_equal(structured_filter(two_src, agreeing, TAU, mode), [True, True])
    np.testing.assert_array_equal(structured_filter(two_src, disagreeing, TAU, mode), [True, True])


def brute_force_topk(scores, k, threshold=None):
    picked = []
    for row in range(scores.shape[0]):
        order = np.argsort(-scores[row], kind="stable")[:k]
        for col in order:
            value = scores[row, col]
            if value > -np.inf and (threshold is None or value > threshold):
                picked.append((row, col))
    picked.sort()
    rows = np.array([p[0] for p in picked], dtype=np.int64)
    cols = np.array([p[1] for p in picked], dtype=np.int64)
    return rows, cols


@pytest.mark.parametrize("k,threshold", [(1, None), (3, None), (5, 0.2), (40, None), (7, -np.inf)])
def test_topk_matches_a_brute_force_argsort(k, threshold):
    rng = np.random.default_rng(k)
    scores = rng.normal(size=(25, 30)).astype(np.float32)
    scores[:, 3] = scores[:, 4]            # ties: the lower column wins
    scores[4, :] = 0.5                     # a row of equal values
    scores[6, 10:] = -np.inf               # masked entries are never candidates
    rows, cols, values = topk_candidates(scores, k, threshold)
    expected_rows, expected_cols = brute_force_topk(scores, k, threshold)
    np.testing.assert_array_equal(rows, expected_rows)
    np.testing.assert_array_equal(cols, expected_cols)
    np.testing.assert_array_equal(values, scores[expected_rows, expected_cols])
    assert rows.dtype == np.int64 and cols.dtype == np.int64 and values.dtype == np.float32
    if threshold is None:
        assert np.count_nonzero(rows == 0) == min(k, 30)


def test_topk_empty_and_bad_input():
    rows, cols, values = topk_candidates(np.zeros((0, 5)), 3)
    assert len(rows) == len(cols) == len(values) == 0
    with pytest.raises(UppnetError):
        topk_candidates(np.zeros((3, 3)), 0)
    with pytest.raises(UppnetError):
        topk_candidates(np.zeros(3), 1)
    with pytest.raises(UppnetError):
        topk_candidates(np.full((2, 2), np.nan), 1)
    with pytest.raises(UppnetError):
        structured_filter(np.zeros((3, 3)), np.zeros((3, 3)), TAU, mode="vote")
    with pytest.raises(UppnetError):
        spatial_compatibility(np.zeros((3, 3)), np.zeros((4, 3)), TAU)


@pytest.mark.parametrize("k", [1, 2, 16])
def test_thresholded_topk_of_a_sinkhorn_like_matrix_matches_brute_force(k, monkeypatch):
    """The thresholded route takes only the entries above the threshold (sparse rows, as a
    Sinkhorn output's): the same selection as the brute force, ties above the threshold
    included, and the same as the full-matrix route."""
    rng = np.random.default_rng(10 + k)
    scores = rng.dirichlet(np.full(60, 0.05), size=40)              # (40, 60), rows sum to 1
    scores[3, :] = 0.001
    scores[3, [5, 9, 20]] = 0.3                                       # ties above the threshold
    scores[7, :] = -np.inf                                            # a masked row
    scores[8, 30:] = -np.inf
    rows, cols, values = topk_candidates(scores, k, 0.01)
    expected_rows, expected_cols = brute_force_topk(scores, k, 0.01)
    np.testing.assert_array_equal(rows, expected_rows)
    np.testing.assert_array_equal(cols, expected_cols)
    np.testing.assert_array_equal(values, scores[expected_rows, expected_cols])
    assert 0 < rows.size and np.count_nonzero(rows == 7) == 0
    if k == 2:
        np.testing.assert_array_equal(cols[rows == 3][:2], [5, 9])
    monkeypatch.setattr(correspondences, "SPARSE_TOPK_FACTOR", 0)   # now: the full matrix
    dense = topk_candidates(scores, k, 0.01)
    for sparse_part, dense_part in zip((rows, cols, values), dense):
        np.testing.assert_array_equal(sparse_part, dense_part)
