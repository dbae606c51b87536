"""Vegetation and street clutter of a world: yard trees, tree lines, bushes, hedges, bikes, bins,
signs, benches and containers, placed along every road side at the densities of ``ClutterConfig``.

Everything here draws from the world's clutter random stream (never the main one), so the
buildings, cars, poles and street trees of a world stay where they are whether clutter is on or
off. Objects are kept off building footprints and off the carriageway and sidewalks of every road
(``ClutterConfig.building_margin`` / ``road_margin``). Foliage (crowns, bushes, hedges) is a cloud
of small randomly oriented triangles, so returns scatter through its volume like leaves.
"""

from __future__ import annotations

import numpy as np

from uppnet.data.materials import Material
from uppnet.data.meshes import (MeshBuilder, boxes, cylinders, sample_in_boxes, sample_in_ellipsoids,
                                scattered_triangles)
from uppnet.data.roads import RoadNetwork
from uppnet.data.world_parts import Footprint, Terrain, WorldConfig, edge_frame, tree_crown

# Object shapes (metres): not style parameters, just what the things are.
BIN_RADIUS, BIN_HEIGHT = 0.3, 1.0
SIGN_POLE_RADIUS, SIGN_HEIGHT, SIGN_PLATE = 0.04, (2.2, 3.0), (0.6, 0.05, 0.6)
BENCH_SIZE, BENCH_SEAT_HEIGHT, BENCH_BACK_HEIGHT = (1.8, 0.45), 0.45, 0.9
BIKE_LENGTH, BIKE_WHEEL, BIKE_WIDTH = 1.05, 0.68, 0.05
CONTAINER_SIZE = (6.06, 2.44, 2.59)
TRUNK_RADIUS = (0.12, 0.3)


def _inside_footprints(points_xy: np.ndarray, footprints: list[Footprint], margin: float) -> np.ndarray:
    """(n,) bool: which of points (n,2) lie within ``margin`` of any footprint."""
    inside = np.zeros(len(points_xy), dtype=bool)
    if not footprints or not len(points_xy):
        return inside
    centers = np.stack([f.center for f in footprints])
    yaw = np.array([f.yaw for f in footprints])
    half = np.column_stack([[f.length / 2.0 + margin for f in footprints], [f.depth / 2.0 + margin for f in footprints]])
    reach = np.linalg.norm(half, axis=1)
    for start in range(0, len(points_xy), 4096):
        d = points_xy[start:start + 4096, None, :] - centers[None]  # (b,m,2)
        near = (d ** 2).sum(-1) < reach ** 2
        along = d[..., 0] * np.cos(yaw) + d[..., 1] * np.sin(yaw)
        across = -d[..., 0] * np.sin(yaw) + d[..., 1] * np.cos(yaw)
        inside[start:start + 4096] = (near & (np.abs(along) < half[:, 0]) & (np.abs(across) < half[:, 1])).any(1)
    return inside


class _Placer:
    """Draws object positions along one road side and rejects those that collide."""

    def __init__(self, rng: np.random.Generator, roads: RoadNetwork, footprints: list[Footprint],
                 cfg: WorldConfig) -> None:
        self.rng, self.roads, self.footprints, self.cfg = rng, roads, footprints, cfg
        self.outer = cfg.road_half_width + (cfg.curb_width + cfg.sidewalk_width if cfg.sidewalks else 0.0)

    def along(self, start: np.ndarray, direction: np.ndarray, normal: np.ndarray, length: float,
              spacing: float, lateral: tuple[float, float], clearance: float) -> np.ndarray:
        """Poisson(usable length / spacing) positions (k,2) on this side, ``lateral`` metres from
        the axis, at least ``clearance`` from buildings and kept off every road."""
        s0, s1 = self.cfg.junction_clearance, length - self.cfg.junction_clearance
        if spacing <= 0 or s1 <= s0:
            return np.zeros((0, 2))
        count = int(self.rng.poisson((s1 - s0) / spacing))
        s = self.rng.uniform(s0, s1, count)
        offset = self.rng.uniform(lateral[0], lateral[1], count)
        return self.keep(start + s[:, None] * direction + offset[:, None] * normal, clearance,
                         min(lateral[0], self.outer) - self.cfg.clutter.road_margin)

    def keep(self, xy: np.ndarray, clearance: float, road_clearance: float) -> np.ndarray:
        """The positions (k,2) that are ``clearance`` off buildings and ``road_clearance`` off axes."""
        if not len(xy):
            return xy
        ok = ~_inside_footprints(xy, self.footprints, clearance)
        ok &= self.roads.segment_distance(xy) > road_clearance
        return xy[ok]


def _ground(terrain: Terrain, xy: np.ndarray) -> np.ndarray:
    return terrain(xy[:, 0], xy[:, 1])


def _trees(builder: MeshBuilder, rng: np.random.Generator, terrain: Terrain, xy: np.ndarray,
           cfg: WorldConfig) -> None:
    """Trunks and crowns at (k,2) positions (sizes from the world's tree ranges)."""
    if not len(xy):
        return
    ground = _ground(terrain, xy)
    trunk = rng.uniform(*cfg.tree_trunk_height, len(xy))
    radius = rng.uniform(*cfg.tree_crown_radius, len(xy))
    builder.add(cylinders(xy, rng.uniform(*TRUNK_RADIUS, len(xy)),
                          np.column_stack([ground - 0.3, ground + trunk + 0.5]), 6), Material.BARK)
    for p, g, t, r in zip(xy, ground, trunk, radius):
        tree_crown(builder, rng, np.array([p[0], p[1], g + t + 0.8 * r]), (r, r, 0.9 * r), cfg)


def _bushes(builder: MeshBuilder, rng: np.random.Generator, terrain: Terrain, xy: np.ndarray,
            cfg: WorldConfig) -> None:
    """Low leaf-cloud bushes (semi-axes r, r, 0.7 r) standing on the ground at (k,2)."""
    if not len(xy):
        return
    clutter = cfg.clutter
    r = rng.uniform(*clutter.bush_radius, len(xy))
    radii = np.column_stack([r, r, 0.7 * r])
    centers = np.column_stack([xy, _ground(terrain, xy) + 0.6 * r])
    counts = np.maximum(1, (clutter.bush_leaf_density * 4.0 / 3.0 * np.pi * radii.prod(1)).astype(int))
    leaves = sample_in_ellipsoids(rng, centers, radii, counts)
    builder.add(scattered_triangles(rng, leaves, 0.6 * clutter.leaf_size), Material.FOLIAGE)


def _hedges(builder: MeshBuilder, rng: np.random.Generator, terrain: Terrain, start: np.ndarray,
            direction: np.ndarray, normal: np.ndarray, length: float, placer: _Placer,
            cfg: WorldConfig) -> int:
    """Hedges along the front of the yards of one side, cut where they would enter a building or
    a road; returns how many hedge segments were placed."""
    clutter = cfg.clutter
    if clutter.hedge_probability <= 0 or rng.random() >= clutter.hedge_probability:
        return 0
    s0, s1 = cfg.junction_clearance, length - cfg.junction_clearance
    if s1 - s0 < clutter.hedge_length[0]:
        return 0
    hedge_len = min(rng.uniform(*clutter.hedge_length), s1 - s0)
    s = rng.uniform(s0, s1 - hedge_len)
    depth = rng.uniform(*clutter.hedge_depth)
    height = rng.uniform(*clutter.hedge_height)
    lateral = placer.outer + 0.3 + depth / 2.0
    pieces = np.arange(s, s + hedge_len, 1.0) + 0.5  # 1 m pieces, dropped one by one where blocked
    xy = start + pieces[:, None] * direction + lateral * normal
    kept = placer.keep(xy, depth / 2.0, placer.outer)
    if not len(kept):
        return 0
    yaw = float(np.arctan2(direction[1], direction[0]))
    ground = _ground(terrain, kept)
    volume = 1.0 * depth * height
    counts = np.full(len(kept), max(1, int(clutter.bush_leaf_density * volume)))
    leaves = sample_in_boxes(rng, kept, np.tile([1.0, depth], (len(kept), 1)),
                             np.column_stack([ground, ground + height]), np.full(len(kept), yaw), counts)
    builder.add(scattered_triangles(rng, leaves, 0.6 * clutter.leaf_size), Material.FOLIAGE)
    return 1


def _furniture(builder: MeshBuilder, rng: np.random.Generator, terrain: Terrain, kind: str,
               xy: np.ndarray, yaw: float) -> None:
    """Bins, signs, benches or bikes at (k,2) positions, aligned with the road (yaw, rad)."""
    n = len(xy)
    if not n:
        return
    ground = _ground(terrain, xy)
    yaws = np.full(n, yaw)
    if kind == "bins":
        builder.add(cylinders(xy, np.full(n, BIN_RADIUS), np.column_stack([ground, ground + BIN_HEIGHT]), 8),
                    Material.METAL)
    elif kind == "signs":
        top = ground + rng.uniform(*SIGN_HEIGHT, n)
        builder.add(cylinders(xy, np.full(n, SIGN_POLE_RADIUS), np.column_stack([ground - 0.2, top]), 6),
                    Material.METAL)
        builder.add(boxes(xy, np.tile(SIGN_PLATE[:2], (n, 1)), np.column_stack([top, top + SIGN_PLATE[2]]),
                          yaws + rng.choice([0.0, np.pi / 2], n)), Material.METAL)
    elif kind == "benches":
        along = np.column_stack([np.cos(yaws), np.sin(yaws)])
        across = np.column_stack([-np.sin(yaws), np.cos(yaws)])
        builder.add(boxes(xy, np.tile(BENCH_SIZE, (n, 1)),
                          np.column_stack([ground + BENCH_SEAT_HEIGHT - 0.06, ground + BENCH_SEAT_HEIGHT]), yaws),
                    Material.WOOD)
        back = xy + across * (BENCH_SIZE[1] / 2.0)
        builder.add(boxes(back, np.tile([BENCH_SIZE[0], 0.06], (n, 1)),
                          np.column_stack([ground + BENCH_SEAT_HEIGHT, ground + BENCH_BACK_HEIGHT]), yaws),
                    Material.WOOD)
        legs = np.vstack([xy + along * (0.8 * BENCH_SIZE[0] / 2.0), xy - along * (0.8 * BENCH_SIZE[0] / 2.0)])
        builder.add(boxes(legs, np.tile([0.06, BENCH_SIZE[1]], (2 * n, 1)),
                          np.column_stack([np.tile(ground, 2), np.tile(ground + BENCH_SEAT_HEIGHT - 0.06, 2)]),
                          np.tile(yaws, 2)), Material.METAL)
    elif kind == "bikes":
        # parked across the sidewalk: two wheels (thin upright plates) and a frame bar
        bike_yaw = yaws + np.pi / 2 + rng.normal(0.0, 0.15, n)
        along = np.column_stack([np.cos(bike_yaw), np.sin(bike_yaw)])
        wheels = np.vstack([xy + along * BIKE_LENGTH / 2.0, xy - along * BIKE_LENGTH / 2.0])
        builder.add(boxes(wheels, np.tile([BIKE_WHEEL, BIKE_WIDTH], (2 * n, 1)),
                          np.column_stack([np.tile(ground, 2), np.tile(ground + BIKE_WHEEL, 2)]),
                          np.tile(bike_yaw, 2)), Material.METAL)
        builder.add(boxes(xy, np.tile([BIKE_LENGTH, BIKE_WIDTH], (n, 1)),
                          np.column_stack([ground + 0.55, ground + 0.62]), bike_yaw), Material.METAL)
        builder.add(boxes(xy + along * 0.45, np.tile([0.08, 0.55], (n, 1)),
                          np.column_stack([ground + 0.95, ground + 1.0]), bike_yaw), Material.METAL)
    else:
        raise ValueError(kind)


def _containers(builder: MeshBuilder, rng: np.random.Generator, terrain: Terrain, xy: np.ndarray,
                yaw: float, cfg: WorldConfig) -> int:
    """Stacks of shipping containers (1..container_stack high) at (k,2); returns containers placed."""
    if not len(xy):
        return 0
    levels = rng.integers(cfg.clutter.container_stack[0], cfg.clutter.container_stack[1] + 1, len(xy))
    yaws = yaw + rng.choice([0.0, np.pi / 2], len(xy))
    ground = _ground(terrain, xy) - 0.1
    owner = np.repeat(np.arange(len(xy)), levels)
    level = np.concatenate([np.arange(k) for k in levels])
    bottom = ground[owner] + level * CONTAINER_SIZE[2]
    builder.add(boxes(xy[owner], np.tile(CONTAINER_SIZE[:2], (len(owner), 1)),
                      np.column_stack([bottom, bottom + CONTAINER_SIZE[2]]), yaws[owner]), Material.METAL)
    return int(len(owner))


def place_clutter(builder: MeshBuilder, rng: np.random.Generator, roads: RoadNetwork, terrain: Terrain,
                  footprints: list[Footprint], cfg: WorldConfig, counts: dict) -> None:
    """Add the vegetation and clutter of ``cfg.clutter`` along both sides of every road edge.

    footprints: the buildings already placed (clutter keeps off them); counts: updated with the
    number of objects of each kind ("yard_trees", "tree_lines", "bushes", "hedges", "bikes",
    "bins", "signs", "benches", "containers").
    """
    clutter = cfg.clutter
    placer = _Placer(rng, roads, footprints, cfg)
    inner = cfg.road_half_width + cfg.curb_width
    walk = (inner + 0.3, placer.outer - 0.3) if cfg.sidewalks else (cfg.road_half_width + 0.8,
                                                                     cfg.road_half_width + 2.5)
    yard = (placer.outer + clutter.yard_depth[0], placer.outer + clutter.yard_depth[1])

    def add(kind: str, n: int) -> None:
        counts[kind] = counts.get(kind, 0) + int(n)

    for edge in roads.edges:
        start, direction, left, length = edge_frame(roads, edge)
        yaw = float(np.arctan2(direction[1], direction[0]))
        for normal in (left, -left):
            xy = placer.along(start, direction, normal, length, clutter.yard_tree_spacing, yard,
                              cfg.tree_crown_radius[1] * 0.5)
            _trees(builder, rng, terrain, xy, cfg)
            add("yard_trees", len(xy))
            if clutter.tree_line_probability > 0 and rng.random() < clutter.tree_line_probability:
                offset = placer.outer + rng.uniform(*clutter.tree_line_offset)
                s0, s1 = cfg.junction_clearance, length - cfg.junction_clearance
                spacing = rng.uniform(*clutter.tree_line_spacing)
                s = np.arange(s0 + rng.uniform(0, spacing), s1, spacing) if s1 > s0 else np.zeros(0)
                line = start + s[:, None] * direction + offset * normal
                line = placer.keep(line + rng.normal(0.0, 0.3, line.shape), cfg.tree_crown_radius[1] * 0.5,
                                   placer.outer)
                _trees(builder, rng, terrain, line, cfg)
                add("tree_lines", len(line) > 0)
                add("tree_line_trees", len(line))
            xy = placer.along(start, direction, normal, length, clutter.bush_spacing, yard, clutter.bush_radius[1])
            _bushes(builder, rng, terrain, xy, cfg)
            add("bushes", len(xy))
            add("hedges", _hedges(builder, rng, terrain, start, direction, normal, length, placer, cfg))
            for kind, spacing in (("bikes", clutter.bike_spacing), ("bins", clutter.bin_spacing),
                                  ("signs", clutter.sign_spacing), ("benches", clutter.bench_spacing)):
                xy = placer.along(start, direction, normal, length, spacing, walk, 0.3)
                _furniture(builder, rng, terrain, kind, xy, yaw)
                add(kind, len(xy))
            xy = placer.along(start, direction, normal, length, clutter.container_spacing,
                              (placer.outer + 3.0, yard[1]), float(np.hypot(*CONTAINER_SIZE[:2])) / 2.0)
            add("containers", _containers(builder, rng, terrain, xy, yaw, cfg))
