"""One cloud made ready for matching: its pyramid, its point-to-super-point groups and, once the
backbone has run, its features. The runtime, the torch reference, training samples and export all
make clouds with ``prepare_cloud``, so every consumer sees the same indices.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.grouping import Grouping, group_points
from uppnet_runtime.pyramid import Pyramid, build_pyramid

Backbone = Callable[[Pyramid], tuple[np.ndarray, np.ndarray]]


def gather_padded(values: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (N, C) at ``indices`` (any shape, padded with N) -> indices.shape + (C,);
    the padding index reads a zero row."""
    padded = np.concatenate([values, np.zeros((1,) + values.shape[1:], dtype=values.dtype)])
    return padded[indices]


def neighbor_features(point_features: np.ndarray, patches: np.ndarray,
                      patch_mask: np.ndarray) -> np.ndarray:
    """Max-pooled point features (N, c) over each patch (M, P) (mask (M, P) bool) -> (M, c)
    float32; a patch without points gives zeros (the NumPy twin of uppnet.patches')."""
    features = gather_padded(point_features, patches)                          # (M, P, c)
    lowest = np.finfo(features.dtype).min
    masked = np.where(patch_mask[:, :, None], features, lowest)
    pooled = masked.max(axis=1) if masked.shape[1] else np.full(
        (masked.shape[0], masked.shape[2]), lowest, dtype=features.dtype)
    return np.where(patch_mask.any(axis=1, keepdims=True), pooled, 0.0).astype(np.float32)


@dataclass(frozen=True, eq=False)
class CloudFeatures:
    """Backbone outputs of one cloud.

    point_features: (N_0, point_dim) float32. super_features: (M, super_dim) float32.
    neighbor_features: (M, point_dim) float32, point features max-pooled over each patch.
    """

    point_features: np.ndarray
    super_features: np.ndarray
    neighbor_features: np.ndarray


@dataclass(frozen=True, eq=False)
class PreparedCloud:
    """A cloud's inputs to matching.

    Attributes:
        pyramid: the Pyramid (level 0 = the voxel-subsampled points).
        grouping: the level-0 points' groups around the super points (``patches`` (M, P) int64
            padded with N_0, ``mask`` (M, P) bool, ``assignment`` (N_0,) int64).
        features: the backbone outputs, None until ``with_features`` ran.
    """

    pyramid: Pyramid
    grouping: Grouping
    features: CloudFeatures | None = None

    @property
    def patches(self) -> np.ndarray:
        """(M, P) int64 level-0 point indices of each super point's group, padded with N_0."""
        return self.grouping.patches

    @property
    def patch_mask(self) -> np.ndarray:
        """(M, P) bool, True for real patch slots."""
        return self.grouping.mask

    @property
    def points(self) -> np.ndarray:
        """(N_0, 3) float32 level-0 points."""
        return self.pyramid.points[0]

    @property
    def super_points(self) -> np.ndarray:
        """(M, 3) float32 super points."""
        return self.pyramid.super_points

    @property
    def computed(self) -> CloudFeatures:
        """The features; an UppnetError when the backbone has not run."""
        if self.features is None:
            raise UppnetError("prepared cloud: the backbone has not run on it")
        return self.features

    def with_features(self, backbone: Backbone) -> "PreparedCloud":
        """A copy with ``backbone(pyramid)`` and the neighbour features of the groups."""
        point_features, super_features = backbone(self.pyramid)
        point_features = np.asarray(point_features, dtype=np.float32)
        features = CloudFeatures(point_features=point_features,
                                 super_features=np.asarray(super_features, dtype=np.float32),
                                 neighbor_features=neighbor_features(point_features, self.patches,
                                                                     self.patch_mask))
        return replace(self, features=features)


def prepare_cloud(points: np.ndarray, config: ModelConfig, backbone: Backbone | None = None,
                  workers: int = 1) -> PreparedCloud:
    """Pyramid and groups of ``points`` (N, 3) (and the backbone's features when ``backbone``
    is given: a ``LearnedBlocks.backbone``)."""
    pyramid = build_pyramid(points, config, workers=workers)
    grouping = group_points(pyramid.points[0], pyramid.super_points, config.geometry.patch_size,
                            workers=workers)
    cloud = PreparedCloud(pyramid=pyramid, grouping=grouping)
    return cloud if backbone is None else cloud.with_features(backbone)
