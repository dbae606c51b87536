"""Furniture and small objects as groups of boxes, prisms and ellipsoids.

An ``Item`` is built in its own frame: the footprint is x in [-w/2, w/2] (along the wall it stands
against), y in [-d/2, d/2] with the back at +y (towards the wall) and the front at -y (towards the
room), z up from the floor. ``Item.emit`` moves its parts to the item's world position and yaw and
adds them to a ``MeshBuilder``. Items remember their top surfaces (where small objects may stand)
and their footprint in world coordinates (what walking and other furniture must avoid).

The builders (``BUILDERS``) draw their own proportions from the generator and the style: a table
of a style with ``legged`` stands on four legs, otherwise on two slab ends; a bookcase is filled
with books; a kitchen run has a plinth, base cabinets, a worktop, a hob and a sink basin, and wall
cabinets unless a window is behind it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uppnet.data.indoor.materials import IndoorMaterial as M
from uppnet.data.indoor.styles import IndoorStyle
from uppnet.data.meshes import MeshBuilder, boxes, cylinder, ellipsoid


@dataclass
class Item:
    """One piece of furniture (see the module docstring). ``center`` (2,) and ``yaw`` place it;
    ``size`` = (w, d) its footprint; ``height`` its top."""

    kind: str
    size: tuple[float, float]
    center: np.ndarray = field(default_factory=lambda: np.zeros(2))
    yaw: float = 0.0
    height: float = 0.0
    base: float = 0.0       # floor height under the item (0 on the floor; wall items hang higher)
    obstacle: bool = True   # blocks walking (rugs, pictures and wall cabinets do not)
    parts: list = field(default_factory=list)
    surfaces: list = field(default_factory=list)

    def box(self, x0: float, y0: float, x1: float, y1: float, z0: float, z1: float, material: int) -> None:
        self.parts.append(("box", (x0, y0, x1, y1, z0, z1), int(material)))
        self.height = max(self.height, z1)

    def cyl(self, x: float, y: float, radius: float, z0: float, z1: float, material: int, segments: int = 10) -> None:
        self.parts.append(("cyl", (x, y, radius, z0, z1, segments), int(material)))
        self.height = max(self.height, z1)

    def blob(self, x: float, y: float, z: float, radii: tuple, material: int) -> None:
        self.parts.append(("ellipsoid", (x, y, z, *radii), int(material)))
        self.height = max(self.height, z + radii[2])

    def surface(self, x0: float, y0: float, x1: float, y1: float, z: float) -> None:
        """A free top surface (local rectangle at height z) for small objects."""
        self.surfaces.append((x0, y0, x1, y1, z))

    def to_world(self, local_xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        local_xy = np.asarray(local_xy, dtype=np.float64).reshape(-1, 2)
        return np.column_stack([c * local_xy[:, 0] - s * local_xy[:, 1],
                                s * local_xy[:, 0] + c * local_xy[:, 1]]) + self.center

    def footprint(self, margin: float = 0.0) -> tuple[float, float, float, float]:
        """World axis-aligned bounding rectangle (x0, y0, x1, y1) of the footprint."""
        w, d = self.size[0] / 2.0 + margin, self.size[1] / 2.0 + margin
        corners = self.to_world(np.array([[-w, -d], [w, -d], [w, d], [-w, d]]))
        return (*corners.min(axis=0), *corners.max(axis=0))

    def world_surfaces(self) -> list[tuple[np.ndarray, float, float]]:
        """Each surface as (world centre (2,), yaw, size (w, d), z)."""
        out = []
        for x0, y0, x1, y1, z in self.surfaces:
            out.append((self.to_world([(x0 + x1) / 2.0, (y0 + y1) / 2.0])[0], self.yaw, (x1 - x0, y1 - y0),
                        self.base + z))
        return out

    def emit(self, builder: MeshBuilder) -> None:
        for kind, p, material in self.parts:
            if kind == "box":
                x0, y0, x1, y1, z0, z1 = p
                centre = self.to_world([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
                builder.add(boxes(centre, [[x1 - x0, y1 - y0]], [[self.base + z0, self.base + z1]], [self.yaw]),
                            material)
            elif kind == "cyl":
                x, y, radius, z0, z1, segments = p
                builder.add(cylinder(self.to_world([x, y])[0], radius, (self.base + z0, self.base + z1), segments),
                            material)
            else:
                x, y, z, rx, ry, rz = p
                xy = self.to_world([x, y])[0]
                builder.add(ellipsoid(np.array([xy[0], xy[1], self.base + z]), (rx, ry, rz)), material)


def _u(rng: np.random.Generator, low: float, high: float, scale: float = 1.0) -> float:
    return float(rng.uniform(low, high)) * scale


# ------------------------------------------------------------------------------------------------
# sizes: (w, d) of each kind, drawn before placement
# ------------------------------------------------------------------------------------------------
def draw_size(rng: np.random.Generator, kind: str, style: IndoorStyle, room_area: float = 12.0) -> tuple[float, float]:
    k = style.size_scale
    sizes = {
        "sofa": (_u(rng, 1.6, 2.4, k), _u(rng, 0.85, 0.95)),
        "armchair": (_u(rng, 0.75, 0.9, k), _u(rng, 0.8, 0.9)),
        "coffee_table": (_u(rng, 0.8, 1.2, k), _u(rng, 0.5, 0.7)),
        "tv_unit": (_u(rng, 1.2, 1.8, k), _u(rng, 0.38, 0.45)),
        "bookcase": (_u(rng, 0.7, 1.2, k), _u(rng, 0.3, 0.38)),
        "sideboard": (_u(rng, 1.2, 1.8, k), _u(rng, 0.42, 0.5)),
        "wardrobe": (_u(rng, 1.0, 2.0, k), _u(rng, 0.58, 0.62)),
        "bed": ((_u(rng, 0.9, 1.0) if room_area < 10.0 else _u(rng, 1.4, 1.8, k)), _u(rng, 2.05, 2.15)),
        "nightstand": (_u(rng, 0.4, 0.5), _u(rng, 0.35, 0.42)),
        "desk": (_u(rng, 1.2, 1.6, k), _u(rng, 0.65, 0.8)),
        "dining_table": ((_u(rng, 1.2, 1.8, k), _u(rng, 0.8, 0.95)) if room_area > 12.0
                         else (_u(rng, 0.8, 1.0), _u(rng, 0.7, 0.8))),
        "meeting_table": (min(_u(rng, 2.0, 3.6, k), max(1.6, np.sqrt(room_area) * 0.75)), _u(rng, 1.0, 1.2)),
        "fridge": (_u(rng, 0.6, 0.7), _u(rng, 0.62, 0.68)),
        "island": (_u(rng, 1.6, 2.2, k), _u(rng, 0.85, 0.95)),
        "bathtub": (_u(rng, 1.6, 1.75), _u(rng, 0.7, 0.8)),
        "shower": (_u(rng, 0.8, 0.95), _u(rng, 0.8, 0.95)),
        "toilet": (_u(rng, 0.38, 0.42), _u(rng, 0.62, 0.7)),
        "washbasin": (_u(rng, 0.5, 0.8), _u(rng, 0.42, 0.5)),
        "washing_machine": (0.6, 0.6),
        "filing_cabinet": (_u(rng, 0.4, 0.9), _u(rng, 0.45, 0.6)),
        "shoe_cabinet": (_u(rng, 0.6, 1.0), _u(rng, 0.3, 0.36)),
        "coat_rack": (0.45, 0.45),
        "plant": (_u(rng, 0.3, 0.5), 0.0),
        "floor_lamp": (0.35, 0.35),
        "floor_box": (_u(rng, 0.3, 0.6), _u(rng, 0.25, 0.45)),
        "basket": (_u(rng, 0.35, 0.5), _u(rng, 0.3, 0.4)),
        "chair": (0.46, 0.5),
        "office_chair": (0.6, 0.6),
    }
    w, d = sizes[kind]
    if kind == "plant":
        d = w
    return float(w), float(d)


# ------------------------------------------------------------------------------------------------
# builders: fill ``item.parts`` in the item's frame
# ------------------------------------------------------------------------------------------------
def table(item: Item, rng: np.random.Generator, style: IndoorStyle, height: float, material: int) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    top = 0.03
    item.box(-w, -d, w, d, height - top, height, material)
    if style.legged:
        leg, inset = 0.05, 0.04
        for sx in (-1, 1):
            for sy in (-1, 1):
                x, y = sx * (w - inset - leg / 2.0), sy * (d - inset - leg / 2.0)
                item.box(x - leg / 2, y - leg / 2, x + leg / 2, y + leg / 2, 0.0, height - top, M.METAL
                         if material == M.LAMINATE else material)
    else:
        for sx in (-1, 1):
            x = sx * (w - 0.06)
            item.box(x - 0.025, -d + 0.05, x + 0.025, d - 0.05, 0.0, height - top, material)
    item.surface(-w + 0.05, -d + 0.05, w - 0.05, d - 0.05, height)


def build_chair(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    seat = _u(rng, 0.44, 0.47)
    material = style.table
    item.box(-w, -d, w, d - 0.02, seat - 0.04, seat, material if rng.random() < 0.5 else style.sofa)
    if style.legged:
        for sx in (-1, 1):
            for sy in (-1, 1):
                x, y = sx * (w - 0.03), sy * (d - 0.04)
                item.box(x - 0.018, y - 0.018, x + 0.018, y + 0.018, 0.0, seat - 0.04, material)
    else:
        for sx in (-1, 1):
            item.box(sx * (w - 0.02) - 0.015, -d + 0.02, sx * (w - 0.02) + 0.015, d - 0.02, 0.0, 0.03, M.METAL)
            item.box(sx * (w - 0.02) - 0.015, -d + 0.05, sx * (w - 0.02) + 0.015, -d + 0.08, 0.0, seat - 0.04, M.METAL)
            item.box(sx * (w - 0.02) - 0.015, d - 0.08, sx * (w - 0.02) + 0.015, d - 0.05, 0.0, seat - 0.04, M.METAL)
    item.box(-w + 0.02, d - 0.05, w - 0.02, d, seat, seat + _u(rng, 0.4, 0.5), material)


def build_office_chair(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    item.cyl(0.0, 0.0, 0.3, 0.0, 0.09, M.PLASTIC, 5)
    item.cyl(0.0, 0.0, 0.03, 0.09, 0.44, M.METAL, 6)
    item.box(-0.24, -0.24, 0.24, 0.22, 0.44, 0.52, M.DARK_FABRIC)
    item.box(-0.22, 0.22, 0.22, 0.28, 0.56, _u(rng, 0.95, 1.15), M.DARK_FABRIC)
    for sx in (-1, 1):
        item.box(sx * 0.25 - 0.025, -0.15, sx * 0.25 + 0.025, 0.15, 0.62, 0.66, M.PLASTIC)


def build_sofa(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    material = style.sofa
    foot = 0.08 if style.legged else 0.0
    if foot:
        for sx in (-1, 1):
            for sy in (-1, 1):
                item.box(sx * (w - 0.06) - 0.025, sy * (d - 0.06) - 0.025, sx * (w - 0.06) + 0.025,
                         sy * (d - 0.06) + 0.025, 0.0, foot, M.WOOD)
    item.box(-w, -d, w, d, foot, 0.40, material)
    arm = 0.16 if item.size[0] > 1.0 else 0.12
    item.box(-w, -d, -w + arm, d, 0.40, 0.62, material)
    item.box(w - arm, -d, w, d, 0.40, 0.62, material)
    item.box(-w + arm, d - 0.22, w - arm, d, 0.40, _u(rng, 0.8, 0.9), material)
    seats = max(1, int(round((item.size[0] - 2 * arm) / 0.65)))
    edges = np.linspace(-w + arm, w - arm, seats + 1)
    for a, b in zip(edges[:-1], edges[1:]):
        item.box(a + 0.01, -d + 0.02, b - 0.01, d - 0.22, 0.40, 0.47, material)
    for _ in range(int(rng.integers(0, 3)) if w - arm - 0.25 > -w + arm + 0.25 else 0):
        x = _u(rng, -w + arm + 0.25, w - arm - 0.25)
        item.box(x - 0.2, d - 0.35, x + 0.2, d - 0.22, 0.47, 0.82, M.FABRIC)


def build_bed(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    frame = style.bed_frame
    for sx in (-1, 1):
        for sy in (-1, 1):
            item.box(sx * (w - 0.05) - 0.03, sy * (d - 0.05) - 0.03, sx * (w - 0.05) + 0.03,
                     sy * (d - 0.05) + 0.03, 0.0, 0.12, frame)
    item.box(-w, -d, w, d - 0.06, 0.12, 0.32, frame)
    item.box(-w + 0.02, -d + 0.02, w - 0.02, d - 0.08, 0.32, 0.54, M.FABRIC)
    item.box(-w, d - 0.06, w, d, 0.0, _u(rng, 0.9, 1.15), frame)
    pillows = 1 if item.size[0] < 1.2 else 2
    edges = np.linspace(-w + 0.08, w - 0.08, pillows + 1)
    for a, b in zip(edges[:-1], edges[1:]):
        item.box(a + 0.03, d - 0.5, b - 0.03, d - 0.12, 0.54, 0.66, M.FABRIC)
    item.box(-w + 0.01, -d + 0.01, w - 0.01, d - 0.75, 0.54, 0.6, M.FABRIC if rng.random() < 0.5 else M.DARK_FABRIC)


def build_cabinet(item: Item, rng: np.random.Generator, style: IndoorStyle, height: float,
                  material: int | None = None, handles: int = 2) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    material = style.cabinet if material is None else material
    plinth = 0.08
    item.box(-w + 0.03, -d + 0.04, w - 0.03, d, 0.0, plinth, material)
    item.box(-w, -d, w, d, plinth, height, material)
    xs = np.linspace(-w, w, handles + 2)[1:-1] if handles else []
    for x in xs:
        item.box(x - 0.015, -d - 0.025, x + 0.015, -d, height * 0.55, height * 0.55 + 0.12, M.METAL)
    item.surface(-w + 0.03, -d + 0.03, w - 0.03, d - 0.03, height)


def build_bookcase(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    height = _u(rng, 1.6, 2.1)
    board, material = 0.02, style.cabinet if rng.random() < 0.5 else M.WOOD
    item.box(-w, -d, -w + board, d, 0.0, height, material)
    item.box(w - board, -d, w, d, 0.0, height, material)
    item.box(-w, d - 0.01, w, d, 0.0, height, material)
    levels = np.linspace(0.05, height - board, int(round(height / 0.38)) + 1)
    for z in levels:
        item.box(-w + board, -d, w - board, d - 0.01, z, z + board, material)
    for z0, z1 in zip(levels[:-1], levels[1:]):
        x = -w + board + _u(rng, 0.0, 0.1)
        end = w - board - _u(rng, 0.0, 0.3)
        while x < end - 0.03:
            if rng.random() < 0.12:                   # a gap or a lying stack
                x += _u(rng, 0.05, 0.2)
                continue
            width = _u(rng, 0.015, 0.06)
            tall = min(_u(rng, 0.15, 0.32), z1 - z0 - board - 0.02)
            depth = _u(rng, 0.14, min(0.28, 2 * d - 0.03))
            item.box(x, d - 0.01 - depth, min(x + width, end), d - 0.012, z0 + board, z0 + board + tall,
                     M.PAPER if rng.random() < 0.7 else M.DARK_FABRIC)
            x += width + 0.002
    item.surface(-w + 0.02, -d + 0.02, w - 0.02, d - 0.02, height)


def build_wardrobe(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    build_cabinet(item, rng, style, _u(rng, 1.95, 2.25), handles=max(2, int(item.size[0] / 0.5)))
    item.surfaces.clear()


def build_tv_unit(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    build_cabinet(item, rng, style, _u(rng, 0.4, 0.55), handles=2)
    top = item.height
    w = min(item.size[0] - 0.2, _u(rng, 0.95, 1.45))
    item.box(-0.15, -0.05, 0.15, 0.1, top, top + 0.02, M.PLASTIC)
    item.box(-0.03, 0.0, 0.03, 0.05, top + 0.02, top + 0.1, M.PLASTIC)
    item.box(-w / 2.0, 0.0, w / 2.0, 0.05, top + 0.08, top + 0.08 + w * 0.57, M.SCREEN)
    item.surfaces = [(-item.size[0] / 2 + 0.03, -item.size[1] / 2 + 0.03, -w / 2 - 0.02, item.size[1] / 2 - 0.03, top)]


def build_desk(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    height = _u(rng, 0.72, 0.76)
    table(item, rng, style, height, style.table)
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    side = 1 if rng.random() < 0.5 else -1
    if rng.random() < 0.6:
        x0, x1 = sorted((side * (w - 0.05), side * (w - 0.45)))
        item.box(x0, -d + 0.08, x1, d - 0.05, 0.0, height - 0.03, style.cabinet)
    screens = 2 if rng.random() < 0.25 else 1
    for k in range(screens):
        x = (k - (screens - 1) / 2.0) * 0.6
        item.box(x - 0.1, d - 0.3, x + 0.1, d - 0.12, height, height + 0.01, M.PLASTIC)
        item.box(x - 0.02, d - 0.2, x + 0.02, d - 0.16, height, height + 0.15, M.PLASTIC)
        item.box(x - 0.28, d - 0.26, x + 0.28, d - 0.23, height + 0.1, height + 0.45, M.SCREEN)
    item.box(-0.22, -d + 0.15, 0.22, -d + 0.3, height, height + 0.02, M.PLASTIC)
    item.surfaces = [(-w + 0.05, -d + 0.05, -0.3, d - 0.35, height), (0.3, -d + 0.05, w - 0.05, d - 0.35, height)]


def build_kitchen_run(item: Item, rng: np.random.Generator, style: IndoorStyle, upper: bool,
                      ceiling: float) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    material = style.cabinet
    item.box(-w, -d + 0.06, w, d, 0.0, 0.1, M.PLASTIC)
    item.box(-w, -d + 0.02, w, d, 0.1, 0.86, material)
    item.box(-w, -d, w, d, 0.86, 0.9, M.WOOD if rng.random() < 0.5 else M.CERAMIC)
    doors = max(2, int(item.size[0] / 0.6))
    for x in np.linspace(-w, w, doors + 1)[1:-1]:
        item.box(x - 0.004, -d + 0.015, x + 0.004, -d + 0.02, 0.12, 0.84, M.PLASTIC)
    # hob and sink: a dark plate and a basin (four rims around a lowered bottom)
    hob = _u(rng, -w + 0.4, w - 0.4)
    item.box(hob - 0.29, -d + 0.06, hob + 0.29, d - 0.06, 0.9, 0.905, M.SCREEN)
    sink = hob + 1.0 if hob + 1.0 < w - 0.35 else hob - 1.0
    if -w + 0.35 < sink < w - 0.35:
        item.box(sink - 0.25, -d + 0.1, sink + 0.25, d - 0.08, 0.88, 0.905, M.METAL)
        item.cyl(sink, d - 0.05, 0.015, 0.9, 1.15, M.METAL, 6)
    item.surface(-w + 0.03, -d + 0.03, hob - 0.35, d - 0.03, 0.9)
    item.surface(hob + 0.35, -d + 0.03, w - 0.03, d - 0.03, 0.9)
    if upper:
        top = min(ceiling - 0.05, _u(rng, 2.1, 2.3))
        item.box(-w, d - 0.35, w, d, 1.45, top, material)
        for x in np.linspace(-w, w, doors + 1)[1:-1]:
            item.box(x - 0.004, d - 0.355, x + 0.004, d - 0.35, 1.47, top - 0.02, M.PLASTIC)
        item.box(hob - 0.3, d - 0.5, hob + 0.3, d - 0.35, 1.5, 1.65, M.METAL)


def build_fridge(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    height = _u(rng, 1.75, 2.0)
    material = M.METAL if rng.random() < 0.5 else M.LAMINATE
    item.box(-w, -d, w, d, 0.0, height, material)
    item.box(w - 0.08, -d - 0.04, w - 0.05, -d, 0.9, 1.5, M.METAL)
    item.box(-w + 0.01, -d - 0.005, w - 0.01, -d, height * 0.62, height * 0.62 + 0.01, M.PLASTIC)


def build_island(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    item.box(-w + 0.05, -d + 0.25, w - 0.05, d - 0.05, 0.0, 0.88, style.cabinet)
    item.box(-w, -d, w, d, 0.88, 0.92, M.WOOD)
    item.surface(-w + 0.03, -d + 0.03, w - 0.03, d - 0.03, 0.92)


def build_bathtub(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    rim, height = 0.07, _u(rng, 0.52, 0.6)
    item.box(-w, -d, w, d, 0.0, 0.15, M.CERAMIC)
    item.box(-w, -d, w, -d + rim, 0.0, height, M.CERAMIC)
    item.box(-w, d - rim, w, d, 0.0, height, M.CERAMIC)
    item.box(-w, -d, -w + rim, d, 0.0, height, M.CERAMIC)
    item.box(w - rim, -d, w, d, 0.0, height, M.CERAMIC)
    item.cyl(w - 0.2, d + 0.0, 0.02, height, height + 0.25, M.METAL, 6)


def build_shower(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    item.box(-w, -d, w, d, 0.0, 0.06, M.CERAMIC)
    item.box(-w, -d, w, -d + 0.01, 0.06, 2.0, M.GLASS)
    item.box(-w, -d, -w + 0.01, d, 0.06, 2.0, M.GLASS)
    item.cyl(0.0, d - 0.03, 0.012, 1.0, 2.05, M.METAL, 6)
    item.cyl(0.0, d - 0.12, 0.1, 2.0, 2.03, M.METAL, 8)


def build_toilet(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    item.box(-w, d - 0.18, w, d, 0.35, 0.8, M.CERAMIC)
    item.box(-0.12, -0.05, 0.12, d - 0.18, 0.0, 0.35, M.CERAMIC)
    item.cyl(0.0, -d + 0.2, 0.19, 0.0, 0.38, M.CERAMIC, 12)
    item.cyl(0.0, -d + 0.2, 0.2, 0.38, 0.41, M.PLASTIC, 12)


def build_washbasin(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    item.box(-w + 0.02, -d + 0.04, w - 0.02, d, 0.15, 0.8, style.cabinet)
    item.box(-w, -d, w, d, 0.8, 0.86, M.CERAMIC)
    item.cyl(0.0, d - 0.06, 0.015, 0.86, 1.05, M.METAL, 6)
    item.box(-w + 0.02, d - 0.01, w - 0.02, d + 0.0, 1.1, 1.8, M.MIRROR)
    item.box(-w + 0.02, d - 0.12, w - 0.02, d - 0.02, 1.05, 1.07, M.CERAMIC)
    item.surface(-w + 0.02, d - 0.12, w - 0.02, d - 0.02, 1.07)


def build_washing_machine(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    item.box(-w, -d, w, d, 0.0, 0.85, M.LAMINATE)
    item.cyl(0.0, -d - 0.01, 0.2, 0.3, 0.31, M.GLASS, 12)   # (a disc on the front, as a porthole)
    item.surface(-w + 0.02, -d + 0.02, w - 0.02, d - 0.02, 0.85)


def build_filing_cabinet(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    height = _u(rng, 0.7, 1.35)
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    item.box(-w, -d, w, d, 0.0, height, M.METAL)
    for z in np.arange(0.25, height - 0.05, 0.33):
        item.box(-0.06, -d - 0.02, 0.06, -d, z, z + 0.02, M.PLASTIC)
    item.surface(-w + 0.02, -d + 0.02, w - 0.02, d - 0.02, height)


def build_shoe_cabinet(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    build_cabinet(item, rng, style, _u(rng, 0.8, 1.1), handles=2)


def build_coat_rack(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    item.cyl(0.0, 0.0, 0.2, 0.0, 0.03, M.METAL, 8)
    item.cyl(0.0, 0.0, 0.02, 0.03, 1.8, M.METAL, 6)
    for k in range(int(rng.integers(1, 4))):
        angle = k * 2.1
        item.blob(0.15 * np.cos(angle), 0.15 * np.sin(angle), 1.35, (0.18, 0.12, 0.35), M.DARK_FABRIC)


def build_plant(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    r = item.size[0] / 2.0
    pot = _u(rng, 0.25, 0.45)
    item.cyl(0.0, 0.0, r * 0.6, 0.0, pot, M.CERAMIC, 10)
    crown, tall = _u(rng, 0.25, 0.55), _u(rng, 0.3, 0.6)
    crown = max(crown, 0.7 * tall)        # the leaves start above the floor
    item.cyl(0.0, 0.0, 0.02, pot, pot + crown, M.PLANT, 5)
    item.blob(0.0, 0.0, pot + crown, (r, r, tall), M.PLANT)


def build_floor_lamp(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    item.cyl(0.0, 0.0, 0.15, 0.0, 0.03, M.METAL, 8)
    height = _u(rng, 1.4, 1.75)
    item.cyl(0.0, 0.0, 0.015, 0.03, height, M.METAL, 6)
    item.cyl(0.0, 0.0, 0.17, height - 0.05, height + 0.2, M.FABRIC, 10)


def build_floor_box(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    w, d = item.size[0] / 2.0, item.size[1] / 2.0
    height = _u(rng, 0.2, 0.5)
    item.box(-w, -d, w, d, 0.0, height, M.PAPER)
    if rng.random() < 0.4:
        item.box(-w * 0.7, -d * 0.7, w * 0.7, d * 0.7, height, height + _u(rng, 0.1, 0.3), M.PAPER)


def build_basket(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    item.cyl(0.0, 0.0, item.size[1] / 2.0, 0.0, _u(rng, 0.35, 0.55), M.PLASTIC, 10)


def build_armchair(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    build_sofa(item, rng, style)


def build_coffee_table(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    table(item, rng, style, _u(rng, 0.38, 0.46), style.table)


def build_dining_table(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    table(item, rng, style, _u(rng, 0.72, 0.77), style.table)


def build_meeting_table(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    table(item, rng, style, _u(rng, 0.72, 0.76), style.table)


def build_sideboard(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    build_cabinet(item, rng, style, _u(rng, 0.75, 0.95), handles=3)


def build_nightstand(item: Item, rng: np.random.Generator, style: IndoorStyle) -> None:
    build_cabinet(item, rng, style, _u(rng, 0.5, 0.6), handles=1)
    top = item.height
    item.cyl(0.0, 0.03, 0.07, top, top + 0.03, M.CERAMIC, 8)
    item.cyl(0.0, 0.03, 0.012, top + 0.03, top + 0.3, M.METAL, 5)
    item.cyl(0.0, 0.03, 0.11, top + 0.25, top + 0.42, M.FABRIC, 10)


BUILDERS = {
    "sofa": build_sofa, "armchair": build_armchair, "coffee_table": build_coffee_table, "tv_unit": build_tv_unit,
    "bookcase": build_bookcase, "sideboard": build_sideboard, "wardrobe": build_wardrobe, "bed": build_bed,
    "nightstand": build_nightstand, "desk": build_desk, "dining_table": build_dining_table,
    "meeting_table": build_meeting_table, "fridge": build_fridge, "island": build_island, "bathtub": build_bathtub,
    "shower": build_shower, "toilet": build_toilet, "washbasin": build_washbasin,
    "washing_machine": build_washing_machine, "filing_cabinet": build_filing_cabinet,
    "shoe_cabinet": build_shoe_cabinet, "coat_rack": build_coat_rack, "plant": build_plant,
    "floor_lamp": build_floor_lamp, "floor_box": build_floor_box, "basket": build_basket, "chair": build_chair,
    "office_chair": build_office_chair,
}
# kinds taller than a window sill may not stand in front of a window
TALL = {"bookcase", "wardrobe", "fridge", "shower", "coat_rack", "floor_lamp", "filing_cabinet"}


def small_object(item: Item, rng: np.random.Generator, x: float, y: float, z: float) -> tuple[float, float]:
    """One small object standing at local (x, y, z) of ``item`` (a book stack, a box, a cup, a
    bottle, a bowl, a vase, a small plant, a laptop or a lamp); returns its footprint (w, d)."""
    kind = int(rng.integers(9))
    if kind == 0:                                            # a stack of books
        w, d = _u(rng, 0.15, 0.25), _u(rng, 0.2, 0.3)
        top = z
        for _ in range(int(rng.integers(1, 5))):
            t = _u(rng, 0.02, 0.05)
            item.box(x - w / 2, y - d / 2, x + w / 2, y + d / 2, top, top + t, M.PAPER)
            top += t
        return w, d
    if kind == 1:                                            # a box
        w, d = _u(rng, 0.1, 0.35), _u(rng, 0.1, 0.3)
        item.box(x - w / 2, y - d / 2, x + w / 2, y + d / 2, z, z + _u(rng, 0.06, 0.3), M.PAPER)
        return w, d
    if kind == 2:                                            # a cup
        item.cyl(x, y, 0.04, z, z + 0.1, M.CERAMIC, 8)
        return 0.08, 0.08
    if kind == 3:                                            # a bottle
        item.cyl(x, y, 0.035, z, z + _u(rng, 0.22, 0.32), M.PLASTIC, 8)
        return 0.07, 0.07
    if kind == 4:                                            # a bowl
        r = _u(rng, 0.08, 0.15)
        item.cyl(x, y, r, z, z + 0.07, M.CERAMIC, 12)
        return 2 * r, 2 * r
    if kind == 5:                                            # a vase
        item.cyl(x, y, 0.06, z, z + _u(rng, 0.18, 0.35), M.CERAMIC, 10)
        return 0.12, 0.12
    if kind == 6:                                            # a small plant
        item.cyl(x, y, 0.07, z, z + 0.12, M.CERAMIC, 8)
        item.blob(x, y, z + 0.22, (0.12, 0.12, 0.12), M.PLANT)
        return 0.24, 0.24
    if kind == 7:                                            # a laptop, open
        item.box(x - 0.17, y - 0.12, x + 0.17, y + 0.12, z, z + 0.02, M.PLASTIC)
        item.box(x - 0.17, y + 0.11, x + 0.17, y + 0.13, z + 0.02, z + 0.24, M.SCREEN)
        return 0.34, 0.26
    item.cyl(x, y, 0.07, z, z + 0.03, M.CERAMIC, 8)          # a table lamp
    item.cyl(x, y, 0.012, z + 0.03, z + 0.3, M.METAL, 5)
    item.cyl(x, y, 0.11, z + 0.25, z + 0.42, M.FABRIC, 10)
    return 0.22, 0.22
