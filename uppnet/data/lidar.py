"""A spinning multi-beam LiDAR simulated with open3d's RaycastingScene.

``SensorModel`` holds a sensor's beam elevations, azimuth steps, range limits and noise; ``SENSORS``
has HDL-64E (KITTI's), VLP-32C, VLP-16 and VLS-128 models. ``simulate_scan`` casts one revolution
from a world pose and returns KITTI-style points (x, y, z, reflectance) in the sensor frame
(x forward, y left, z up). Per-point effects: Gaussian range noise, random dropout, weak returns
lost at long range, reflectance from material albedo, incidence angle and range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uppnet.data.materials import ALBEDO
from uppnet_runtime.errors import UppnetError


@dataclass(frozen=True)
class SensorModel:
    """elevations_deg: (B,) beam elevation angles; azimuth_steps: rays per beam per revolution;
    range_noise: std of the Gaussian range error (m); dropout: chance any return is lost;
    weak_return_floor: a return is lost when albedo * cos(incidence) / (range / max_range)^2 falls
    below this (dark or grazing surfaces far away); reflectance_noise:
    std of the additive reflectance noise."""

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_steps: int
    max_range: float
    min_range: float = 1.0
    range_noise: float = 0.02
    dropout: float = 0.03
    weak_return_floor: float = 0.05
    reflectance_noise: float = 0.03

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    def ray_directions(self) -> np.ndarray:
        """Unit ray directions in the sensor frame, beam-major: (B * azimuth_steps, 3) float64."""
        elevation = np.deg2rad(np.asarray(self.elevations_deg))[:, None]
        azimuth = (np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps))[None, :]
        directions = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                               np.sin(elevation) * np.ones_like(azimuth)], -1)
        return directions.reshape(-1, 3)


def _hdl64_elevations() -> tuple[float, ...]:
    """HDL-64E: an upper block of 32 beams +2.0..-8.33 deg and a lower block of 32 down to -24.8."""
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.8, 32)
    return tuple(float(e) for e in np.concatenate([upper, lower]))


def _vlp32_elevations() -> tuple[float, ...]:
    """VLP-32C: 32 beams +15..-25 deg, dense around the horizon (about 0.33 deg near -1 deg)."""
    u = np.linspace(-1.0, 1.0, 32)
    return tuple(float(e) for e in np.sort(-1.0 + np.where(u > 0, 16.0, 24.0) * np.abs(u) ** 2.0 * np.sign(u))[::-1])


SENSORS: dict[str, SensorModel] = {
    "hdl64": SensorModel("hdl64", _hdl64_elevations(), 2000, 120.0, range_noise=0.02, dropout=0.03),
    "vlp32": SensorModel("vlp32", _vlp32_elevations(), 1800, 200.0, range_noise=0.03, dropout=0.03),
    "vlp16": SensorModel("vlp16", tuple(float(e) for e in np.linspace(15.0, -15.0, 16)), 1800, 100.0,
                         range_noise=0.03, dropout=0.03),
    "vls128": SensorModel("vls128", tuple(float(e) for e in np.linspace(15.0, -25.0, 128)), 1800, 245.0,
                          range_noise=0.02, dropout=0.02),
}


def get_sensor(name: str) -> SensorModel:
    """The sensor model called ``name`` (one of SENSORS); UppnetError otherwise."""
    if name not in SENSORS:
        raise UppnetError(f"unknown sensor '{name}' (choose from {', '.join(sorted(SENSORS))})")
    return SENSORS[name]


def simulate_scan(scene, materials: np.ndarray, sensor: SensorModel, pose: np.ndarray,
                  rng: np.random.Generator, threads: int = 0) -> np.ndarray:
    """One revolution from world pose ``pose`` (4,4): points (N,4) float32 x, y, z, reflectance.

    scene: open3d RaycastingScene whose primitive ids index ``materials`` (F,) int32.
    Points are in the sensor frame, ordered beam by beam; threads: open3d ray threads (0 = all).
    """
    import open3d as o3d

    local = sensor.ray_directions()
    world_dirs = local @ pose[:3, :3].T
    rays = np.empty((len(local), 6), dtype=np.float32)
    rays[:, :3] = pose[:3, 3]
    rays[:, 3:] = world_dirs
    hits = scene.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
    distance = hits["t_hit"].numpy().astype(np.float64)
    keep = np.isfinite(distance) & (distance > sensor.min_range) & (distance < sensor.max_range)
    primitive = hits["primitive_ids"].numpy()[keep]
    normal = hits["primitive_normals"].numpy()[keep].astype(np.float64)
    distance, local, world_dirs = distance[keep], local[keep], world_dirs[keep]

    cos_incidence = np.abs((normal * world_dirs).sum(1))
    albedo = ALBEDO[materials[primitive]]
    falloff = 1.0 / (1.0 + (distance / (0.5 * sensor.max_range)) ** 2)
    expected = albedo * (0.25 + 0.75 * cos_incidence) * (0.6 + 0.4 * falloff)
    received = albedo * cos_incidence / np.maximum(distance / sensor.max_range, 0.05) ** 2
    lost = (rng.random(len(distance)) < sensor.dropout) | (received < sensor.weak_return_floor)
    measured = distance + rng.normal(0.0, sensor.range_noise, len(distance))
    reflectance = np.clip(expected + rng.normal(0.0, sensor.reflectance_noise, len(distance)), 0.0, 1.0)
    points = np.empty((int((~lost).sum()), 4), dtype=np.float32)
    points[:, :3] = local[~lost] * measured[~lost, None]
    points[:, 3] = reflectance[~lost]
    return points
