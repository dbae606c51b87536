"""Correspondences as index pairs, and the two filters every matching stage applies to them:
the cap by score and structured matching (``uppnet_runtime.correspondences.structured_filter``,
the paper's coherence rule); ``MatchingCriteria``: the stages' runtime settings outside the model
config."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from uppnet_runtime.correspondences import (STRUCTURED_MODES, CompatibilityCriteria,
                                            structured_filter)
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.sinkhorn import SinkhornCriteria


@dataclass(frozen=True)
class MatchingCriteria:
    """Settings of the two matching stages that the model config (``MatchingConfig``) does not
    hold: they trade work for no measurable change of the registration.

    sinkhorn: both stages' Sinkhorn settings; ``MatchingConfig.sinkhorn_iters`` is the most
        iterations, ``tolerance`` stops earlier (probabilities within about the tolerance of
        the fixed count).
    candidate_cap: the most point candidates (highest probability first) that go on to
        structured matching and from there to RANSAC; 0 (the default) = the model's
        ``MatchingConfig.max_correspondences`` (4,000), a smaller value wins over it. The
        coherence score costs K^2 (``compatibility`` below), six calls per query (two levels,
        three submaps).
    super_candidate_cap: the same cap for the super point candidates before their structured
        matching (same rule against ``max_correspondences``; default 0). Both caps default to
        no cap because a cap by probability cuts the less confident members of the right
        cluster before structured matching can find it: on hard pairs the capped matching
        lost right poses that the uncapped one found (docs/design.md, "Correspondences and
        pose").
    super_cap: the most super point correspondences (highest probability first) that go on to
        point matching, applied after structured matching; 0 = no further cap. Every
        point-matching sub-stage scales with it (one patch pair per super point correspondence;
        many survive structured matching without it). 512, twice GeoTransformer's 256, which
        lost hard pairs that 512 registers (docs/design.md, "Correspondences and pose"). The
        calibration is fitted with the shipped criteria, since they change the evidence a
        decision sees.
    structured_mode: the score of structured matching at both levels: "coherence" (the paper's
        rule, how many correspondences are compatible with both) or "count" (how many are
        compatible with the correspondence: the paper's compatibility-score ablation,
        appendix table "compatibility matrix of score and similarity").
    compatibility: row blocks and threads of structured matching's (K, K) compatibility matrix
        (``CompatibilityCriteria``; the Registrar gives it its own thread count); faster than
        the float64 ``cdist`` blocks it replaced (``benchmarks/bench_core.py --threads 2``
        times both, ``results/bench_core-structured.json``).
    """

    sinkhorn: SinkhornCriteria = field(default_factory=lambda: SinkhornCriteria(tolerance=1e-5))
    candidate_cap: int = 0
    super_candidate_cap: int = 0
    super_cap: int = 512
    structured_mode: str = "coherence"
    compatibility: CompatibilityCriteria = field(default_factory=CompatibilityCriteria)

    def with_workers(self, workers: int) -> "MatchingCriteria":
        """These criteria with structured matching on ``workers`` threads."""
        return replace(self, compatibility=replace(self.compatibility, workers=int(workers)))

    def candidate_limit(self, max_correspondences: int, level: str = "point") -> int:
        """The candidates that go on at ``level`` ("point" or "super"): the smaller of the
        model's limit and that level's cap (0 = no limit on either side)."""
        if level not in ("point", "super"):
            raise UppnetError(f"MatchingCriteria: level must be 'point' or 'super', got {level!r}")
        cap = self.candidate_cap if level == "point" else self.super_candidate_cap
        limits = [int(v) for v in (max_correspondences, cap) if int(v) > 0]
        return min(limits) if limits else 0

    def __post_init__(self) -> None:
        for name in ("candidate_cap", "super_candidate_cap", "super_cap"):
            if getattr(self, name) < 0:
                raise UppnetError(f"MatchingCriteria: {name} must be >= 0, got "
                                  f"{getattr(self, name)}")
        if self.structured_mode not in STRUCTURED_MODES:
            raise UppnetError(f"MatchingCriteria: structured_mode must be one of {STRUCTURED_MODES}, "
                              f"got {self.structured_mode!r}")


@dataclass(frozen=True, eq=False)
class Matches:
    """Correspondences as index pairs.

    Attributes:
        map_index: (K,) int64 map indices. query_index: (K,) int64 query indices.
        scores: (K,) float64 Sinkhorn probabilities.
    """

    map_index: np.ndarray
    query_index: np.ndarray
    scores: np.ndarray

    @classmethod
    def empty(cls) -> "Matches":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64))

    @property
    def count(self) -> int:
        return int(self.map_index.shape[0])

    def subset(self, keep: np.ndarray) -> "Matches":
        return Matches(self.map_index[keep], self.query_index[keep], self.scores[keep])


def probabilities(log_assignment: np.ndarray) -> np.ndarray:
    """Inner block probabilities of (..., M+1, N+1) log assignments; -inf stays -inf (excluded)."""
    return entry_probabilities(np.asarray(log_assignment)[..., :-1, :-1])


def entry_probabilities(log_values: np.ndarray) -> np.ndarray:
    """float64 exp of log assignment entries (any shape), -inf where an entry is not finite."""
    values = np.asarray(log_values).astype(np.float64)
    with np.errstate(over="ignore"):
        return np.where(np.isfinite(values), np.exp(values), -np.inf)


def cap_matches(matches: Matches, limit: int) -> Matches:
    """The ``limit`` highest-scoring matches (ties: earlier first), in their original order;
    limit 0 = all."""
    if limit == 0 or matches.count <= limit:
        return matches
    # everything above the limit-th highest score, then the earliest of its ties: the first
    # ``limit`` of a stable sort by descending score, without the sort
    scores = matches.scores
    kth = np.partition(scores, scores.shape[0] - limit)[scores.shape[0] - limit]
    keep = scores > kth
    ties = np.flatnonzero(scores == kth)[:limit - np.count_nonzero(keep)]
    keep[ties] = True
    return matches.subset(keep)


def structured_matches(matches: Matches, map_points: np.ndarray, query_points: np.ndarray,
                       tau: float, mode: str = "coherence",
                       compatibility: CompatibilityCriteria = CompatibilityCriteria()) -> Matches:
    """Keep the matches that pass structured matching; fewer than 3 stay as they are.

    map_points (N, 3), query_points (Q, 3): the points the indices refer to; tau in metres;
    mode: "coherence" (the paper's rule) or "count" (``structured_filter``). compatibility:
    its row blocks and threads.
    """
    if matches.count < 3:
        return matches
    keep = structured_filter(query_points[matches.query_index], map_points[matches.map_index], tau,
                             mode=mode, criteria=compatibility)
    return matches.subset(keep)
