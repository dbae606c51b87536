"""Seeded, vectorised RANSAC for a rigid transform from putative correspondences.

Each batch draws ``batch_size`` minimal sets of 3 distinct correspondences (uniformly, or with
correspondence scores given, by score ** ``sample_power``), drops the sets that are degenerate or
fail the rigidity check (a side length changed by 2 x threshold or more: not all inliers of any
transform), solves the rest at once with a batched SVD (Kabsch with the reflection guard), scores
every hypothesis against every correspondence in one matrix product, and refines a new best on
its inliers (local optimisation). The loop stops at ``max_iterations`` draws or as soon as the
bound log(1 - confidence) / log(1 - P) is reached, P = the probability that one draw is three
distinct inliers of the best hypothesis so far (w^3 for uniform draws, w = its inlier share).
The winner is refined by least squares on its inliers, re-scored, and refined again while its
inlier count grows.

Where the draws end at ``max_iterations`` short of that bound (an inlier share of a few percent, as
a small scan's matches have), a second search draws each minimal set guided by rigidity: the
second and third correspondence among those whose distances to the ones drawn are kept by the
transform, which every inlier's are (``RansacCriteria.guided_candidates``).

The rigidity check never skips a set of three inliers of any transform, so it loses no
hypothesis the bound counts on, while it spares most drawn sets the solve and the scoring.
Sampling by score reaches the bound after fewer draws where high scores are more often inliers;
on pairs of different places neither makes the inlier ratios higher.

Scoring uses the expansion |R p + t - q|^2 = |p|^2 + |q|^2 + g(R, t) . f(p, q) with a 16-vector per
hypothesis (g) and per correspondence (f), so a whole batch is one (B, 16) @ (16, K) product. The
data are centred first (float64), which keeps that expansion free of cancellation; the final
inlier sets are computed from the residuals directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uppnet_runtime.correspondences import validated_pairs
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.timing import Stopwatch

MINIMAL_SET_SIZE = 3
# Two correspondences with residuals below the threshold change their distance by less than twice
# it (triangle inequality): the rigidity check's tolerance, in thresholds.
RIGIDITY_TOLERANCE = 2.0


@dataclass(frozen=True)
class RansacCriteria:
    """Stopping and scoring parameters of ``ransac_rigid``.

    threshold: inlier distance |T src - dst| in the points' unit (0.6 m, the paper's IR radius).
    max_iterations: most hypotheses drawn (degenerate ones included).
    confidence: probability of having drawn one all-inlier minimal set before stopping early.
    batch_size: hypotheses drawn, solved and scored together.
    seed: seed of ``np.random.default_rng``; the same seed and data give the same result.
    collinearity_tolerance: a minimal set is skipped when, in src or dst, its triangle's height
        over its longest side is below tolerance x that side's length (collinear or repeated points).
    refinement_rounds: most least-squares refit -> re-score rounds on the winner's inliers.
    score_chunk: most hypothesis x correspondence residuals computed at once (memory bound:
        about 8 bytes each).
    sample_power: with correspondence scores given, minimal sets are drawn with probability
        proportional to score ** sample_power (0 = uniform). The stopping bound then uses the
        probability that such a draw is three distinct inliers of the best hypothesis
        (``_all_inlier_probability``): the same confidence with fewer draws when high scores are
        more often inliers, the more so the higher the power.
    rigidity_check: skip (without solving or scoring) a minimal set whose three pairwise lengths
        in src and dst differ by 2 x threshold or more. Such a set cannot be all inliers of any
        transform (two inliers' residuals below the threshold change their distance by less
        than 2 x threshold), so the bound's all-inlier draws are never skipped.
    local_optimisation: each new best hypothesis is refined on its inliers (as the winner is,
        ``refinement_rounds``) before it is compared and before the bound is computed, so the
        bound sees the consensus the hypothesis leads to (LO-RANSAC).
    guided_candidates: when the independent draws end at ``max_iterations`` short of the
        stopping bound (a low inlier share) with a usable set drawn, a second search of at most
        ``guided_max_iterations`` draws, whose minimal sets are drawn guided by rigidity
        (``_guided_triples``), and the better of the two is kept. Each guided set takes the
        first correspondence as before, with this many options drawn the same way; the second
        is the first option rigidly compatible with it (their distance in src and dst differing
        by less than 2 x threshold), the third the next one compatible with both. Every inlier
        of a transform is compatible with every other, so when the first is an inlier the
        second and third are inliers with a probability near the inliers' share of its
        compatible ones instead of their share of all, which matters at the inlier shares of
        small scans (2-4%, where three independent draws are all inliers once in 10^4-10^5 and
        20000 draws often miss the best transform). The stopping bound then counts how often
        the draws so far were all inliers of the best (``_SuccessBound``). Where the
        independent draws meet their bound, nothing changes. 0 (the default): no second
        search. It is off because on the handheld local pairs it finds the right pose of 25 of
        37 scans instead of 21 but the decision accepts no more of them, and on 10-15 m crops
        of street scans it finds no more and slows a negative, every submap of which runs it
        (docs/design.md, "Measurements behind runtime defaults"). A model folder turns it on
        with ``PoseConfig.ransac_guided_candidates``.
    guided_max_iterations: most draws of the guided search.
    """

    threshold: float = 0.6
    max_iterations: int = 20000
    confidence: float = 0.9999
    batch_size: int = 256
    seed: int = 0
    collinearity_tolerance: float = 1e-3
    refinement_rounds: int = 3
    score_chunk: int = 2_000_000
    sample_power: float = 2.0
    rigidity_check: bool = True
    local_optimisation: bool = True
    guided_candidates: int = 0
    guided_max_iterations: int = 4096

    def __post_init__(self) -> None:
        if not self.threshold > 0:
            raise UppnetError(f"RansacCriteria: threshold must be positive, got {self.threshold}")
        if self.max_iterations < 1 or self.batch_size < 1 or self.score_chunk < 1:
            raise UppnetError("RansacCriteria: max_iterations, batch_size and score_chunk must be >= 1")
        if not 0 < self.confidence < 1:
            raise UppnetError(f"RansacCriteria: confidence must be in (0, 1), got {self.confidence}")
        if self.refinement_rounds < 0 or self.collinearity_tolerance < 0 or \
                not self.sample_power >= 0 or self.guided_candidates < 0 or \
                self.guided_max_iterations < 1:
            raise UppnetError("RansacCriteria: refinement_rounds, collinearity_tolerance, "
                              "sample_power and guided_candidates must be >= 0, "
                              "guided_max_iterations >= 1")


@dataclass(frozen=True)
class RansacResult:
    """Outcome of ``ransac_rigid``.

    transformation: (4, 4) float64, maps src to dst.
    inlier_count: correspondences within ``threshold`` under ``transformation``.
    inlier_ratio: inlier_count / K (0.0 when K = 0).
    iterations: hypotheses drawn before stopping.
    inliers: (K,) bool.
    """

    transformation: np.ndarray
    inlier_count: int
    inlier_ratio: float
    iterations: int
    inliers: np.ndarray


def _batched_rotations(src_centred: np.ndarray, dst_centred: np.ndarray,
                       weights: np.ndarray) -> np.ndarray:
    """(B, n, 3) centred src, (B, n, 3) centred dst, (B, n) weights -> (B, 3, 3) proper rotations
    R minimising sum w |R p - q|^2."""
    covariance = np.einsum("bn,bni,bnj->bij", weights, src_centred, dst_centred)  # (B, 3, 3)
    left, _, right_t = np.linalg.svd(covariance)
    # R = V diag(1, 1, d) U^T with d = det(V U^T): the reflection guard.
    sign = np.sign(np.linalg.det(np.matmul(right_t.transpose(0, 2, 1), left.transpose(0, 2, 1))))
    sign[sign == 0] = 1.0
    right = right_t.transpose(0, 2, 1).copy()
    right[:, :, 2] *= sign[:, None]
    return np.matmul(right, left.transpose(0, 2, 1))


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform (Umeyama without scale, never a reflection).

    src, dst: (K, 3) float, K >= 1. weights: (K,) non-negative float with a positive sum, or None.
    Returns (4, 4) float64 T minimising sum_i w_i |R src_i + t - dst_i|^2, det(R) = +1.
    """
    src, dst = validated_pairs(src, dst, "kabsch")
    if len(src) == 0:
        raise UppnetError("kabsch: needs at least one correspondence")
    if weights is None:
        weights = np.ones(len(src))
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != (len(src),) or not np.all(np.isfinite(weights)) or np.any(weights < 0) \
            or not weights.sum() > 0:
        raise UppnetError("kabsch: weights must be (K,) finite, non-negative, with a positive sum")
    weights = weights / weights.sum()
    src_mean = weights @ src
    dst_mean = weights @ dst
    rotation = _batched_rotations((src - src_mean)[None], (dst - dst_mean)[None], weights[None])[0]
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = dst_mean - rotation @ src_mean
    return transform


def _distinct_triples(rng: np.random.Generator, count: int, size: int) -> np.ndarray:
    """(size, 3) int64 indices into range(count), three distinct per row, uniform over such triples."""
    first = rng.integers(0, count, size)
    second = rng.integers(0, count - 1, size)
    second += second >= first
    low, high = np.minimum(first, second), np.maximum(first, second)
    third = rng.integers(0, count - 2, size)
    third += third >= low
    third += third >= high
    return np.stack([first, second, third], axis=1)


def _weighted_triples(rng: np.random.Generator, cumulative: np.ndarray, size: int) -> np.ndarray:
    """(n <= size, 3) int64 triples of distinct indices, each index drawn with probability
    proportional to its weight (cumulative: (K,) running sum of the weights); of ``size`` draws
    of three, those that repeat an index are dropped."""
    draws = _drawn_indices(rng, cumulative, len(cumulative), (size, MINIMAL_SET_SIZE))
    distinct = (draws[:, 0] != draws[:, 1]) & (draws[:, 0] != draws[:, 2]) & \
        (draws[:, 1] != draws[:, 2])
    return draws[distinct]


def _drawn_indices(rng: np.random.Generator, cumulative: np.ndarray | None, count: int,
                   shape: tuple[int, ...]) -> np.ndarray:
    """int64 indices into range(count) of ``shape``: by weight (cumulative: (K,) running sum of
    the weights) or uniformly (None)."""
    if cumulative is None:
        return rng.integers(0, count, shape)
    draws = np.searchsorted(cumulative, rng.random(shape) * cumulative[-1], side="right")
    return np.minimum(draws, count - 1)


def _compatible(coordinates: tuple[np.ndarray, np.ndarray], anchor: np.ndarray,
                options: np.ndarray, tolerance: float) -> np.ndarray:
    """(B, M) bool: option j of row b (``options`` (B, M) indices) is rigidly compatible with
    ``anchor[b]`` (B,): their distance in src and in dst differ by < tolerance, and it is not
    the anchor itself. coordinates: src and dst as (3, K) arrays (one row per axis, so that
    each difference is a contiguous (B, M) array)."""
    lengths = []
    for points in coordinates:
        squared = np.zeros(options.shape)
        for axis in points:
            offset = axis[options] - axis[anchor][:, None]
            squared += offset * offset
        lengths.append(np.sqrt(squared))
    return (np.abs(lengths[0] - lengths[1]) < tolerance) & (options != anchor[:, None])


def _guided_triples(rng: np.random.Generator, coordinates: tuple[np.ndarray, np.ndarray],
                    cumulative: np.ndarray | None, size: int,
                    criteria: RansacCriteria) -> np.ndarray:
    """(n <= size, 3) int64 minimal sets drawn guided by rigidity
    (``RansacCriteria.guided_candidates``): ``size`` first indices (by weight or uniform, as
    the independent draws), each with ``guided_candidates`` options drawn the same way; the
    second is the first option compatible with the first, the third the next option
    compatible with both. Rows short of a second or third are dropped. coordinates: the
    centred src and dst as (3, K) arrays (``_compatible``)."""
    count, tolerance = coordinates[0].shape[1], RIGIDITY_TOLERANCE * criteria.threshold
    first = _drawn_indices(rng, cumulative, count, (size,))
    options = _drawn_indices(rng, cumulative, count, (size, criteria.guided_candidates))
    rows = np.arange(size)
    with_first = _compatible(coordinates, first, options, tolerance)
    second = options[rows, np.argmax(with_first, axis=1)]
    with_both = with_first & _compatible(coordinates, second, options, tolerance)
    third = options[rows, np.argmax(with_both, axis=1)]
    keep = with_first.any(axis=1) & with_both.any(axis=1)
    return np.stack([first[keep], second[keep], third[keep]], axis=1)


def _edges(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, 3, 3) triangles (vertex, xyz) -> their edges 0->1, 0->2, 1->2 (B, 3, 3) (edge, xyz)
    and the edges' squared lengths (B, 3), summed x, y, z in that order."""
    edges = triangles[:, [1, 2, 2]] - triangles[:, [0, 0, 1]]
    squared = edges * edges
    return edges, squared[:, :, 0] + squared[:, :, 1] + squared[:, :, 2]


def _side_lengths(triangles: np.ndarray) -> np.ndarray:
    """(B, 3, 3) triangles (vertex, xyz) -> (B, 3) lengths of the edges 0->1, 0->2, 1->2."""
    return np.sqrt(_edges(triangles)[1])


def _rigid_consistent(src_sets: np.ndarray, dst_sets: np.ndarray, tolerance: float) -> np.ndarray:
    """(B, 3, 3) src and dst triangles -> (B,) bool: every side length changes by < tolerance."""
    change = np.abs(_side_lengths(src_sets) - _side_lengths(dst_sets))
    return np.all(change < tolerance, axis=1)


def _non_degenerate(triangles: np.ndarray, tolerance: float) -> np.ndarray:
    """(B, 3, 3) triangles (vertex, xyz) -> (B,) bool: True when not (nearly) collinear."""
    edges, squared = _edges(triangles)
    (ax, ay, az), (bx, by, bz) = edges[:, 0].T, edges[:, 1].T
    normal_x, normal_y, normal_z = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    twice_area = np.sqrt(normal_x * normal_x + normal_y * normal_y + normal_z * normal_z)
    longest_sq = squared.max(axis=1)
    # height over the longest side = twice_area / longest; require height > tolerance * longest
    return (longest_sq > 0) & (twice_area > tolerance * longest_sq)


class _ResidualScorer:
    """Counts, for many hypotheses at once, the correspondences within the threshold."""

    def __init__(self, src: np.ndarray, dst: np.ndarray, threshold: float, chunk: int):
        count = len(src)
        outer = (dst[:, :, None] * src[:, None, :]).reshape(count, 9)           # q p^T, (K, 9)
        self.features = np.ascontiguousarray(
            np.concatenate([outer, dst, src, np.ones((count, 1))], axis=1).T)       # (16, K)
        # |R p + t - q|^2 < threshold^2  <=>  g . f < threshold^2 - |p|^2 - |q|^2
        self.limit = threshold * threshold - np.sum(src * src, axis=1) - np.sum(dst * dst, axis=1)
        self.rows_per_chunk = max(1, chunk // max(count, 1))

    def inlier_counts(self, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
        """(B, 3, 3), (B, 3) -> (B,) int64 inlier counts."""
        weights = np.concatenate([
            -2.0 * rotations.reshape(-1, 9),                                    # -2 q^T R p
            -2.0 * translations,                                                # -2 q . t
            2.0 * np.einsum("bji,bj->bi", rotations, translations),             # +2 (R^T t) . p
            np.sum(translations * translations, axis=1, keepdims=True),         # |t|^2
        ], axis=1)                                                              # (B, 16)
        counts = np.empty(len(rotations), dtype=np.int64)
        for start in range(0, len(rotations), self.rows_per_chunk):
            stop = start + self.rows_per_chunk
            inside = (weights[start:stop] @ self.features) < self.limit
            counts[start:stop] = inside.sum(axis=1)
        return counts


def _inlier_mask(rotation: np.ndarray, translation: np.ndarray, src: np.ndarray, dst: np.ndarray,
                 threshold: float) -> np.ndarray:
    residual = src @ rotation.T + translation - dst
    return np.sum(residual * residual, axis=1) < threshold * threshold


def _refined(rotation: np.ndarray, translation: np.ndarray, src: np.ndarray, dst: np.ndarray,
             criteria: RansacCriteria) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares refits on the inliers while their count does not drop (at most
    ``criteria.refinement_rounds``). rotation (3, 3), translation (3,), src, dst (K, 3) ->
    (rotation, translation, inliers (K,) bool)."""
    inliers = _inlier_mask(rotation, translation, src, dst, criteria.threshold)
    for _ in range(criteria.refinement_rounds):
        if np.count_nonzero(inliers) < MINIMAL_SET_SIZE:
            break
        refit = kabsch(src[inliers], dst[inliers])
        refit_inliers = _inlier_mask(refit[:3, :3], refit[:3, 3], src, dst, criteria.threshold)
        if np.count_nonzero(refit_inliers) < np.count_nonzero(inliers):
            break
        converged = np.array_equal(refit_inliers, inliers)
        rotation, translation, inliers = refit[:3, :3], refit[:3, 3], refit_inliers
        if converged:
            break
    return rotation, translation, inliers


def _all_inlier_probability(inliers: np.ndarray, weights: np.ndarray | None) -> float:
    """Probability that one draw gives a minimal set of three distinct inliers.

    inliers: (K,) bool. weights: (K,) sampling weights, or None for uniform sampling of distinct
    triples (then w^3 with w the inlier share, the usual bound). With weights, three indices are
    drawn with replacement (p = weights / sum) and a draw with a repeated index is dropped, so
    the probability is sum over distinct inlier triples of p_i p_j p_k
    = S1^3 - 3 S1 S2 + 2 S3 with Sn = sum over the inliers of p^n.
    """
    if weights is None:
        return float(np.count_nonzero(inliers) / inliers.shape[0]) ** MINIMAL_SET_SIZE
    share = weights[inliers] / weights.sum()
    first, second, third = share.sum(), np.sum(share ** 2), np.sum(share ** 3)
    return float(max(first ** 3 - 3.0 * first * second + 2.0 * third, 0.0))


def _required_iterations(all_inlier: float, confidence: float) -> float:
    """Draws needed to get one all-inlier minimal set with probability ``confidence`` when one
    draw succeeds with probability ``all_inlier``."""
    if all_inlier >= 1.0:
        return 0.0
    if all_inlier <= 0.0:
        return np.inf
    return np.log(1.0 - confidence) / np.log1p(-all_inlier)


def _sampling_weights(scores: np.ndarray | None, count: int, power: float) -> np.ndarray | None:
    """(K,) float64 sampling weights score ** power, or None (uniform sampling: no scores,
    power 0, or fewer than three positive weights)."""
    if scores is None or power == 0:
        return None
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape != (count,) or not np.all(np.isfinite(scores)) or np.any(scores < 0):
        raise UppnetError(f"ransac_rigid: scores must be ({count},) finite and non-negative")
    weights = scores ** power
    return weights if np.count_nonzero(weights > 0) >= MINIMAL_SET_SIZE else None


def ransac_rigid(src: np.ndarray, dst: np.ndarray, criteria: RansacCriteria = RansacCriteria(),
                 profile: Stopwatch | None = None, scores: np.ndarray | None = None) -> RansacResult:
    """Robust rigid transform from putative correspondences src[i] <-> dst[i].

    src, dst: (K, 3) float. criteria: see ``RansacCriteria``.
    profile: receives "ransac.hypotheses" (drawing, checking and solving minimal sets),
        "ransac.scoring" and "ransac.refine" (local optimisation and the final refit) seconds
        (None: not kept).
    scores: (K,) non-negative correspondence scores (matching probabilities) for sampling by
        score (``RansacCriteria.sample_power``); None = uniform sampling.
    Returns a ``RansacResult`` whose transformation maps src to dst. K < 3, or no non-degenerate
    minimal set, gives the identity with 0 inliers (not an exception).
    """
    profile = Stopwatch() if profile is None else profile
    src, dst = validated_pairs(src, dst, "ransac_rigid")
    count = len(src)
    empty = RansacResult(np.eye(4), 0, 0.0, 0, np.zeros(count, dtype=bool))
    if count < MINIMAL_SET_SIZE:
        return empty
    weights = _sampling_weights(scores, count, criteria.sample_power)

    src_mean, dst_mean = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - src_mean, dst - dst_mean
    scorer = _ResidualScorer(src_c, dst_c, criteria.threshold, criteria.score_chunk)
    independent = _search(src_c, dst_c, weights, scorer, criteria, profile, guided=False,
                          limit=criteria.max_iterations)
    best, drawn = independent.best, independent.drawn
    if independent.usable and not independent.bound_met and criteria.guided_candidates:
        guided = _search(src_c, dst_c, weights, scorer, criteria, profile, guided=True,
                         limit=criteria.guided_max_iterations)
        drawn += guided.drawn
        if guided.best_count > independent.best_count:
            best = guided.best
    if best is None:
        return RansacResult(np.eye(4), 0, 0.0, drawn, np.zeros(count, dtype=bool))

    with profile.stage("ransac.refine"):
        rotation, translation, inliers = _refined(best[0], best[1], src_c, dst_c, criteria)

    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = dst_mean + translation - rotation @ src_mean
    inlier_count = int(np.count_nonzero(inliers))
    return RansacResult(transform, inlier_count, inlier_count / count, drawn, inliers)


@dataclass(frozen=True)
class _SearchOutcome:
    """One hypothesis loop's end. best: (rotation, translation, inliers (K,) bool), None when no
    hypothesis had an inlier; best_count: its inliers. drawn: draws made. bound_met: whether it
    stopped by the bound (else at its limit). usable: whether any drawn set was usable."""

    best: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    best_count: int
    drawn: int
    bound_met: bool
    usable: bool


def _search(src_c: np.ndarray, dst_c: np.ndarray, weights: np.ndarray | None,
            scorer: _ResidualScorer, criteria: RansacCriteria, profile: Stopwatch,
            guided: bool, limit: int) -> _SearchOutcome:
    """The hypothesis loop on centred src_c, dst_c (K, 3) (``scorer``: their inlier counter):
    batches of minimal sets, drawn independently or ``guided`` by rigidity
    (``_guided_triples``), until ``limit`` draws or the stopping bound."""
    count = len(src_c)
    cumulative = None if weights is None else np.cumsum(weights)
    coordinates = (np.ascontiguousarray(src_c.T), np.ascontiguousarray(dst_c.T)) if guided \
        else None
    rng = np.random.default_rng(criteria.seed)

    best_count, best = 0, None          # best: (rotation, translation, inliers (K,) bool)
    success = _SuccessBound(weights, guided)
    drawn, usable_seen = 0, False
    while drawn < limit:
        size = min(criteria.batch_size, limit - drawn)
        with profile.stage("ransac.hypotheses"):
            if guided:
                triples = _guided_triples(rng, coordinates, cumulative, size, criteria)
            elif cumulative is None:
                triples = _distinct_triples(rng, count, size)
            else:
                triples = _weighted_triples(rng, cumulative, size)
            drawn += size
            success.drew(triples, size)
            src_sets, dst_sets = src_c[triples], dst_c[triples]              # (B, 3, 3)
            usable = _usable(src_sets, dst_sets, criteria)
        if np.any(usable):
            usable_seen = True
            with profile.stage("ransac.hypotheses"):
                rotations, translations = _solved_sets(src_sets[usable], dst_sets[usable])
            with profile.stage("ransac.scoring"):
                counts = scorer.inlier_counts(rotations, translations)
            winner = int(np.argmax(counts))
            if counts[winner] > best_count:
                with profile.stage("ransac.refine"):
                    candidate = _candidate(rotations[winner], translations[winner], src_c, dst_c,
                                           criteria)
                    candidate_count = int(np.count_nonzero(candidate[2]))
                if candidate_count > best_count:
                    best_count, best = candidate_count, candidate
                    success.new_best(best[2])
        if drawn >= _required_iterations(success.value, criteria.confidence):
            return _SearchOutcome(best, best_count, drawn, True, usable_seen)
    return _SearchOutcome(best, best_count, drawn, False, usable_seen)


class _SuccessBound:
    """``value``: the probability that one draw is three inliers of the best hypothesis so far.
    For independent draws it follows from the sampling weights (``_all_inlier_probability``);
    for guided draws (``RansacCriteria.guided_candidates``), whose probability has no closed
    form, it is counted: the share of every draw so far (those that found no compatible second
    or third included) whose three are all inliers of the best."""

    def __init__(self, weights: np.ndarray | None, guided: bool):
        self.weights, self.guided = weights, guided
        self.sets: list[np.ndarray] = []
        self.inliers: np.ndarray | None = None
        self.hits = self.drawn = 0
        self.value = 0.0

    def drew(self, triples: np.ndarray, size: int) -> None:
        """``size`` draws made, of which ``triples`` (n, 3) are the minimal sets."""
        self.drawn += size
        if self.guided:
            self.sets.append(triples)
            if self.inliers is not None:
                self.hits += int(np.count_nonzero(self.inliers[triples].all(axis=1)))
                self.value = self.hits / self.drawn

    def new_best(self, inliers: np.ndarray) -> None:
        """The best hypothesis changed; ``inliers``: its (K,) bool inliers."""
        if not self.guided:
            self.value = _all_inlier_probability(inliers, self.weights)
            return
        self.inliers = inliers
        every = np.concatenate(self.sets)
        self.hits = int(np.count_nonzero(inliers[every].all(axis=1)))
        self.value = self.hits / self.drawn


def _usable(src_sets: np.ndarray, dst_sets: np.ndarray, criteria: RansacCriteria) -> np.ndarray:
    """(B,) bool for minimal sets (B, 3, 3) in src and dst: neither triangle degenerate and,
    with ``criteria.rigidity_check``, the side lengths rigidly consistent."""
    if not criteria.rigidity_check:
        return _non_degenerate(src_sets, criteria.collinearity_tolerance) & \
            _non_degenerate(dst_sets, criteria.collinearity_tolerance)
    # the rigidity check first: most drawn sets fail it, and only the rest need the other two
    usable = _rigid_consistent(src_sets, dst_sets, RIGIDITY_TOLERANCE * criteria.threshold)
    rigid = np.flatnonzero(usable)
    usable[rigid] = _non_degenerate(src_sets[rigid], criteria.collinearity_tolerance) & \
        _non_degenerate(dst_sets[rigid], criteria.collinearity_tolerance)
    return usable


def _solved_sets(src_sets: np.ndarray, dst_sets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, 3, 3) src and dst minimal sets -> their rigid transforms: rotations (B, 3, 3) and
    translations (B, 3) (Kabsch per set, equal weights)."""
    src_centroids, dst_centroids = src_sets.mean(axis=1), dst_sets.mean(axis=1)
    rotations = _batched_rotations(src_sets - src_centroids[:, None],
                                   dst_sets - dst_centroids[:, None],
                                   np.ones(src_sets.shape[:2]))
    translations = dst_centroids - np.einsum("bij,bj->bi", rotations, src_centroids)
    return rotations, translations


def _candidate(rotation: np.ndarray, translation: np.ndarray, src: np.ndarray, dst: np.ndarray,
               criteria: RansacCriteria) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A batch's winner as (rotation, translation, inliers (K,) bool): refined on its inliers
    with ``criteria.local_optimisation`` (``_refined``), else as drawn."""
    if criteria.local_optimisation:
        return _refined(rotation, translation, src, dst, criteria)
    return rotation, translation, _inlier_mask(rotation, translation, src, dst, criteria.threshold)
