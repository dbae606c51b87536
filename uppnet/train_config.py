"""The typed training configuration: one frozen dataclass, loaded from a TOML file.

A training TOML file holds the top-level training values, an ``[augment]`` table (query
augmentation, ``AugmentConfig``), a ``[supervision]`` table (what one step supervises and the loss
weights, ``SupervisionConfig``), a ``[log]`` table (``LogConfig``) and a ``[model]`` table whose
keys override the fields of ``uppnet_runtime.config.ModelConfig`` by their plain names
(``voxel = 0.5``) or per section (``[model.matching]``). Every key must be known: an
unknown key, or a value of the wrong type, is an ``UppnetError`` that names the file and the key.
Relative paths in the file are resolved against the folder that holds the file.

``TrainConfig.to_toml()`` writes a file that ``load_train_config`` reads back to an equal config.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError


DEVICES = ("cpu", "cuda", "auto")


@dataclass(frozen=True)
class AugmentConfig:
    """Random changes applied to each training query (the map is never changed).

    The ground truth T (query -> map) is updated consistently: query' = A query, T' = T A^-1.

    random_yaw:       rotate the query about its z axis by a uniform angle in [0, 360) degrees.
    max_tilt_deg:     the largest roll and pitch (degrees). A step draws its tilt from a mixture:
                      with probability ``tilt_core_probability`` roll and pitch are each uniform in
                      [-c, c] with c = min(tilt_core_deg, max_tilt_deg) (the residual tilt a query
                      keeps after the runtime levels it by its ground plane), otherwise each is
                      uniform in [-max_tilt_deg, max_tilt_deg] (levelling failed or was skipped).
    tilt_core_deg:    the half-width c of the core interval (degrees).
    tilt_core_probability: the share of steps drawn from the core interval (0: every step uniform
                      in [-max_tilt_deg, max_tilt_deg], the old single-interval behaviour).
    jitter_sigma:     standard deviation (m) of Gaussian noise added to every query coordinate.
    jitter_clip:      the noise is clipped to [-jitter_clip, jitter_clip] (m).
    crop_probability: chance that the query is cut to a random range around its sensor origin.
    crop_radius_min, crop_radius_max: the crop radius (m, distance in the ground plane) is
                      uniform in this interval.
    crop_min_points:  a crop that would keep fewer query points than this is not applied.
    short_range_probability: chance that the query is cut to a short range instead (a short-range
                      or handheld sensor, issue 30): radius uniform in
                      [short_range_radius_min, short_range_radius_max]; 0: never (and no draws).
    scale_like_runtime: multiply both clouds (and the ground truth's translation) by the factor
                      the runtime's ``ScaleLadder`` picks from the augmented query's extent, so a
                      small query is trained at the finer scale it is registered at; the map is
                      first cut to ``scaled_map_radius`` (m, x-y) around the query's true position
                      when the factor is above 1 (a map at twice the scale holds ~4x the points).
    level_like_runtime: before the rotation, level the query as the runtime does
                      (``uppnet.augment.level_like_runtime``: its dominant plane at the model's
                      voxel), so the tilt draws model what is left of a depth camera's frame after
                      levelling (upright when the floor was seen, on its side when a wall won).
    """

    random_yaw: bool = True
    max_tilt_deg: float = 30.0
    tilt_core_deg: float = 10.0
    tilt_core_probability: float = 0.7
    jitter_sigma: float = 0.02
    jitter_clip: float = 0.05
    crop_probability: float = 0.5
    crop_radius_min: float = 30.0
    crop_radius_max: float = 80.0
    crop_min_points: int = 2000
    short_range_probability: float = 0.0
    short_range_radius_min: float = 8.0
    short_range_radius_max: float = 30.0
    scale_like_runtime: bool = False
    scaled_map_radius: float = 80.0
    level_like_runtime: bool = False

    def __post_init__(self) -> None:
        if self.max_tilt_deg < 0 or self.jitter_sigma < 0 or self.jitter_clip < 0:
            raise UppnetError("augment: max_tilt_deg, jitter_sigma and jitter_clip must be >= 0")
        if not 0.0 <= self.max_tilt_deg <= 90.0 or not self.tilt_core_deg >= 0:
            raise UppnetError("augment: need 0 <= max_tilt_deg <= 90 and tilt_core_deg >= 0, got "
                              f"{self.max_tilt_deg}, {self.tilt_core_deg}")
        if not 0.0 <= self.tilt_core_probability <= 1.0:
            raise UppnetError("augment: tilt_core_probability must be in [0, 1], got "
                              f"{self.tilt_core_probability}")
        if not 0.0 <= self.crop_probability <= 1.0:
            raise UppnetError(f"augment: crop_probability must be in [0, 1], got {self.crop_probability}")
        if not 0.0 < self.crop_radius_min <= self.crop_radius_max:
            raise UppnetError("augment: need 0 < crop_radius_min <= crop_radius_max, got "
                              f"{self.crop_radius_min}, {self.crop_radius_max}")
        if self.crop_min_points < 1:
            raise UppnetError(f"augment: crop_min_points must be >= 1, got {self.crop_min_points}")
        if not 0.0 <= self.short_range_probability <= 1.0:
            raise UppnetError("augment: short_range_probability must be in [0, 1], got "
                              f"{self.short_range_probability}")
        if not 0.0 < self.short_range_radius_min <= self.short_range_radius_max:
            raise UppnetError("augment: need 0 < short_range_radius_min <= short_range_radius_max, "
                              f"got {self.short_range_radius_min}, {self.short_range_radius_max}")
        if self.scaled_map_radius <= 0:
            raise UppnetError(f"augment: scaled_map_radius must be > 0, got {self.scaled_map_radius}")


@dataclass(frozen=True)
class SupervisionConfig:
    """What one training step supervises, the losses' ground truth and their weights (paper
    Sec. 3.6 and appendix).

    overlap_threshold: tau_g (m), a map point and a moved query point closer than this overlap.
    point_positive_radius: a point pair closer than this (m) under T_gt is a positive of L_p.
    train_submaps: submaps that go through the attention per step; L_s is computed over these.
        0 (the default): every submap of the query's tiling. N > 0: at most N of them.
    max_train_submaps: a memory cap on the submaps of one step (0: no cap). When the tiling (or
        train_submaps) asks for more, the step keeps the ground-truth best submap, the
        ``hard_negative_fraction`` of the remaining slots with the largest overlap label below
        the best (the negatives closest to being positives) and fills the rest at random.
    hard_negative_fraction: the share, in [0, 1], of the non-best slots given to the
        largest-overlap negatives when the submaps are capped (0: all random, the old rule).
    train_point_patches: ground-truth super point pairs (overlap ratio > 0) sampled for L_p.
    train_sinkhorn_grad_iters: final Sinkhorn iterations autograd tracks (the earlier ones run
        without recording: same forward values, truncated backpropagation).
    lambda_g, lambda_p: weights of L = L_s + lambda_g L_g + lambda_p L_p (paper: both 1).
    """

    overlap_threshold: float = 1.0
    point_positive_radius: float = 0.6
    train_submaps: int = 0
    max_train_submaps: int = 48
    hard_negative_fraction: float = 0.5
    train_point_patches: int = 128
    train_sinkhorn_grad_iters: int = 10
    lambda_g: float = 1.0
    lambda_p: float = 1.0

    def step_submap_count(self, num_submaps: int) -> int:
        """How many of a tiling's ``num_submaps`` submaps one step supervises (>= 1)."""
        count = num_submaps if self.train_submaps == 0 else min(self.train_submaps, num_submaps)
        if self.max_train_submaps > 0:
            count = min(count, self.max_train_submaps)
        return max(count, 1)

    def __post_init__(self) -> None:
        if self.train_submaps < 0 or self.max_train_submaps < 0 or self.train_point_patches < 0:
            raise UppnetError("supervision: need train_submaps >= 0 (0: all), max_train_submaps >= 0 "
                              "(0: no cap) and train_point_patches >= 0")
        if not 0.0 <= self.hard_negative_fraction <= 1.0:
            raise UppnetError("supervision: hard_negative_fraction must be in [0, 1], got "
                              f"{self.hard_negative_fraction}")
        if self.overlap_threshold <= 0 or self.point_positive_radius <= 0:
            raise UppnetError("supervision: overlap_threshold and point_positive_radius must be > 0")


@dataclass(frozen=True)
class LogConfig:
    """What training writes besides checkpoints.

    metrics_csv:      file name (inside out_dir) of the per-step CSV log.
    progress_bar:     show a tqdm bar with every loss term (rank 0 only).
    progress_interval_s: the least time between two refreshes of the bar.
    print_every:      also print one plain line every this many steps (0: never).
    keep_checkpoints: how many of the newest step checkpoints to keep (0: keep all).
    """

    metrics_csv: str = "metrics.csv"
    progress_bar: bool = True
    progress_interval_s: float = 5.0
    print_every: int = 10
    keep_checkpoints: int = 3

    def __post_init__(self) -> None:
        if not self.metrics_csv or "/" in self.metrics_csv:
            raise UppnetError(f"log: metrics_csv must be a plain file name, got {self.metrics_csv!r}")
        if self.print_every < 0 or self.keep_checkpoints < 0 or self.progress_interval_s < 0:
            raise UppnetError("log: print_every, keep_checkpoints and progress_interval_s must be >= 0")


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs.

    train_index, val_index: pairs.jsonl files (``uppnet.data.pairs`` format); val_index may be
                      empty (no validation).
    out_dir:          checkpoints, the metrics CSV and a copy of this config go here.
    steps:            optimiser steps in total (a resumed run continues to this number).
    lr:               Adam learning rate (the paper: 1e-4); the rate at step s is
                      lr * lr_decay ** (s // lr_decay_steps).
    seed:             seeds the initial weights, the pair order and every augmentation.
    checkpoint_every: steps between checkpoints (0: none by step count).
    checkpoint_interval_s: also checkpoint when this many seconds passed since the previous one
                      (0: none by time). The last step of a run always checkpoints.
    validate_every:   steps between validations (0: none by step count).
    validate_interval_s: also validate when this many seconds passed since the previous one.
    val_pairs:        how many pairs of the val split one validation registers, spread evenly
                      over the index (always the same ones).
    validate_at_end:  also validate after the last step.
    time_limit_s:     stop one invocation after the first step that ends this many seconds after
                      it started (checkpoint and end validation as after the last step; --resume
                      continues); 0: no limit.
    grad_clip_norm:   clip the global gradient norm to this value (0: no clipping).
    num_threads:      torch.set_num_threads for each process.
    device:           "cpu", "cuda" (fails when no GPU is visible) or "auto" (cuda when available).
    num_workers:      DataLoader worker processes that prepare the samples (NumPy / cKDTree work)
                      while the step runs; 0: in the training process. Worker w is seeded from
                      (seed, w); the sample of a step depends only on (seed, step) either way.
    prefetch_factor:  samples each worker prepares ahead (only with num_workers > 0).
    init_weights:     warm start: a checkpoint or released weights-only file (``models/*.pt``)
                      whose model config must equal [model]; its weights initialise a fresh run
                      (new optimiser, step 0). Ignored by --resume (the checkpoint holds the
                      weights). Relative to the config file; "" = random initial weights.
    find_unused_parameters: passed to DistributedDataParallel when WORLD_SIZE > 1.
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    train_index: str = ""
    val_index: str = ""
    out_dir: str = "runs/default"
    steps: int = 1000
    lr: float = 1e-4
    lr_decay: float = 1.0
    lr_decay_steps: int = 1000
    seed: int = 0
    checkpoint_every: int = 100
    checkpoint_interval_s: float = 0.0
    validate_every: int = 0
    validate_interval_s: float = 0.0
    val_pairs: int = 4
    validate_at_end: bool = True
    time_limit_s: float = 0.0
    grad_clip_norm: float = 0.0
    num_threads: int = 2
    device: str = "cpu"
    num_workers: int = 0
    prefetch_factor: int = 2
    init_weights: str = ""
    find_unused_parameters: bool = True
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise UppnetError(f"train: steps must be >= 0, got {self.steps}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise UppnetError(f"train: lr must be a positive number, got {self.lr}")
        if not 0 < self.lr_decay <= 1.0 or self.lr_decay_steps < 1:
            raise UppnetError("train: need 0 < lr_decay <= 1 and lr_decay_steps >= 1")
        for name in ("checkpoint_every", "validate_every", "val_pairs"):
            if getattr(self, name) < 0:
                raise UppnetError(f"train: {name} must be >= 0, got {getattr(self, name)}")
        if self.num_threads < 1:
            raise UppnetError(f"train: num_threads must be >= 1, got {self.num_threads}")
        for name in ("checkpoint_interval_s", "validate_interval_s", "time_limit_s"):
            if not getattr(self, name) >= 0:
                raise UppnetError(f"train: {name} must be >= 0, got {getattr(self, name)}")
        if self.grad_clip_norm < 0:
            raise UppnetError(f"train: grad_clip_norm must be >= 0, got {self.grad_clip_norm}")
        if self.device not in DEVICES:
            raise UppnetError(f"train: device must be one of {', '.join(DEVICES)}, got {self.device!r}")
        if self.num_workers < 0 or self.prefetch_factor < 1:
            raise UppnetError("train: need num_workers >= 0 and prefetch_factor >= 1")

    def learning_rate(self, step: int) -> float:
        """The learning rate used by the update of (0-based) step ``step``."""
        return self.lr * self.lr_decay ** (step // self.lr_decay_steps)

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    # serialisation --------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain values (str, int, float, bool, lists, nested dicts) that ``from_dict`` reads back."""
        values: dict = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, ModelConfig):
                values[f.name] = value.to_dict()
            elif dataclasses.is_dataclass(value):
                values[f.name] = dataclasses.asdict(value)
            else:
                values[f.name] = value
        return values

    @classmethod
    def from_dict(cls, values: dict, source: object = "train config",
                  base_dir: Path | None = None) -> "TrainConfig":
        """Build a config from plain values; relative paths are resolved against ``base_dir``."""
        if not isinstance(values, dict):
            raise UppnetError("a training config must be a table", source)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise UppnetError(f"unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})", source)
        kwargs = {}
        hints = typing.get_type_hints(cls)
        for name, value in values.items():
            if name == "model":
                kwargs[name] = _model_config(value, source)
            elif name == "augment":
                kwargs[name] = _section(AugmentConfig, value, source, "augment")
            elif name == "supervision":
                kwargs[name] = _section(SupervisionConfig, value, source, "supervision")
            elif name == "log":
                kwargs[name] = _section(LogConfig, value, source, "log")
            else:
                kwargs[name] = _typed_value(value, hints[name], source, name)
        for name in ("train_index", "val_index", "out_dir", "init_weights"):
            if base_dir is not None and kwargs.get(name):
                path = Path(kwargs[name]).expanduser()
                kwargs[name] = str(path if path.is_absolute() else (base_dir / path).resolve())
        try:
            return cls(**kwargs)
        except UppnetError as exc:
            raise UppnetError(str(exc), source) from None

    def to_toml(self) -> str:
        """The config as TOML text (top-level values, then the [augment], [supervision], [log]
        tables and the [model.<section>] tables)."""
        values = self.to_dict()
        model = values.pop("model")
        tables = {name: values.pop(name) for name in ("augment", "supervision", "log")}
        tables.update({f"model.{section}": table for section, table in model.items()})
        lines = [f"{key} = {_toml_value(value)}" for key, value in values.items()]
        for name, table in tables.items():
            lines.append("")
            lines.append(f"[{name}]")
            lines.extend(f"{key} = {_toml_value(value)}" for key, value in table.items())
        return "\n".join(lines) + "\n"


def load_train_config(path: str | Path) -> TrainConfig:
    """Read a training TOML file (see the module docstring). Errors name the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise UppnetError("training config file not found", path)
    try:
        values = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UppnetError(f"not valid TOML ({exc})", path) from None
    except UnicodeDecodeError:
        raise UppnetError("not a UTF-8 text file", path) from None
    return TrainConfig.from_dict(values, source=path, base_dir=path.resolve().parent)


# helpers ------------------------------------------------------------------------------------
def _section(cls, values, source, table: str):
    if not isinstance(values, dict):
        raise UppnetError(f"[{table}] must be a table", source)
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise UppnetError(f"unknown key '{table}.{unknown[0]}' (known: {', '.join(sorted(known))})", source)
    kwargs = {name: _typed_value(value, hints[name], source, f"{table}.{name}")
              for name, value in values.items()}
    try:
        return cls(**kwargs)
    except UppnetError as exc:
        raise UppnetError(str(exc), source) from None


def _model_config(values, source) -> ModelConfig:
    """ModelConfig defaults overridden by the [model] table: plain field names or per-section
    sub-tables (types checked per field)."""
    if not isinstance(values, dict):
        raise UppnetError("[model] must be a table", source)
    defaults = ModelConfig()
    changes: dict = {}
    for key, value in values.items():
        section = getattr(defaults, key, None) if key in ModelConfig.__dataclass_fields__ else None
        if section is not None:
            if not isinstance(value, dict):
                raise UppnetError(f"[model.{key}] must be a table", source)
            items = [(f"model.{key}.{name}", name, item, type(section)) for name, item in value.items()]
        else:
            owner = next((type(getattr(defaults, name)) for name in ModelConfig.__dataclass_fields__
                          if key in type(getattr(defaults, name)).__dataclass_fields__), None)
            if owner is None:
                raise UppnetError(f"unknown key 'model.{key}' (not a ModelConfig field)", source)
            items = [(f"model.{key}", key, value, owner)]
        for label, name, item, cls in items:
            hints = typing.get_type_hints(cls)
            if name not in hints:
                raise UppnetError(f"unknown key '{label}' (not a ModelConfig field)", source)
            changes[name] = _typed_value(item, hints[name], source, label)
    try:
        return defaults.replace(**changes)
    except UppnetError as exc:
        if exc.path is not None:
            raise
        raise UppnetError(f"[model] {exc}", source) from None


def _typed_value(value, hint, source, key: str):
    """``value`` checked against the annotation ``hint`` (bool, int, float, str, tuple[T, ...])."""
    origin = typing.get_origin(hint)
    if origin is tuple:
        item_type = typing.get_args(hint)[0]
        if not isinstance(value, (list, tuple)):
            raise UppnetError(f"{key} must be a list, got {value!r}", source)
        return tuple(_typed_value(v, item_type, source, key) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise UppnetError(f"{key} must be true or false, got {value!r}", source)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UppnetError(f"{key} must be an integer, got {value!r}", source)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UppnetError(f"{key} must be a number, got {value!r}", source)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise UppnetError(f"{key} must be a string, got {value!r}", source)
        return value
    raise UppnetError(f"{key}: unsupported config type {hint!r}", source)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        text = repr(value)
        return text if any(c in text for c in ".en") else text + ".0"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise UppnetError(f"cannot write {value!r} to TOML")
