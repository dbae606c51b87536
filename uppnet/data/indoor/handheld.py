"""Handheld trajectories: a person walks through the flat with a depth camera, turning and
looking up and down.

``handheld_trajectory(world, frames, seed)`` gives camera-to-world poses (frames, 4, 4) in the
camera convention of ``camera.py`` (x right, y down, z forward), one per frame at ``fps``:

* the walk visits the rooms in random order (all that the entrance's part of the floor reaches,
  again and again until the frames are used up), at a spot of each room away from the furniture,
  along the cheapest path on the walkable grid (``IndoorWorld.clearance`` at least ``clearance``,
  the person's half width, everywhere; paths keep further from obstacles where they can), smoothed
  but never closer to an obstacle than that;
* at each spot the person stops for a few seconds and turns to look around the room;
* the view sways left and right of the walking direction, pitches between about 55 deg down and
  35 deg up (floor, furniture tops, ceiling: gravity is not fixed in the camera frame), rolls a
  little, and the camera bobs with the steps at about chest to eye height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from uppnet.data.indoor.world import GRID, IndoorWorld
from uppnet_runtime.errors import UppnetError


@dataclass(frozen=True)
class HandheldConfig:
    """fps: frames per second; speed: mean walking speed (m/s); clearance: least distance (m)
    from the walking path to walls and furniture; height: camera height range (m, one value drawn
    per trajectory); pause: seconds spent looking around at each spot; pitch_deg: mean pitch and
    the two sway amplitudes; yaw_sway_deg: the two yaw sway amplitudes; roll_deg: roll amplitude."""

    fps: float = 10.0
    speed: float = 0.45
    clearance: float = 0.3
    height: tuple[float, float] = (1.3, 1.65)
    pause: tuple[float, float] = (2.0, 5.0)
    pitch_deg: tuple[float, float, float] = (-12.0, 28.0, 14.0)
    yaw_sway_deg: tuple[float, float] = (30.0, 12.0)
    roll_deg: float = 6.0


def _graph(world: IndoorWorld, mask: np.ndarray) -> tuple[csr_matrix, np.ndarray]:
    """8-connected grid graph over ``mask`` cells, edge cost = length * (1 + 0.3 / clearance)."""
    index = -np.ones(mask.shape, dtype=np.int64)
    cells = np.argwhere(mask)
    index[mask] = np.arange(len(cells))
    rows, cols, costs = [], [], []
    penalty = 1.0 + 0.3 / np.maximum(world.clearance, GRID)
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = cells
        b = cells + np.array([di, dj])
        ok = (b[:, 0] >= 0) & (b[:, 0] < mask.shape[0]) & (b[:, 1] >= 0) & (b[:, 1] < mask.shape[1])
        a, b = a[ok], b[ok]
        ok = mask[b[:, 0], b[:, 1]]
        a, b = a[ok], b[ok]
        length = GRID * np.hypot(di, dj)
        cost = length * 0.5 * (penalty[a[:, 0], a[:, 1]] + penalty[b[:, 0], b[:, 1]])
        rows += [index[a[:, 0], a[:, 1]], index[b[:, 0], b[:, 1]]]
        cols += [index[b[:, 0], b[:, 1]], index[a[:, 0], a[:, 1]]]
        costs += [cost, cost]
    n = len(cells)
    graph = csr_matrix((np.concatenate(costs), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return graph, cells


def _walk_path(world: IndoorWorld, rng: np.random.Generator, length: float, clearance: float) -> tuple[np.ndarray, list]:
    """Waypoint polyline (K,2) of a tour through the rooms at least ``length`` long, and the indices
    of its points where the walker stops."""
    walkable = world.clearance >= clearance
    labels, count = ndimage.label(walkable, structure=np.ones((3, 3)))
    if count == 0:
        raise UppnetError(f"no floor with {clearance} m clearance in this world "
                          f"({world.config.style} {world.config.layout}, seed {world.config.seed})")
    sizes = ndimage.sum(walkable, labels, np.arange(1, count + 1))
    mask = labels == (1 + int(np.argmax(sizes)))
    graph, cells = _graph(world, mask)
    centres = (cells + 0.5) * GRID + np.asarray(world.origin)
    room_of = world.room_at(centres)
    rooms = [r for r in range(len(world.plan.rooms)) if np.count_nonzero(room_of == r) >= 4]
    spots = {}
    for r in rooms:
        members = np.flatnonzero(room_of == r)
        c = world.clearance[cells[members, 0], cells[members, 1]]
        spots[r] = members[c >= np.quantile(c, 0.5)]
    current = int(rng.choice(spots[rooms[0]]))
    path = [centres[current]]
    stops: list[int] = []
    travelled = 0.0
    previous_room = rooms[0]
    while travelled < length:
        order = [rooms[int(i)] for i in rng.permutation(len(rooms))]
        if len(order) > 1 and order[0] == previous_room:
            order = order[1:] + order[:1]
        for room in order:
            target = int(rng.choice(spots[room]))
            if target == current:
                continue
            _, predecessors = dijkstra(graph, indices=current, return_predecessors=True)
            leg = [target]
            while leg[-1] != current and leg[-1] >= 0:
                leg.append(int(predecessors[leg[-1]]))
            leg = leg[::-1][1:]
            points = centres[leg]
            travelled += float(np.linalg.norm(np.diff(np.vstack([path[-1], points]), axis=0), axis=1).sum())
            path += list(points)
            stops.append(len(path) - 1)
            current, previous_room = target, room
            if travelled >= length:
                break
        if len(rooms) == 1 and travelled == 0.0:
            break
    return np.array(path), stops


def _smooth_path(world: IndoorWorld, path: np.ndarray, stops: list, clearance: float,
                 spacing: float = 0.02, sigma: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Resample the waypoints every ``spacing`` m, smooth them, fall back to the raw path where
    smoothing would come closer than ``clearance`` to an obstacle. Returns points (M,2) and the
    arc length (M,) of each; the stops become the nearest resampled indices."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, arc[-1] + 1e-9, spacing)
    raw = np.column_stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])])
    smooth = ndimage.gaussian_filter1d(raw, sigma / spacing, axis=0, mode="nearest")
    for _ in range(4):
        bad = world.clearance_at(smooth) < clearance - GRID
        if not bad.any():
            break
        bad = ndimage.binary_dilation(bad, iterations=int(0.3 / spacing))
        smooth[bad] = raw[bad]
    seg = np.linalg.norm(np.diff(smooth, axis=0), axis=1)
    return smooth, np.concatenate([[0.0], np.cumsum(seg)]), np.searchsorted(s, arc[stops])


def _sway(rng: np.random.Generator, t: np.ndarray, amplitudes, low: float = 0.03, high: float = 0.15) -> np.ndarray:
    """A sum of slow sinusoids (one per amplitude) with random frequencies (Hz) and phases."""
    out = np.zeros_like(t)
    for amplitude in amplitudes:
        out += amplitude * np.sin(2 * np.pi * rng.uniform(low, high) * t + rng.uniform(0, 2 * np.pi))
    return out


def look_at_pose(position: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world (4,4) of a camera at ``position`` looking along yaw / pitch (rad, world z up),
    rolled by ``roll`` about its viewing axis; camera axes x right, y down, z forward."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    pose = np.eye(4)
    pose[:3, 0] = c * right + s * down
    pose[:3, 1] = -s * right + c * down
    pose[:3, 2] = forward
    pose[:3, 3] = position
    return pose


def handheld_trajectory(world: IndoorWorld, frames: int, seed: int,
                        config: HandheldConfig = HandheldConfig()) -> np.ndarray:
    """Camera-to-world poses (frames, 4, 4) float64 of a seeded walk (see the module docstring)."""
    if frames < 1:
        raise UppnetError(f"frames must be >= 1, got {frames}")
    rng = np.random.default_rng(seed)
    dt = 1.0 / config.fps
    path, stops = _walk_path(world, rng, frames * dt * config.speed + 2.0, config.clearance)
    points, arc, stop_index = _smooth_path(world, path, stops, config.clearance)
    # time line: walking at a varying speed, a pause with a look around at every stop
    positions, headings, walking = [], [], []
    tangent = np.gradient(points, axis=0)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    heading = ndimage.gaussian_filter1d(heading, 15, mode="nearest")
    s, t, stop_cursor, offset = 0.0, 0.0, 0, 0.0
    while len(positions) < frames:
        i = min(int(np.searchsorted(arc, s)), len(points) - 1)
        if stop_cursor < len(stop_index) and i >= stop_index[stop_cursor]:
            pause = int(rng.uniform(*config.pause) * config.fps)
            turn = rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(90.0, 300.0))
            for k in range(pause):
                positions.append(points[i])
                headings.append(heading[i] + offset + turn * 0.5 * (1 - np.cos(np.pi * (k + 1) / pause)))
                walking.append(False)
            offset += turn
            # the walk goes on the way the path leads; the turn unwinds over the next metres
            stop_cursor += 1
            continue
        if i >= len(points) - 1:
            positions.append(points[-1])
            headings.append(heading[-1] + offset)
            walking.append(False)
            continue
        positions.append(np.array([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])]))
        offset *= 0.9
        headings.append(np.interp(s, arc, heading) + offset)
        walking.append(True)
        s += config.speed * dt * (1.0 + 0.3 * np.sin(0.7 * t))
        t += dt
    positions = np.array(positions[:frames])
    yaw = np.array(headings[:frames])
    walking = np.array(walking[:frames])
    time = np.arange(frames) * dt
    yaw = yaw + np.deg2rad(_sway(rng, time, config.yaw_sway_deg))
    pitch = np.deg2rad(config.pitch_deg[0] + _sway(rng, time, config.pitch_deg[1:]))
    roll = np.deg2rad(_sway(rng, time, [config.roll_deg], 0.05, 0.2))
    base = float(rng.uniform(*config.height))
    height = base + 0.06 * np.sin(2 * np.pi * rng.uniform(0.02, 0.05) * time + rng.uniform(0, 6.3)) \
        + 0.015 * walking * np.sin(2 * np.pi * 1.8 * time)
    height = np.minimum(height, world.plan.height - 0.25)
    return np.stack([look_at_pose(np.array([x, y, z]), a, p, r)
                     for (x, y), z, a, p, r in zip(positions, height, yaw, pitch, roll)])
