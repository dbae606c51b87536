"""Correspondences as index pairs, and the two filters every matching stage applies to them:
the cap by score and structured matching (``uppnet_runtime.correspondences.structured_filter``,
the paper's coherence rule); ``MatchingCriteria``: the stages' runtime settings outside the model
config."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uppnet_runtime.correspondences import STRUCTURED_MODES, structured_filter
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.sinkhorn import SinkhornCriteria


@dataclass(frozen=True)
class MatchingCriteria:
    """Settings of the two matching stages that the model config (``MatchingConfig``) does not
    hold: they trade work for no measurable change of the registration.

    sinkhorn: both stages' Sinkhorn settings; ``MatchingConfig.sinkhorn_iters`` is the most
        iterations, ``tolerance`` stops earlier (probabilities within about 1e-5 of the fixed
        count on the example pair).
    super_cap: the most super point correspondences (highest probability first) that go on to
        point matching, applied after structured matching (GeoTransformer keeps 256); 0 = no
        cap beyond ``MatchingConfig.max_correspondences``. Off by default: measured with model
        uppnet-default, a cap of 256 made point matching 2-3x faster and kept every positive
        pair right (example + six simulated: within 2.3 deg / 0.5 m of the truth), but it
        raised the inlier ratio of wrong places (six negative pairs) from 0.014-0.028 to
        0.015-0.057 (0.078 with the cap before structured matching), past the decision's
        ``min_inlier_ratio`` 0.05: tests/test_trust.py's "another place" registered. Enable it
        only together with a decision recalibrated on its evidence.
    structured_mode: the score of structured matching at both levels: "coherence" (the paper's
        rule, how many correspondences are compatible with both) or "count" (how many are
        compatible with the correspondence: the paper's compatibility-score ablation,
        appendix table "compatibility matrix of score and similarity").
    """

    sinkhorn: SinkhornCriteria = field(default_factory=lambda: SinkhornCriteria(tolerance=1e-5))
    super_cap: int = 0
    structured_mode: str = "coherence"

    def __post_init__(self) -> None:
        if self.super_cap < 0:
            raise UppnetError(f"MatchingCriteria: super_cap must be >= 0, got {self.super_cap}")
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
    inner = np.asarray(log_assignment)[..., :-1, :-1].astype(np.float64)
    with np.errstate(over="ignore"):
        return np.where(np.isfinite(inner), np.exp(inner), -np.inf)


def cap_matches(matches: Matches, limit: int) -> Matches:
    """The ``limit`` highest-scoring matches (ties: earlier first), in their original order;
    limit 0 = all."""
    if limit == 0 or matches.count <= limit:
        return matches
    order = np.argsort(-matches.scores, kind="stable")[:limit]
    return matches.subset(np.sort(order))


def structured_matches(matches: Matches, map_points: np.ndarray, query_points: np.ndarray,
                       tau: float, mode: str = "coherence") -> Matches:
    """Keep the matches that pass structured matching; fewer than 3 stay as they are.

    map_points (N, 3), query_points (Q, 3): the points the indices refer to; tau in metres;
    mode: "coherence" (the paper's rule) or "count" (``structured_filter``).
    """
    if matches.count < 3:
        return matches
    keep = structured_filter(query_points[matches.query_index], map_points[matches.map_index], tau,
                             mode=mode)
    return matches.subset(keep)
