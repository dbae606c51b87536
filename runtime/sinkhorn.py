"""Log-domain Sinkhorn with a slack row and column (SuperGlue / CoFiNet optimal transport).

A score matrix S (M x N) is augmented with one slack ("dustbin") row and one slack column, all
filled with the same slack score z, and the entropic optimal transport problem on the augmented
(M+1) x (N+1) matrix is solved by alternating row and column normalisations in log space.

Marginals (per batch element, with m valid rows and n valid columns):
    each valid row     mass 1          slack row     mass n
    each valid column  mass 1          slack column  mass m
    invalid rows / columns (masked out) mass 0
all divided by (m + n) so the transport plan sums to one. The returned log assignment has that
normalisation removed again, so exp(result) has valid rows summing to 1 (slack column included),
valid columns summing to 1 (slack row included), a slack row summing to n and a slack column
summing to m (both at convergence; after the last iteration the column sums are exact and the row
sums are as converged as ``iterations`` allow).

Entries of masked rows and columns, including their slack entries, are -inf in the result.
"""

from __future__ import annotations

import numpy as np

from uppnet_runtime.errors import UppnetError


def masked_logsumexp(values: np.ndarray, axis: int) -> np.ndarray:
    """log(sum(exp(values))) along ``axis``, stable, and -inf (without warnings) where every entry is -inf.

    values: any shape, float32 or float64, may hold -inf (never +inf or NaN).
    Returns an array of the same dtype with ``axis`` removed.
    """
    peak = np.max(values, axis=axis, keepdims=True)
    peak = np.where(np.isfinite(peak), peak, 0.0).astype(values.dtype, copy=False)
    total = np.sum(np.exp(values - peak), axis=axis)
    with np.errstate(divide="ignore"):
        return np.log(total) + np.squeeze(peak, axis=axis)


def _logsumexp_of_sum(couplings: np.ndarray, potentials: np.ndarray, axis: int,
                      buffer: np.ndarray) -> np.ndarray:
    """masked_logsumexp(couplings + potentials, axis) with ``buffer`` (couplings' shape and dtype)
    as the only large temporary. potentials broadcast against couplings (keepdims layout)."""
    np.add(couplings, potentials, out=buffer)
    peak = np.max(buffer, axis=axis, keepdims=True)
    peak = np.where(np.isfinite(peak), peak, 0.0).astype(buffer.dtype, copy=False)
    np.subtract(buffer, peak, out=buffer)
    np.exp(buffer, out=buffer)
    total = np.sum(buffer, axis=axis)
    with np.errstate(divide="ignore"):
        return np.log(total) + np.squeeze(peak, axis=axis)


def _validated_mask(mask: np.ndarray | None, shape: tuple[int, int], name: str) -> np.ndarray:
    if mask is None:
        return np.ones(shape, dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != shape:
        raise UppnetError(f"log_sinkhorn: {name} has shape {mask.shape}, expected {shape}")
    if mask.dtype != bool:
        raise UppnetError(f"log_sinkhorn: {name} must be a bool array, got {mask.dtype}")
    return mask


def log_sinkhorn(
    scores: np.ndarray,
    slack: float,
    iterations: int,
    row_mask: np.ndarray | None = None,
    col_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Log assignment matrices of a batch of score matrices, with a slack row and column.

    scores: (B, M, N) float32 or float64, finite in the valid block (masked entries are ignored).
    slack: the score z written into the appended row and column (a learned scalar).
    iterations: number of (row, column) normalisation pairs, >= 0.
    row_mask: (B, M) bool, True = real row; None = all rows valid.
    col_mask: (B, N) bool, True = real column; None = all columns valid.
    Returns (B, M+1, N+1) of the input dtype: log assignment, normalisation removed (see the module
    docstring); -inf for every entry of a masked row or column.
    """
    scores = np.asarray(scores)
    if scores.ndim != 3:
        raise UppnetError(f"log_sinkhorn: scores must be (B, M, N), got shape {scores.shape}")
    if scores.dtype not in (np.float32, np.float64):
        raise UppnetError(f"log_sinkhorn: scores must be float32 or float64, got {scores.dtype}")
    if int(iterations) != iterations or iterations < 0:
        raise UppnetError(f"log_sinkhorn: iterations must be a non-negative integer, got {iterations}")
    if not np.isfinite(slack):
        raise UppnetError(f"log_sinkhorn: slack score must be finite, got {slack}")
    dtype = scores.dtype
    batch, rows, cols = scores.shape
    row_mask = _validated_mask(row_mask, (batch, rows), "row_mask")
    col_mask = _validated_mask(col_mask, (batch, cols), "col_mask")

    # Augmented validity: the slack row and column always take part (their mass may still be 0).
    row_valid = np.concatenate([row_mask, np.ones((batch, 1), dtype=bool)], axis=1)  # (B, M+1)
    col_valid = np.concatenate([col_mask, np.ones((batch, 1), dtype=bool)], axis=1)  # (B, N+1)
    entry_valid = row_valid[:, :, None] & col_valid[:, None, :]                      # (B, M+1, N+1)

    couplings = np.full((batch, rows + 1, cols + 1), slack, dtype=dtype)
    couplings[:, :rows, :cols] = scores
    couplings = np.where(entry_valid, couplings, -np.inf).astype(dtype, copy=False)
    if not np.all(np.isfinite(couplings[entry_valid])):
        raise UppnetError("log_sinkhorn: scores hold NaN or inf in the valid (unmasked) block")

    valid_rows = row_mask.sum(axis=1).astype(np.float64)  # (B,) m
    valid_cols = col_mask.sum(axis=1).astype(np.float64)  # (B,) n
    total = valid_rows + valid_cols
    log_norm = -np.log(np.where(total > 0, total, 1.0))   # (B,) log 1/(m+n); 0 when nothing is valid
    with np.errstate(divide="ignore"):
        log_mu = np.where(row_mask, log_norm[:, None], -np.inf)            # (B, M)
        log_mu = np.concatenate([log_mu, (np.log(valid_cols) + log_norm)[:, None]], axis=1)
        log_nu = np.where(col_mask, log_norm[:, None], -np.inf)            # (B, N)
        log_nu = np.concatenate([log_nu, (np.log(valid_rows) + log_norm)[:, None]], axis=1)
    log_mu = log_mu.astype(dtype)  # (B, M+1); -inf = zero mass
    log_nu = log_nu.astype(dtype)  # (B, N+1)
    row_has_mass = np.isfinite(log_mu)
    col_has_mass = np.isfinite(log_nu)

    u = np.where(row_has_mass, 0.0, -np.inf).astype(dtype)  # (B, M+1) row potentials
    v = np.where(col_has_mass, 0.0, -np.inf).astype(dtype)  # (B, N+1) column potentials
    buffer = np.empty_like(couplings)
    for _ in range(int(iterations)):
        row_lse = _logsumexp_of_sum(couplings, v[:, None, :], 2, buffer)
        u = np.where(row_has_mass, log_mu - np.where(row_has_mass, row_lse, 0.0), -np.inf).astype(dtype)
        col_lse = _logsumexp_of_sum(couplings, u[:, :, None], 1, buffer)
        v = np.where(col_has_mass, log_nu - np.where(col_has_mass, col_lse, 0.0), -np.inf).astype(dtype)

    log_assignment = couplings + u[:, :, None] + v[:, None, :] - log_norm.astype(dtype)[:, None, None]
    return np.where(entry_valid, log_assignment, -np.inf).astype(dtype, copy=False)
