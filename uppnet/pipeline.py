"""The torch reference inference pipeline of UPPNet: the runtime's orchestration, torch blocks.

tiling -> attention -> proposal -> super point matching -> point matching -> structured matching
-> RANSAC. The orchestration and every non-learned step are the runtime's NumPy code
(``uppnet_runtime.registration.register_sides``), the same code the ONNX pipeline runs; this
module only supplies ``TorchSteps``, the learned blocks evaluated in torch (eval mode, no grad), so
the two pipelines differ only in who evaluates the learned blocks. Nothing here sees a
ground-truth transform.
"""

from __future__ import annotations

import numpy as np
import torch

from uppnet.model import UPPNet
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.grouping import group_points
from uppnet_runtime.pyramid import Pyramid, build_pyramid
from uppnet_runtime.registration import Stopwatch, cloud_side, register_sides
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.submaps import whole_map_submap  # noqa: F401  (kept importable from here)


def _tensors(arrays) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(np.ascontiguousarray(array)) for array in arrays)


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array))


class TorchSteps:
    """``uppnet_runtime.registration.LearnedSteps`` backed by a torch UPPNet (NumPy in and out,
    float32; every call runs without grad)."""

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
    def attention(self, query_features: np.ndarray, submap_features: np.ndarray,
                  submap_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        query_tokens, submap_tokens = self.model.attention(
            _tensor(query_features), _tensor(submap_features), _tensor(submap_mask))
        return query_tokens.numpy(), submap_tokens.numpy()

    @torch.no_grad()
    def proposal_distances(self, query_tokens: np.ndarray, submap_tokens: np.ndarray,
                           submap_mask: np.ndarray) -> np.ndarray:
        return self.model.proposal(_tensor(query_tokens), _tensor(submap_tokens),
                                   _tensor(submap_mask)).numpy()

    @torch.no_grad()
    def super_point_scores(self, map_tokens: np.ndarray, query_tokens: np.ndarray,
                           map_neighbor: np.ndarray, query_neighbor: np.ndarray) -> np.ndarray:
        return self.model.super_scores(_tensor(map_tokens), _tensor(query_tokens),
                                       _tensor(map_neighbor), _tensor(query_neighbor)).numpy()

    @torch.no_grad()
    def point_scores(self, map_patch_features: np.ndarray,
                     query_patch_features: np.ndarray) -> np.ndarray:
        return self.model.point_matching(_tensor(map_patch_features),
                                         _tensor(query_patch_features)).numpy()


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
        RegistrationResult (transformation maps query -> map). Timings (s): "pyramid" (both
        clouds, with their groupings), "backbone" (both clouds), then "submaps", "attention",
        "proposal", "super_matching", "point_matching", "ransac" and "total".
    """
    stopwatch = Stopwatch()
    model.eval()
    steps = TorchSteps(model)
    map_pyramid = build_pyramid(map_points, config)
    query_pyramid = build_pyramid(query_points, config)
    map_grouping = group_points(map_pyramid.points[0], map_pyramid.super_points, config.patch_size)
    query_grouping = group_points(query_pyramid.points[0], query_pyramid.super_points,
                                  config.patch_size)
    stopwatch.lap("pyramid")

    map_side = cloud_side(steps, map_pyramid, map_grouping.patches, map_grouping.mask)
    query_side = cloud_side(steps, query_pyramid, query_grouping.patches, query_grouping.mask)
    stopwatch.lap("backbone")

    pair = register_sides(steps, map_side, query_side, config, seed=seed, topk=topk,
                          use_submaps=use_submaps, use_structured=use_structured,
                          stopwatch=stopwatch, caller="register_reference")
    return pair.result(stopwatch.finish())
