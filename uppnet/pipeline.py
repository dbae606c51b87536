"""The torch reference inference pipeline of UPPNet: the runtime's orchestration, torch blocks.

tiling -> attention -> proposal -> super point matching -> point matching -> structured matching
-> RANSAC. The orchestration and every non-learned step are the runtime's NumPy code
(``uppnet_runtime.registration.register_sides``), the same code the ONNX pipeline runs; this
module only supplies ``TorchBlocks``, the learned blocks evaluated in torch (eval mode, no grad), so
the two pipelines differ only in who evaluates the learned blocks. Nothing here sees a
ground-truth transform.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from uppnet.model import UPPNet
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.local_frame import make_frame, to_caller_frames
from uppnet_runtime.matches import MatchingCriteria
from uppnet_runtime.pipeline import _sensor_xy
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet_runtime.pyramid import Pyramid
from uppnet_runtime.registration import register_sides
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.place_ranking import MapPlaces, place_ranks
from uppnet_runtime.places import PlaceConfig, query_place_descriptor
from uppnet_runtime.submap_proposal import SearchCriteria, tile_for_query
from uppnet_runtime.timing import Stopwatch
from uppnet_runtime.verification import MapVerifier, verify_pair


def _tensors(arrays) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(np.ascontiguousarray(array)) for array in arrays)


class TorchBlocks:
    """``uppnet_runtime.learned_blocks.LearnedBlocks`` backed by a torch UPPNet (NumPy in and
    out, float32; every call runs without grad)."""

    def __init__(self, model: UPPNet):
        self.model = model
        self.super_slack = float(model.super_matching.slack.detach())
        self.point_slack = float(model.point_matching.slack.detach())

    @torch.no_grad()
    def backbone(self, pyramid: Pyramid) -> tuple[np.ndarray, np.ndarray]:
        point_features, super_features = self.model.extract(
            _tensors(pyramid.points), _tensors(pyramid.neighbors), _tensors(pyramid.pools),
            _tensors(pyramid.upsamples))
        return point_features.numpy(), super_features.numpy()

    @torch.no_grad()
    def query_attention(self, query_features: np.ndarray) -> np.ndarray:
        return self.model.attention.attend_query(*_tensors((query_features,))).numpy()

    @torch.no_grad()
    def attention(self, attended_query: np.ndarray, submap_features: np.ndarray,
                  submap_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        query_tokens, submap_tokens = self.model.attention.attend_submaps(*_tensors(
            (attended_query, submap_features, submap_mask)))
        return query_tokens.numpy(), submap_tokens.numpy()

    @torch.no_grad()
    def proposal(self, query_tokens: np.ndarray, submap_tokens: np.ndarray,
                 submap_mask: np.ndarray) -> np.ndarray:
        return self.model.proposal(*_tensors((query_tokens, submap_tokens, submap_mask))).numpy()

    @torch.no_grad()
    def super_matching(self, map_tokens: np.ndarray, query_tokens: np.ndarray,
                       map_neighbor_features: np.ndarray,
                       query_neighbor_features: np.ndarray) -> np.ndarray:
        return self.model.super_matching(*_tensors(
            (map_tokens, query_tokens, map_neighbor_features, query_neighbor_features))).numpy()

    @torch.no_grad()
    def point_matching(self, map_patch_features: np.ndarray,
                       query_patch_features: np.ndarray) -> np.ndarray:
        return self.model.point_matching(*_tensors((map_patch_features,
                                                    query_patch_features))).numpy()


def register_reference(model: UPPNet, map_points: np.ndarray, query_points: np.ndarray,
                       config: ModelConfig, seed: int = 0, topk: int | None = None,
                       use_submaps: bool = True, use_structured: bool = True,
                       level: bool = True,
                       search: SearchCriteria = SearchCriteria(),
                       criteria: MatchingCriteria = MatchingCriteria(),
                       places: PlaceConfig | None = PlaceConfig()) -> RegistrationResult:
    """Register ``query_points`` against ``map_points`` with the torch model.

    Args:
        model: a UPPNet (switched to eval mode here).
        map_points: (N, 3) float map cloud. query_points: (Q, 3) float query cloud.
        config: the model config.
        seed: RANSAC seed.
        topk: submaps to try (None: the config's submap_topk).
        use_submaps: False = the whole map is one submap (the ablation without proposal).
        use_structured: False = no structured matching (the ablation).
        level: level both clouds by their dominant plane, as the runtime does (local frames
            around float64 origins, ``uppnet_runtime.local_frame``; the answer is in the
            caller's frames). The decision is the runtime's uncalibrated one
            (``uppnet_runtime.verification.verify_pair``).
        search: the runtime's adaptive search (used when ``topk`` is None), stopping at the
            first round whose coarse winner that decision registers (the runtime's with
            ``refine=False``).
        criteria: the matching stages' runtime settings, as the runtime's Registrar takes them
            (its structured matching threads included).
        places: the place ranking of the submaps, as the Registrar's ``places`` (the same NumPy
            code, ``uppnet_runtime.retrieval.place_ranks``); None: the learned proposal.

    Returns:
        RegistrationResult (transformation maps query -> map). Timings (s): "pyramid" (both
        clouds, with their groups), "backbone" (both clouds), then ``register_sides``'s stages
        and "total".
    """
    stopwatch = Stopwatch()
    model.eval()
    blocks = TorchBlocks(model)
    voxel = config.geometry.voxel
    with stopwatch.stage("pyramid"):
        map_frame = make_frame(map_points, voxel, level)
        query_frame = make_frame(query_points, voxel, level)
        map_cloud = prepare_cloud(map_frame.to_local(map_points).astype(np.float32), config)
        query_cloud = prepare_cloud(query_frame.to_local(query_points).astype(np.float32), config)
    with stopwatch.stage("backbone"):
        map_cloud = map_cloud.with_features(blocks.backbone)
        query_cloud = query_cloud.with_features(blocks.backbone)
    verifier = MapVerifier.build(map_cloud.points, voxel)

    def decision(pair):
        return verify_pair(verifier, query_cloud.points, pair,
                           np.asarray(pair.chosen.ransac.transformation, dtype=np.float64),
                           None, config.pose)

    submaps, ranked = None, None
    if places is not None and use_submaps:
        with stopwatch.stage("places"):
            submaps = tile_for_query(map_cloud, query_cloud, config.matching)
            query = query_place_descriptor(query_cloud.points,
                                           _sensor_xy(query_frame, query_cloud.points), places)
            ranked = place_ranks(MapPlaces.build(map_cloud.points, places), query,
                                 submaps, map_cloud.super_points, places)
    pair = register_sides(blocks, map_cloud, query_cloud, config, seed=seed, topk=topk,
                          use_submaps=use_submaps, use_structured=use_structured,
                          stopwatch=stopwatch, caller="register_reference", search=search,
                          criteria=criteria,
                          settled=lambda pair: search.stops(*decision(pair)[:2]),
                          submaps=submaps, ranked=ranked)
    registered, confidence, reason, evidence = decision(pair)
    result = replace(pair.result(stopwatch.finish()), registered=registered, reason=reason,
                     confidence=confidence, evidence=evidence)
    return to_caller_frames(result, map_frame, query_frame)
