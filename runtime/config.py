"""The typed model configuration shared by training, export and the runtime.

``ModelConfig`` is four frozen sections, one per part of the pipeline:

* ``geometry``: the voxel grid, the KPConv pyramid and the point-to-super-point groups;
* ``network``: the learned blocks' sizes and initial values;
* ``matching``: submap tiling and proposal, Sinkhorn, the k's and thresholds, structured matching;
* ``pose``: RANSAC and the registration decision.

What only training needs (loss ground truth, supervision sizes, loss weights) lives in the training
config (``uppnet.train_config.SupervisionConfig``), not here. The manifest of an exported model
stores ``to_dict()`` (one object per section) and the runtime rebuilds it with ``from_dict``;
``from_flat_dict`` reads the one-record layout of manifest format 1 and older checkpoints (their
training-only keys are returned apart, see ``split_flat_dict``). Values derived from others (the
per-level voxel sizes, radii and kernel extents) are properties, never separate fields.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from uppnet_runtime.errors import UppnetError


@dataclass(frozen=True)
class GeometryConfig:
    """Voxel grid, pyramid and grouping (paper: 1 m voxel on KITTI-UPP; KPConv radius 2.5 x voxel,
    sigma 1 x voxel).

    neighbor_limits: per level, the most radius neighbours kept (padded with a shadow index).
    pool_limits: per level transition, the most fine points pooled into a coarse one.
    patch_size: the most level-0 points in a super point's group (its patch).
    """

    voxel: float = 1.0
    num_levels: int = 3
    radius_factor: float = 2.5
    sigma_factor: float = 1.0
    neighbor_limits: tuple[int, ...] = (32, 32, 32)
    pool_limits: tuple[int, ...] = (32, 32)
    patch_size: int = 32

    def __post_init__(self) -> None:
        if self.num_levels < 2:
            raise UppnetError(f"config: num_levels must be >= 2, got {self.num_levels}")
        if len(self.neighbor_limits) != self.num_levels:
            raise UppnetError(f"config: neighbor_limits has {len(self.neighbor_limits)} entries "
                              f"for {self.num_levels} levels")
        if len(self.pool_limits) != self.num_levels - 1:
            raise UppnetError(f"config: pool_limits has {len(self.pool_limits)} entries, "
                              f"expected {self.num_levels - 1}")
        if self.voxel <= 0:
            raise UppnetError(f"config: voxel must be positive, got {self.voxel}")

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


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes and initial values of the learned blocks.

    encoder_blocks: residual KPConv blocks after the first (strided) KPConv of each encoder level.
    norm_groups: GroupNorm groups of every normalised layer (each width must divide by it).
    leaky_slope: negative slope of the LeakyReLU after each normalised layer.
    kernel_seed: seed of the repulsion optimisation that places the kernel points (buffers).
    attention_ffn_factor: hidden width of the attention feed-forward layers / super_dim.
    gem_eps: lower clamp of the lifted features before GeM pooling (x^p needs x > 0).
    submap_distance_scale: initial beta of the submap score -beta * d^GD (descriptors are
        L2-normalised, so d^GD lies in [0, sqrt(2)]).
    """

    kernel_points: int = 15
    input_dim: int = 1
    encoder_dims: tuple[int, ...] = (64, 128, 256)
    point_dim: int = 32
    super_dim: int = 256
    num_heads: int = 4
    descriptor_dim: int = 256
    gem_p_init: float = 3.0
    slack_init: float = 1.0
    encoder_blocks: tuple[int, ...] = (0, 1, 1)
    norm_groups: int = 8
    leaky_slope: float = 0.1
    kernel_seed: int = 0
    attention_ffn_factor: int = 2
    gem_eps: float = 1e-6
    submap_distance_scale: float = 10.0


@dataclass(frozen=True)
class MatchingConfig:
    """Submap tiling, proposal, Sinkhorn, candidate extraction and structured matching.

    submap_extent_quantile: submap half-size v = this quantile of the query points' x-y distances
        from the centre of their x-y bounding box (1.0 = the farthest point); a LiDAR scan's far
        tail is a few sparse rings, so 0.9 keeps submaps (and the attention's tokens) smaller.
    super_compatibility / point_compatibility: tau of structured matching (m) per level.
    max_correspondences: the most candidates (highest probability first) that go on per stage.
    """

    sinkhorn_iters: int = 100
    submap_topk: int = 3
    submap_overlap: float = 0.5
    submap_extent_quantile: float = 0.9
    super_topk: int = 16
    super_threshold: float = 0.01
    point_topk: int = 16
    point_threshold: float = 0.01
    super_compatibility: float = 3.0
    point_compatibility: float = 1.0
    max_correspondences: int = 4000


@dataclass(frozen=True)
class PoseConfig:
    """RANSAC and the minimums of the registration decision.

    min_inliers / min_inlier_ratio / min_fitness / min_occupancy: the decision of a model without
        a calibrated confidence (uppnet_runtime.verification.decide): RANSAC's minimums, and the
        least share of the scan that must land on the map (fitness) and on occupied map voxels.
    min_points: a cloud with fewer level-0 points (after the voxel grid) is unusable input.
    min_constraint: the scan's geometry fixes the translation only when the smallest eigenvalue
        of sum(n n^T) / N over its point normals reaches this (a single plane or a straight
        featureless corridor leaves a direction unconstrained, eigenvalue ~0). 0.0042: 1.5 x
        the largest value of such clouds at the scale they are processed at
        (``scripts/fit_degeneracy.py``, ``results/short_range/degeneracy.json``); 0.02 before,
        fitted on full vehicle scans, refused fixable short-range scans.
    ransac_guided_candidates: RANSAC's guided search after independent draws that miss their
        bound (``uppnet_runtime.ransac.RansacCriteria.guided_candidates``; 0: off, the shipped
        value). It belongs to the model folder because it changes the evidence its calibration
        was fitted on.
    """

    ransac_threshold: float = 0.6
    ransac_max_iterations: int = 20000
    ransac_confidence: float = 0.9999
    ransac_guided_candidates: int = 0
    min_inliers: int = 10
    min_inlier_ratio: float = 0.05
    min_points: int = 50
    min_constraint: float = 0.0042
    min_fitness: float = 0.3
    min_occupancy: float = 0.3


_SECTIONS = {"geometry": GeometryConfig, "network": NetworkConfig, "matching": MatchingConfig,
             "pose": PoseConfig}

# Keys of the flat layout (manifest format 1, early checkpoints) that belong to training now.
TRAINING_ONLY_KEYS = ("overlap_threshold", "point_positive_radius", "train_submaps",
                      "train_point_patches", "train_sinkhorn_grad_iters", "lambda_g", "lambda_p")


def _section_of_field() -> dict[str, str]:
    return {f.name: section for section, cls in _SECTIONS.items() for f in dataclasses.fields(cls)}


def _typed_section(cls, values: dict, source: object, section: str):
    """``cls(**values)`` with lists turned into the tuples the defaults use; unknown keys refused."""
    if not isinstance(values, dict):
        raise UppnetError(f"config section '{section}' must be an object", source)
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise UppnetError(f"unknown config keys {[f'{section}.{k}' for k in unknown]}", source)
    kwargs = {}
    for name, value in values.items():
        default = known[name].default
        kwargs[name] = tuple(int(x) if isinstance(default[0], int) else x for x in value) \
            if isinstance(default, tuple) else value
    return cls(**kwargs)


@dataclass(frozen=True)
class ModelConfig:
    """Everything the geometry, the network and the matching stages need (module docstring)."""

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)

    # serialisation --------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """{section: {field: value}} with tuples as lists (JSON and TOML friendly)."""
        return {name: {key: (list(value) if isinstance(value, tuple) else value)
                       for key, value in dataclasses.asdict(getattr(self, name)).items()}
                for name in _SECTIONS}

    @classmethod
    def from_dict(cls, values: dict, source: object = "config") -> "ModelConfig":
        """The sectioned layout of ``to_dict``; missing sections or keys take their defaults."""
        if not isinstance(values, dict):
            raise UppnetError("a model config must be an object", source)
        unknown = sorted(set(values) - set(_SECTIONS))
        if unknown:
            flat = set(_section_of_field()) | set(TRAINING_ONLY_KEYS)
            hint = " (a flat config of the old layout: use from_flat_dict)" \
                if set(unknown) <= flat else ""
            raise UppnetError(f"unknown config sections {unknown}{hint}", source)
        return cls(**{name: _typed_section(_SECTIONS[name], values.get(name, {}), source, name)
                      for name in _SECTIONS})

    @classmethod
    def from_flat_dict(cls, values: dict, source: object = "config") -> "ModelConfig":
        """The one-record layout (manifest format 1); training-only keys are ignored here
        (``split_flat_dict`` returns them)."""
        model_values, _ = split_flat_dict(values, source)
        return cls().replace(**model_values)

    def replace(self, **changes) -> "ModelConfig":
        """A copy with fields changed by their plain names (``replace(voxel=0.5)``) or whole
        sections (``replace(pose=PoseConfig(...))``)."""
        owner = _section_of_field()
        sections = {name: changes.pop(name) for name in list(changes) if name in _SECTIONS}
        grouped: dict[str, dict] = {}
        for name, value in changes.items():
            if name not in owner:
                raise UppnetError(f"config: unknown field {name!r}")
            grouped.setdefault(owner[name], {})[name] = value
        for section, values in grouped.items():
            base = sections.get(section, getattr(self, section))
            sections[section] = _typed_section(type(base), {**dataclasses.asdict(base), **values},
                                               "config", section)
        return dataclasses.replace(self, **sections)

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


def split_flat_dict(values: dict, source: object = "config") -> tuple[dict, dict]:
    """A flat (format 1) config -> (model fields, training-only fields); unknown keys refused."""
    if not isinstance(values, dict):
        raise UppnetError("a model config must be an object", source)
    owner = _section_of_field()
    unknown = sorted(set(values) - set(owner) - set(TRAINING_ONLY_KEYS))
    if unknown:
        raise UppnetError(f"unknown config keys {unknown}", source)
    model = {key: value for key, value in values.items() if key in owner}
    training = {key: value for key, value in values.items() if key in TRAINING_ONLY_KEYS}
    return model, training
