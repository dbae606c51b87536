"""The typed model configuration shared by training, export and the runtime.

One frozen dataclass holds every value the geometry, the network and the matching stages need.
The manifest of an exported model stores it verbatim (``to_dict``), and the runtime rebuilds it with
``from_dict``, so nothing is guessed at inference time. Values derived from others (the per-level
voxel sizes, radii and kernel extents) are properties, never separate fields.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from uppnet_runtime.errors import UppnetError


@dataclass(frozen=True)
class ModelConfig:
    # --- geometry (paper: 1 m voxel on KITTI-UPP; KPConv radius 2.5 x voxel, sigma 1 x voxel) ---
    voxel: float = 1.0
    num_levels: int = 3
    radius_factor: float = 2.5
    sigma_factor: float = 1.0
    neighbor_limits: tuple[int, ...] = (32, 32, 32)
    pool_limits: tuple[int, ...] = (32, 32)
    patch_size: int = 32

    # --- network ---
    kernel_points: int = 15
    input_dim: int = 1
    encoder_dims: tuple[int, ...] = (64, 128, 256)
    point_dim: int = 32
    super_dim: int = 256
    num_heads: int = 4
    descriptor_dim: int = 256
    gem_p_init: float = 3.0
    slack_init: float = 1.0

    # --- matching ---
    sinkhorn_iters: int = 100
    submap_topk: int = 3
    submap_overlap: float = 0.5
    super_topk: int = 16
    super_threshold: float = 0.01
    point_topk: int = 16
    point_threshold: float = 0.01
    super_compatibility: float = 3.0
    point_compatibility: float = 1.0
    max_correspondences: int = 4000

    # --- pose ---
    ransac_threshold: float = 0.6
    ransac_max_iterations: int = 20000
    ransac_confidence: float = 0.9999
    min_inliers: int = 10
    min_inlier_ratio: float = 0.05

    # --- ground truth for the losses (paper appendix: tau_g) ---
    overlap_threshold: float = 1.0
    point_positive_radius: float = 0.6

    # --- network details (fields added with the model, issue 4) ---
    # Residual KPConv blocks after the first (strided) KPConv of each encoder level.
    encoder_blocks: tuple[int, ...] = (0, 1, 1)
    # GroupNorm groups of every normalised layer; each encoder/decoder width must divide by it.
    norm_groups: int = 8
    # Negative slope of the LeakyReLU after each normalised layer.
    leaky_slope: float = 0.1
    # Seed of the repulsion optimisation that places the KPConv kernel points (stored as buffers).
    kernel_seed: int = 0
    # Hidden width of the attention feed-forward layers, as a multiple of super_dim.
    attention_ffn_factor: int = 2
    # Lower clamp of the lifted features before GeM pooling (x^p needs x > 0).
    gem_eps: float = 1e-6
    # Submap half-size v = this quantile of the query points' x-y distances from the centre of
    # their x-y bounding box (uppnet_runtime.submaps; 1.0 = the farthest point). A LiDAR scan's far
    # tail is a few sparse rings, so 0.9 keeps submaps (and the attention's token count) smaller.
    submap_extent_quantile: float = 0.9
    # Initial value of the learned factor beta in the submap score -beta * d^GD (descriptors are
    # L2-normalised, so d^GD lies in [0, sqrt(2)]).
    submap_distance_scale: float = 10.0

    # --- training (which parts of a pair one step supervises) ---
    # Submaps that go through the attention per training step: the ground-truth best submap plus
    # (train_submaps - 1) others drawn at random; L_s is computed over these.
    train_submaps: int = 3
    # Ground-truth super point pairs (min overlap ratio > 0) sampled per step for L_p.
    train_point_patches: int = 128
    # Final Sinkhorn iterations autograd tracks in training (the earlier ones run without
    # recording: same forward values, truncated backpropagation, far less time and memory).
    train_sinkhorn_grad_iters: int = 10
    # Loss weights of L = L_s + lambda_g L_g + lambda_p L_p (paper: both 1).
    lambda_g: float = 1.0
    lambda_p: float = 1.0

    def __post_init__(self) -> None:
        if self.num_levels < 2:
            raise UppnetError(f"config: num_levels must be >= 2, got {self.num_levels}")
        if len(self.neighbor_limits) != self.num_levels:
            raise UppnetError(
                f"config: neighbor_limits has {len(self.neighbor_limits)} entries for "
                f"{self.num_levels} levels"
            )
        if len(self.pool_limits) != self.num_levels - 1:
            raise UppnetError(
                f"config: pool_limits has {len(self.pool_limits)} entries, expected {self.num_levels - 1}"
            )
        if self.voxel <= 0:
            raise UppnetError(f"config: voxel must be positive, got {self.voxel}")

    # derived values -------------------------------------------------------------------------
    @property
    def level_voxels(self) -> tuple[float, ...]:
        """Voxel size of each pyramid level: voxel * 2^l."""
        return tuple(self.voxel * 2.0**level for level in range(self.num_levels))

    @property
    def level_radii(self) -> tuple[float, ...]:
        """Radius of the KPConv neighbourhood at each level: radius_factor * level voxel."""
        return tuple(self.radius_factor * v for v in self.level_voxels)

    @property
    def level_sigmas(self) -> tuple[float, ...]:
        """Kernel point influence extent at each level: sigma_factor * level voxel."""
        return tuple(self.sigma_factor * v for v in self.level_voxels)

    @property
    def super_point_voxel(self) -> float:
        return self.level_voxels[-1]

    # serialisation --------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {f.name: (list(v) if isinstance(v, tuple) else v)
                for f, v in ((f, getattr(self, f.name)) for f in dataclasses.fields(self))}

    @classmethod
    def from_dict(cls, values: dict, source: object = "config") -> "ModelConfig":
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise UppnetError(f"unknown config keys {unknown}", source)
        kwargs = {}
        for name, value in values.items():
            default = known[name].default
            kwargs[name] = tuple(int(x) if isinstance(default[0], int) else x for x in value) \
                if isinstance(default, tuple) else value
        return cls(**kwargs)

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    @classmethod
    def load(cls, path: str | Path) -> "ModelConfig":
        path = Path(path)
        if not path.is_file():
            raise UppnetError("config file not found", path)
        try:
            values = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise UppnetError(f"not valid JSON ({exc.msg} at line {exc.lineno})", path) from None
        if not isinstance(values, dict):
            raise UppnetError("a config file must hold a JSON object", path)
        return cls.from_dict(values, source=path)
