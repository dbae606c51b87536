"""Training checkpoints: written atomically, found by step, read back with the config they need.

A checkpoint file ``checkpoint-<step>.pt`` (step zero-padded to 8 digits) is a ``torch.save``
dictionary that ``torch.load(..., weights_only=True)`` can read:

    format           "uppnet-train-checkpoint"
    format_version   1
    step             optimiser steps completed
    model            the UPPNet state_dict (never the DistributedDataParallel wrapper's)
    optimizer        the Adam state_dict
    model_config     ModelConfig.to_dict()
    train_config     TrainConfig.to_dict()
    rng              one entry per rank: {"torch": ByteTensor, "numpy": dict, "python": list}
    world_size       number of processes of the run that wrote it
    elapsed_s        training wall time (s) up to this step, over all resumed parts
    torch_version    torch.__version__ of the writer

The file is written to a temporary name in the same folder, flushed to disk and renamed, so a
reader never sees a half-written checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
import random
import re
from pathlib import Path

import numpy as np
import torch

from uppnet.model import UPPNet
from uppnet_runtime.atomic import atomic_path
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError

CHECKPOINT_FORMAT = "uppnet-train-checkpoint"
CHECKPOINT_VERSION = 2
# Version 1 stored model_config as one flat record (with the training-only keys); it is read
# and converted (uppnet_runtime.config.ModelConfig.from_flat_dict).
READABLE_CHECKPOINT_VERSIONS = (1, 2)
_NAME = re.compile(r"^checkpoint-(\d+)\.pt$")
_REQUIRED_KEYS = ("format", "format_version", "step", "model", "model_config")


def checkpoint_path(out_dir: str | Path, step: int) -> Path:
    """``out_dir/checkpoint-<step:08d>.pt``."""
    return Path(out_dir) / f"checkpoint-{int(step):08d}.pt"


def list_checkpoints(out_dir: str | Path) -> list[tuple[int, Path]]:
    """(step, path) of every checkpoint file in ``out_dir``, by increasing step."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    found = []
    for path in out_dir.iterdir():
        match = _NAME.match(path.name)
        if match and path.is_file():
            found.append((int(match.group(1)), path))
    return sorted(found)


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The checkpoint with the highest step in ``out_dir``, or None when there is none."""
    found = list_checkpoints(out_dir)
    return found[-1][1] if found else None


def prune_checkpoints(out_dir: str | Path, keep: int) -> list[Path]:
    """Delete all but the ``keep`` newest checkpoints (keep = 0: delete none); returns the deleted."""
    if keep <= 0:
        return []
    deleted = []
    for _, path in list_checkpoints(out_dir)[:-keep]:
        path.unlink(missing_ok=True)
        deleted.append(path)
    return deleted


def capture_rng_state() -> dict:
    """This process's torch, NumPy (legacy global) and Python ``random`` states as plain values."""
    name, keys, position, has_gauss, cached = np.random.get_state()
    python_state = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)),
                  "position": int(position), "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": [python_state[0], list(python_state[1]), python_state[2]],
    }


def restore_rng_state(state: dict) -> None:
    """Inverse of ``capture_rng_state``."""
    torch.set_rng_state(state["torch"])
    numpy_state = state["numpy"]
    np.random.set_state((numpy_state["name"], numpy_state["keys"].numpy().astype(np.uint32),
                         numpy_state["position"], numpy_state["has_gauss"], numpy_state["cached"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` (the dictionary of the module docstring) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION,
               "torch_version": str(torch.__version__), **payload}
    with atomic_path(path) as temporary, open(temporary, "wb") as handle:
        torch.save(payload, handle)
        handle.flush()
        os.fsync(handle.fileno())
    return path


RELEASE_DROPPED_KEYS = ("optimizer", "rng")


def release_checkpoint(source: str | Path, destination: str | Path, overwrite: bool = False) -> Path:
    """Write the weights-only copy of a training checkpoint that ships under ``models/``.

    The optimiser state and the RNG states (what only resuming needs, about two thirds of the
    file) are dropped; everything else (step, model, configs, elapsed time) is kept, so the
    result loads with ``load_model_from_checkpoint`` and exports with ``uppnet-export``.
    """
    destination = Path(destination)
    if destination.exists() and not overwrite:
        raise UppnetError("exists already (refusing to overwrite)", destination)
    if Path(source).resolve() == destination.resolve():
        raise UppnetError("the release must not replace its source checkpoint", destination)
    payload = load_checkpoint(source)
    kept = {key: value for key, value in payload.items()
            if key not in RELEASE_DROPPED_KEYS + ("format", "format_version", "torch_version")}
    return save_checkpoint(destination, kept)


def load_checkpoint(path: str | Path) -> dict:
    """Read and check a checkpoint; bad or missing files raise ``UppnetError`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise UppnetError("checkpoint not found", path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a file that is not a checkpoint
        raise UppnetError(f"not a readable torch checkpoint ({type(exc).__name__})", path) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise UppnetError(f"not an uppnet training checkpoint (no format {CHECKPOINT_FORMAT!r})", path)
    if payload.get("format_version") not in READABLE_CHECKPOINT_VERSIONS:
        raise UppnetError(f"checkpoint format version {payload.get('format_version')!r} is not "
                          f"supported (expected {CHECKPOINT_VERSION})", path)
    missing = [key for key in _REQUIRED_KEYS if key not in payload]
    if missing:
        raise UppnetError(f"checkpoint lacks {missing}", path)
    return payload


def checkpoint_model_config(payload: dict, path: object = "checkpoint") -> ModelConfig:
    """The ModelConfig a checkpoint was trained with (a version-1 flat record converted)."""
    if payload.get("format_version") == 1:
        return ModelConfig.from_flat_dict(payload["model_config"], source=path)
    return ModelConfig.from_dict(payload["model_config"], source=path)


def load_model_from_checkpoint(path: str | Path):
    """(UPPNet in eval mode with the checkpoint's weights, its ModelConfig, the payload)."""
    payload = load_checkpoint(path)
    config = checkpoint_model_config(payload, path)
    model = UPPNet(config)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UppnetError(f"weights do not fit the model of its config ({first_line})", path) from None
    model.eval()
    return model, config, payload


# Buffers of the KPConv layers that hold lengths (kernel point positions scale with each level's
# radius, hence with the voxel); a warm start at another voxel keeps the new model's own.
_LENGTH_BUFFERS = ("kernel_points", "kernel_sq_norms")


def warm_start_compatible(source: ModelConfig, target: ModelConfig) -> bool:
    """Whether weights trained under ``source`` can initialise a model of ``target``: the same
    network and the same pyramid in units of the voxel (every geometry field but ``voxel``
    equal). The matching and pose sections shape no weight and may differ (thresholds in
    metres that scale with the voxel)."""
    geometry = dataclasses.replace(source.geometry, voxel=target.geometry.voxel)
    return source.network == target.network and geometry == target.geometry


def load_initial_weights(model: UPPNet, path: str | Path, config: ModelConfig) -> dict:
    """Warm start: copy the weights of a checkpoint or released weights-only file into ``model``.

    The file's model config must equal ``config`` (the run's [model]), or differ only where no
    weight depends on it (``warm_start_compatible``: the voxel, the matching and pose values).
    At another voxel the KPConv kernel point buffers (lengths, a radius times a fixed unit
    disposition) stay those of ``model``; every learned weight is copied, so the network sees
    clouds in the same units of voxels as it was trained on. Only the weights are taken (no
    optimiser state, step or RNG state). Returns the payload read.

    Raises:
        UppnetError: the file is missing or not a checkpoint, its model config differs in the
            network or the pyramid, or its weights do not fit the model.
    """
    payload = load_checkpoint(path)
    source = checkpoint_model_config(payload, path)
    if source != config and not warm_start_compatible(source, config):
        raise UppnetError("--init-weights: its model config differs from the [model] of the "
                          "training config", path)
    state = dict(payload["model"])
    if source.geometry.voxel != config.geometry.voxel:
        own = model.state_dict()
        for name in state:
            if name.rsplit(".", 1)[-1] in _LENGTH_BUFFERS and name in own:
                state[name] = own[name]
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UppnetError(f"--init-weights: weights do not fit the model ({first_line})", path) from None
    return payload
