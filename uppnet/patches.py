"""Point features of patches, shared by super point and point matching (paper Sec. 3.4 and 3.5).

A patch is a super point's group of level-0 points, capped at patch_size points and padded with
the shadow index N. ``patch_features`` gathers the point features of patches (what point matching
compares), ``neighbor_features`` max-pools them per patch (the neighbour features of super point
matching); the NumPy twin of the latter is ``uppnet_runtime.prepared_cloud.neighbor_features``.
Plain-tensor functions (ONNX export).
"""

from __future__ import annotations

import torch

from uppnet.kpconv import gather_rows, pad_shadow_row


def patch_features(point_features: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
    """Point features of patches: point_features (N, c), patches (..., P) int64 padded with N
    -> (..., P, c), zeros at padded slots."""
    return gather_rows(pad_shadow_row(point_features), patches)


def neighbor_features(point_features: torch.Tensor, patches: torch.Tensor,
                      patch_mask: torch.Tensor) -> torch.Tensor:
    """Max-pooled point features of every patch.

    point_features (N, c), patches (M, P) int64 padded with N, patch_mask (M, P) bool
    -> (M, c); a patch without points gives zeros.
    """
    features = patch_features(point_features, patches)                      # (M, P, c)
    lowest = torch.finfo(features.dtype).min
    masked = torch.where(patch_mask.unsqueeze(2), features, torch.full_like(features, lowest))
    pooled = masked.max(dim=1).values
    has_points = patch_mask.any(dim=1, keepdim=True)
    return torch.where(has_points, pooled, torch.zeros_like(pooled))
