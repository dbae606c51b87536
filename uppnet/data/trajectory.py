"""A vehicle trajectory along the roads: a seeded random drive through junctions, one pose per frame.

The car drives in the right-hand lane, turns at junctions (never straight back unless at a dead
end), rounds the corners, moves about ``step`` metres per frame with a gentle speed variation, and
carries the sensor ``sensor_height`` metres above the road, pitched and rolled with the terrain.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from uppnet.data.roads import RoadNetwork
from uppnet.data.world_parts import Terrain


@dataclass(frozen=True)
class DriveConfig:
    """step: mean metres per frame (10 Hz); lane_offset: metres right of the road axis;
    corner_smoothing: Gaussian sigma (m) that rounds the junction corners; speed_variation:
    relative amplitude of the slow speed change; turn_probability: chance of turning (instead of
    going straight) at a junction that allows both."""

    step: float = 1.0
    lane_offset: float = 1.75
    sensor_height: float = 1.73
    corner_smoothing: float = 8.0
    speed_variation: float = 0.15
    turn_probability: float = 0.5


def _route(roads: RoadNetwork, rng: np.random.Generator, start_node: int, min_length: float,
           turn_probability: float) -> np.ndarray:
    """Node sequence of a random drive at least ``min_length`` metres long: (R,) int64."""
    route = [start_node, roads.neighbors(start_node)[rng.integers(len(roads.neighbors(start_node)))]]
    length = float(np.linalg.norm(roads.nodes[route[1]] - roads.nodes[route[0]]))
    while length < min_length:
        here, previous = route[-1], route[-2]
        options = [n for n in roads.neighbors(here) if n != previous] or [previous]
        heading = roads.nodes[here] - roads.nodes[previous]
        heading /= np.linalg.norm(heading)
        straightness = []
        for n in options:
            d = roads.nodes[n] - roads.nodes[here]
            straightness.append(float(heading @ d / np.linalg.norm(d)))
        straight = int(np.argmax(straightness))
        turns = [i for i in range(len(options)) if i != straight]
        goes_straight = straightness[straight] > 0.7 and rng.random() >= turn_probability
        pick = straight if goes_straight or not turns else turns[rng.integers(len(turns))]
        route.append(options[pick])
        length += float(np.linalg.norm(roads.nodes[route[-1]] - roads.nodes[here]))
    return np.array(route, dtype=np.int64)


def _resample(polyline: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` metres of arc length along a (K,2) polyline: (M,2) float64."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1], spacing)
    return np.column_stack([np.interp(s, arc, polyline[:, 0]), np.interp(s, arc, polyline[:, 1])])


def lane_path(roads: RoadNetwork, route: np.ndarray, config: DriveConfig) -> np.ndarray:
    """The smoothed right-lane path of a route, sampled every 0.25 m: (M,2) float64."""
    dense = _resample(roads.nodes[route], 0.25)
    sigma = config.corner_smoothing / 0.25
    smooth = np.column_stack([gaussian_filter1d(dense[:, 0], sigma, mode="nearest"),
                              gaussian_filter1d(dense[:, 1], sigma, mode="nearest")])
    tangent = np.gradient(smooth, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    right = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    return smooth + config.lane_offset * right


def sensor_poses(path: np.ndarray, terrain: Terrain, frames: int, rng: np.random.Generator,
                 config: DriveConfig) -> np.ndarray:
    """World poses of the sensor for ``frames`` frames along ``path`` (M,2): (frames,4,4) float64.

    Sensor axes follow KITTI's Velodyne: x forward, y left, z up.
    """
    phase = rng.uniform(0, 2 * np.pi)
    period = rng.uniform(80.0, 160.0)
    steps = config.step * (1.0 + config.speed_variation * np.sin(2 * np.pi * np.arange(frames) / period + phase))
    arc_frames = np.concatenate([[0.0], np.cumsum(steps[:-1])]) + 5.0
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    x = np.interp(arc_frames, arc, path[:, 0])
    y = np.interp(arc_frames, arc, path[:, 1])
    ahead_x = np.interp(arc_frames + 1.0, arc, path[:, 0])
    ahead_y = np.interp(arc_frames + 1.0, arc, path[:, 1])
    behind_x = np.interp(arc_frames - 1.0, arc, path[:, 0])
    behind_y = np.interp(arc_frames - 1.0, arc, path[:, 1])
    forward = np.column_stack([ahead_x - behind_x, ahead_y - behind_y, np.zeros(frames)])
    gx, gy = terrain.gradient(x, y)
    up = np.column_stack([-gx, -gy, np.ones(frames)])
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    forward -= (forward * up).sum(1, keepdims=True) * up
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    left = np.cross(up, forward)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = forward, left, up
    poses[:, 0, 3], poses[:, 1, 3] = x, y
    poses[:, 2, 3] = terrain(x, y) + config.sensor_height
    return poses


def drive(roads: RoadNetwork, terrain: Terrain, frames: int, seed: int,
          config: DriveConfig = DriveConfig()) -> np.ndarray:
    """A seeded drive of ``frames`` frames: world sensor poses (frames,4,4) float64."""
    rng = np.random.default_rng(seed)
    start = int(rng.integers(len(roads.nodes)))
    route = _route(roads, rng, start, frames * config.step * (1.0 + config.speed_variation) + 60.0,
                   config.turn_probability)
    return sensor_poses(lane_path(roads, route, config), terrain, frames, rng, config)
