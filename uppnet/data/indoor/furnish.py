"""Furnishing a room: which furniture each kind of room gets and where it stands.

Placement works on the room's free floor (between the wall faces) with axis-aligned footprints:

* *wall items* stand with their back against a wall (a sofa, a bed's headboard, a wardrobe, a
  kitchen run), facing into the room, at a random place along a random wall;
* *groups* stand free: a dining or meeting table with chairs around it, desk islands of an open
  office; a coffee table goes in front of the sofa, nightstands beside the bed's head, an office
  chair in front of each desk;
* nothing blocks a door: the floor in front of each door (its width plus 0.15 m each side, 0.9 m
  deep) stays free on both sides; nothing taller than a window sill stands in front of a window;
  footprints do not overlap (chairs may reach under their table).

Optional items appear with a probability scaled by the style's ``fill``. Small objects are then
strewn over the free top surfaces (Poisson, the style's ``clutter`` per m^2) and a few boxes and
baskets along the walls.
"""

from __future__ import annotations

import numpy as np

from uppnet.data.indoor.furniture import BUILDERS, TALL, Item, build_kitchen_run, draw_size, small_object
from uppnet.data.indoor.materials import IndoorMaterial as M
from uppnet.data.indoor.plan import FloorPlan, Room
from uppnet.data.indoor.styles import IndoorStyle

DOOR_ZONE_DEPTH = 0.9
DOOR_ZONE_SIDE = 0.15
WINDOW_ZONE_DEPTH = 0.6
# outward normal of each side of a room: south, east, north, west
SIDE_NORMALS = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])


def _overlap(a: tuple, b: tuple, margin: float = 0.0) -> bool:
    return a[0] < b[2] + margin and b[0] < a[2] + margin and a[1] < b[3] + margin and b[1] < a[3] + margin


def opening_zones(plan: FloorPlan) -> tuple[list, list]:
    """Floor rectangles kept free in front of doors and entrances, and those in front of windows
    (with the window's sill height): ([rect], [(rect, sill)])."""
    doors, windows = [], []
    for opening in plan.openings:
        wall = plan.walls[opening.wall]
        s0, s1 = opening.span
        half = wall.thickness / 2.0
        if opening.kind == "window":
            depth, side, out = WINDOW_ZONE_DEPTH, 0.0, windows
        else:
            depth, side, out = DOOR_ZONE_DEPTH, DOOR_ZONE_SIDE, doors
        lo, hi = wall.at - half - depth, wall.at + half + depth
        rect = (s0 - side, lo, s1 + side, hi) if wall.axis == 0 else (lo, s0 - side, hi, s1 + side)
        out.append(rect if opening.kind != "window" else (rect, opening.z[0]))
    return doors, windows


class RoomFurnisher:
    """Places items in one room (see the module docstring); ``items`` collects them."""

    def __init__(self, rng: np.random.Generator, plan: FloorPlan, room: Room, style: IndoorStyle,
                 door_zones: list, window_zones: list, occupied: list) -> None:
        self.rng, self.plan, self.room, self.style = rng, plan, room, style
        self.door_zones, self.window_zones = door_zones, window_zones
        self.occupied = occupied      # world rects shared with the plan's fixed obstacles
        self.items: list[Item] = []
        x0, y0, x1, y1 = room.inner
        self.inner = (x0, y0, x1, y1)

    def maybe(self, probability: float) -> bool:
        return bool(self.rng.random() < min(1.0, probability * self.style.fill))

    def fits(self, rect: tuple, tall: bool, ignore: tuple = ()) -> bool:
        x0, y0, x1, y1 = self.inner
        if rect[0] < x0 - 1e-6 or rect[1] < y0 - 1e-6 or rect[2] > x1 + 1e-6 or rect[3] > y1 + 1e-6:
            return False
        if any(_overlap(rect, zone) for zone in self.door_zones):
            return False
        if tall and any(_overlap(rect, zone) for zone, _ in self.window_zones):
            return False
        return not any(_overlap(rect, other, 0.02) for i, other in enumerate(self.occupied) if i not in ignore)

    def _commit(self, item: Item, build: bool = True, **options) -> Item:
        if build and item.kind in BUILDERS:
            BUILDERS[item.kind](item, self.rng, self.style, **options)
        self.items.append(item)
        if item.obstacle:
            self.occupied.append(item.footprint())
        return item

    def wall_pose(self, size: tuple[float, float], side: int, t: float, gap: float = 0.01) -> tuple[np.ndarray, float]:
        """Centre and yaw of an item of ``size`` with its back on ``side`` at fraction t along it."""
        x0, y0, x1, y1 = self.inner
        n = SIDE_NORMALS[side]
        w, d = size
        yaw = float(np.arctan2(-n[0], n[1]))
        if side in (0, 2):
            x = x0 + w / 2.0 + t * max(0.0, (x1 - x0) - w)
            y = (y0 if side == 0 else y1) - n[1] * (d / 2.0 + gap)
        else:
            y = y0 + w / 2.0 + t * max(0.0, (y1 - y0) - w)
            x = (x0 if side == 3 else x1) - n[0] * (d / 2.0 + gap)
        return np.array([x, y]), yaw

    def against_wall(self, kind: str, size: tuple[float, float] | None = None, sides: list | None = None,
                     attempts: int = 40, tall: bool | None = None, **options) -> Item | None:
        """Place ``kind`` with its back to a wall (random side and position); None if it fits nowhere."""
        size = size or draw_size(self.rng, kind, self.style, self.room.area)
        tall = kind in TALL if tall is None else tall
        sides = list(range(4)) if sides is None else sides
        x0, y0, x1, y1 = self.inner
        for _ in range(attempts):
            side = sides[int(self.rng.integers(len(sides)))]
            length = (x1 - x0) if side in (0, 2) else (y1 - y0)
            if size[0] > length:
                continue
            t = float(self.rng.random()) if self.rng.random() < 0.6 else float(self.rng.integers(2))
            center, yaw = self.wall_pose(size, side, t)
            item = Item(kind, size, center, yaw)
            if self.fits(item.footprint(), tall):
                item.side = side
                return self._commit(item, **options)
        return None

    def free_standing(self, kind: str, size: tuple[float, float], reach: tuple[float, float], attempts: int = 40,
                      wall_gap: float = 0.5) -> Item | None:
        """Place ``kind`` free in the room, its footprint grown by ``reach`` (x, y) for chairs
        kept clear too, at least ``wall_gap`` from the walls; yaw along the room's long side."""
        x0, y0, x1, y1 = self.inner
        long_x = (x1 - x0) >= (y1 - y0)
        yaw = 0.0 if long_x else np.pi / 2.0
        ex, ey = (size[0] / 2 + reach[0], size[1] / 2 + reach[1]) if long_x else (size[1] / 2 + reach[1],
                                                                                     size[0] / 2 + reach[0])
        lo_x, hi_x, lo_y, hi_y = x0 + ex + wall_gap, x1 - ex - wall_gap, y0 + ey + wall_gap, y1 - ey - wall_gap
        if lo_x > hi_x or lo_y > hi_y:
            lo_x, hi_x, lo_y, hi_y = x0 + ex, x1 - ex, y0 + ey, y1 - ey
            if lo_x > hi_x or lo_y > hi_y:
                return None
        for k in range(attempts):
            if k == 0:
                center = np.array([(lo_x + hi_x) / 2.0, (lo_y + hi_y) / 2.0])
            else:
                center = np.array([self.rng.uniform(lo_x, hi_x), self.rng.uniform(lo_y, hi_y)])
            group = (center[0] - ex, center[1] - ey, center[0] + ex, center[1] + ey)
            if self.fits(group, False):
                item = Item(kind, size, center, float(yaw + self.rng.normal(0.0, 0.02)))
                self._commit(item)
                self.occupied[-1] = group
                return item
        return None

    def chairs_around(self, table: Item, group: tuple, kind: str = "chair", ends: bool = True) -> None:
        """Chairs along the long sides (and ends) of ``table``, facing it, some pulled out, all
        within the floor ``group`` reserved for the table and its chairs."""
        w, d = table.size
        seats = max(1, int(w // 0.62))
        spots = []
        for k in range(seats):
            x = (k - (seats - 1) / 2.0) * (w / seats)
            spots += [(x, -d / 2.0, 0.0), (x, d / 2.0, np.pi)]
        if ends and d >= 0.75:
            spots += [(-w / 2.0, 0.0, -np.pi / 2.0), (w / 2.0, 0.0, np.pi / 2.0)]
        room = group
        for x, y, turn in spots:
            if self.rng.random() < 0.15:
                continue
            size = draw_size(self.rng, kind, self.style)
            pull = float(self.rng.uniform(0.0, 0.2))
            inward = np.array([-np.sin(turn), np.cos(turn)])     # from the chair towards the table
            local = np.array([x, y]) - inward * (size[1] / 2.0 + pull - 0.12)
            # the chair's front (-y) faces the table
            chair = Item(kind, size, table.to_world(local)[0],
                         float(table.yaw + turn + np.pi + self.rng.normal(0.0, 0.12)), obstacle=False)
            x0, y0, x1, y1 = chair.footprint()
            if x0 >= room[0] - 0.05 and y0 >= room[1] - 0.05 and x1 <= room[2] + 0.05 and y1 <= room[3] + 0.05 \
                    and x0 >= self.inner[0] and y0 >= self.inner[1] and x1 <= self.inner[2] and y1 <= self.inner[3]:
                self._commit(chair)

    def in_front(self, anchor: Item, kind: str, size: tuple[float, float], gap: float,
                 facing: bool = False) -> Item | None:
        """``kind`` in front of ``anchor`` (along its -y), ``gap`` metres from its front."""
        local = np.array([0.0, -anchor.size[1] / 2.0 - gap - size[1] / 2.0])
        yaw = anchor.yaw + (np.pi if facing else 0.0)
        item = Item(kind, size, anchor.to_world(local)[0], float(yaw))
        if self.fits(item.footprint(), False):
            return self._commit(item)
        return None

    def beside(self, anchor: Item, kind: str, end: int) -> Item | None:
        """``kind`` against the same wall as ``anchor``, next to its end (-1 left, +1 right), backs flush."""
        size = draw_size(self.rng, kind, self.style)
        local = np.array([end * (anchor.size[0] / 2.0 + 0.03 + size[0] / 2.0), anchor.size[1] / 2.0 - size[1] / 2.0])
        item = Item(kind, size, anchor.to_world(local)[0], anchor.yaw)
        if self.fits(item.footprint(), kind in TALL):
            return self._commit(item)
        return None

    def rug(self, center: np.ndarray, size: tuple[float, float], yaw: float) -> None:
        item = Item("rug", size, np.asarray(center, dtype=np.float64), yaw, obstacle=False)
        w, d = size[0] / 2.0, size[1] / 2.0
        item.box(-w, -d, w, d, 0.0, 0.01, M.CARPET if self.rng.random() < 0.5 else M.FABRIC)
        self.items.append(item)

    def on_wall(self, kind: str, width: float, z: tuple[float, float], material: int) -> None:
        """A flat wall item (a picture, a whiteboard, a mirror) at a free stretch of wall."""
        for _ in range(20):
            side = int(self.rng.integers(4))
            center, yaw = self.wall_pose((width, 0.03), side, float(self.rng.random()), gap=0.0)
            item = Item(kind, (width, 0.03), center, yaw, obstacle=False)
            rect = item.footprint(0.05)
            if any(_overlap(rect, zone) for zone in self.door_zones) or any(_overlap(rect, zone)
                                                                            for zone, _ in self.window_zones):
                continue
            if any(_overlap(rect, it.footprint()) and it.height > z[0] - 0.05 for it in self.items if it.obstacle):
                continue
            item.box(-width / 2.0, -0.015, width / 2.0, 0.015, z[0], z[1], material)
            self.items.append(item)
            return


def _kitchen(f: RoomFurnisher, ceiling: float) -> None:
    x0, y0, x1, y1 = f.inner
    sides = sorted(range(4), key=lambda s: -((x1 - x0) if s in (0, 2) else (y1 - y0)))
    for side in sides:
        length = (x1 - x0) if side in (0, 2) else (y1 - y0)
        for fraction in (0.9, 0.7, 0.5):
            size = (round(max(1.2, length * fraction) / 0.6) * 0.6, 0.6)
            if size[0] > length:
                size = (length - 0.02, 0.6)
            centre, yaw = f.wall_pose(size, side, float(f.rng.random()))
            probe = Item("kitchen_run", size, centre, yaw)
            if not f.fits(probe.footprint(), False):
                continue
            upper = not any(_overlap(probe.footprint(0.1), zone) for zone, _ in f.window_zones)
            build_kitchen_run(probe, f.rng, f.style, upper, ceiling)
            f._commit(probe, build=False)
            if f.maybe(0.9):
                f.beside(probe, "fridge", 1 if f.rng.random() < 0.5 else -1) or f.against_wall("fridge")
            return


def _table_group(f: RoomFurnisher, kind: str, chair: str = "chair") -> Item | None:
    size = draw_size(f.rng, kind, f.style, f.room.area)
    table = f.free_standing(kind, size, (0.55, 0.6))
    if table is not None:
        f.chairs_around(table, f.occupied[-1], chair, ends=kind == "meeting_table" or size[0] > 1.3)
    return table


def _desk_with_chair(f: RoomFurnisher, chair: str = "office_chair") -> Item | None:
    desk = f.against_wall("desk")
    if desk is not None:
        size = draw_size(f.rng, chair, f.style)
        local = np.array([float(f.rng.uniform(-0.15, 0.15)), -desk.size[1] / 2.0 + 0.05 - size[1] / 2.0 + 0.2])
        seat = Item(chair, size, desk.to_world(local)[0], float(desk.yaw + np.pi + f.rng.normal(0.0, 0.3)))
        if f.fits(seat.footprint(), False, ignore=(len(f.occupied) - 1,)):
            f._commit(seat)
    return desk


def furnish_room(f: RoomFurnisher, ceiling: float) -> None:
    """Put the furniture of ``f.room``'s kind in it (see the module docstring)."""
    kind, area, rng = f.room.kind, f.room.area, f.rng
    furnish_kind = ROOM_FURNISHERS.get(kind)
    if furnish_kind is not None:
        furnish_kind(f, ceiling)
    for _ in range(int(rng.integers(0, 3))):
        if kind not in ("bathroom", "corridor") and f.maybe(0.6):
            width = float(rng.uniform(0.3, 1.0))
            bottom = float(rng.uniform(1.2, 1.6))
            f.on_wall("picture", width, (bottom, bottom + width * float(rng.uniform(0.6, 1.0))),
                      M.PAPER if rng.random() < 0.5 else M.WOOD)
    for _ in range(rng.poisson(max(0.0, area * f.style.clutter * 0.04))):
        f.against_wall("floor_box" if rng.random() < 0.6 else "basket", attempts=8)
    _strew_small_objects(f)


def _furnish_living(f: RoomFurnisher, ceiling: float) -> None:
    """A living room, or a studio's main room (its kitchen and bed too)."""
    kind, area, rng = f.room.kind, f.room.area, f.rng
    sofa = f.against_wall("sofa") if kind == "living" or f.maybe(0.8) else None
    if sofa is not None:
        table = f.in_front(sofa, "coffee_table", draw_size(rng, "coffee_table", f.style), 0.45)
        if table is not None and f.maybe(0.7):
            f.rug(table.center, (table.size[0] + 0.8, table.size[1] + 1.0), table.yaw)
        if f.maybe(0.5):
            f.beside(sofa, "floor_lamp", 1 if rng.random() < 0.5 else -1)
        if f.maybe(0.8):
            opposite = int((sofa.side + 2) % 4)
            f.against_wall("tv_unit", sides=[opposite]) or f.against_wall("tv_unit")
    if kind == "main":
        _kitchen(f, ceiling)
        bed = f.against_wall("bed")
        if bed is not None and f.maybe(0.6):
            f.beside(bed, "nightstand", 1 if rng.random() < 0.5 else -1)
        if f.maybe(0.7):
            f.against_wall("wardrobe")
    if f.maybe(0.6):
        f.against_wall("armchair")
    for _ in range(int(rng.integers(1, 3))):
        if f.maybe(0.6):
            f.against_wall("bookcase")
    if f.maybe(0.5):
        f.against_wall("sideboard")
    if area > (18.0 if kind == "living" else 14.0) and f.maybe(0.8):
        _table_group(f, "dining_table")
    elif kind == "main" and f.maybe(0.7):
        _table_group(f, "dining_table")
    if f.style.name == "loft" and kind == "main" and f.maybe(0.6):
        f.free_standing("island", draw_size(rng, "island", f.style), (0.0, 0.3), wall_gap=0.9)
    for _ in range(int(rng.integers(1, 4))):
        if f.maybe(0.6):
            f.against_wall("plant")


def _furnish_kitchen(f: RoomFurnisher, ceiling: float) -> None:
    """A kitchen or kitchenette: the kitchen run, an island, a dining table."""
    area, rng = f.room.area, f.rng
    _kitchen(f, ceiling)
    if f.style.name == "loft" and area > 14.0 and f.maybe(0.8):
        f.free_standing("island", draw_size(rng, "island", f.style), (0.0, 0.3), wall_gap=0.9)
    if area > 7.0 and f.maybe(0.8):
        _table_group(f, "dining_table")
    if f.maybe(0.3):
        f.against_wall("washing_machine")
    if f.maybe(0.5):
        f.against_wall("basket")


def _furnish_bedroom(f: RoomFurnisher, ceiling: float) -> None:
    """A bedroom: the bed with nightstands, a wardrobe, maybe a desk."""
    bed = f.against_wall("bed")
    if bed is not None:
        for end in (-1, 1):
            if f.maybe(0.75):
                f.beside(bed, "nightstand", end)
        if f.maybe(0.5):
            f.rug(bed.to_world([0.0, -bed.size[1] / 2.0 - 0.2])[0], (bed.size[0] + 0.6, 0.8), bed.yaw)
    if f.maybe(0.9):
        f.against_wall("wardrobe")
    if f.maybe(0.4):
        _desk_with_chair(f, "chair")
    if f.maybe(0.5):
        f.against_wall("sideboard")
    if f.maybe(0.4):
        f.against_wall("bookcase")
    if f.maybe(0.4):
        f.against_wall("armchair")
    if f.maybe(0.5):
        f.against_wall("plant")


def _furnish_study(f: RoomFurnisher, ceiling: float) -> None:
    """A study: a desk with its chair, bookcases."""
    rng = f.rng
    _desk_with_chair(f)
    for _ in range(int(rng.integers(1, 3))):
        f.against_wall("bookcase")
    if f.maybe(0.5):
        f.against_wall("filing_cabinet")
    if f.maybe(0.4):
        f.against_wall("armchair")
    if f.maybe(0.5):
        f.against_wall("plant")


def _furnish_bathroom(f: RoomFurnisher, ceiling: float) -> None:
    """A bathroom: a bathtub or shower, the toilet, the washbasin."""
    if max(f.inner[2] - f.inner[0], f.inner[3] - f.inner[1]) > 1.8 and f.maybe(0.7):
        f.against_wall("bathtub") or f.against_wall("shower")
    else:
        f.against_wall("shower")
    f.against_wall("toilet")
    f.against_wall("washbasin")
    if f.maybe(0.4):
        f.against_wall("washing_machine")
    if f.maybe(0.5):
        f.against_wall("basket")


def _furnish_office(f: RoomFurnisher, ceiling: float) -> None:
    """An office: a desk per 6 m^2 (1 to 4), cabinets, a whiteboard."""
    area, rng = f.room.area, f.rng
    for _ in range(int(np.clip(area // 6.0, 1, 4))):
        _desk_with_chair(f)
    for _ in range(int(rng.integers(1, 3))):
        if f.maybe(0.7):
            f.against_wall("filing_cabinet")
    if f.maybe(0.7):
        f.against_wall("bookcase")
    if f.maybe(0.6):
        f.against_wall("plant")
    if f.maybe(0.5):
        f.on_wall("whiteboard", float(rng.uniform(1.0, 1.8)), (0.9, 2.0), M.LAMINATE)


def _furnish_open_office(f: RoomFurnisher, ceiling: float) -> None:
    """An open office: desk islands, cabinets and bookcases, plants."""
    area, rng = f.room.area, f.rng
    for _ in range(int(np.clip(area // 14.0, 1, 4))):
        island = f.free_standing("desk_island", (float(rng.uniform(2.4, 3.2)), 1.6), (0.0, 0.75), wall_gap=0.6)
        if island is None:
            break
        _desk_island(f, island)
    for _ in range(int(rng.integers(2, 5))):
        if f.maybe(0.7):
            f.against_wall("filing_cabinet" if rng.random() < 0.5 else "bookcase")
    for _ in range(int(rng.integers(1, 4))):
        if f.maybe(0.6):
            f.against_wall("plant")


def _furnish_meeting(f: RoomFurnisher, ceiling: float) -> None:
    """A meeting room: the table with chairs, a whiteboard."""
    rng = f.rng
    _table_group(f, "meeting_table")
    if f.maybe(0.8):
        f.on_wall("whiteboard", float(rng.uniform(1.2, 2.0)), (0.9, 2.0), M.LAMINATE)
    if f.maybe(0.6):
        f.against_wall("sideboard")
    if f.maybe(0.6):
        f.against_wall("plant")


def _furnish_corridor(f: RoomFurnisher, ceiling: float) -> None:
    """A corridor: plants, a filing cabinet."""
    rng = f.rng
    for _ in range(int(rng.integers(0, 3))):
        if f.maybe(0.5):
            f.against_wall("plant")
    if f.maybe(0.4):
        f.against_wall("filing_cabinet", size=(0.8, 0.4))


def _furnish_hall(f: RoomFurnisher, ceiling: float) -> None:
    """A hall: a shoe cabinet, a coat rack, a mirror."""
    if f.maybe(0.8):
        f.against_wall("shoe_cabinet")
    if f.maybe(0.6):
        f.against_wall("coat_rack")
    if f.maybe(0.4):
        f.against_wall("wardrobe")
    if f.maybe(0.5):
        f.on_wall("mirror", 0.5, (1.0, 1.8), M.MIRROR)


# room kind -> what furnishes it (before the pictures, boxes and small objects of furnish_room)
ROOM_FURNISHERS = {
    "living": _furnish_living,
    "main": _furnish_living,
    "kitchen": _furnish_kitchen,
    "kitchenette": _furnish_kitchen,
    "bedroom": _furnish_bedroom,
    "study": _furnish_study,
    "bathroom": _furnish_bathroom,
    "office": _furnish_office,
    "open_office": _furnish_open_office,
    "meeting": _furnish_meeting,
    "corridor": _furnish_corridor,
    "hall": _furnish_hall,
}


def _desk_island(f: RoomFurnisher, island: Item) -> None:
    """Four desks back to back in the island's footprint, each with an office chair."""
    island.parts.clear()
    island.surfaces.clear()
    w, d = island.size
    for sx in (-1, 1):
        for sy in (-1, 1):
            local = np.array([sx * w / 4.0, sy * d / 4.0])
            desk = Item("desk", (w / 2.0 - 0.02, d / 2.0 - 0.02), island.to_world(local)[0],
                        float(island.yaw + (0.0 if sy > 0 else np.pi)))
            desk.obstacle = False
            f._commit(desk)
            size = draw_size(f.rng, "office_chair", f.style)
            seat_local = np.array([sx * w / 4.0 + f.rng.uniform(-0.15, 0.15), sy * (d / 2.0 + 0.2)])
            chair = Item("office_chair", size, island.to_world(seat_local)[0],
                         float(island.yaw + (np.pi if sy > 0 else 0.0) + f.rng.normal(0.0, 0.3)))
            chair.obstacle = False
            f._commit(chair)


def _strew_small_objects(f: RoomFurnisher) -> None:
    """Small objects on the top surfaces of the room's items (Poisson per m^2, no overlaps)."""
    rng = f.rng
    for item in list(f.items):
        for center, yaw, (w, d), z in item.world_surfaces():
            if w < 0.12 or d < 0.12 or z > 1.9:
                continue
            count = min(8, rng.poisson(w * d * f.style.clutter))
            if not count:
                continue
            holder = Item("clutter", (w, d), center, yaw, obstacle=False)
            placed: list = []
            for _ in range(count):
                trial = Item("probe", (0.0, 0.0))
                size = small_object(trial, rng, 0.0, 0.0, z)
                room_x, room_y = w / 2.0 - size[0] / 2.0 - 0.02, d / 2.0 - size[1] / 2.0 - 0.02
                if room_x < 0.0 or room_y < 0.0:
                    continue
                x, y = rng.uniform(-room_x, room_x), rng.uniform(-room_y, room_y)
                rect = (x - size[0] / 2, y - size[1] / 2, x + size[0] / 2, y + size[1] / 2)
                if any(_overlap(rect, other, 0.01) for other in placed):
                    continue
                placed.append(rect)
                holder.parts += [_shifted(part, x, y) for part in trial.parts]
            if holder.parts:
                f.items.append(holder)


def _shifted(part: tuple, dx: float, dy: float) -> tuple:
    """An ``Item`` part moved by (dx, dy) in its item's frame."""
    kind, p, material = part
    if kind == "box":
        return kind, (p[0] + dx, p[1] + dy, p[2] + dx, p[3] + dy, *p[4:]), material
    return kind, (p[0] + dx, p[1] + dy, *p[2:]), material
