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

In the exp domain the batch is iterated in groups cropped to how far their valid rows and columns
reach (``SinkhornCriteria.crop_step``; padded patches are mostly padding), which changes no value.
With ``SinkhornCriteria.tolerance`` > 0 the iterations stop once every valid row's marginal is
within that relative error (``iterations`` is then the most); the columns are exact after every
iteration either way. Both save work where patches are mostly padding and converge early; with
a tolerance the probabilities differ from the fixed iteration count by about that tolerance.
The kernel stays float64: the cropped products are small, so float32 would gain little speed
and would move the probabilities by more than the tolerance does.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True)
class SinkhornCriteria:
    """How ``log_sinkhorn`` iterates and evaluates (the iteration count is its own argument: the
    most iterations).

    tolerance: stop early once every valid row's mass is within this relative error of its
        target, i.e. max |log(row sum) - log(mu)| < tolerance after a column update (the change
        the next row update would make; the columns are exact after every iteration). 0 = run
        every iteration (the fixed-count recipe of training and the torch twin).
    exp_domain_max_range: the exp-domain evaluation is used when, in every batch element, the
        valid couplings (scores and slack) span less than this (float64 exp(-x) is a normal
        number for x < 708); 0 = always the log-domain loop. Both give the same iterates.
    crop_step: batch elements are grouped by how far their valid rows and columns reach (rounded
        up to a multiple of this) and each group is iterated on that crop plus the slack row and
        column: rows and columns past the last valid one carry no mass, so the crop changes no
        value. 0 = one group at the full size.
    """

    tolerance: float = 0.0
    exp_domain_max_range: float = 600.0
    crop_step: int = 8

    def __post_init__(self) -> None:
        if not self.tolerance >= 0 or not self.exp_domain_max_range >= 0 or \
                self.crop_step < 0:
            raise UppnetError(f"SinkhornCriteria: every field must be >= 0, got {self}")


def _converged(u: np.ndarray, previous: np.ndarray, row_has_mass: np.ndarray,
               tolerance: float) -> bool:
    """True when tolerance > 0 and every row with mass moved its potential by less than it.
    u, previous: (B, R) row potentials after and before a row update (-inf = no mass); the
    change is the log row-marginal error of the plan before the update."""
    if tolerance <= 0:
        return False
    with np.errstate(invalid="ignore"):
        change = np.where(row_has_mass, np.abs(u - previous), 0.0)
    return not np.any(change >= tolerance)


def _extent(mask: np.ndarray) -> np.ndarray:
    """(B, M) bool -> (B,) int64: 1 + the index of the last True per row (0 when none)."""
    last = mask.shape[1] - np.argmax(mask[:, ::-1], axis=1)
    return np.where(mask.any(axis=1), last, 0).astype(np.int64)


def _crop_groups(row_mask: np.ndarray, col_mask: np.ndarray,
                 step: int) -> list[tuple[np.ndarray, int, int]]:
    """The batch split by valid extent: [(batch indices (b,), rows, cols)], rows / cols = the
    group's extent rounded up to a multiple of ``step`` (at most M / N). step 0: one group."""
    batch, rows, cols = row_mask.shape[0], row_mask.shape[1], col_mask.shape[1]
    if step == 0 or batch == 0:
        return [(np.arange(batch), rows, cols)]
    row_crop = np.minimum(-(-_extent(row_mask) // step) * step, rows)
    col_crop = np.minimum(-(-_extent(col_mask) // step) * step, cols)
    keys = row_crop * (cols + 1) + col_crop
    groups = []
    for key in np.unique(keys):
        members = np.flatnonzero(keys == key)
        groups.append((members, int(key // (cols + 1)), int(key % (cols + 1))))
    return groups


def _exp_domain_potentials(couplings: np.ndarray, log_mu: np.ndarray, log_nu: np.ndarray,
                           iterations: int, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """The potentials (u (B, R), v (B, C), float64) after at most ``iterations`` row/column
    updates (fewer once the row marginals are within ``tolerance``, see SinkhornCriteria),
    evaluated in the exp domain (module docstring).

    couplings (B, R, C) with -inf at invalid entries; log_mu (B, R), log_nu (B, C) the log
    marginals (-inf = no mass).
    """
    couplings = couplings.astype(np.float64, copy=False)
    log_mu = log_mu.astype(np.float64, copy=False)
    log_nu = log_nu.astype(np.float64, copy=False)
    row_has_mass, col_has_mass = np.isfinite(log_mu), np.isfinite(log_nu)
    peak = _finite_max(couplings, axis=(1, 2))                            # (B, 1, 1)
    kernel = np.exp(couplings - peak)                                     # (B, R, C), 0 = invalid
    peak = peak[:, :, 0]                                                  # (B, 1)
    u = np.where(row_has_mass, 0.0, -np.inf)
    v = np.where(col_has_mass, 0.0, -np.inf)
    done = 0
    # masked rows/columns give log(0) and -inf - -inf before np.where drops them
    with np.errstate(divide="ignore", invalid="ignore"):
        while done < int(iterations):
            shift = _finite_max(v, axis=1)                                # (B, 1)
            sums = np.matmul(kernel, np.exp(v - shift)[:, :, None])[:, :, 0]         # (B, R)
            previous = u
            u = np.where(row_has_mass, log_mu - (np.log(sums) + shift + peak), -np.inf)
            shift = _finite_max(u, axis=1)
            sums = np.matmul(np.exp(u - shift)[:, None, :], kernel)[:, 0, :]         # (B, C)
            v = np.where(col_has_mass, log_nu - (np.log(sums) + shift + peak), -np.inf)
            done += 1
            if done > 1 and _converged(u, previous, row_has_mass, tolerance):
                break
    return u, v


def _cropped_potentials(couplings: np.ndarray, log_mu: np.ndarray, log_nu: np.ndarray,
                        row_mask: np.ndarray, col_mask: np.ndarray, iterations: int,
                        criteria: SinkhornCriteria) -> tuple[np.ndarray, np.ndarray]:
    """``_exp_domain_potentials`` per crop group (``_crop_groups``), scattered back to
    u (B, M+1), v (B, N+1) float64 (-inf at the cropped-away rows and columns, which are masked).
    couplings (B, M+1, N+1); row_mask (B, M), col_mask (B, N)."""
    batch, rows, cols = couplings.shape[0], couplings.shape[1] - 1, couplings.shape[2] - 1
    u = np.full((batch, rows + 1), -np.inf)
    v = np.full((batch, cols + 1), -np.inf)
    groups = _crop_groups(row_mask, col_mask, criteria.crop_step)
    if len(groups) == 1 and groups[0][1:] == (rows, cols):               # nothing to crop
        return _exp_domain_potentials(couplings, log_mu, log_nu, iterations, criteria.tolerance)
    for members, row_crop, col_crop in groups:
        row_index = np.r_[np.arange(row_crop), rows]                      # crop + the slack row
        col_index = np.r_[np.arange(col_crop), cols]
        u_group, v_group = _exp_domain_potentials(
            couplings[np.ix_(members, row_index, col_index)], log_mu[np.ix_(members, row_index)],
            log_nu[np.ix_(members, col_index)], iterations, criteria.tolerance)
        u[np.ix_(members, row_index)] = u_group
        v[np.ix_(members, col_index)] = v_group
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
    criteria: SinkhornCriteria = SinkhornCriteria(),
) -> np.ndarray:
    """Log assignment matrices of a batch of score matrices, with a slack row and column.

    scores: (B, M, N) float32 or float64, finite in the valid block (masked entries are ignored).
    slack: the score z written into the appended row and column (a learned scalar).
    iterations: number of (row, column) normalisation pairs, >= 0 (the most, with a tolerance).
    row_mask: (B, M) bool, True = real row; None = all rows valid.
    col_mask: (B, N) bool, True = real column; None = all columns valid.
    criteria: tolerance (early stop), evaluation domain and cropping (``SinkhornCriteria``; the
        default runs every iteration).
    Returns (B, M+1, N+1) of the input dtype: log assignment, normalisation removed (see the module
    docstring); -inf for every entry of a masked row or column.
    """
    scores = _validated_scores(scores, slack, iterations)
    dtype = scores.dtype
    batch, rows, cols = scores.shape
    row_mask = _validated_mask(row_mask, (batch, rows), "row_mask")
    col_mask = _validated_mask(col_mask, (batch, cols), "col_mask")
    couplings, entry_valid = _augmented_couplings(scores, slack, row_mask, col_mask)
    log_mu, log_nu, log_norm = _log_marginals(row_mask, col_mask, dtype)

    span = _coupling_range(couplings, entry_valid) if couplings.size else np.inf
    if span < criteria.exp_domain_max_range:
        u, v = _cropped_potentials(couplings, log_mu, log_nu, row_mask, col_mask, iterations,
                                   criteria)
        log_assignment = (couplings.astype(np.float64) + u[:, :, None] + v[:, None, :]
                          - log_norm[:, None, None])
        return np.where(entry_valid, log_assignment, -np.inf).astype(dtype, copy=False)

    u, v = _log_domain_potentials(couplings, log_mu, log_nu, iterations, criteria.tolerance)
    log_assignment = couplings + u[:, :, None] + v[:, None, :] - log_norm.astype(dtype)[:, None, None]
    return np.where(entry_valid, log_assignment, -np.inf).astype(dtype, copy=False)


def _validated_scores(scores: np.ndarray, slack: float, iterations: int) -> np.ndarray:
    """``scores`` as an array, after checking the arguments of ``log_sinkhorn``."""
    scores = np.asarray(scores)
    if scores.ndim != 3:
        raise UppnetError(f"log_sinkhorn: scores must be (B, M, N), got shape {scores.shape}")
    if scores.dtype not in (np.float32, np.float64):
        raise UppnetError(f"log_sinkhorn: scores must be float32 or float64, got {scores.dtype}")
    if int(iterations) != iterations or iterations < 0:
        raise UppnetError(f"log_sinkhorn: iterations must be a non-negative integer, got {iterations}")
    if not np.isfinite(slack):
        raise UppnetError(f"log_sinkhorn: slack score must be finite, got {slack}")
    return scores


def _augmented_couplings(scores: np.ndarray, slack: float, row_mask: np.ndarray,
                         col_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scores (B, M, N) with the slack row and column appended: couplings (B, M+1, N+1) of
    the scores' dtype, -inf outside the valid entries, and that validity (B, M+1, N+1) bool."""
    dtype = scores.dtype
    batch, rows, cols = scores.shape
    # Augmented validity: the slack row and column always take part (their mass may still be 0).
    row_valid = np.concatenate([row_mask, np.ones((batch, 1), dtype=bool)], axis=1)  # (B, M+1)
    col_valid = np.concatenate([col_mask, np.ones((batch, 1), dtype=bool)], axis=1)  # (B, N+1)
    entry_valid = row_valid[:, :, None] & col_valid[:, None, :]                      # (B, M+1, N+1)

    couplings = np.full((batch, rows + 1, cols + 1), slack, dtype=dtype)
    couplings[:, :rows, :cols] = scores
    couplings = np.where(entry_valid, couplings, -np.inf).astype(dtype, copy=False)
    if not np.all(np.isfinite(couplings[entry_valid])):
        raise UppnetError("log_sinkhorn: scores hold NaN or inf in the valid (unmasked) block")
    return couplings, entry_valid


def _log_marginals(row_mask: np.ndarray, col_mask: np.ndarray,
                   dtype: np.dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The log marginals of the augmented problem (module docstring): log_mu (B, M+1) and
    log_nu (B, N+1) of ``dtype`` (-inf = zero mass), and log_norm (B,) float64, log 1/(m+n)."""
    valid_rows = row_mask.sum(axis=1).astype(np.float64)  # (B,) m
    valid_cols = col_mask.sum(axis=1).astype(np.float64)  # (B,) n
    total = valid_rows + valid_cols
    log_norm = -np.log(np.where(total > 0, total, 1.0))   # (B,) log 1/(m+n); 0 when nothing is valid
    with np.errstate(divide="ignore"):
        log_mu = np.where(row_mask, log_norm[:, None], -np.inf)            # (B, M)
        log_mu = np.concatenate([log_mu, (np.log(valid_cols) + log_norm)[:, None]], axis=1)
        log_nu = np.where(col_mask, log_norm[:, None], -np.inf)            # (B, N)
        log_nu = np.concatenate([log_nu, (np.log(valid_rows) + log_norm)[:, None]], axis=1)
    return log_mu.astype(dtype), log_nu.astype(dtype), log_norm


def _log_domain_potentials(couplings: np.ndarray, log_mu: np.ndarray, log_nu: np.ndarray,
                           iterations: int, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """The potentials (u (B, M+1), v (B, N+1), of the couplings' dtype) after at most
    ``iterations`` row/column updates (fewer once the row marginals are within ``tolerance``),
    by the plain stable log-domain loop (``_logsumexp_of_sum``)."""
    dtype = couplings.dtype
    row_has_mass = np.isfinite(log_mu)
    col_has_mass = np.isfinite(log_nu)
    u = np.where(row_has_mass, 0.0, -np.inf).astype(dtype)  # (B, M+1) row potentials
    v = np.where(col_has_mass, 0.0, -np.inf).astype(dtype)  # (B, N+1) column potentials
    buffer = np.empty_like(couplings)
    for done in range(int(iterations)):
        row_lse = _logsumexp_of_sum(couplings, v[:, None, :], 2, buffer)
        previous = u
        u = np.where(row_has_mass, log_mu - np.where(row_has_mass, row_lse, 0.0), -np.inf).astype(dtype)
        col_lse = _logsumexp_of_sum(couplings, u[:, :, None], 1, buffer)
        v = np.where(col_has_mass, log_nu - np.where(col_has_mass, col_lse, 0.0), -np.inf).astype(dtype)
        if done > 0 and _converged(u, previous, row_has_mass, tolerance):
            break
    return u, v


def _coupling_range(couplings: np.ndarray, entry_valid: np.ndarray) -> float:
    """Largest (max - min) of the valid couplings over the batch elements (0 without any)."""
    valid_any = entry_valid.any(axis=(1, 2))
    if not valid_any.any():
        return 0.0
    high = np.max(np.where(entry_valid, couplings, -np.inf), axis=(1, 2))
    low = np.min(np.where(entry_valid, couplings, np.inf), axis=(1, 2))
    return float(np.max((high - low)[valid_any]))
