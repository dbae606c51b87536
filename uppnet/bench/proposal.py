"""Proposal recall of the ONNX rows: does the submap proposal rank the right submap high?

The runtime's ``RegistrationOutcome`` does not carry the proposal, so ``rank_proposal`` recomputes
it with the runtime's own public steps, as ``Registrar.register_detailed`` does (the same
``Registrar.prepare_query``, the same tiling ``tile_for_query`` against the map cache's super
points, the same ``Registrar.place_ranking`` or ``attention_per_submap`` + ``rank_submaps``),
but ranks every submap, not only the ``submap_topk`` the pipeline tries. It
runs after the timed registration, so latencies are unaffected; the ranking is checked against
the pipeline's answer (its chosen submap must be among the proposal's first ``submap_topk``).

Ground truth per submap (``submap_overlaps``), in the map's LOCAL frame: the query's level-0
points are moved by T (query -> map) into it, and the map's level-0 points of a submap are the
points whose super point is one of the submap's members. With tau = ``overlap_radius`` voxels,

    r_map(s)   = submap points with a moved query point within tau / submap points
    r_query(s) = moved query points with a submap point within tau / query points
    overlap(s) = min(r_map(s), r_query(s))

(the definition of the training's submap labels, Zhat_s). The best submap has the largest
overlap; a "good" submap has at least ``overlap_fraction`` of the best's. recall@k: the share of
positive pairs whose best (good) submap is among the proposal's first k.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.local_frame import LocalFrame
from uppnet_runtime.se3 import scale_transform, transform_points
from uppnet_runtime.submaps import Submaps


@dataclass(frozen=True)
class ProposalParams:
    """ks: the k of recall@k. overlap_fraction: a submap with at least this fraction of the best
    submap's overlap is "good". overlap_radius: tau of the overlap, in model voxels (1 voxel = the
    1 m of the training labels at the KITTI-UPP voxel)."""

    ks: tuple[int, ...] = (1, 3, 5)
    overlap_fraction: float = 0.5
    overlap_radius: float = 1.0


@dataclass(frozen=True, eq=False)
class ProposalRanking:
    """One pair's submap proposal, every submap ranked.

    distances: (S,) descriptor distances (smaller = proposed earlier; ties by submap index).
    submaps: the tiling. proposed: (k,) int64 the submaps the pipeline may try (the adaptive search's budget), best first.
    map_points: (N, 3) float32 map level-0 points (map local frame); map_assignment: (N,) int64
    their super points; num_super_points: M. query_points: (Q, 3) float32 query level-0 points
    (query local frame). map_frame / query_frame: the LocalFrames. voxel: the model's voxel.
    query: the PreparedQuery. scale: the factor both clouds were multiplied by (the scan's
    scale, ``uppnet_runtime.scales``); a ground truth in the caller's units is scaled by it.
    """

    distances: np.ndarray
    submaps: Submaps
    proposed: np.ndarray
    map_points: np.ndarray
    map_assignment: np.ndarray
    num_super_points: int
    query_points: np.ndarray
    map_frame: LocalFrame
    query_frame: LocalFrame
    voxel: float
    query: Any = None
    scale: float = 1.0

    @property
    def num_submaps(self) -> int:
        return self.submaps.num_submaps


def rank_proposal(registrar: Any, map_cache: Any, query_points: np.ndarray, level: bool = True,
                  gravity: np.ndarray | None = None, scale: float = 1.0,
                  factor: float | None = None) -> ProposalRanking:
    """The proposal of ``Registrar.register_detailed`` for (Q, 3) ``query_points`` against
    ``map_cache`` (a MapCache of the same registrar; both at ``scale``), with every submap
    ranked: the place ranking when the Registrar has one (``Registrar.places``; at the scale
    ladder's ``factor`` as the runtime ranks, None: the places as they are), else the learned
    proposal."""
    from uppnet_runtime.submap_proposal import (attention_per_submap, rank_submaps,
                                                ranked_proposal, tile_for_query)

    config = registrar.config
    query = registrar.prepare_query(query_points, level=level, gravity=gravity)
    query_cloud, query_frame = query.cloud, query.frame
    map_cloud = map_cache.cloud
    submaps = tile_for_query(map_cloud, query_cloud, config.matching, use_submaps=True)
    tried = registrar.search.round_ends(submaps.num_submaps, config.matching)[-1]   # the budget
    places = registrar.place_ranking(map_cache, query, submaps, scale_factor=factor)
    if places is not None:                 # the place ranking the Registrar searches by
        ranked = ranked_proposal(submaps, places, submaps.num_submaps)
    else:
        tokens = attention_per_submap(registrar.blocks, query_cloud.computed.super_features,
                                      map_cloud.computed.super_features, submaps)
        ranked = rank_submaps(registrar.blocks, submaps, *tokens, submaps.num_submaps)
    return ProposalRanking(
        distances=np.asarray(ranked.distances, dtype=np.float64), submaps=submaps,
        proposed=np.asarray(ranked.proposed[:tried], dtype=np.int64),
        map_points=map_cloud.points, map_assignment=map_cloud.grouping.assignment,
        num_super_points=int(map_cloud.super_points.shape[0]), query_points=query_cloud.points,
        map_frame=map_cache.frame, query_frame=query_frame, voxel=float(config.geometry.voxel),
        query=query, scale=float(scale))


def submap_overlaps(ranking: ProposalRanking, T: np.ndarray, radius: float) -> np.ndarray:
    """(S,) float64 ground-truth overlap of every submap (module docstring) under T (query ->
    map, caller frames); ``radius`` in the frames' units (tau)."""
    truth = scale_transform(np.asarray(T, dtype=np.float64), ranking.scale)
    to_map_local = (ranking.map_frame.caller_to_local() @ truth
                    @ ranking.query_frame.local_to_caller())
    moved = transform_points(to_map_local, np.asarray(ranking.query_points, dtype=np.float64))
    members = ranking.submaps.member_matrix(ranking.num_super_points)   # (S, M)
    return overlaps_of_members(moved, np.asarray(ranking.map_points, dtype=np.float64),
                               ranking.map_assignment, members, radius)


def overlaps_of_members(moved: np.ndarray, map_points: np.ndarray, map_assignment: np.ndarray,
                        members: np.ndarray, radius: float) -> np.ndarray:
    """(S,) float64 min(r_map, r_query) (module docstring) of the submaps of the (S, M) bool
    ``members`` matrix (super points of each submap), for the query's points already moved
    into the map's frame (Q, 3), the map's points (N, 3) and their super points (N,)."""
    point_in = members[:, map_assignment]                              # (S, N)
    near_query, _ = cKDTree(moved).query(map_points, distance_upper_bound=radius)
    covered = np.isfinite(near_query)                                  # (N,)
    sizes = point_in.sum(axis=1)
    ratio_map = (point_in & covered).sum(axis=1) / np.maximum(sizes, 1)
    neighbours = cKDTree(map_points).query_ball_point(moved, r=radius)
    lengths = np.fromiter((len(n) for n in neighbours), dtype=np.int64, count=len(neighbours))
    query_index = np.repeat(np.arange(moved.shape[0]), lengths)
    map_index = (np.concatenate([np.asarray(n, dtype=np.int64) for n in neighbours if n])
                 if lengths.sum() else np.zeros(0, dtype=np.int64))
    pairs = np.unique(np.stack([query_index, map_assignment[map_index]], axis=1), axis=0)
    hits = members[:, pairs[:, 1]] if pairs.size else np.zeros((members.shape[0], 0), bool)
    ratio_query = np.array([np.unique(pairs[hits[s], 0]).size for s in range(members.shape[0])],
                           dtype=np.float64) / max(moved.shape[0], 1)
    return np.minimum(ratio_map, ratio_query)


def proposal_ranks(distances: np.ndarray, overlap: np.ndarray,
                   overlap_fraction: float) -> tuple[int, int]:
    """(rank of the best submap, best rank of a good submap), 1-based; (0, 0) when no submap
    overlaps the query at all (nothing to find)."""
    distances = np.asarray(distances, dtype=np.float64)
    overlap = np.asarray(overlap, dtype=np.float64)
    if distances.ndim != 1 or distances.shape != overlap.shape or distances.size == 0:
        raise UppnetError(f"proposal ranks need two (S,) arrays with S >= 1, got shapes "
                          f"{distances.shape} and {overlap.shape}")
    best = int(np.argmax(overlap))
    if overlap[best] <= 0.0:
        return 0, 0
    order = np.argsort(distances, kind="stable")
    rank_of = np.empty(order.size, dtype=np.int64)
    rank_of[order] = np.arange(1, order.size + 1)
    good = overlap >= overlap_fraction * overlap[best]
    return int(rank_of[best]), int(rank_of[good].min())


def proposal_row(ranking: ProposalRanking, T: np.ndarray, chosen_submap: int | None,
                 params: ProposalParams = ProposalParams()) -> dict:
    """The JSON record of one positive pair's proposal: submap count, ranks, best overlap, the
    submaps tried and whether the pipeline's chosen submap is among them."""
    overlap = submap_overlaps(ranking, T, params.overlap_radius * ranking.voxel)
    best_rank, half_rank = proposal_ranks(ranking.distances, overlap, params.overlap_fraction)
    proposed = [int(s) for s in ranking.proposed]
    return {"num_submaps": ranking.num_submaps, "best_rank": best_rank, "half_rank": half_rank,
            "best_overlap": float(overlap.max()), "best_submap": int(np.argmax(overlap)),
            "proposed": proposed,
            "chosen_in_proposed": None if chosen_submap is None else int(chosen_submap) in proposed}


def recall_at(ranks: Iterable[int], ks: Sequence[int]) -> dict[int, float | None]:
    """k -> share of the ranks (1-based; 0 = nothing to find, left out) that are <= k; None for
    every k when no rank is known."""
    known = np.asarray([r for r in ranks if r and r > 0], dtype=np.int64)
    if known.size == 0:
        return {int(k): None for k in ks}
    return {int(k): float(np.mean(known <= k)) for k in ks}


def summarize_proposals(rows: Sequence[dict], params: ProposalParams = ProposalParams()) -> dict | None:
    """recall@k of the best and of a good submap over the rows that carry a ``proposal`` record
    (positive pairs of methods with a proposal); None when no row does."""
    records = [r["proposal"] for r in rows if r.get("proposal")]
    if not records:
        return None
    best = recall_at((p["best_rank"] for p in records), params.ks)
    half = recall_at((p["half_rank"] for p in records), params.ks)
    consistent = [p["chosen_in_proposed"] for p in records if p.get("chosen_in_proposed") is not None]
    return {"num_pairs": len(records),
            "num_ranked": sum(1 for p in records if p["best_rank"] > 0),
            **{f"recall_best_at_{k}": v for k, v in best.items()},
            **{f"recall_half_at_{k}": v for k, v in half.items()},
            "chosen_in_proposed": (float(np.mean(consistent)) if consistent else None),
            "mean_num_submaps": float(np.mean([p["num_submaps"] for p in records]))}
