"""Retrieval before attention: a query-independent descriptor per submap, so that the paper's
cross-attention proposal runs on a few submaps only.

``RetrievalConfig`` picks the descriptor and how many submaps are kept. Two are stored in a map
index:

- "places" (the default): the submaps ranked by the top-down place descriptors
  (``uppnet_runtime.places``; the ranking itself is ``uppnet_runtime.place_ranking``).
- "features": built from the exported backbone alone (no trained retrieval head): the super
  point features (M, C) of a submap's members (or of the whole query) are pooled over the
  points and L2-normalised (``descriptor_of``), and submaps are ranked by cosine similarity
  (``rank_by_descriptor``). ``pooling``:

    "mean"  the mean feature
    "gem"   generalised mean (1/K sum max(x, eps)^p)^(1/p) per channel, p = ``gem_p``
    "max"   the per-channel maximum
    "mean_max"  mean and maximum, each normalised, concatenated (2 C)

``uppnet-bench city`` measures the recall of both (README, "City-scale maps").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uppnet_runtime.errors import UppnetError


POOLINGS = ("mean", "gem", "max", "mean_max")


METHODS = ("places", "features")


@dataclass(frozen=True)
class RetrievalConfig:
    """method: "places" (submaps ranked by the top-down place descriptors of
    ``uppnet_runtime.places.PlaceConfig``) or "features" (by the pooled backbone super point
    features, ``pooling``). pooling: one of POOLINGS. gem_p: GeM exponent. gem_eps: lower
    clamp before x^p. retrieval_topn: submaps kept for the cross-attention proposal (the
    paper's top-k of ``submap_topk`` is then taken among these); few are kept because among
    look-alike submaps the cross-attention proposal ranks worse than the place descriptors.
    Both descriptors are stored in an index; ``method`` picks the one used."""

    method: str = "places"
    pooling: str = "gem"
    gem_p: float = 3.0
    gem_eps: float = 1e-6
    retrieval_topn: int = 3

    def __post_init__(self) -> None:
        if self.pooling not in POOLINGS:
            raise UppnetError(f"retrieval pooling must be one of {POOLINGS}, got {self.pooling!r}")
        if self.method not in METHODS:
            raise UppnetError(f"retrieval method must be one of {METHODS}, got {self.method!r}")


def _unit(vector: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector / norm if norm > 0 else vector


def descriptor_of(features: np.ndarray, config: RetrievalConfig = RetrievalConfig()) -> np.ndarray:
    """The unit descriptor (D,) float32 of one set of super point features (K, C), K >= 1
    (D = C, or 2 C for "mean_max")."""
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or features.shape[0] == 0:
        raise UppnetError(f"descriptor_of: need (K >= 1, C) features, got {features.shape}")
    if config.pooling == "mean":
        pooled = features.mean(axis=0)
    elif config.pooling == "max":
        pooled = features.max(axis=0)
    elif config.pooling == "gem":
        clamped = np.maximum(features, config.gem_eps)
        pooled = np.mean(clamped ** config.gem_p, axis=0) ** (1.0 / config.gem_p)
    else:
        pooled = np.concatenate([_unit(features.mean(axis=0)), _unit(features.max(axis=0))])
    return _unit(pooled).astype(np.float32)


def rank_by_descriptor(descriptors: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Submap descriptors (S, D) and the query's (D,) (unit vectors) -> (order (S,) int64 best
    first, cosine similarities (S,) float32)."""
    similarity = (np.asarray(descriptors, dtype=np.float32) @
                  np.asarray(query, dtype=np.float32)).astype(np.float32)
    return np.argsort(-similarity, kind="stable").astype(np.int64), similarity
