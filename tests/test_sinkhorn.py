"""log_sinkhorn: marginals, float32 against an independent float64 loop reference, masks."""

import math

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.sinkhorn import log_sinkhorn, masked_logsumexp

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
