"""A seeded, procedural outdoor world as one triangle mesh (vertices, triangles, per-triangle material).

Contents: gentle terrain whose surface is the road; a road network with junctions and turns;
curbs with sidewalks; buildings of varied footprint and height along the roads, including rows of
identical look-alike buildings (same footprint, height and balcony pattern); walls and fences in
the gaps; parked cars; poles; trees (trunk + crown). Optional vegetation and street clutter
(``ClutterConfig``, placed by ``uppnet.data.clutter`` from its own random stream, so turning it on
leaves every building, car and tree where it was) and the world styles of ``uppnet.data.styles``
change the mix. The same ``WorldConfig`` always gives the same mesh. Coordinates: metres, z up.
The parameters, the terrain and the pieces the clutter shares are in ``uppnet.data.world_parts``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from uppnet.data.clutter import place_clutter
from uppnet.data.materials import Material
from uppnet.data.meshes import (MeshBuilder, boxes, cylinder, height_grid, raycasting_scene,
                                swept_profile)
from uppnet.data.roads import RoadNetwork, make_road_network
from uppnet.data.world_parts import Footprint, Terrain, WorldConfig, edge_frame, tree_crown


@dataclass(frozen=True)
class BuildingDesign:
    """Footprint length x depth, height and whether the street facade carries balconies."""

    length: float
    depth: float
    height: float
    balconies: bool


@dataclass
class World:
    """The mesh of a world plus what the trajectory planner needs (roads, terrain)."""

    config: WorldConfig
    roads: RoadNetwork
    terrain: Terrain
    vertices: np.ndarray   # (V,3) float32
    triangles: np.ndarray  # (F,3) uint32
    materials: np.ndarray  # (F,) int32, Material values
    counts: dict = field(default_factory=dict)

    @cached_property
    def scene(self):
        """An open3d RaycastingScene holding the whole mesh as one geometry (primitive id = triangle)."""
        return raycasting_scene(self.vertices, self.triangles)


def _add_building(builder: MeshBuilder, terrain: Terrain, design: BuildingDesign, center: np.ndarray,
                  yaw: float, street_normal: np.ndarray, cfg: WorldConfig,
                  footprints: list[Footprint]) -> None:
    """One building: a box from below the terrain to ``height``, balconies on the street side."""
    footprints.append(Footprint(np.asarray(center, dtype=np.float64), yaw, design.length, design.depth))
    ground = terrain(np.array([center[0]]), np.array([center[1]]))[0]
    sink = cfg.terrain_amplitude * 0.5 + 1.0
    builder.add(boxes(center, (design.length, design.depth), (ground - sink, ground + design.height),
                      [yaw]), Material.FACADE)
    if not design.balconies:
        return
    bays = int(design.length // cfg.balcony_bay)
    storeys = int(design.height // cfg.storey_height)
    if bays < 1 or storeys < 2:
        return
    along = np.array([np.cos(yaw), np.sin(yaw)])
    offsets = (np.arange(bays) - (bays - 1) / 2.0) * cfg.balcony_bay
    levels = ground + cfg.storey_height * np.arange(1, storeys)
    o, z = np.meshgrid(offsets, levels, indexing="ij")
    front = center + street_normal * (design.depth / 2.0 + 0.4)
    centers = front[None, :] + o.reshape(-1, 1) * along[None, :]
    n = len(centers)
    builder.add(boxes(centers, np.tile([0.55 * cfg.balcony_bay, 0.8], (n, 1)),
                      np.stack([z.ravel(), z.ravel() + 1.0], 1), np.full(n, yaw)), Material.CONCRETE)


def _street_side(builder: MeshBuilder, rng: np.random.Generator, terrain: Terrain, designs: list,
                 start: np.ndarray, direction: np.ndarray, normal: np.ndarray, length: float,
                 cfg: WorldConfig, counts: dict, footprints: list[Footprint],
                 crown_rng: np.random.Generator | None) -> None:
    """Curb + sidewalk, buildings, walls, cars, poles and trees along one side of one road edge.

    normal: (2,) unit vector pointing from the road axis to this side; footprints: collects the
    buildings placed; crown_rng: the clutter stream for leaf-cloud crowns (None: closed crowns).
    """
    s0, s1 = cfg.junction_clearance, length - cfg.junction_clearance
    if s1 - s0 < 10.0:
        return
    yaw = float(np.arctan2(direction[1], direction[0]))
    # swept_profile offsets to the left of the path; flip the path so "left" is this side
    left = np.array([-direction[1], direction[0]])
    sign = 1.0 if float(left @ normal) > 0 else -1.0
    path = start + np.linspace(s0, s1, max(2, int((s1 - s0) / 2.0) + 1))[:, None] * direction
    inner = cfg.road_half_width
    outer = inner + cfg.curb_width + cfg.sidewalk_width
    profile = np.array([[inner, -0.4], [inner, cfg.curb_height], [outer, cfg.curb_height], [outer, -0.4]])
    profile[:, 0] *= sign
    if cfg.sidewalks:
        builder.add(swept_profile(path, profile, terrain), Material.CONCRETE)

    def at(s: float, lateral: float) -> np.ndarray:
        return start + s * direction + lateral * normal

    # buildings, alternating single designs and rows of one shared design
    s = s0 + rng.uniform(*cfg.building_gap)
    while s < s1:
        if rng.random() < cfg.lookalike_row_probability:
            design = designs[rng.integers(len(designs))]
            repeats = int(rng.integers(cfg.lookalike_row_length[0], cfg.lookalike_row_length[1] + 1))
            gap = rng.uniform(*cfg.building_gap)
            setback = rng.uniform(*cfg.building_setback)
        else:
            design = BuildingDesign(rng.uniform(*cfg.building_length), rng.uniform(*cfg.building_depth),
                                    rng.uniform(*cfg.building_height), bool(rng.random() < cfg.balcony_probability))
            repeats, gap, setback = 1, rng.uniform(*cfg.building_gap), rng.uniform(*cfg.building_setback)
        for _ in range(repeats):
            if s + design.length > s1:
                break
            if cfg.building_probability < 1.0 and rng.random() >= cfg.building_probability:
                s += design.length + gap
                continue
            lateral = outer + setback + design.depth / 2.0
            _add_building(builder, terrain, design, at(s + design.length / 2.0, lateral), yaw, -normal, cfg,
                          footprints)
            counts["buildings"] = counts.get("buildings", 0) + 1
            if rng.random() < cfg.wall_probability and gap > 2.0:
                wall_path = np.stack([at(s + design.length + 0.3, outer + 0.3),
                                      at(s + design.length + gap - 0.3, outer + 0.3)])
                thickness, height = (0.25, rng.uniform(1.0, 2.5))
                wall_profile = np.array([[0, -0.3], [0, height], [thickness, height], [thickness, -0.3]])
                builder.add(swept_profile(wall_path, wall_profile, terrain),
                            Material.FENCE if height < 1.6 else Material.CONCRETE)
                counts["walls"] = counts.get("walls", 0) + 1
            s += design.length + gap
        s += rng.uniform(*cfg.building_gap)

    _parked_cars(builder, rng, terrain, at, (s0, s1), inner, yaw, cfg, counts)
    _poles_and_trees(builder, rng, terrain, at, (s0, s1), inner, cfg, counts, crown_rng)



def _parked_cars(builder: MeshBuilder, rng: np.random.Generator, terrain: Terrain, at,
                 span: tuple[float, float], inner: float, yaw: float, cfg: WorldConfig,
                 counts: dict) -> None:
    """Cars in the parking strip of one street side; ``at(s, lateral)`` gives (2,) positions
    along the side, ``span`` the (start, end) of the side along the road."""
    # parked cars in the parking strip
    slots = np.arange(span[0], span[1] - cfg.car_slot_length, cfg.car_slot_length) + cfg.car_slot_length / 2.0
    parked = slots[rng.random(len(slots)) < cfg.car_probability]
    if len(parked):
        centers = np.stack([at(p, inner - 1.25) for p in parked])
        ground = terrain(centers[:, 0], centers[:, 1])
        n = len(parked)
        yaws = yaw + rng.normal(0.0, 0.03, n)
        length = rng.uniform(3.9, 4.9, n)
        body_top = ground + rng.uniform(0.9, 1.1, n)
        builder.add(boxes(centers, np.stack([length, np.full(n, 1.8)], 1),
                          np.stack([ground + 0.3, body_top], 1), yaws), Material.CAR_PAINT)
        builder.add(boxes(centers, np.stack([0.55 * length, np.full(n, 1.6)], 1),
                          np.stack([body_top, body_top + rng.uniform(0.4, 0.6, n)], 1), yaws), Material.GLASS)
        counts["cars"] = counts.get("cars", 0) + n


def _poles_and_trees(builder: MeshBuilder, rng: np.random.Generator, terrain: Terrain, at,
                     span: tuple[float, float], inner: float, cfg: WorldConfig, counts: dict,
                     crown_rng: np.random.Generator | None) -> None:
    """Poles near the curb and trees further in along one street side (see ``_parked_cars``)."""
    # poles near the curb, trees further in
    for p in np.arange(span[0] + rng.uniform(0, cfg.pole_spacing), span[1], cfg.pole_spacing):
        xy = at(p, inner + cfg.curb_width + 0.4)
        ground = terrain(xy[:1], xy[1:])[0]
        builder.add(cylinder(xy, 0.12, (ground - 0.3, ground + rng.uniform(*cfg.pole_height)), 6), Material.METAL)
        counts["poles"] = counts.get("poles", 0) + 1
    if rng.random() < cfg.tree_side_probability:
        p = span[0] + rng.uniform(*cfg.tree_spacing) / 2.0
        while p < span[1]:
            xy = at(p, inner + cfg.curb_width + 1.8)
            ground = terrain(xy[:1], xy[1:])[0]
            trunk = rng.uniform(*cfg.tree_trunk_height)
            radius = rng.uniform(*cfg.tree_crown_radius)
            builder.add(cylinder(xy, rng.uniform(0.15, 0.3), (ground - 0.3, ground + trunk + 0.5), 6), Material.BARK)
            tree_crown(builder, crown_rng, np.array([xy[0], xy[1], ground + trunk + 0.8 * radius]),
                       (radius, radius, 0.9 * radius), cfg)
            counts["trees"] = counts.get("trees", 0) + 1
            p += rng.uniform(*cfg.tree_spacing)

def _ground(builder: MeshBuilder, roads: RoadNetwork, terrain: Terrain, cfg: WorldConfig) -> None:
    """Terrain grid over the network's extent; triangles on a road axis strip are asphalt."""
    low = roads.nodes.min(axis=0) - cfg.terrain_margin
    high = roads.nodes.max(axis=0) + cfg.terrain_margin
    vertices, triangles = height_grid((low[0], high[0]), (low[1], high[1]), cfg.terrain_step, terrain)
    centroids = vertices[triangles].mean(axis=1)[:, :2]
    distance = roads.segment_distance(centroids)
    on_road = distance < cfg.road_half_width
    builder.add((vertices, triangles[on_road]), Material.ASPHALT)
    if cfg.paved_width > 0:
        paved = ~on_road & (distance < cfg.paved_width)
        builder.add((vertices, triangles[paved]), Material.PAVING)
        on_road = on_road | paved
    builder.add((vertices, triangles[~on_road]), Material.TERRAIN)


CLUTTER_STREAM = 0x0C1A77E5  # second seed word of the vegetation/clutter random stream


def build_world(config: WorldConfig = WorldConfig()) -> World:
    """Build the whole world for ``config`` (deterministic in ``config.seed``)."""
    rng = np.random.default_rng(config.seed)
    roads = make_road_network(rng, config.blocks, config.block_spacing, config.junction_jitter,
                              config.drop_fraction)
    terrain = Terrain(config.terrain_amplitude, config.terrain_wavelength,
                      tuple(float(p) for p in rng.uniform(0, 2 * np.pi, 3)))
    designs = [BuildingDesign(rng.uniform(*config.building_length), rng.uniform(*config.building_depth),
                              rng.uniform(*config.building_height), True)
               for _ in range(config.lookalike_templates)]
    builder = MeshBuilder()
    _ground(builder, roads, terrain, config)
    counts: dict = {"roads": len(roads.edges), "junctions": len(roads.nodes)}
    footprints: list[Footprint] = []
    clutter_rng = np.random.default_rng([config.seed, CLUTTER_STREAM]) if config.clutter.any else None
    for edge in roads.edges:
        start, direction, left, length = edge_frame(roads, edge)
        for side in (left, -left):
            _street_side(builder, rng, terrain, designs, start, direction, side, length, config, counts,
                         footprints, clutter_rng)
    if clutter_rng is not None:
        place_clutter(builder, clutter_rng, roads, terrain, footprints, config, counts)
    vertices, triangles, materials = builder.build()
    counts["triangles"] = len(triangles)
    return World(config, roads, terrain, vertices, triangles, materials, counts)
