"""A seeded indoor world: one floor plan, built and furnished, as one triangle mesh.

``build_indoor_world(IndoorConfig(seed, style, layout))`` draws a plan (``plan.py``), builds

* floors (per room, the style's material for the room's kind: tiles in kitchens and bathrooms,
  carpet in classic bedrooms) and one ceiling over the whole footprint;
* walls as boxes on their centre lines, full height, cut by every opening: doors leave a lintel
  above, windows a parapet below and a lintel above; windows get a frame, a glass pane (which the
  depth camera does not see) and an inner sill, with a radiator below most of them; the entrance
  is a closed door leaf; an interior door either stands open at 90 degrees against its hinge side
  or has no leaf;
* ceiling lights (a pendant or a flush lamp; panel lights in offices);
* furniture and small objects (``furnish.py``), with their own random stream per room, so a change
  of furniture never moves a wall.

It also rasterises the walkable floor: a 5 cm grid that is free inside the rooms and in the
doorways and blocked by walls, furniture, door leaves and radiators, with the distance to the
nearest blocked cell (``clearance``) for the handheld trajectories. Metres, z up, floor at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.ndimage import distance_transform_edt

from uppnet.data.indoor.furnish import RoomFurnisher, furnish_room, opening_zones
from uppnet.data.indoor.furniture import Item
from uppnet.data.indoor.materials import IndoorMaterial as M
from uppnet.data.indoor.plan import FloorPlan, Opening, Wall, make_plan
from uppnet.data.indoor.styles import get_layout, get_style
from uppnet.data.meshes import MeshBuilder, boxes, cylinder, raycasting_scene

FURNITURE_STREAM = 0xF0A1       # second seed word of each room's furniture stream
GRID = 0.05                     # walkable-floor grid (m)


@dataclass(frozen=True)
class IndoorConfig:
    """seed: the world's random stream; style: one of ``styles.STYLES``; layout: one of ``LAYOUTS``."""

    seed: int = 0
    style: str = "modern"
    layout: str = "flat"


@dataclass
class IndoorWorld:
    config: IndoorConfig
    plan: FloorPlan
    vertices: np.ndarray    # (V,3) float32
    triangles: np.ndarray   # (F,3) uint32
    materials: np.ndarray   # (F,) int32, IndoorMaterial values
    items: list[Item]
    free: np.ndarray        # (nx, ny) bool walkable cells; cell (i, j) centre = origin + GRID * (i + 0.5, j + 0.5)
    clearance: np.ndarray   # (nx, ny) float32 metres to the nearest blocked cell
    counts: dict = field(default_factory=dict)
    origin: tuple[float, float] = (0.0, 0.0)

    @cached_property
    def scene(self):
        """An open3d RaycastingScene of the whole mesh (primitive id = triangle index)."""
        return raycasting_scene(self.vertices, self.triangles)

    def cell(self, xy: np.ndarray) -> np.ndarray:
        """Grid indices (n,2) int64 of world points (n,2) (clipped to the grid)."""
        index = np.floor((np.asarray(xy, dtype=np.float64).reshape(-1, 2) - np.asarray(self.origin)) / GRID)
        return np.clip(index.astype(np.int64), 0, np.array(self.free.shape) - 1)

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """Clearance (n,) in metres at world points (n,2); 0 outside the footprint."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        cells = self.cell(xy)
        inside = (xy[:, 0] >= self.origin[0]) & (xy[:, 1] >= self.origin[1]) & \
            (xy[:, 0] < self.origin[0] + GRID * self.free.shape[0]) & (xy[:, 1] < self.origin[1] + GRID * self.free.shape[1])
        return np.where(inside, self.clearance[cells[:, 0], cells[:, 1]], 0.0)

    def room_at(self, xy: np.ndarray) -> np.ndarray:
        """Index of the room whose free floor holds each point (n,2), -1 for none (walls, doorways)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(xy), -1, dtype=np.int64)
        for room in self.plan.rooms:
            x0, y0, x1, y1 = room.inner
            out[(xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)] = room.index
        return out


def _span_box(builder: MeshBuilder, wall: Wall, a: float, b: float, z0: float, z1: float, material: int,
              offset: float = 0.0, thickness: float | None = None) -> tuple:
    """A box on ``wall`` from a to b along it, z0..z1, ``thickness`` across (default the wall's),
    its centre ``offset`` across the centre line. Returns its footprint (x0, y0, x1, y1)."""
    t = wall.thickness if thickness is None else thickness
    c = wall.at + offset
    if wall.axis == 0:
        centre, size = ((a + b) / 2.0, c), (b - a, t)
    else:
        centre, size = (c, (a + b) / 2.0), (t, b - a)
    builder.add(boxes([centre], [size], [[z0, z1]], [0.0]), material)
    return (centre[0] - size[0] / 2.0, centre[1] - size[1] / 2.0, centre[0] + size[0] / 2.0, centre[1] + size[1] / 2.0)


def _room_side(plan: FloorPlan, wall: Wall, room: int) -> float:
    """+1 when ``room`` lies on the positive side of ``wall`` (greater y for axis 0), else -1."""
    x0, y0, x1, y1 = plan.rooms[room].rect
    centre = (y0 + y1) / 2.0 if wall.axis == 0 else (x0 + x1) / 2.0
    return 1.0 if centre > wall.at else -1.0


def _walls(builder: MeshBuilder, rng: np.random.Generator, plan: FloorPlan, exterior: float,
           interior: float) -> list:
    """Walls, windows, the entrance and door leaves; returns the footprints that block walking."""
    blocked = []
    height = plan.height
    for w, wall in enumerate(plan.walls):
        limit = plan.width if wall.axis == 0 else plan.depth
        ends = []
        for s in wall.span:
            ends.append((exterior if abs(s) < 1e-6 or abs(s - limit) < 1e-6 else interior) / 2.0)
        start, end = wall.span[0] - ends[0], wall.span[1] + ends[1]
        cursor = start
        openings = sorted((o for o in plan.openings if o.wall == w), key=lambda o: o.span[0])
        for opening in openings:
            a, b = opening.span
            if a > cursor:
                _span_box(builder, wall, cursor, a, 0.0, height, M.PLASTER)
            if opening.z[0] > 0.0:
                _span_box(builder, wall, a, b, 0.0, opening.z[0], M.PLASTER)
            if opening.z[1] < height:
                _span_box(builder, wall, a, b, opening.z[1], height, M.PLASTER)
            cursor = b
            blocked += _opening(builder, rng, plan, wall, opening)
        if cursor < end:
            _span_box(builder, wall, cursor, end, 0.0, height, M.PLASTER)
    return blocked


def _opening(builder: MeshBuilder, rng: np.random.Generator, plan: FloorPlan, wall: Wall, opening: Opening) -> list:
    a, b = opening.span
    z0, z1 = opening.z
    t = wall.thickness
    if opening.kind == "entrance":
        _span_box(builder, wall, a, b, 0.0, z1, M.WOOD, thickness=0.05)
        side = _room_side(plan, wall, opening.rooms[0])
        _span_box(builder, wall, b - 0.12, b - 0.08, 1.0, 1.04, M.METAL, offset=side * 0.05, thickness=0.05)
        return []
    if opening.kind == "window":
        side = _room_side(plan, wall, opening.rooms[0])
        frame = 0.05
        _span_box(builder, wall, a, b, z0, z0 + frame, M.PLASTIC, thickness=0.08)
        _span_box(builder, wall, a, b, z1 - frame, z1, M.PLASTIC, thickness=0.08)
        _span_box(builder, wall, a, a + frame, z0, z1, M.PLASTIC, thickness=0.08)
        _span_box(builder, wall, b - frame, b, z0, z1, M.PLASTIC, thickness=0.08)
        if b - a > 1.3:
            middle = (a + b) / 2.0
            _span_box(builder, wall, middle - 0.03, middle + 0.03, z0, z1, M.PLASTIC, thickness=0.08)
        _span_box(builder, wall, a + frame, b - frame, z0 + frame, z1 - frame, M.GLASS, thickness=0.02)
        _span_box(builder, wall, a - 0.04, b + 0.04, z0 - 0.03, z0, M.CERAMIC if rng.random() < 0.5 else M.WOOD,
                  offset=side * (t / 2.0 + 0.025) - side * t / 4.0, thickness=t / 2.0 + 0.05)
        blocked = []
        if plan.rooms[opening.rooms[0]].kind != "bathroom" and rng.random() < 0.8 and z0 > 0.45:
            width = 0.7 * (b - a)
            middle = (a + b) / 2.0
            blocked.append(_span_box(builder, wall, middle - width / 2.0, middle + width / 2.0, 0.12,
                                     min(z0 - 0.08, 0.75), M.METAL, offset=side * (t / 2.0 + 0.08), thickness=0.08))
        return blocked
    if opening.leaf is None:
        return []
    room, hinge = opening.leaf
    side = _room_side(plan, wall, room)
    width = b - a - 0.02
    along = (a, a + 0.04) if hinge == 0 else (b - 0.04, b)
    return [_span_box(builder, wall, along[0], along[1], 0.005, z1 - 0.01, M.WOOD,
                      offset=side * (t / 2.0 + width / 2.0), thickness=width)]


def _lights(builder: MeshBuilder, rng: np.random.Generator, plan: FloorPlan) -> None:
    height = plan.height
    for room in plan.rooms:
        x0, y0, x1, y1 = room.inner
        if room.kind in ("office", "open_office", "meeting", "corridor"):
            nx, ny = max(1, int((x1 - x0) // 2.4)), max(1, int((y1 - y0) // 2.4))
            xs = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
            ys = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
            gx, gy = np.meshgrid(xs, ys, indexing="ij")
            n = gx.size
            builder.add(boxes(np.column_stack([gx.ravel(), gy.ravel()]), np.tile([0.6, 0.6], (n, 1)),
                              np.tile([height - 0.04, height], (n, 1)), np.zeros(n)), M.LAMINATE)
            continue
        centre = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
        if rng.random() < 0.5 and height > 2.6:
            drop = float(rng.uniform(0.5, min(0.9, height - 2.1)))
            builder.add(cylinder(centre, 0.01, (height - drop, height), 4), M.METAL)
            builder.add(cylinder(centre, float(rng.uniform(0.15, 0.3)), (height - drop - 0.25, height - drop), 12),
                        M.FABRIC)
        else:
            builder.add(cylinder(centre, float(rng.uniform(0.15, 0.25)), (height - 0.08, height), 12), M.LAMINATE)


def _walkable(plan: FloorPlan, blocked: list) -> tuple[np.ndarray, np.ndarray]:
    nx, ny = int(np.ceil(plan.width / GRID)), int(np.ceil(plan.depth / GRID))
    cx = (np.arange(nx) + 0.5) * GRID
    cy = (np.arange(ny) + 0.5) * GRID
    free = np.zeros((nx, ny), dtype=bool)

    def mark(rect: tuple, value: bool) -> None:
        i0, i1 = np.searchsorted(cx, rect[0]), np.searchsorted(cx, rect[2], side="right")
        j0, j1 = np.searchsorted(cy, rect[1]), np.searchsorted(cy, rect[3], side="right")
        free[i0:i1, j0:j1] = value

    for room in plan.rooms:
        mark(room.inner, True)
    for door in plan.doors():
        wall = plan.walls[door.wall]
        a, b = door.span
        half = wall.thickness / 2.0 + GRID
        mark((a, wall.at - half, b, wall.at + half) if wall.axis == 0 else (wall.at - half, a, wall.at + half, b), True)
    for rect in blocked:
        mark(rect, False)
    clearance = distance_transform_edt(free).astype(np.float32) * GRID
    return free, clearance


def build_indoor_world(config: IndoorConfig = IndoorConfig()) -> IndoorWorld:
    """Build the world of ``config`` (deterministic in its seed, style and layout)."""
    style = get_style(config.style)
    get_layout(config.layout)
    rng = np.random.default_rng(config.seed)
    plan = make_plan(rng, config.layout, style)
    builder = MeshBuilder()
    for room in plan.rooms:
        x0, y0, x1, y1 = room.rect
        material = style.floor.get(room.kind, style.floor["default"])
        builder.add(boxes([[(x0 + x1) / 2.0, (y0 + y1) / 2.0]], [[x1 - x0, y1 - y0]], [[-0.05, 0.0]], [0.0]), material)
    e = style.exterior_wall / 2.0
    builder.add(boxes([[plan.width / 2.0, plan.depth / 2.0]], [[plan.width + 2 * e, plan.depth + 2 * e]],
                      [[plan.height, plan.height + 0.05]], [0.0]), M.CEILING)
    blocked = _walls(builder, rng, plan, style.exterior_wall, style.interior_wall)
    _lights(builder, rng, plan)
    door_zones, window_zones = opening_zones(plan)
    occupied = list(blocked)
    items: list[Item] = []
    for room in plan.rooms:
        furnisher = RoomFurnisher(np.random.default_rng([config.seed, FURNITURE_STREAM, room.index]), plan, room,
                                  style, door_zones, window_zones, occupied)
        furnish_room(furnisher, plan.height)
        items += furnisher.items
    for item in items:
        item.emit(builder)
    obstacles = blocked + [item.footprint() for item in items if item.obstacle]
    free, clearance = _walkable(plan, obstacles)
    vertices, triangles, materials = builder.build()
    counts: dict = {"rooms": len(plan.rooms), "doors": len(plan.doors()),
                    "windows": sum(o.kind == "window" for o in plan.openings), "triangles": int(len(triangles))}
    for item in items:
        if item.kind not in ("clutter", "probe"):
            counts[item.kind] = counts.get(item.kind, 0) + 1
    counts["small_objects"] = sum(len(i.parts) for i in items if i.kind == "clutter")
    return IndoorWorld(config, plan, vertices, triangles, materials, items, free, clearance, counts)


def write_mesh_ply(path, world: IndoorWorld) -> None:
    """The world mesh as a binary PLY (vertices, faces with a ``material`` property), atomically."""
    from plyfile import PlyData, PlyElement

    from uppnet_runtime.atomic import atomic_write

    vertex = np.empty(len(world.vertices), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    vertex["x"], vertex["y"], vertex["z"] = world.vertices.T
    face = np.empty(len(world.triangles), dtype=[("vertex_indices", "i4", (3,)), ("material", "u1")])
    face["vertex_indices"] = world.triangles.astype(np.int32)
    face["material"] = world.materials.astype(np.uint8)
    with atomic_write(path) as handle:
        PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")], text=False,
                byte_order="<").write(handle)
