"""The pieces of a world that ``uppnet.data.world`` (buildings, cars, trees along the roads) and
``uppnet.data.clutter`` (vegetation and street clutter) both use: the world's parameters
(``WorldConfig`` with its ``ClutterConfig``), the terrain height field, building footprints, the
frame of a road edge and tree crowns. Coordinates: metres, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uppnet.data.materials import Material
from uppnet.data.meshes import MeshBuilder, ellipsoid, sample_in_ellipsoids, scattered_triangles
from uppnet.data.roads import RoadNetwork


@dataclass(frozen=True)
class ClutterConfig:
    """Vegetation and street clutter (lengths in metres). All densities default to none.

    A *spacing* is the mean distance between objects of that kind along each road side (objects
    per side ~ Poisson(side length / spacing)); 0 turns the kind off. Foliage is a cloud of small
    randomly oriented triangles (``leaf_size`` from corner to centre, ``leaf_density`` per m^3 of
    crown, bush or hedge volume), so LiDAR returns scatter through it as through leaves.
    scattered_crowns: street trees get such leaf-cloud crowns instead of closed ellipsoids.
    yard_depth: lateral band beyond the sidewalk (from its outer edge) for yard trees, bushes and
    containers; tree lines (rural) run ``tree_line_offset`` beyond the sidewalk edge.
    """

    scattered_crowns: bool = False
    leaf_size: float = 0.25
    leaf_density: float = 20.0
    max_leaves: int = 3000
    bush_leaf_density: float = 40.0
    yard_depth: tuple[float, float] = (1.5, 14.0)
    yard_tree_spacing: float = 0.0
    tree_line_probability: float = 0.0
    tree_line_offset: tuple[float, float] = (4.0, 12.0)
    tree_line_spacing: tuple[float, float] = (5.0, 9.0)
    bush_spacing: float = 0.0
    bush_radius: tuple[float, float] = (0.4, 1.2)
    hedge_probability: float = 0.0
    hedge_length: tuple[float, float] = (6.0, 30.0)
    hedge_height: tuple[float, float] = (0.8, 1.8)
    hedge_depth: tuple[float, float] = (0.6, 1.2)
    bike_spacing: float = 0.0
    bin_spacing: float = 0.0
    sign_spacing: float = 0.0
    bench_spacing: float = 0.0
    container_spacing: float = 0.0
    container_stack: tuple[int, int] = (1, 3)
    building_margin: float = 0.6          # clutter keeps this far from building footprints
    road_margin: float = 0.3              # and this far from any other road's carriageway + sidewalk

    @property
    def any(self) -> bool:
        """True when any vegetation or clutter is placed."""
        return self.scattered_crowns or any(
            v > 0 for v in (self.yard_tree_spacing, self.tree_line_probability, self.bush_spacing,
                            self.hedge_probability, self.bike_spacing, self.bin_spacing,
                            self.sign_spacing, self.bench_spacing, self.container_spacing))


@dataclass(frozen=True)
class WorldConfig:
    """Parameters of the world (lengths in metres). The defaults give about 1.2 x 1.2 km."""

    seed: int = 0
    blocks: tuple[int, int] = (9, 9)
    block_spacing: float = 130.0
    junction_jitter: float = 12.0
    drop_fraction: float = 0.25
    road_half_width: float = 6.0          # two 3.5 m lanes + a 2.5 m parking strip each side
    curb_width: float = 0.3
    curb_height: float = 0.15
    sidewalk_width: float = 3.0
    junction_clearance: float = 18.0      # no buildings/curbs/cars this close to a junction
    terrain_amplitude: float = 1.5
    terrain_wavelength: float = 420.0
    terrain_step: float = 2.5
    terrain_margin: float = 60.0
    building_length: tuple[float, float] = (8.0, 32.0)
    building_depth: tuple[float, float] = (8.0, 24.0)
    building_height: tuple[float, float] = (4.0, 28.0)
    building_setback: tuple[float, float] = (0.5, 5.0)
    building_gap: tuple[float, float] = (1.0, 9.0)
    lookalike_templates: int = 4          # shared designs for rows of identical buildings
    lookalike_row_probability: float = 0.35
    lookalike_row_length: tuple[int, int] = (3, 7)
    storey_height: float = 3.0
    balcony_bay: float = 4.0
    wall_probability: float = 0.45
    car_slot_length: float = 6.0
    car_probability: float = 0.35
    pole_spacing: float = 32.0
    tree_spacing: tuple[float, float] = (9.0, 18.0)
    tree_side_probability: float = 0.6
    tree_trunk_height: tuple[float, float] = (2.2, 4.0)
    tree_crown_radius: tuple[float, float] = (1.8, 3.5)
    balcony_probability: float = 0.4      # chance a single (non-row) building has balconies
    building_probability: float = 1.0     # chance each building slot holds a building (rural: few)
    sidewalks: bool = True                # curb + sidewalk along the roads
    pole_height: tuple[float, float] = (6.0, 9.0)
    paved_width: float = 0.0              # ground within this of a road axis is paving (plazas); 0 = none
    style: str = "urban"                  # the preset name (uppnet.data.styles), for provenance
    clutter: ClutterConfig = ClutterConfig()


@dataclass(frozen=True)
class Terrain:
    """Smooth height field z = h(x, y): a sum of three seeded sinusoids of the given amplitude."""

    amplitude: float
    wavelength: float
    phases: tuple[float, float, float]

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """x, y: (n,) float -> (n,) float64 heights."""
        k = 2.0 * np.pi / self.wavelength
        p0, p1, p2 = self.phases
        return self.amplitude * (0.6 * np.sin(k * x + p0) * np.cos(0.8 * k * y + p1)
                                 + 0.4 * np.sin(0.7 * k * (x + y) + p2))

    def gradient(self, x: np.ndarray, y: np.ndarray, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """Central-difference slope (dz/dx, dz/dy), each (n,) float64."""
        return ((self(x + step, y) - self(x - step, y)) / (2 * step),
                (self(x, y + step) - self(x, y - step)) / (2 * step))


def edge_frame(roads: RoadNetwork, edge: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Start (2,), unit direction (2,), unit left normal (2,) and length of a road edge."""
    a, b = roads.nodes[edge[0]], roads.nodes[edge[1]]
    length = float(np.linalg.norm(b - a))
    direction = (b - a) / length
    return a, direction, np.array([-direction[1], direction[0]]), length


@dataclass(frozen=True)
class Footprint:
    """An upright box's ground-plane footprint: centre (2,), yaw (rad), length along yaw, depth."""

    center: np.ndarray
    yaw: float
    length: float
    depth: float


def tree_crown(builder: MeshBuilder, crown_rng: np.random.Generator | None, center: np.ndarray,
               radii: tuple[float, float, float], cfg: WorldConfig) -> None:
    """A tree crown at ``center`` (3,) with semi-axes ``radii``: a closed ellipsoid, or a leaf cloud
    (``cfg.clutter.scattered_crowns``, leaves drawn from ``crown_rng``)."""
    clutter = cfg.clutter
    if not clutter.scattered_crowns or crown_rng is None:
        builder.add(ellipsoid(center, radii), Material.FOLIAGE)
        return
    volume = 4.0 / 3.0 * np.pi * float(np.prod(radii))
    count = int(min(clutter.max_leaves, max(1.0, clutter.leaf_density * volume)))
    leaves = sample_in_ellipsoids(crown_rng, np.asarray(center)[None], np.asarray(radii)[None], np.array([count]))
    builder.add(scattered_triangles(crown_rng, leaves, clutter.leaf_size), Material.FOLIAGE)
