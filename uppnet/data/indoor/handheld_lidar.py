"""A handheld spinning LiDAR carried through a building, written in KITTI layout.

The handheld world of the short-range issue: a person walks through one floor of a building
(``styles.BUILDING_LAYOUT``: a corridor with bands of offices, open-plan offices, meeting rooms
and a kitchenette, furnished as the indoor world's offices) holding a 16-beam LiDAR
(``lidar.SENSORS["handheld16"]``: returns from 0.5 to 30 m).

* **The walk** is the depth camera's handheld walk (``handheld.py``: room to room along the
  cheapest clear path, a pause and a look around in each room) at a faster pace
  (``HandheldLidarConfig.walk``). The LiDAR points where the camera would look, but a hand holds
  a puck steadier than it aims a camera: its pitch is the camera's scaled by ``tilt_scale``
  (about 27 deg down to 15 deg up), its roll the camera's. So the sensor frame is not level, and
  neither is the map frame (the first scan's, as KITTI's).
* **Returns** come from the world's triangles with the indoor near-infrared reflectivity (glass
  and mirrors give none); range noise and dropout as the sensor model says.
* **On disk** the sequence is a KITTI sequence (``velodyne/*.bin``, ``calib.txt``, ``times.txt``,
  ``poses/NN.txt``; ``kitti.py``), so ``uppnet-data kitti-upp`` builds its map / query pairs
  (15 consecutive scans against one between them; the whole walk against one scan) and
  ``uppnet-data negatives`` its negatives, as for the street sequences. ``synth.json`` holds the
  settings (the resume check) and the world's counts; each frame's noise has its own stream
  (seed, name, frame), so a resumed sequence equals an uninterrupted one byte for byte.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uppnet.data.indoor.handheld import HandheldConfig, handheld_trajectory
from uppnet.data.indoor.materials import IR_REFLECTIVITY
from uppnet.data.indoor.styles import BUILDING_LAYOUT, get_style
from uppnet.data.indoor.world import IndoorConfig, build_indoor_world
from uppnet.data.kitti import KittiSequence, write_scan, write_sequence_metadata
from uppnet.data.lidar import get_sensor, simulate_scan
from uppnet.data.synth import PROVENANCE_FILE, sequence_seed
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError

GENERATOR = "uppnet.data.indoor.handheld_lidar"


@dataclass(frozen=True)
class HandheldLidarConfig:
    """sensor: a ``lidar.SENSORS`` name; walk: the walk's pace, pauses and camera-like sway;
    tilt_scale: the share of the walk's pitch the LiDAR takes (1: as much as a camera)."""

    sensor: str = "handheld16"
    walk: HandheldConfig = field(default_factory=lambda: HandheldConfig(speed=0.9, pause=(1.0, 3.0)))
    tilt_scale: float = 0.5

    def __post_init__(self) -> None:
        get_sensor(self.sensor)
        if not 0.0 <= self.tilt_scale <= 1.0:
            raise UppnetError(f"tilt_scale must lie in [0, 1], got {self.tilt_scale}")


def camera_angles(camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Yaw, pitch and roll (K,) in radians of camera poses (K,4,4) made by
    ``handheld.look_at_pose`` (x right, y down, z forward; world z up)."""
    forward = camera_to_world[:, :3, 2]
    yaw = np.arctan2(forward[:, 1], forward[:, 0])
    pitch = np.arcsin(np.clip(forward[:, 2], -1.0, 1.0))
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    x_axis = camera_to_world[:, :3, 0]
    roll = np.arctan2((x_axis * down).sum(1), (x_axis * right).sum(1))
    return yaw, pitch, roll


def sensor_pose(position: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Sensor-to-world (4,4) of a LiDAR at ``position`` (x forward, y left, z up in its own frame)
    turned by ``yaw`` about the world's vertical, its forward axis raised by ``pitch``, rolled by
    ``roll`` about that axis (radians)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    turn = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    raise_forward = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    about_forward = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    pose = np.eye(4)
    pose[:3, :3] = turn @ raise_forward @ about_forward
    pose[:3, 3] = position
    return pose


def lidar_walk(world, frames: int, seed: int, config: HandheldLidarConfig = HandheldLidarConfig()) -> np.ndarray:
    """Sensor-to-world poses (frames, 4, 4) of the handheld LiDAR on a seeded walk through ``world``."""
    cameras = handheld_trajectory(world, frames, seed, config.walk)
    yaw, pitch, roll = camera_angles(cameras)
    return np.stack([sensor_pose(c[:3, 3], a, config.tilt_scale * p, r)
                     for c, a, p, r in zip(cameras, yaw, pitch, roll)])


def _settings(name: str, style: str, frames: int, seed: int, config: HandheldLidarConfig) -> dict:
    return {"generator": GENERATOR, "sequence": name, "frames": frames, "sensor": config.sensor, "seed": seed,
            "world_seed": sequence_seed(seed, name), "world": None, "style": style, "layout": BUILDING_LAYOUT,
            "clutter": "style", "realism": "off", "walk": asdict(config.walk), "tilt_scale": config.tilt_scale}


def write_building_walk(root: Path, name: str, style: str, frames: int, seed: int = 0,
                        config: HandheldLidarConfig = HandheldLidarConfig(), threads: int = 1,
                        progress: bool = True) -> KittiSequence:
    """Simulate ``frames`` scans (10 per second) of the handheld LiDAR walking through one
    building floor of ``style`` as KITTI sequence ``name`` under ``root`` (resumable)."""
    if frames < 2:
        raise UppnetError(f"--frames must be >= 2, got {frames}")
    if not name.isalnum():
        raise UppnetError(f"sequence name must be letters and digits (like 00), got '{name}'")
    get_style(style)
    sequence = KittiSequence(Path(root), name)
    settings = json.loads(json.dumps(_settings(name, style, frames, seed, config)))
    provenance = sequence.folder / PROVENANCE_FILE
    started = provenance.is_file()
    if started:
        previous = json.loads(provenance.read_text())
        if {k: previous.get(k) for k in settings} != settings:
            raise UppnetError("sequence exists with other settings; choose another --root", provenance)
    todo = [f for f in range(frames) if not sequence.scan_path(f).is_file()]
    if started and not todo:
        return sequence
    world_seed = sequence_seed(seed, name)
    world = build_indoor_world(IndoorConfig(world_seed, style, BUILDING_LAYOUT))
    poses = lidar_walk(world, frames, world_seed, config)
    if not started:
        write_sequence_metadata(sequence.root, name, np.linalg.inv(poses[0]) @ poses)
        info = {**settings, "world_counts": world.counts, "footprint_m": [world.plan.width, world.plan.depth]}
        write_text_atomic(provenance, json.dumps(info, indent=1) + "\n")
    sensor = get_sensor(config.sensor)
    scene = world.scene
    for frame in tqdm(todo, desc=f"handheld {name}", unit="scan", disable=not progress):
        rng = np.random.default_rng([seed, zlib.crc32(name.encode()), frame])
        points = simulate_scan(scene, world.materials, sensor, poses[frame], rng, threads, albedo=IR_REFLECTIVITY)
        write_scan(sequence.scan_path(frame), points)
    return sequence
