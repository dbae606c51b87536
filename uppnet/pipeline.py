"""The torch reference inference pipeline of UPPNet: the runtime's steps, torch's blocks.

``register_reference`` runs the runtime's ``Registrar`` (``uppnet_runtime.pipeline``: the
query's preparation, the submap ranking, the search's rounds with their ICP, verification and
place rounds) with ``TorchBlocks``, the learned blocks evaluated in torch (eval mode, no grad),
so the ONNX and torch pipelines differ only in who evaluates the learned blocks, and the parity
tests cover what ships. Nothing here sees a ground-truth transform.
"""

from __future__ import annotations


import numpy as np
import torch

from uppnet.model import UPPNet
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.free_space import FreeSpaceCriteria
from uppnet_runtime.matches import MatchingCriteria
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.pyramid import Pyramid
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.places import PlaceConfig
from uppnet_runtime.search import SearchPolicy
from uppnet_runtime.settings import RuntimeConfig, VerificationSettings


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


def reference_registrar(model: UPPNet, config: ModelConfig, threads: int = 1,
                        search: SearchPolicy = SearchPolicy(),
                        criteria: MatchingCriteria = MatchingCriteria(),
                        places: PlaceConfig | None = PlaceConfig(),
                        free_space: FreeSpaceCriteria | None = FreeSpaceCriteria()) -> Registrar:
    """The runtime's Registrar with ``model``'s blocks in torch (switched to eval mode), no
    calibration (the decision on the RANSAC minimums and the geometric evidence)."""
    model.eval()
    settings = RuntimeConfig(search=search, matching=criteria, places=places,
                             verification=VerificationSettings(free_space=free_space))
    return Registrar.from_blocks(config, TorchBlocks(model), settings, threads=threads)


def register_reference(model: UPPNet, map_points: np.ndarray, query_points: np.ndarray,
                       config: ModelConfig, seed: int = 0, topk: int | None = None,
                       use_submaps: bool = True, use_structured: bool = True,
                       level: bool = True, refine: bool = True,
                       search: SearchPolicy = SearchPolicy(),
                       criteria: MatchingCriteria = MatchingCriteria(),
                       places: PlaceConfig | None = PlaceConfig()) -> RegistrationResult:
    """Register ``query_points`` (Q, 3) against ``map_points`` (N, 3) with the torch model,
    exactly as ``Registrar.register`` does with the exported graphs (``reference_registrar``).

    seed / topk / use_submaps / use_structured change ``search`` (the runtime's SearchPolicy);
    level: level both clouds by their dominant plane; refine: the final ICP; criteria: the
    matching stages' runtime settings; places: the place ranking (None: the learned proposal).
    Returns the RegistrationResult (transformation maps query -> map, the caller's frames).
    """
    registrar = reference_registrar(model, config, search=search, criteria=criteria,
                                    places=places)
    return registrar.register(map_points, query_points, seed=seed, topk=topk,
                              use_submaps=use_submaps, use_structured=use_structured,
                              level=level, refine=refine)
