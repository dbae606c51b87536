"""Writing simulated LiDAR sequences in KITTI layout (resumable: finished scans are not redone).

Each sequence gets its own world (seed derived from the base seed and the sequence name) and its
own drive, so different sequences never share streets. Every frame has its own noise generator
seeded by (seed, sequence, frame): an interrupted run resumes with byte-identical results.

The world style (``uppnet.data.styles``), its clutter level and the sensor realism preset are
recorded in ``synth.json``; a sequence written before they existed reads as urban, clutter
"style", realism "off" (what it is).
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uppnet.data.kitti import KittiSequence, write_scan, write_sequence_metadata
from uppnet.data.lidar import get_realism, get_sensor, simulate_scan
from uppnet.data.trajectory import drive
from uppnet.data.world import build_world
from uppnet.data.world_parts import WorldConfig
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError

PROVENANCE_FILE = "synth.json"


def sequence_seed(seed: int, name: str) -> int:
    """World and drive seed of sequence ``name`` under base seed ``seed``."""
    return int(seed) * 1_000_003 + zlib.crc32(name.encode())


# synth.json keys that must match to resume a sequence, with the value a file without the key means
SETTING_DEFAULTS = {"frames": None, "sensor": None, "seed": None, "world": None, "style": "urban",
                    "clutter": "style", "realism": "off"}
# the keys that fix the world and the drive (must agree between a query root and a map root)
WORLD_KEYS = ("frames", "seed", "world_seed", "world", "style", "clutter")


def _provenance(name: str, frames: int, sensor: str, seed: int, world: WorldConfig | None,
                clutter: str, realism: str) -> dict:
    return {"generator": "uppnet.data.synth", "sequence": name, "frames": frames, "sensor": sensor,
            "seed": seed, "world_seed": sequence_seed(seed, name),
            "world": None if world is None else {"blocks": list(world.blocks), "block_spacing": world.block_spacing},
            "style": "urban" if world is None else world.style, "clutter": clutter, "realism": realism}


def read_provenance(folder: Path) -> dict | None:
    """The synth.json of a sequence folder with missing settings filled in (None for real data)."""
    path = folder / PROVENANCE_FILE
    if not path.is_file():
        return None
    try:
        values = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UppnetError(f"not valid JSON ({exc.msg})", path) from None
    return {**{k: v for k, v in SETTING_DEFAULTS.items() if v is not None}, **values}


def _check_previous(folder: Path, expected: dict) -> bool:
    """True when this sequence was started before with the same settings; UppnetError if others."""
    path = folder / PROVENANCE_FILE
    previous = read_provenance(folder)
    if previous is None:
        return False
    keys = tuple(SETTING_DEFAULTS)
    if any(previous.get(k) != expected[k] for k in keys):
        raise UppnetError("sequence exists with other settings "
                          f"({ {k: previous.get(k) for k in keys} }); choose another --root", path)
    return True


def synthesize_sequence(root: Path, name: str, frames: int, sensor: str = "hdl64", seed: int = 0,
                        world_config: WorldConfig | None = None, threads: int = 1,
                        progress: bool = True, realism: str = "off", clutter: str = "style") -> KittiSequence:
    """Simulate ``frames`` scans of sequence ``name`` under ``root`` in KITTI layout.

    world_config: world parameters (its seed is replaced by the sequence seed); default WorldConfig()
    (urban); ``uppnet.data.styles.world_config`` gives the presets of the other styles.
    threads: open3d ray-casting threads (0 = all cores); realism: a ``lidar.REALISM`` preset name;
    clutter: the clutter level the world_config was made with (recorded only). Returns the sequence.
    """
    if frames < 1:
        raise UppnetError(f"--frames must be >= 1, got {frames}")
    if not name.isalnum():
        raise UppnetError(f"sequence name must be letters and digits (like 00), got '{name}'")
    model = get_sensor(sensor)
    effects = get_realism(realism)
    base = world_config or WorldConfig()
    config = WorldConfig(**{**base.__dict__, "seed": sequence_seed(seed, name)})
    sequence = KittiSequence(Path(root), name)
    info = _provenance(name, frames, sensor, seed, None if world_config is None else base, clutter, realism)
    todo = [f for f in range(frames) if not sequence.scan_path(f).is_file()]
    started = _check_previous(sequence.folder, info)
    if started and not todo:
        return sequence
    world = build_world(config)
    world_poses = drive(world.roads, world.terrain, frames, seed=config.seed)
    if not started:
        write_sequence_metadata(sequence.root, name, np.linalg.inv(world_poses[0]) @ world_poses)
        write_text_atomic(sequence.folder / PROVENANCE_FILE,
                          json.dumps({**info, "world_counts": world.counts}, indent=1) + "\n")
    for frame in tqdm(todo, desc=f"synth {name}", unit="scan", disable=not progress):
        rng = np.random.default_rng([seed, zlib.crc32(name.encode()), frame])
        points = simulate_scan(world.scene, world.materials, model, world_poses[frame], rng, threads, effects)
        write_scan(sequence.scan_path(frame), points)
    return sequence
