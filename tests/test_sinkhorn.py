"""log_sinkhorn: marginals, float32 against an independent float64 loop reference, masks."""

import math

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.sinkhorn import SinkhornCriteria, log_sinkhorn, masked_logsumexp

SLACK = 0.7
ITERATIONS = 100


def reference_log_sinkhorn(scores: np.ndarray, slack: float, iterations: int) -> np.ndarray:
    """Plain-loop float64 log Sinkhorn of one (M, N) matrix, no masks (SuperGlue's recipe)."""
    rows, cols = scores.shape
    couplings = [[float(scores[i][j]) if i < rows and j < cols else slack for j in range(cols + 1)]
                 for i in range(rows + 1)]
    norm = -math.log(rows + cols)
    log_mu = [norm] * rows + [math.log(cols) + norm]
    log_nu = [norm] * cols + [math.log(rows) + norm]
    u = [0.0] * (rows + 1)
    v = [0.0] * (cols + 1)

    def lse(values):
        top = max(values)
        return top + math.log(sum(math.exp(x - top) for x in values))

    for _ in range(iterations):
        u = [log_mu[i] - lse([couplings[i][j] + v[j] for j in range(cols + 1)]) for i in range(rows + 1)]
        v = [log_nu[j] - lse([couplings[i][j] + u[i] for i in range(rows + 1)]) for j in range(cols + 1)]
    return np.array([[couplings[i][j] + u[i] + v[j] - norm for j in range(cols + 1)] for i in range(rows + 1)])


@pytest.fixture
def batch_scores() -> np.ndarray:
    rng = np.random.default_rng(7)
    return rng.normal(scale=1.5, size=(3, 12, 9))


def test_marginals_match_the_superglue_definition(batch_scores):
    log_assignment = log_sinkhorn(batch_scores, SLACK, ITERATIONS)
    assert log_assignment.shape == (3, 13, 10)
    assert log_assignment.dtype == np.float64
    assignment = np.exp(log_assignment)
    rows, cols = batch_scores.shape[1:]
    np.testing.assert_allclose(assignment[:, :rows].sum(axis=2), 1.0, atol=1e-5)   # valid rows
    np.testing.assert_allclose(assignment[:, :, :cols].sum(axis=1), 1.0, atol=1e-5)  # valid cols
    np.testing.assert_allclose(assignment[:, rows].sum(axis=1), cols, atol=1e-5)      # slack row
    np.testing.assert_allclose(assignment[:, :, cols].sum(axis=1), rows, atol=1e-5)   # slack col


def test_float32_matches_an_independent_float64_loop(batch_scores):
    log_assignment = log_sinkhorn(batch_scores.astype(np.float32), SLACK, ITERATIONS)
    assert log_assignment.dtype == np.float32
    for b in range(len(batch_scores)):
        expected = reference_log_sinkhorn(batch_scores[b], SLACK, ITERATIONS)
        np.testing.assert_allclose(log_assignment[b], expected, atol=1e-5, rtol=0)


def test_float64_matches_the_loop_tightly(batch_scores):
    log_assignment = log_sinkhorn(batch_scores[:1], SLACK, 7)
    np.testing.assert_allclose(log_assignment[0], reference_log_sinkhorn(batch_scores[0], SLACK, 7),
                               atol=1e-12, rtol=0)


def test_padding_gives_minus_inf_and_leaves_the_valid_block_unchanged():
    rng = np.random.default_rng(11)
    sizes = [(5, 8), (9, 3), (1, 1)]
    padded = rng.normal(size=(3, 9, 8))
    row_mask = np.zeros((3, 9), dtype=bool)
    col_mask = np.zeros((3, 8), dtype=bool)
    for b, (m, n) in enumerate(sizes):
        row_mask[b, :m] = True
        col_mask[b, :n] = True
    padding = ~(row_mask[:, :, None] & col_mask[:, None, :])
    padded[padding] = rng.normal(scale=1e3, size=int(padding.sum()))  # garbage that must not matter
    result = log_sinkhorn(padded, SLACK, ITERATIONS, row_mask=row_mask, col_mask=col_mask)
    for b, (m, n) in enumerate(sizes):
        alone = log_sinkhorn(padded[b:b + 1, :m, :n], SLACK, ITERATIONS)[0]
        valid_rows = np.r_[np.arange(m), 9]
        valid_cols = np.r_[np.arange(n), 8]
        np.testing.assert_allclose(result[b][np.ix_(valid_rows, valid_cols)], alone, atol=1e-12, rtol=0)
        assert np.all(result[b, m:9] == -np.inf)
        assert np.all(result[b, :, n:8] == -np.inf)
        assignment = np.exp(result[b])
        np.testing.assert_allclose(assignment[:m].sum(axis=1), 1.0, atol=1e-5)
        np.testing.assert_allclose(assignment[9].sum(), n, atol=1e-5)
        np.testing.assert_allclose(assignment[:, 8].sum(), m, atol=1e-5)


def test_no_valid_columns_sends_every_row_to_the_slack_column():
    scores = np.zeros((1, 4, 3), dtype=np.float32)
    result = log_sinkhorn(scores, SLACK, 10, col_mask=np.zeros((1, 3), dtype=bool))
    assignment = np.exp(result[0])
    np.testing.assert_allclose(assignment[:4, 3], 1.0, atol=1e-6)
    assert np.all(result[0, 4] == -np.inf)       # slack row has mass #valid cols = 0
    assert np.all(result[0, :, :3] == -np.inf)
    assert not np.isnan(result).any()


def test_everything_masked_is_all_minus_inf_without_nan():
    result = log_sinkhorn(np.zeros((2, 3, 3)), SLACK, 5, row_mask=np.zeros((2, 3), bool),
                          col_mask=np.zeros((2, 3), bool))
    assert np.all(result == -np.inf)


def test_masked_logsumexp_is_stable_and_handles_all_minus_inf():
    values = np.array([[1000.0, 1000.0, -np.inf], [-np.inf, -np.inf, -np.inf]], dtype=np.float32)
    result = masked_logsumexp(values, axis=1)
    assert result.dtype == np.float32
    np.testing.assert_allclose(result[0], 1000.0 + math.log(2.0), rtol=1e-6)
    assert result[1] == -np.inf


def test_bad_input_raises_uppnet_error():
    with pytest.raises(UppnetError):
        log_sinkhorn(np.zeros((3, 3)), SLACK, 5)
    with pytest.raises(UppnetError):
        log_sinkhorn(np.zeros((1, 3, 3), dtype=np.int64), SLACK, 5)
    with pytest.raises(UppnetError):
        log_sinkhorn(np.full((1, 2, 2), np.nan), SLACK, 5)
    with pytest.raises(UppnetError):
        log_sinkhorn(np.zeros((1, 2, 2)), SLACK, 5, row_mask=np.ones((1, 3), dtype=bool))


@pytest.mark.parametrize("dtype,scale", [(np.float64, 1.5), (np.float64, 40.0), (np.float32, 3.0)])
def test_exp_domain_and_log_domain_give_the_same_result(dtype, scale):
    """The exp-domain evaluation (narrow score ranges) against the float64 log-domain loop
    (forced by exp_domain_max_range=0), with row and column masks, a batch element without
    valid rows, one without valid columns, and without masks: within 1e-6 (float32 output:
    1e-6 relative, its own rounding)."""
    rng = np.random.default_rng(5)
    scores = (rng.normal(size=(6, 17, 11)) * scale).astype(dtype)
    row_mask = rng.random((6, 17)) > 0.3
    col_mask = rng.random((6, 11)) > 0.3
    row_mask[4] = False                      # no valid rows: the slack column has no mass
    col_mask[5] = False                      # no valid columns: every row goes to the slack
    for masks in ((row_mask, col_mask), (None, None)):
        fast = log_sinkhorn(scores, SLACK, ITERATIONS, *masks)
        slow = log_sinkhorn(scores.astype(np.float64), SLACK, ITERATIONS, *masks,
                            criteria=SinkhornCriteria(exp_domain_max_range=0.0))
        assert fast.dtype == dtype
        finite = np.isfinite(slow)
        np.testing.assert_array_equal(np.isfinite(fast), finite)
        assert not np.isnan(fast).any()
        difference = np.abs(fast[finite].astype(np.float64) - slow[finite])
        allowed = 1e-6 * (1.0 if dtype == np.float64 else np.maximum(1.0, np.abs(slow[finite])))
        assert np.all(difference < allowed)


def test_wide_score_ranges_use_the_log_domain_and_stay_finite():
    """Scores spanning 2,000 (beyond float64 exp) still give a proper assignment."""
    rng = np.random.default_rng(9)
    scores = rng.normal(size=(2, 8, 6)) * 500.0
    result = log_sinkhorn(scores, SLACK, ITERATIONS)
    assert np.all(np.isfinite(result))
    np.testing.assert_allclose(np.exp(result)[:, :, :6].sum(axis=1), 1.0, atol=1e-5)


def _patch_like_batch(seed: int, batch: int = 40, size: int = 32):
    """Point-patch-like scores (B, 32, 32) with prefix masks of 1..32 valid rows / columns."""
    rng = np.random.default_rng(seed)
    scores = rng.normal(scale=2.0, size=(batch, size, size)).astype(np.float32)
    rows = rng.integers(1, size + 1, batch)
    cols = rng.integers(1, size + 1, batch)
    row_mask = np.arange(size)[None] < rows[:, None]
    col_mask = np.arange(size)[None] < cols[:, None]
    return scores, row_mask, col_mask


@pytest.mark.parametrize("step", [1, 3, 8, 32])
def test_cropping_changes_no_value(step):
    """Cropped groups give the full-size iterates: prefix masks (patches) and scattered masks."""
    scores, row_mask, col_mask = _patch_like_batch(1)
    scattered = np.random.default_rng(2).random(row_mask.shape) > 0.4
    for rows in (row_mask, scattered):
        full = log_sinkhorn(scores.astype(np.float64), SLACK, ITERATIONS, rows, col_mask,
                            criteria=SinkhornCriteria(crop_step=0))
        cropped = log_sinkhorn(scores.astype(np.float64), SLACK, ITERATIONS, rows, col_mask,
                               criteria=SinkhornCriteria(crop_step=step))
        np.testing.assert_array_equal(np.isfinite(cropped), np.isfinite(full))
        finite = np.isfinite(full)
        np.testing.assert_allclose(cropped[finite], full[finite], rtol=0, atol=1e-12)


@pytest.mark.parametrize("evaluation", ["exp", "log"])
def test_tolerance_matches_the_fixed_count_within_a_bound(evaluation):
    """Stopping at tolerance 1e-5 (at most 100 iterations) gives probabilities within 1e-4 of
    100 fixed iterations, after far fewer iterations; the columns stay exact."""
    scores, row_mask, col_mask = _patch_like_batch(3)
    domain = 600.0 if evaluation == "exp" else 0.0
    fixed = log_sinkhorn(scores, SLACK, ITERATIONS, row_mask, col_mask,
                         criteria=SinkhornCriteria(exp_domain_max_range=domain))
    early = log_sinkhorn(scores, SLACK, ITERATIONS, row_mask, col_mask,
                         criteria=SinkhornCriteria(tolerance=1e-5, exp_domain_max_range=domain))
    np.testing.assert_array_equal(np.isfinite(early), np.isfinite(fixed))
    difference = np.abs(np.exp(early.astype(np.float64)) - np.exp(fixed.astype(np.float64)))
    assert difference.max() < 1e-4
    columns = np.exp(early.astype(np.float64))[:, :, :-1].sum(axis=1)      # slack row included
    np.testing.assert_allclose(columns[col_mask], 1.0, atol=1e-5)

    # one group (no cropping): the early stop is exactly some fixed count, far below 100
    one_group = log_sinkhorn(scores, SLACK, ITERATIONS, row_mask, col_mask,
                             criteria=SinkhornCriteria(tolerance=1e-5, crop_step=0,
                                                       exp_domain_max_range=domain))
    stopped_at = [count for count in range(1, ITERATIONS // 2) if np.array_equal(
        log_sinkhorn(scores, SLACK, count, row_mask, col_mask,
                     criteria=SinkhornCriteria(crop_step=0, exp_domain_max_range=domain)),
        one_group)]
    assert len(stopped_at) == 1


def test_bad_criteria_raise_uppnet_error():
    with pytest.raises(UppnetError):
        SinkhornCriteria(tolerance=-1.0)
    with pytest.raises(UppnetError):
        SinkhornCriteria(crop_step=-1)
