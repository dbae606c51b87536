"""One training step's inputs and ground truth, from map points, query points and T_gt (NumPy).

``make_sample`` builds, with the runtime's own geometry (so training sees exactly the indices
inference sees):

* both prepared clouds (``uppnet_runtime.prepared_cloud.prepare_cloud``: KPConv pyramid and the
  point-to-super-point groups of the level-0 points), exactly as inference makes them;
* the submap tiling of the map (``uppnet_runtime.submaps.tile_submaps``, sized by the query's
  level-0 points), of which every submap goes into the step by default
  (``supervision.train_submaps = 0``), capped at ``supervision.max_train_submaps``: the
  ground-truth best submap (highest Zhat_s(s, query)) first, then the hardest negatives (largest
  overlap below the best) and random others (``select_step_submaps``);
* the ground truth of the three losses (formulas in ``uppnet.losses``): the submap label matrix,
  the super point label matrix of the best submap, and ``supervision.train_point_patches`` super
  point pairs (Zhat_g > 0, anywhere in the map, drawn at random) with their binary point labels.

Overlap ratios use the full groups (every level-0 point joins its nearest super point) and the
distance tau_g = ``supervision.overlap_threshold`` between a map point and a query point moved by T_gt.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet.train_config import SupervisionConfig
from uppnet_runtime.grouping import Grouping
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet_runtime.se3 import transform_points
from uppnet_runtime.submaps import Submaps, tile_submaps


@dataclass(frozen=True, eq=False)
class PairSample:
    """Everything one training step needs (NumPy arrays; ``to_torch`` gives the same dataclass
    holding torch tensors). N_l / Q_l: map / query points of level l, M / Q': super points,
    P: patch_size, S: submaps of the step, K: Kmax members, B: sampled patch pairs.

    Attributes:
        map_points, map_neighbors, map_pools, map_upsamples: the map pyramid (tuples per level,
            see ``uppnet_runtime.pyramid.Pyramid``; float32 points, int64 indices).
        query_points, query_neighbors, query_pools, query_upsamples: the query pyramid.
        map_patches: (M, P) int64 level-0 map point indices of each group, padded with N_0.
        map_patch_mask: (M, P) bool.
        query_patches: (Q', P) int64, padded with Q_0. query_patch_mask: (Q', P) bool.
        submap_members: (S, K) int64 map super point indices, padded with M; row 0 is the
            ground-truth best submap.
        submap_mask: (S, K) bool.
        submap_indices: (S,) int64 index of each row in the full tiling.
        submap_labels: (S+1, 2) float32 Zhat_s (column 0 = the query, column 1 / row S = slack).
        super_labels: (K+1, Q'+1) float32 Zhat_g of submap row 0 (rows = its member slots, row K
            = slack; padded slots are 0).
        patch_pairs: (B, 2) int64 (map super point, query super point) ground-truth pairs.
        point_labels: (B, P+1, P+1) float32 binary Zhat of the pairs' patches (slack last).
        transform: (4, 4) float64 T_gt (map ~= T @ query).
    """

    map_points: tuple
    map_neighbors: tuple
    map_pools: tuple
    map_upsamples: tuple
    query_points: tuple
    query_neighbors: tuple
    query_pools: tuple
    query_upsamples: tuple
    map_patches: np.ndarray
    map_patch_mask: np.ndarray
    query_patches: np.ndarray
    query_patch_mask: np.ndarray
    submap_members: np.ndarray
    submap_mask: np.ndarray
    submap_indices: np.ndarray
    submap_labels: np.ndarray
    super_labels: np.ndarray
    patch_pairs: np.ndarray
    point_labels: np.ndarray
    transform: np.ndarray

    @property
    def num_submaps(self) -> int:
        return int(self.submap_members.shape[0])

    def to_torch(self, device=None) -> "PairSample":
        """The same sample with every array as a torch tensor (bool, int64, float32 / float64
        kept), on ``device`` (None: CPU)."""
        import torch

        def convert(value):
            if isinstance(value, tuple):
                return tuple(convert(item) for item in value)
            return torch.from_numpy(np.ascontiguousarray(value)).to(device)

        return PairSample(**{field.name: convert(getattr(self, field.name))
                             for field in dataclasses.fields(self)})


@dataclass(frozen=True, eq=False)
class OverlapPairs:
    """Level-0 (map point, query point) pairs closer than tau_g under T_gt, and group sizes.

    Attributes:
        map_index, query_index: (E,) int64 level-0 point indices of the pairs.
        map_group, query_group: (E,) int64 their super points.
        map_group_sizes: (M,) int64 points per map group. query_group_sizes: (Q',) int64.
    """

    map_index: np.ndarray
    query_index: np.ndarray
    map_group: np.ndarray
    query_group: np.ndarray
    map_group_sizes: np.ndarray
    query_group_sizes: np.ndarray


def overlap_pairs(map_points: np.ndarray, query_points_in_map: np.ndarray, map_grouping: Grouping,
                  query_grouping: Grouping, num_map_super: int, num_query_super: int,
                  tau: float) -> OverlapPairs:
    """All (map, query) level-0 point pairs within ``tau`` (query points already moved by T_gt)."""
    pairs = cKDTree(map_points).query_ball_tree(cKDTree(query_points_in_map), r=tau)
    lengths = np.fromiter((len(p) for p in pairs), dtype=np.int64, count=len(pairs))
    map_index = np.repeat(np.arange(len(pairs), dtype=np.int64), lengths)
    query_index = (np.concatenate([np.asarray(p, dtype=np.int64) for p in pairs if p])
                   if lengths.sum() else np.zeros(0, dtype=np.int64))
    return OverlapPairs(
        map_index=map_index, query_index=query_index,
        map_group=map_grouping.assignment[map_index], query_group=query_grouping.assignment[query_index],
        map_group_sizes=np.bincount(map_grouping.assignment, minlength=num_map_super),
        query_group_sizes=np.bincount(query_grouping.assignment, minlength=num_query_super))


def _distinct_per_key(points: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted distinct keys and, for each, how many distinct points carry it."""
    if keys.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    distinct = np.unique(np.stack([keys, points], axis=1), axis=0)
    unique_keys, counts = np.unique(distinct[:, 0], return_counts=True)
    return unique_keys, counts.astype(np.int64)


def super_point_overlaps(overlaps: OverlapPairs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zhat_g(i', j') = min(r(i', j'), r(j', i')) of every super point pair with overlap.

    r(i', j') = (map points of G_i' with a query point of G_j' within tau) / |G_i'|, and r(j', i')
    the same from the query side. Returns (map_super (E',) int64, query_super (E',) int64,
    ratio (E',) float64 > 0), ordered by (map_super, query_super).
    """
    num_query_super = overlaps.query_group_sizes.size
    keys = overlaps.map_group * num_query_super + overlaps.query_group
    unique_keys, map_counts = _distinct_per_key(overlaps.map_index, keys)
    _, query_counts = _distinct_per_key(overlaps.query_index, keys)  # same sorted keys
    map_super, query_super = np.divmod(unique_keys, num_query_super)
    ratio_map = map_counts / overlaps.map_group_sizes[map_super]
    ratio_query = query_counts / overlaps.query_group_sizes[query_super]
    return map_super, query_super, np.minimum(ratio_map, ratio_query)


def _fraction_overlapped(indices: np.ndarray, groups: np.ndarray, group_sizes: np.ndarray) -> np.ndarray:
    """(G,) float64 per group: distinct points among ``indices`` (points with a partner) over the
    group's size; ``groups`` holds the group of each entry of ``indices``."""
    unique_groups, counts = _distinct_per_key(indices, groups)
    fraction = np.zeros(group_sizes.size)
    fraction[unique_groups] = counts / np.maximum(group_sizes[unique_groups], 1)
    return fraction


def submap_labels(overlaps: OverlapPairs, member_matrix: np.ndarray, num_query_points: int) -> np.ndarray:
    """Zhat_s of all submaps: (S+1, 2) float64 (``uppnet.losses``); member_matrix (S, M) bool."""
    num_submaps = member_matrix.shape[0]
    labels = np.zeros((num_submaps + 1, 2))
    members = member_matrix.astype(np.float64)
    sizes = members @ overlaps.map_group_sizes.astype(np.float64)
    overlapped = _fraction_overlapped(overlaps.map_index, overlaps.map_group,
                                      overlaps.map_group_sizes) * overlaps.map_group_sizes
    ratio_submap = (members @ overlapped) / np.maximum(sizes, 1.0)                    # r(S_s, Y)
    ratio_query = np.zeros(num_submaps)                                               # r(Y, S_s)
    for submap in range(num_submaps):
        inside = member_matrix[submap, overlaps.map_group]
        ratio_query[submap] = np.unique(overlaps.query_index[inside]).size / max(num_query_points, 1)
    labels[:num_submaps, 0] = np.minimum(ratio_submap, ratio_query)
    labels[:num_submaps, 1] = 1.0 - ratio_submap
    labels[num_submaps, 0] = 1.0 - np.unique(overlaps.query_index).size / max(num_query_points, 1)
    return labels


def super_point_labels(overlaps: OverlapPairs, pair_map: np.ndarray, pair_query: np.ndarray,
                       pair_ratio: np.ndarray, members: np.ndarray, member_count: int,
                       num_map_super: int) -> np.ndarray:
    """Zhat_g of one submap: (K+1, Q'+1) float64; rows = the member slots of ``members`` (K,)."""
    num_slots = members.shape[0]
    num_query_super = overlaps.query_group_sizes.size
    labels = np.zeros((num_slots + 1, num_query_super + 1))
    slot_of = np.full(num_map_super + 1, -1, dtype=np.int64)
    slot_of[members[:member_count]] = np.arange(member_count)
    slots = slot_of[pair_map]
    inside = slots >= 0
    labels[slots[inside], pair_query[inside]] = pair_ratio[inside]
    # slack column: 1 - r(i'), r(i') against the whole query
    ratio_map = _fraction_overlapped(overlaps.map_index, overlaps.map_group, overlaps.map_group_sizes)
    labels[:member_count, num_query_super] = 1.0 - ratio_map[members[:member_count]]
    # slack row: 1 - r(j'), r(j') against the points of this submap
    in_submap = slot_of[overlaps.map_group] >= 0
    ratio_query = _fraction_overlapped(overlaps.query_index[in_submap], overlaps.query_group[in_submap],
                                       overlaps.query_group_sizes)
    labels[num_slots, :num_query_super] = 1.0 - ratio_query
    return labels


def point_labels(map_points: np.ndarray, query_points_in_map: np.ndarray, map_patches: np.ndarray,
                 query_patches: np.ndarray, radius: float) -> np.ndarray:
    """Binary Zhat of patch pairs: (B, P+1, P+1) float64 (``uppnet.losses``).

    map_patches (B, P) / query_patches (B, P) index the level-0 points, padded with their size.
    """
    num_pairs, patch = map_patches.shape
    labels = np.zeros((num_pairs, patch + 1, patch + 1))
    if num_pairs == 0:
        return labels
    map_valid = map_patches < map_points.shape[0]
    query_valid = query_patches < query_points_in_map.shape[0]
    padded_map = np.concatenate([map_points, np.zeros((1, 3), map_points.dtype)])
    padded_query = np.concatenate([query_points_in_map, np.zeros((1, 3), query_points_in_map.dtype)])
    a = padded_map[map_patches].astype(np.float64)                                     # (B, P, 3)
    b = padded_query[query_patches].astype(np.float64)
    distances = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=3)            # (B, P, P)
    positive = (distances < radius) & map_valid[:, :, None] & query_valid[:, None, :]
    labels[:, :patch, :patch] = positive
    labels[:, :patch, patch] = map_valid & ~positive.any(axis=2)
    labels[:, patch, :patch] = query_valid & ~positive.any(axis=1)
    return labels


def select_step_submaps(overlap: np.ndarray, supervision: SupervisionConfig,
                        rng: np.random.Generator) -> np.ndarray:
    """The submaps one step supervises, as (S',) int64 tiling indices; entry 0 is the best.

    overlap: (S,) float, Zhat_s(s, query) of every submap of the tiling. S' =
    ``supervision.step_submap_count(S)``. When S' = S every submap is kept (the best first, then
    the others in tiling order). Otherwise, after the best: the round(hard_negative_fraction *
    (S' - 1)) others with the largest overlap (ties by tiling index), then others drawn at random
    without replacement from the rest. The rng is used only in the capped case.
    """
    overlap = np.asarray(overlap, dtype=np.float64)
    if overlap.ndim != 1 or overlap.size == 0:
        raise UppnetError(f"select_step_submaps: need (S,) overlaps with S >= 1, got {overlap.shape}")
    num_submaps = overlap.shape[0]
    best = int(np.argmax(overlap))
    others = np.array([s for s in range(num_submaps) if s != best], dtype=np.int64)
    count = supervision.step_submap_count(num_submaps)
    if count >= num_submaps:
        return np.concatenate([[best], others]).astype(np.int64)
    slots = count - 1
    num_hard = min(int(round(supervision.hard_negative_fraction * slots)), slots)
    by_overlap = others[np.argsort(-overlap[others], kind="stable")]
    hard, rest = by_overlap[:num_hard], by_overlap[num_hard:]
    random_part = rng.choice(rest, size=slots - num_hard, replace=False) if slots > num_hard \
        else np.zeros(0, dtype=np.int64)
    return np.concatenate([[best], hard, random_part]).astype(np.int64)


def make_sample(map_points: np.ndarray, query_points: np.ndarray, T_gt: np.ndarray,
                config: ModelConfig, supervision: SupervisionConfig = SupervisionConfig(),
                rng: np.random.Generator | None = None, workers: int = 1) -> PairSample:
    """Build one training sample (module docstring).

    Args:
        map_points: (N, 3) float map cloud (any density; subsampled at config.geometry.voxel here).
        query_points: (Q, 3) float query cloud, in its own frame.
        T_gt: (4, 4) float, map ~= T_gt @ query.
        config: the model config. supervision: what the step supervises (training config).
        rng: draws the random capped submaps and the patch pairs; None = ``np.random.default_rng(0)``.
        workers: threads of the tree queries.

    Returns:
        The PairSample.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    T_gt = np.asarray(T_gt, dtype=np.float64)
    if T_gt.shape != (4, 4):
        raise UppnetError(f"make_sample: T_gt must be (4, 4), got {T_gt.shape}")
    map_cloud = prepare_cloud(map_points, config, workers=workers)
    query_cloud = prepare_cloud(query_points, config, workers=workers)
    map_pyramid, query_pyramid = map_cloud.pyramid, query_cloud.pyramid
    map_grouping, query_grouping = map_cloud.grouping, query_cloud.grouping
    map_level0, query_level0 = map_cloud.points, query_cloud.points
    map_super, query_super = map_cloud.super_points, query_cloud.super_points
    submaps: Submaps = tile_submaps(map_super, query_level0, overlap=config.matching.submap_overlap,
                           extent_quantile=config.matching.submap_extent_quantile)

    query_in_map = transform_points(T_gt, query_level0.astype(np.float64))
    overlaps = overlap_pairs(map_level0, query_in_map, map_grouping, query_grouping,
                             map_super.shape[0], query_super.shape[0], supervision.overlap_threshold)

    # submaps of this step: the best one, then (all, or capped: hardest negatives + random) others
    all_submap_labels = submap_labels(overlaps, submaps.member_matrix(map_super.shape[0]),
                                      query_level0.shape[0])
    chosen = select_step_submaps(all_submap_labels[:submaps.num_submaps, 0], supervision, rng)
    counts = submaps.counts[chosen]
    width = int(counts.max())
    members = submaps.members[chosen, :width]
    mask = submaps.mask[chosen, :width]
    step_labels = np.concatenate([all_submap_labels[chosen], all_submap_labels[submaps.num_submaps:]],
                                 axis=0)

    pair_map, pair_query, pair_ratio = super_point_overlaps(overlaps)
    super_labels = super_point_labels(overlaps, pair_map, pair_query, pair_ratio, members[0],
                                      int(counts[0]), map_super.shape[0])

    num_patches = min(int(supervision.train_point_patches), pair_map.size)
    picked = np.sort(rng.choice(pair_map.size, size=num_patches, replace=False)) if num_patches \
        else np.zeros(0, dtype=np.int64)
    patch_pairs = np.stack([pair_map[picked], pair_query[picked]], axis=1).astype(np.int64) \
        if num_patches else np.zeros((0, 2), dtype=np.int64)
    labels_p = point_labels(map_level0, query_in_map, map_grouping.patches[patch_pairs[:, 0]],
                            query_grouping.patches[patch_pairs[:, 1]], supervision.point_positive_radius)

    return PairSample(
        map_points=map_pyramid.points, map_neighbors=map_pyramid.neighbors,
        map_pools=map_pyramid.pools, map_upsamples=map_pyramid.upsamples,
        query_points=query_pyramid.points, query_neighbors=query_pyramid.neighbors,
        query_pools=query_pyramid.pools, query_upsamples=query_pyramid.upsamples,
        map_patches=map_grouping.patches, map_patch_mask=map_grouping.mask,
        query_patches=query_grouping.patches, query_patch_mask=query_grouping.mask,
        submap_members=members, submap_mask=mask, submap_indices=chosen,
        submap_labels=step_labels.astype(np.float32), super_labels=super_labels.astype(np.float32),
        patch_pairs=patch_pairs, point_labels=labels_p.astype(np.float32), transform=T_gt)
