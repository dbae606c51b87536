"""The torch reference inference pipeline of UPPNet, in one readable function.

tiling -> attention -> proposal -> super point matching -> point matching -> structured matching
-> RANSAC. The learned blocks run in torch (eval mode, no grad); everything after them is the
runtime's NumPy code (``uppnet_runtime.sinkhorn``, ``uppnet_runtime.registration``), the same code
the ONNX pipeline uses, so the two pipelines differ only in who evaluates the learned blocks.
Nothing here sees a ground-truth transform.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from uppnet.matching import neighbor_features, patch_features
from uppnet.model import UPPNet
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.grouping import group_points
from uppnet_runtime.pyramid import build_pyramid
from uppnet_runtime.registration import (Candidate, choose_candidate, estimate_candidate, point_matches,
                                         registration_decision, super_point_matches)
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.sinkhorn import log_sinkhorn
from uppnet_runtime.submaps import Submaps, tile_submaps


def _tensors(arrays) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(np.ascontiguousarray(array)) for array in arrays)


def whole_map_submap(num_super_points: int) -> Submaps:
    """The ablation without submap proposal: one submap holding every map super point."""
    members = np.arange(num_super_points, dtype=np.int64)[None, :]
    return Submaps(centers=np.zeros((1, 2)), half_size=float("inf"), members=members,
                   mask=np.ones_like(members, dtype=bool))


def register_reference(model: UPPNet, map_points: np.ndarray, query_points: np.ndarray,
                       config: ModelConfig, seed: int = 0, topk: int | None = None,
                       use_submaps: bool = True, use_structured: bool = True) -> RegistrationResult:
    """Register ``query_points`` against ``map_points`` with the torch model.

    Args:
        model: a UPPNet (switched to eval mode here).
        map_points: (N, 3) float map cloud. query_points: (Q, 3) float query cloud.
        config: the model config (geometry, k's, thresholds, RANSAC, decision).
        seed: RANSAC seed.
        topk: submaps to try (None: config.submap_topk).
        use_submaps: False = the whole map is one submap (the ablation without proposal).
        use_structured: False = no structured matching (the ablation).

    Returns:
        RegistrationResult (transformation maps query -> map).
    """
    timings: dict[str, float] = {}
    start = clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    model.eval()
    map_pyramid = build_pyramid(map_points, config)
    query_pyramid = build_pyramid(query_points, config)
    map_level0, query_level0 = map_pyramid.points[0], query_pyramid.points[0]
    map_super, query_super = map_pyramid.super_points, query_pyramid.super_points
    map_grouping = group_points(map_level0, map_super, config.patch_size)
    query_grouping = group_points(query_level0, query_super, config.patch_size)
    lap("pyramid")

    submaps = tile_submaps(map_super, query_level0, overlap=config.submap_overlap,
                           extent_quantile=config.submap_extent_quantile) if use_submaps \
        else whole_map_submap(map_super.shape[0])
    lap("submaps")

    with torch.no_grad():
        map_point_features, map_super_features = model.extract(
            _tensors(map_pyramid.points), _tensors(map_pyramid.neighbors),
            _tensors(map_pyramid.pools), _tensors(map_pyramid.upsamples))
        query_point_features, query_super_features = model.extract(
            _tensors(query_pyramid.points), _tensors(query_pyramid.neighbors),
            _tensors(query_pyramid.pools), _tensors(query_pyramid.upsamples))
        map_neighbor = neighbor_features(map_point_features, torch.from_numpy(map_grouping.patches),
                                         torch.from_numpy(map_grouping.mask))
        query_neighbor = neighbor_features(query_point_features, torch.from_numpy(query_grouping.patches),
                                           torch.from_numpy(query_grouping.mask))
        lap("backbone")

        members = torch.from_numpy(submaps.members)
        member_mask = torch.from_numpy(submaps.mask)
        query_tokens, submap_tokens = model.attention(
            query_super_features, model.submap_features(map_super_features, members), member_mask)
        lap("attention")

        distances = model.proposal(query_tokens, submap_tokens, member_mask).numpy()
        count = submaps.num_submaps if not use_submaps else min(
            int(config.submap_topk if topk is None else topk), submaps.num_submaps)
        if count < 1:
            raise UppnetError(f"register_reference: topk must be >= 1, got {topk}")
        proposed = np.argsort(distances, kind="stable")[:count]
        lap("proposal")

        candidates: list[Candidate] = []
        super_seconds = point_seconds = ransac_seconds = 0.0
        for submap in proposed:
            tick = time.perf_counter()
            row_members = members[submap]
            scores = model.super_scores(submap_tokens[submap], query_tokens[submap],
                                        model.submap_features(map_neighbor, row_members[None])[0],
                                        query_neighbor).numpy()
            log_assignment = log_sinkhorn(scores, float(model.super_matching.slack), config.sinkhorn_iters,
                                          row_mask=member_mask[submap][None].numpy())[0]
            supers = super_point_matches(log_assignment, submaps.members[submap], map_super, query_super,
                                         config, use_structured=use_structured)
            tock = time.perf_counter()
            super_seconds += tock - tick

            map_patches = map_grouping.patches[supers.map_index]
            query_patches = query_grouping.patches[supers.query_index]
            point_scores = model.point_matching(
                patch_features(map_point_features, torch.from_numpy(map_patches)),
                patch_features(query_point_features, torch.from_numpy(query_patches))).numpy()
            point_log = log_sinkhorn(point_scores, float(model.point_matching.slack), config.sinkhorn_iters,
                                     row_mask=map_grouping.mask[supers.map_index],
                                     col_mask=query_grouping.mask[supers.query_index])
            points = point_matches(point_log, map_patches, query_patches, map_level0, query_level0,
                                   config, use_structured=use_structured)
            tick = time.perf_counter()
            point_seconds += tick - tock

            candidates.append(estimate_candidate(int(submap), points, map_level0, query_level0,
                                                 config, seed=seed))
            ransac_seconds += time.perf_counter() - tick
    timings["super_matching"] = super_seconds
    timings["point_matching"] = point_seconds
    timings["ransac"] = ransac_seconds

    winner = choose_candidate(candidates)
    chosen = candidates[winner]
    registered, reason = registration_decision(chosen.ransac.inlier_count, chosen.ransac.inlier_ratio,
                                               config)
    timings["total"] = time.perf_counter() - start
    return RegistrationResult(
        transformation=chosen.ransac.transformation, registered=registered, reason=reason,
        inlier_count=chosen.ransac.inlier_count, inlier_ratio=chosen.ransac.inlier_ratio,
        submap_index=chosen.submap_index, num_correspondences=int(chosen.src.shape[0]),
        timings=timings, correspondences=(chosen.src, chosen.dst))
