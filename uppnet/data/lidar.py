"""A spinning multi-beam LiDAR simulated with open3d's RaycastingScene.

``SensorModel`` holds a sensor's beam elevations, azimuth steps, range limits and noise; ``SENSORS``
has HDL-64E (KITTI's), VLP-32C, VLP-16 and VLS-128 models, and a handheld 16-beam one. ``simulate_scan`` casts one revolution
from a world pose and returns KITTI-style points (x, y, z, reflectance) in the sensor frame
(x forward, y left, z up). Per-point effects: Gaussian range noise, random dropout, weak returns
lost at long range, reflectance from material albedo, incidence angle and range.

``RealismConfig`` (off by default, so old data is reproduced exactly) adds what real drives show:
the ego vehicle's body blocks every ray that meets it (no returns from, or through, a box around
the sensor's car), a larger minimum range, returns only out to the sensor's ``usable_range``
(KITTI's HDL-64E gives few useful points beyond about 80 m), dropout that grows with range, and
extra range noise.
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
    std of the additive reflectance noise; usable_range: the farthest return kept when a
    ``RealismConfig`` is given (0: max_range)."""

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_steps: int
    max_range: float
    usable_range: float = 0.0   # range limit under RealismConfig (0: max_range)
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
    "hdl64": SensorModel("hdl64", _hdl64_elevations(), 2000, 120.0, usable_range=80.0, range_noise=0.02,
                         dropout=0.03),
    "vlp32": SensorModel("vlp32", _vlp32_elevations(), 1800, 200.0, usable_range=100.0, range_noise=0.03,
                         dropout=0.03),
    "vlp16": SensorModel("vlp16", tuple(float(e) for e in np.linspace(15.0, -15.0, 16)), 1800, 100.0,
                         usable_range=70.0, range_noise=0.03, dropout=0.03),
    "vls128": SensorModel("vls128", tuple(float(e) for e in np.linspace(15.0, -25.0, 128)), 1800, 245.0,
                          usable_range=150.0, range_noise=0.02, dropout=0.02),
    # a 16-beam puck carried by hand through a building: VLP-16's beams at 1024 steps a turn,
    # returns from 0.5 m (the carrier's hands and arm are closer) to 30 m
    "handheld16": SensorModel("handheld16", tuple(float(e) for e in np.linspace(15.0, -15.0, 16)), 1024, 30.0,
                              min_range=0.5, range_noise=0.02, dropout=0.02),
}


@dataclass(frozen=True)
class RealismConfig:
    """Sensor effects of real drives (lengths in metres, sensor frame: x forward, y left, z up).

    ego_box_min / ego_box_max: corners of the ego vehicle's body around the sensor (default a
    4.5 x 2.0 m car, the sensor 0.4 m ahead of its centre; the box top is 0.8 m below the sensor,
    the car's body below the line of sight of the lowest beams, so like KITTI's HDL-64E the ground
    is seen from about 4 m on all around): a ray that meets the box gives no return, and no
    return lies inside it. min_range: returns closer than this are dropped.
    use_usable_range: keep returns only out to the sensor's ``usable_range``.
    far_dropout: extra chance of losing a return, growing as (range / range limit)^2 to this at
    the limit. extra_range_noise: std added (in quadrature) to the sensor's range noise.
    """

    ego_box_min: tuple[float, float, float] = (-2.65, -1.0, -2.0)
    ego_box_max: tuple[float, float, float] = (1.85, 1.0, -0.8)
    min_range: float = 2.5
    use_usable_range: bool = True
    far_dropout: float = 0.15
    extra_range_noise: float = 0.02

    def range_limit(self, sensor: SensorModel) -> float:
        """The farthest return kept for ``sensor``."""
        if self.use_usable_range and sensor.usable_range > 0:
            return min(sensor.max_range, sensor.usable_range)
        return sensor.max_range


REALISM: dict[str, RealismConfig | None] = {"off": None, "kitti": RealismConfig()}


def get_realism(name: str) -> RealismConfig | None:
    """The realism preset called ``name`` (one of REALISM; "off" is None); UppnetError otherwise."""
    if name not in REALISM:
        raise UppnetError(f"unknown realism preset '{name}' (choose from {', '.join(REALISM)})")
    return REALISM[name]


def ray_box_entry(directions: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """Distance at which rays from the origin along unit ``directions`` (N,3) enter the box
    [box_min, box_max] (3,) each (slab test): (N,) float64, inf for rays that miss it, 0 when the
    origin is inside."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / directions
        t0 = np.asarray(box_min)[None, :] * inverse
        t1 = np.asarray(box_max)[None, :] * inverse
    t0 = np.where(np.isnan(t0), -np.inf, t0)
    t1 = np.where(np.isnan(t1), np.inf, t1)
    near = np.minimum(t0, t1).max(axis=1)
    far = np.maximum(t0, t1).min(axis=1)
    entry = np.maximum(near, 0.0)
    return np.where(far >= entry, entry, np.inf)


def get_sensor(name: str) -> SensorModel:
    """The sensor model called ``name`` (one of SENSORS); UppnetError otherwise."""
    if name not in SENSORS:
        raise UppnetError(f"unknown sensor '{name}' (choose from {', '.join(sorted(SENSORS))})")
    return SENSORS[name]


def simulate_scan(scene, materials: np.ndarray, sensor: SensorModel, pose: np.ndarray,
                  rng: np.random.Generator, threads: int = 0,
                  realism: RealismConfig | None = None, albedo: np.ndarray = ALBEDO) -> np.ndarray:
    """One revolution from world pose ``pose`` (4,4): points (N,4) float32 x, y, z, reflectance.

    scene: open3d RaycastingScene whose primitive ids index ``materials`` (F,) int32.
    Points are in the sensor frame, ordered beam by beam; threads: open3d ray threads (0 = all);
    realism: the effects of ``RealismConfig`` (None: the plain sensor, as the first data set);
    albedo: the return strength of each material id (the outdoor ``ALBEDO``, or the indoor
    world's near-infrared table).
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
    if realism is not None:
        limit = realism.range_limit(sensor)
        blocked = ray_box_entry(local, np.array(realism.ego_box_min), np.array(realism.ego_box_max)) < distance
        keep &= ~blocked & (distance > realism.min_range) & (distance < limit)
    primitive = hits["primitive_ids"].numpy()[keep]
    normal = hits["primitive_normals"].numpy()[keep].astype(np.float64)
    distance, local, world_dirs = distance[keep], local[keep], world_dirs[keep]

    cos_incidence = np.abs((normal * world_dirs).sum(1))
    strength = albedo[materials[primitive]]
    falloff = 1.0 / (1.0 + (distance / (0.5 * sensor.max_range)) ** 2)
    expected = strength * (0.25 + 0.75 * cos_incidence) * (0.6 + 0.4 * falloff)
    received = strength * cos_incidence / np.maximum(distance / sensor.max_range, 0.05) ** 2
    dropout, range_noise = sensor.dropout, sensor.range_noise
    if realism is not None:
        dropout = dropout + realism.far_dropout * (distance / realism.range_limit(sensor)) ** 2
        range_noise = float(np.hypot(range_noise, realism.extra_range_noise))
    lost = (rng.random(len(distance)) < dropout) | (received < sensor.weak_return_floor)
    measured = distance + rng.normal(0.0, range_noise, len(distance))
    reflectance = np.clip(expected + rng.normal(0.0, sensor.reflectance_noise, len(distance)), 0.0, 1.0)
    points = np.empty((int((~lost).sum()), 4), dtype=np.float32)
    points[:, :3] = local[~lost] * measured[~lost, None]
    points[:, 3] = reflectance[~lost]
    return points
