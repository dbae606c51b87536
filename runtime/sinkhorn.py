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

Two evaluations of the same iterates:

* exp domain (used when the valid couplings of every batch element span less than
  ``exp_domain_max_range``): with g the largest valid coupling of a batch element, the kernel
  K = exp(couplings - g) is computed once in float64 (every valid entry >= exp(-range), so no
  valid entry underflows), and each log-sum-exp of an iteration becomes a batched matrix-vector
  product: lse_j(c_ij + v_j) = g + max(v) + log(sum_j K_ij exp(v_j - max(v))). The largest
  factor exp(v_j - max v) is 1 and every valid row/column holds it, so the sums never underflow;
  the potentials u, v stay in log form, so these are the log-domain updates computed differently
  (no exp per entry and iteration).
* log domain: the plain stable loop (``_logsumexp_of_sum``), in the input dtype, for wider
  score ranges.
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


def _finite_max(values: np.ndarray, axis: int | tuple[int, ...]) -> np.ndarray:
    """max over ``axis`` (keepdims) of values that may hold -inf; 0 where every entry is -inf."""
    peak = np.max(values, axis=axis, keepdims=True)
    return np.where(np.isfinite(peak), peak, 0.0)


def _exp_domain_potentials(couplings: np.ndarray, log_mu: np.ndarray, log_nu: np.ndarray,
                           iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """The potentials (u (B, M+1), v (B, N+1), float64) after ``iterations`` row/column updates,
    evaluated in the exp domain (module docstring). couplings (B, M+1, N+1) with -inf at
    invalid entries; log_mu, log_nu the log marginals (-inf = no mass)."""
    couplings = couplings.astype(np.float64, copy=False)
    log_mu = log_mu.astype(np.float64, copy=False)
    log_nu = log_nu.astype(np.float64, copy=False)
    row_has_mass, col_has_mass = np.isfinite(log_mu), np.isfinite(log_nu)
    peak = _finite_max(couplings, axis=(1, 2))                            # (B, 1, 1)
    kernel = np.exp(couplings - peak)                                     # (B, M+1, N+1), 0 = invalid
    peak = peak[:, :, 0]                                                  # (B, 1)
    u = np.where(row_has_mass, 0.0, -np.inf)
    v = np.where(col_has_mass, 0.0, -np.inf)
    # masked rows/columns give log(0) and -inf - -inf before np.where drops them
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(int(iterations)):
            shift = _finite_max(v, axis=1)                                # (B, 1)
            sums = np.matmul(kernel, np.exp(v - shift)[:, :, None])[:, :, 0]         # (B, M+1)
            u = np.where(row_has_mass, log_mu - (np.log(sums) + shift + peak), -np.inf)
            shift = _finite_max(u, axis=1)
            sums = np.matmul(np.exp(u - shift)[:, None, :], kernel)[:, 0, :]         # (B, N+1)
            v = np.where(col_has_mass, log_nu - (np.log(sums) + shift + peak), -np.inf)
    return u, v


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
    exp_domain_max_range: float = 600.0,
) -> np.ndarray:
    """Log assignment matrices of a batch of score matrices, with a slack row and column.

    scores: (B, M, N) float32 or float64, finite in the valid block (masked entries are ignored).
    slack: the score z written into the appended row and column (a learned scalar).
    iterations: number of (row, column) normalisation pairs, >= 0.
    row_mask: (B, M) bool, True = real row; None = all rows valid.
    col_mask: (B, N) bool, True = real column; None = all columns valid.
    exp_domain_max_range: the exp-domain evaluation is used when, in every batch element, the
        valid couplings (scores and slack) span less than this (float64 exp(-x) is a normal
        number for x < 708); 0 = always the log-domain loop. Both give the same iterates.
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

    if couplings.size and _coupling_range(couplings, entry_valid) < exp_domain_max_range:
        u, v = _exp_domain_potentials(couplings, log_mu, log_nu, iterations)
        log_assignment = (couplings.astype(np.float64) + u[:, :, None] + v[:, None, :]
                          - log_norm[:, None, None])
        return np.where(entry_valid, log_assignment, -np.inf).astype(dtype, copy=False)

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


def _coupling_range(couplings: np.ndarray, entry_valid: np.ndarray) -> float:
    """Largest (max - min) of the valid couplings over the batch elements (0 without any)."""
    valid_any = entry_valid.any(axis=(1, 2))
    if not valid_any.any():
        return 0.0
    high = np.max(np.where(entry_valid, couplings, -np.inf), axis=(1, 2))
    low = np.min(np.where(entry_valid, couplings, np.inf), axis=(1, 2))
    return float(np.max((high - low)[valid_any]))
