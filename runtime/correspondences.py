"""Correspondence candidates and structured matching (paper Sec. 3.4 and appendix).

Candidates come from a score or probability matrix by top-k per row (the paper's KNN search),
optionally thresholded. Structured matching then rejects candidates that violate spatial
compatibility: two correspondences (p_i, q_i) and (p_j, q_j) are compatible when
|d(p_i, p_j) - d(q_i, q_j)| < tau. Two scores are available:

* ``"coherence"`` (the paper's choice): coherence = C @ C, entry (i, j) = how many correspondences
  are compatible with both i and j; each correspondence is scored by its mean coherence (mean of
  its row of C @ C).
* ``"count"`` (the paper's ablation): the number of other correspondences compatible with it.

A correspondence is kept when its score is at least the mean score over all correspondences.

Memory and speed: the (K, K) compatibility matrix is stored as bool (K = 5,000: 25 MB) and built
in row blocks (``CompatibilityCriteria``), so the float temporaries stay at ``block x K``. Each
block's squared distances come from one matrix product of augmented float32 coordinates, centred
on their mean: [-2p, |p|^2, 1] . [q, 1, |q|^2] = |p - q|^2, cheaper than two float64 ``cdist``
calls (``benchmarks/bench_core.py``'s structured-filter rows time both). Its rounding error is
largest for short distances between points far from the centre and grows with that distance; it
flips only the rare entries of C whose length change lies that close to tau (docs/design.md,
"Measurements behind runtime defaults"). Only the blocks on and right of the diagonal are
computed and the rest is their transpose (inside a diagonal block, its upper triangle's), so C is
exactly symmetric and the same for every block size. Blocks run on ``workers`` threads (NumPy
releases the GIL; BLAS is held to one thread meanwhile through threadpoolctl, a process-wide
setting, or two thread pools would oversubscribe the cores).
The mean coherence is computed without forming C @ C: mean_j (C @ C)_ij = (1/K) sum_l C_il * deg_l
with deg = the column sums of C, which is the same number, exact in integer arithmetic, and
O(K^2) instead of O(K^3) (float32 products up to K = 4,096, where every partial sum is still an
exact float32 integer). ``structured_filter`` goes further and never forms C: with U its upper
triangle, deg = U's row sums + column sums - 1 and C @ deg = U @ deg + U^T @ deg - deg, so only
the blocks on and right of the diagonal are computed, once, and no transposed copy is made
(at K = 4,096, 1 thread: about 50 -> 26 ms).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Callable

import numpy as np

from uppnet_runtime.blas_threads import SingleThreadedBlas
from uppnet_runtime.errors import UppnetError

STRUCTURED_MODES = ("coherence", "count")
FLOAT32_EXACT_INTEGERS = 2 ** 24  # float32 represents every integer up to this exactly
# with a threshold, the top-k of the entries above it alone, when they are at most this many per
# row and k (a Sinkhorn output above 0.01 holds at most 100 per row): one pass and a small sort
# instead of a partition, two comparisons and a cumulative sum over the whole matrix
SPARSE_TOPK_FACTOR = 4


def topk_candidates(
    scores: np.ndarray, k: int, threshold: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k highest entries of every row of a score matrix.

    scores: (M, N) float (scores, log probabilities or probabilities). Entries equal to -inf
        (masked entries of a log assignment) are never returned; NaN is rejected.
    k: candidates per row, >= 1 (a row with fewer than k finite entries gives all of them).
    threshold: when given, only entries with value > threshold are kept.
    Returns (rows (K,) int64, cols (K,) int64, values (K,) of the input dtype), ordered by row, then
    column. Ties at the k-th value go to the lower column index, so the selection is deterministic.
    """
    scores = np.asarray(scores)
    if scores.ndim != 2:
        raise UppnetError(f"topk_candidates: scores must be (M, N), got shape {scores.shape}")
    if int(k) != k or k < 1:
        raise UppnetError(f"topk_candidates: k must be a positive integer, got {k}")
    if np.isnan(scores).any():
        raise UppnetError("topk_candidates: scores hold NaN")
    num_rows, num_cols = scores.shape
    if num_rows == 0 or num_cols == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, scores.dtype)
    k = min(int(k), num_cols)
    if threshold is not None:
        rows, cols = np.nonzero(scores > threshold)                                  # (C,)
        if rows.size <= SPARSE_TOPK_FACTOR * num_rows * k:
            return _topk_of_entries(scores, rows, cols, k)

    # k-th largest value of each row, then: everything above it, plus the first ties at it.
    kth_value = np.partition(scores, num_cols - k, axis=1)[:, num_cols - k]        # (M,)
    above = scores > kth_value[:, None]
    missing = k - above.sum(axis=1)                                                # (M,) >= 1
    at_kth = scores == kth_value[:, None]
    selected = above | (at_kth & (np.cumsum(at_kth, axis=1) <= missing[:, None]))
    selected &= scores > -np.inf
    if threshold is not None:
        selected &= scores > threshold
    rows, cols = np.nonzero(selected)
    return rows.astype(np.int64), cols.astype(np.int64), scores[rows, cols]


def _topk_of_entries(scores: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                     k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``topk_candidates`` when only the entries (rows, cols) (row-major order) pass the
    threshold: every entry above it beats every entry below, so a row's top k above it are its
    top k among these entries, ties to the lower column (sorted by value within the rows that
    hold more than k of them; the other rows keep all theirs)."""
    values = scores[rows, cols]
    counts = np.bincount(rows, minlength=scores.shape[0])
    crowded = np.flatnonzero((counts > k)[rows])                 # entries of rows with > k
    if crowded.size:
        order = crowded[np.lexsort((cols[crowded], -values[crowded].astype(np.float64),
                                    rows[crowded]))]                # row, value down, column
        row_counts = counts[counts > k]
        rank = np.arange(order.size) - np.repeat(np.cumsum(row_counts) - row_counts, row_counts)
        keep = np.ones(rows.size, dtype=bool)
        keep[order[rank >= k]] = False
        rows, cols, values = rows[keep], cols[keep], values[keep]
    return rows.astype(np.int64), cols.astype(np.int64), values


def validated_pairs(src: np.ndarray, dst: np.ndarray, caller: str) -> tuple[np.ndarray, np.ndarray]:
    """Correspondence endpoints as float64 (K, 3) arrays; UppnetError naming ``caller`` otherwise."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or dst.shape != src.shape:
        raise UppnetError(f"{caller}: src and dst must both be (K, 3), got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise UppnetError(f"{caller}: correspondence coordinates hold NaN or inf")
    return src, dst


def _validated_pairs(src: np.ndarray, dst: np.ndarray, tau: float, caller: str) -> tuple[np.ndarray, np.ndarray]:
    if not tau > 0:
        raise UppnetError(f"{caller}: tau must be positive, got {tau}")
    return validated_pairs(src, dst, caller)


@dataclass(frozen=True)
class CompatibilityCriteria:
    """How the (K, K) compatibility matrix and the coherence totals are computed.

    block_rows: rows computed at once (each worker holds two float32 temporaries of about
        4 x block_rows x K bytes: 4 MB each for 256 rows at K = 4,000). workers: threads over the
        row blocks (1: the calling thread only, BLAS left as it is).
    """

    block_rows: int = 256
    workers: int = 1

    def __post_init__(self) -> None:
        for name in ("block_rows", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise UppnetError(f"CompatibilityCriteria: {name} must be an integer >= 1, got "
                                  f"{value!r}")


class _BlockRunner:
    """Runs work(start, stop) over the row blocks of ``count`` rows, on ``criteria.workers``
    threads: one thread pool and one BLAS limit for everything a structured filter does."""

    def __init__(self, criteria: CompatibilityCriteria):
        self.criteria = criteria
        self._stack = ExitStack()
        self._pool = None

    def __enter__(self) -> "_BlockRunner":
        if self.criteria.workers > 1:
            self._stack.enter_context(SingleThreadedBlas())
            self._pool = self._stack.enter_context(
                ThreadPoolExecutor(max_workers=int(self.criteria.workers)))
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    def run(self, work: Callable[[int, int], None], count: int) -> None:
        step = int(self.criteria.block_rows)
        starts = range(0, count, step)
        if self._pool is None or len(starts) == 1:
            for start in starts:
                work(start, min(start + step, count))
            return
        # list() re-raises the first error of any block
        list(self._pool.map(lambda start: work(start, min(start + step, count)), starts))


def _augmented(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) points -> left (K, 5) and right (5, K) float32 factors whose product is the (K, K)
    matrix of squared distances (coordinates centred on their mean first)."""
    centred = (points - points.mean(axis=0)).astype(np.float32)
    norms = np.einsum("ij,ij->i", centred, centred)[:, None]
    ones = np.ones_like(norms)
    left = np.hstack([-2.0 * centred, norms, ones])
    right = np.ascontiguousarray(np.hstack([centred, ones, norms]).T)
    return left, right


def _block_distances(left: np.ndarray, right: np.ndarray, start: int, stop: int) -> np.ndarray:
    """Distances (stop - start, K - start) of rows start:stop to columns start: (float32)."""
    squared = left[start:stop] @ right[:, start:]
    np.maximum(squared, 0.0, out=squared)
    return np.sqrt(squared, out=squared)


def _upper_blocks(src: np.ndarray, dst: np.ndarray, tau: float, runner: _BlockRunner
                  ) -> dict[int, np.ndarray]:
    """The upper triangle U of ``spatial_compatibility`` (diagonal included) by row blocks:
    {start: (stop - start, K - start) bool}, rows start:stop and columns start:, False left
    of the diagonal; C = U + U^T - I (``_compatibility`` assembles it)."""
    src_left, src_right = _augmented(src)
    dst_left, dst_right = _augmented(dst)
    blocks: dict[int, np.ndarray] = {}

    def upper(start: int, stop: int) -> None:
        change = _block_distances(src_left, src_right, start, stop)
        change -= _block_distances(dst_left, dst_right, start, stop)
        np.abs(change, out=change)
        block = change < tau
        rows = np.arange(stop - start)
        block[:, :stop - start][rows[:, None] > rows[None, :]] = False
        block[rows, rows] = True
        blocks[start] = block

    runner.run(upper, len(src))
    return blocks


def _compatibility(src: np.ndarray, dst: np.ndarray, tau: float, runner: _BlockRunner
                   ) -> np.ndarray:
    """``spatial_compatibility`` of validated (K, 3) float64 endpoints, on ``runner``: the
    upper blocks of ``_upper_blocks`` and their transpose (C = U or U^T; both hold the
    diagonal)."""
    count = len(src)
    upper = np.zeros((count, count), dtype=bool)
    for start, block in _upper_blocks(src, dst, tau, runner).items():
        upper[start:start + block.shape[0], start:] = block
    return upper | upper.T


def spatial_compatibility(
    src: np.ndarray, dst: np.ndarray, tau: float,
    criteria: CompatibilityCriteria = CompatibilityCriteria()
) -> np.ndarray:
    """Pairwise spatial compatibility of K correspondences (src[i] <-> dst[i]).

    src, dst: (K, 3) float. tau: length tolerance (> 0, same unit as the points).
    criteria: row blocks and threads (``CompatibilityCriteria``).
    Returns (K, K) bool, C[i, j] = |d(src_i, src_j) - d(dst_i, dst_j)| < tau with the distances
    of the float32 products (module docstring); symmetric, diagonal True.
    """
    src, dst = _validated_pairs(src, dst, tau, "spatial_compatibility")
    with _BlockRunner(criteria) as runner:
        return _compatibility(src, dst, tau, runner)


def _coherence_totals(compatibility: np.ndarray, runner: _BlockRunner) -> np.ndarray:
    """``mean_coherence`` on ``runner``."""
    count = len(compatibility)
    # Every partial sum is an integer <= K^2: float32 holds them exactly while K^2 <= 2^24
    # (K <= 4096, the default cap), and its products move half the bytes.
    dtype = np.float32 if count * count <= FLOAT32_EXACT_INTEGERS else np.float64
    degree = np.empty(count, dtype=dtype)
    totals = np.empty(count, dtype=np.float64)

    def degrees(start: int, stop: int) -> None:
        degree[start:stop] = np.count_nonzero(compatibility[start:stop], axis=1)

    def products(start: int, stop: int) -> None:
        totals[start:stop] = compatibility[start:stop].astype(dtype) @ degree

    runner.run(degrees, count)
    runner.run(products, count)
    return totals


def mean_coherence(compatibility: np.ndarray,
                   criteria: CompatibilityCriteria = CompatibilityCriteria()) -> np.ndarray:
    """Mean compatibility coherence of each correspondence, times K.

    compatibility: (K, K) bool, symmetric. criteria: row blocks and threads.
    Returns (K,) float64, entry i = sum_j (C @ C)_ij = sum_l C_il * deg_l (deg = column sums of C,
    here the row sums, C being symmetric), i.e. K times the mean of row i of the coherence matrix
    C @ C. The values are integers, exact in float64 (at most K^3 < 2^53 for any K that fits in
    memory).
    """
    with _BlockRunner(criteria) as runner:
        return _coherence_totals(compatibility, runner)


def _structured_totals(src: np.ndarray, dst: np.ndarray, tau: float, mode: str,
                       runner: _BlockRunner) -> np.ndarray:
    """(K,) float64 exact integer scores of ``structured_filter`` from the upper blocks alone
    (no (K, K) matrix, no transposed copy): deg = row sums of U + column sums of U - 1, the
    column sums of C; "count": deg - 1; "coherence": C @ deg = U @ deg + U^T @ deg - deg."""
    count = len(src)
    blocks = _upper_blocks(src, dst, tau, runner)
    degree = np.full(count, -1, dtype=np.int64)
    for start, block in blocks.items():
        degree[start:start + block.shape[0]] += np.count_nonzero(block, axis=1)
        degree[start:] += np.count_nonzero(block, axis=0)
    if mode == "count":
        return (degree - 1).astype(np.float64)
    # every partial product is an integer <= K^2: exact in float32 while K^2 <= 2^24
    dtype = np.float32 if count * count <= FLOAT32_EXACT_INTEGERS else np.float64
    weights = degree.astype(dtype)
    partial: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def products(start: int, stop: int) -> None:
        block = blocks[start].astype(dtype)
        partial[start] = (block @ weights[start:], weights[start:stop] @ block)

    runner.run(products, count)
    totals = -degree.astype(np.float64)
    for start, (rows, columns) in partial.items():
        totals[start:start + rows.shape[0]] += rows
        totals[start:] += columns
    return totals


def structured_filter(src: np.ndarray, dst: np.ndarray, tau: float, mode: str = "coherence",
                      criteria: CompatibilityCriteria = CompatibilityCriteria()) -> np.ndarray:
    """Keep mask of the structured matching rule.

    src, dst: (K, 3) float, correspondence i = (src[i], dst[i]). tau: compatibility tolerance (> 0).
    mode: "coherence" (score = mean of the correspondence's row of C @ C) or "count" (score =
        number of other correspondences compatible with it).
    criteria: row blocks and threads of the compatibility matrix and its totals.
    Returns (K,) bool: True where the score is >= the mean score over all K correspondences. The
    comparison is done on exact integer totals, so equal scores are never split by rounding.
    K = 0 gives an empty mask; K = 1 and K = 2 keep everything (all scores equal the mean).
    Memory: the upper triangle of C as bool row blocks (K = 5,000: about 13 MB) plus, per
    worker, two float32 distance blocks and one cast block (256 rows: about 20 MB); the full
    (K, K) matrix is never formed (``_structured_totals``).
    """
    if mode not in STRUCTURED_MODES:
        raise UppnetError(f"structured_filter: mode must be one of {STRUCTURED_MODES}, got {mode!r}")
    src, dst = _validated_pairs(src, dst, tau, "structured_filter")
    count = len(src)
    if count == 0:
        return np.zeros(0, dtype=bool)
    with _BlockRunner(criteria) as runner:
        totals = _structured_totals(src, dst, tau, mode, runner)
    # score_i >= mean(score)  <=>  K * total_i >= sum(total), compared as exact int64
    # (K * total_i <= K^4 fits int64 for K < 55,000).
    totals = np.rint(totals).astype(np.int64)
    return count * totals >= totals.sum()
