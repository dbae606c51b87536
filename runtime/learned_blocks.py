"""The learned blocks a pipeline evaluates, as one protocol with NumPy in and out (float32).

Two implementations exist and nothing else differs between the two pipelines:
``uppnet_runtime.onnx_blocks.OnnxBlocks`` (the exported graphs in onnxruntime) and
``uppnet.pipeline.TorchBlocks`` (the torch modules, no grad). The method names are the block names
of the manifest and of ``uppnet.model.UPPNet``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from uppnet_runtime.pyramid import Pyramid


class LearnedBlocks(Protocol):
    """super_slack / point_slack: the learned slack scores of the two Sinkhorns."""

    super_slack: float
    point_slack: float

    def backbone(self, pyramid: Pyramid) -> tuple[np.ndarray, np.ndarray]:
        """Pyramid -> (point features (N_0, point_dim), super point features (M, super_dim))."""

    def query_attention(self, query_features: np.ndarray) -> np.ndarray:
        """query (Q', C) -> the query after its first self-attention (Q', C), once per query."""

    def attention(self, attended_query: np.ndarray, submap_features: np.ndarray,
                  submap_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """attended query (Q', C) from ``query_attention``, submaps (S, K, C), mask (S, K) bool
        -> (query tokens (S, Q', C), submap tokens (S, K, C))."""

    def proposal(self, query_tokens: np.ndarray, submap_tokens: np.ndarray,
                 submap_mask: np.ndarray) -> np.ndarray:
        """Attention outputs (S, Q', C), (S, K, C) and the mask (S, K) -> descriptor distances (S,)."""

    def super_matching(self, map_tokens: np.ndarray, query_tokens: np.ndarray,
                       map_neighbor_features: np.ndarray,
                       query_neighbor_features: np.ndarray) -> np.ndarray:
        """Tokens (B, K, C), (B, Q', C), neighbour features (B, K, c), (B, Q', c) -> (B, K, Q')."""

    def point_matching(self, map_patch_features: np.ndarray,
                       query_patch_features: np.ndarray) -> np.ndarray:
        """Patch point features (B, P, c), (B, P', c), B >= 1 -> point scores (B, P, P')."""
