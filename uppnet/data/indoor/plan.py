"""Floor plans: rectangular rooms, the walls between them, doors, windows and the entrance.

Every plan lies in the first quadrant, x in [0, width], y in [0, depth], z up, with walls on
axis-aligned centre lines. ``make_plan(rng, layout, style)`` draws one:

* ``flat``: the footprint is split recursively (always the largest room, across its longer side,
  at 35-65%, never below the style's ``min_room``) into the style's number of rooms; the largest
  becomes the living room, the smallest the bathroom, the second smallest the kitchen, the rest
  bedrooms (and a study when there are five or more);
* ``office``: a corridor along the long axis, a band of rooms on each side (offices, one meeting
  room, one kitchenette, and open-plan offices where a room came out wide); every room opens onto
  the corridor;
* ``building``: the office plan on a building floor's footprint (``styles.BUILDING_LAYOUT``);
* ``studio``: a bathroom and an entrance hall side by side along one short wall, the main room
  (bed, sofa, kitchen wall) beyond them; mirrored at random.

Doors: a random spanning tree of the rooms' adjacency (the bathroom a leaf of it: never a
passage), plus extra doors with the style's ``extra_door_probability``; each door lies on the
shared stretch of wall, clear of the walls at its ends. The entrance is a closed door in an
exterior wall of the living room (flat), the corridor (office) or the hall (studio). Windows sit in
exterior walls of every room but corridors and halls, clear of corners, doors and each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uppnet.data.indoor.styles import IndoorStyle

EPS = 1e-6
END_MARGIN = 0.12          # openings keep this far (m) from the faces of the walls at their ends
WINDOW_CORNER_MARGIN = 0.45


@dataclass
class Room:
    """A room: its kind and rectangle (x0, y0, x1, y1) on the walls' centre lines."""

    index: int
    kind: str
    rect: tuple[float, float, float, float]
    inner: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # free floor between wall faces

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.inner
        return (x1 - x0) * (y1 - y0)


@dataclass
class Wall:
    """A straight wall: along x (axis 0, at y = ``at``) or along y (axis 1, at x = ``at``), from
    ``span[0]`` to ``span[1]`` along its axis."""

    axis: int
    at: float
    span: tuple[float, float]
    thickness: float
    exterior: bool


@dataclass
class Opening:
    """A door, window or entrance in wall ``wall``: ``span`` along the wall, ``z`` from sill (0 for
    doors) to top; ``rooms`` the rooms on its two sides (-1: outside). ``leaf``: for an open door,
    (room the leaf swings into, hinge end 0 or 1 of the span)."""

    kind: str
    wall: int
    span: tuple[float, float]
    z: tuple[float, float]
    rooms: tuple[int, int]
    leaf: tuple[int, int] | None = None


@dataclass
class FloorPlan:
    layout: str
    width: float
    depth: float
    height: float
    rooms: list[Room]
    walls: list[Wall]
    openings: list[Opening] = field(default_factory=list)

    def doors(self) -> list[Opening]:
        return [o for o in self.openings if o.kind == "door"]

    def connected(self) -> bool:
        """True when every room can be reached from room 0 through the doors."""
        reached, frontier = {0}, [0]
        while frontier:
            here = frontier.pop()
            for door in self.doors():
                if here in door.rooms:
                    other = door.rooms[1] if door.rooms[0] == here else door.rooms[0]
                    if other >= 0 and other not in reached:
                        reached.add(other)
                        frontier.append(other)
        return len(reached) == len(self.rooms)


def _split_rooms(rng: np.random.Generator, rect: tuple, count: int, min_room: float) -> tuple[list, list]:
    """Recursive splits of ``rect`` into up to ``count`` rectangles; returns (rects, split walls as
    (axis, at, span))."""
    rects, splits = [rect], []
    while len(rects) < count:
        order = sorted(range(len(rects)), key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]))
        for i in order:
            x0, y0, x1, y1 = rects[i]
            along_x = (x1 - x0) >= (y1 - y0)
            low, high = (x0, x1) if along_x else (y0, y1)
            if high - low < 2 * min_room:
                continue
            lo = max(low + min_room, low + 0.35 * (high - low))
            hi = min(high - min_room, low + 0.65 * (high - low))
            if hi < lo:
                continue
            cut = round(float(rng.uniform(lo, hi)) / 0.05) * 0.05
            if along_x:
                rects[i:i + 1] = [(x0, y0, cut, y1), (cut, y0, x1, y1)]
                splits.append((1, cut, (y0, y1)))
            else:
                rects[i:i + 1] = [(x0, y0, x1, cut), (x0, cut, x1, y1)]
                splits.append((0, cut, (x0, x1)))
            break
        else:
            break
    return rects, splits


def _shared(a: tuple, b: tuple) -> tuple[int, float, float, float] | None:
    """(axis of the wall, its coordinate, lo, hi) of the boundary rects a and b share, or None."""
    for axis in (0, 1):
        # axis 1 walls (constant x): a's x1 == b's x0 or the reverse
        c0, c1 = (1, 3) if axis == 1 else (0, 2)     # along-wall coordinates
        k0, k1 = (0, 2) if axis == 1 else (1, 3)     # across-wall coordinates
        for p, q in ((a, b), (b, a)):
            if abs(p[k1] - q[k0]) < EPS:
                lo, hi = max(p[c0], q[c0]), min(p[c1], q[c1])
                if hi - lo > EPS:
                    return axis, p[k1], lo, hi
    return None


def _find_wall(walls: list[Wall], axis: int, at: float, lo: float, hi: float) -> int:
    for i, wall in enumerate(walls):
        if wall.axis == axis and abs(wall.at - at) < EPS and wall.span[0] - EPS <= lo and hi <= wall.span[1] + EPS:
            return i
    raise RuntimeError(f"no wall holds the stretch {axis} {at} {lo}-{hi}")  # the plan's own invariant


def _end_margin(plan: FloorPlan, wall: Wall, s: float, style: IndoorStyle) -> float:
    """Clearance from a stretch end at ``s`` along ``wall``: half the thickness of the wall that
    may meet it there, plus END_MARGIN."""
    limit = plan.width if wall.axis == 0 else plan.depth
    boundary = abs(s) < EPS or abs(s - limit) < EPS
    return (style.exterior_wall if boundary else style.interior_wall) / 2.0 + END_MARGIN


def _free_spot(rng: np.random.Generator, lo: float, hi: float, width: float, taken: list,
               near_end: bool = False) -> tuple[float, float] | None:
    """A span of ``width`` within [lo, hi] not overlapping ``taken`` spans (with 0.3 m between)."""
    if hi - lo < width:
        return None
    for _ in range(20):
        if near_end and rng.random() < 0.6:
            start = lo + rng.uniform(0.0, min(0.3, hi - lo - width)) if rng.random() < 0.5 \
                else hi - width - rng.uniform(0.0, min(0.3, hi - lo - width))
        else:
            start = rng.uniform(lo, hi - width)
        span = (float(start), float(start + width))
        if all(span[1] + 0.3 <= t[0] or span[0] >= t[1] + 0.3 for t in taken):
            return span
    return None


def _add_door(rng: np.random.Generator, plan: FloorPlan, style: IndoorStyle, a: int, b: int,
              taken: dict) -> bool:
    shared = _shared(plan.rooms[a].rect, plan.rooms[b].rect)
    if shared is None:
        return False
    axis, at, lo, hi = shared
    w = _find_wall(plan.walls, axis, at, lo, hi)
    wall = plan.walls[w]
    width = float(rng.uniform(*style.door_width))
    span = _free_spot(rng, lo + _end_margin(plan, wall, lo, style), hi - _end_margin(plan, wall, hi, style),
                      width, taken.setdefault(w, []), near_end=True)
    if span is None:
        return False
    taken[w].append(span)
    leaf = None
    if rng.random() < style.open_leaf_probability:
        into = a if plan.rooms[a].kind != "corridor" else b
        if plan.rooms[b].kind == "bathroom":
            into = b
        leaf = (into, int(rng.integers(2)))
    plan.openings.append(Opening("door", w, span, (0.0, float(rng.uniform(*style.door_height))), (a, b), leaf))
    return True


def _exterior_sides(plan: FloorPlan, room: Room) -> list[tuple[int, float, float, float]]:
    """(axis, at, lo, hi) of the room's sides on the footprint's boundary."""
    x0, y0, x1, y1 = room.rect
    sides = []
    for axis, at, lo, hi in ((0, y0, x0, x1), (0, y1, x0, x1), (1, x0, y0, y1), (1, x1, y0, y1)):
        limit = plan.depth if axis == 0 else plan.width
        if abs(at) < EPS or abs(at - limit) < EPS:
            sides.append((axis, at, lo, hi))
    return sides


def _add_exterior_opening(rng: np.random.Generator, plan: FloorPlan, style: IndoorStyle, room: Room,
                          kind: str, taken: dict, sides: list | None = None) -> bool:
    sides = sides if sides is not None else _exterior_sides(plan, room)
    if not sides:
        return False
    for i in rng.permutation(len(sides)):
        axis, at, lo, hi = sides[int(i)]
        w = _find_wall(plan.walls, axis, at, lo, hi)
        margin = style.exterior_wall / 2.0 + (END_MARGIN if kind == "entrance" else WINDOW_CORNER_MARGIN)
        if kind == "entrance":
            width, z = float(rng.uniform(*style.door_width)) + 0.05, (0.0, float(rng.uniform(*style.door_height)))
        elif room.kind == "bathroom":
            width, z = 0.6, (1.4, 1.4 + 0.6)
        else:
            width = float(rng.uniform(*style.window_width))
            z = (float(rng.uniform(*style.window_sill)), float(rng.uniform(*style.window_top)))
        z = (z[0], min(z[1], plan.height - 0.2))
        span = _free_spot(rng, lo + margin, hi - margin, width, taken.setdefault(w, []))
        if span is None:
            continue
        taken[w].append(span)
        plan.openings.append(Opening("entrance" if kind == "entrance" else "window", w, span, z, (room.index, -1)))
        return True
    return False


def _name_flat_rooms(rng: np.random.Generator, rects: list) -> list[str]:
    order = np.argsort([-(r[2] - r[0]) * (r[3] - r[1]) for r in rects], kind="stable")
    kinds = ["bedroom"] * len(rects)
    kinds[order[0]] = "living"
    if len(rects) >= 2:
        kinds[order[-1]] = "bathroom"
    if len(rects) >= 3:
        kinds[order[-2]] = "kitchen"
    bedrooms = [i for i, k in enumerate(kinds) if k == "bedroom"]
    if len(rects) >= 5 and bedrooms:
        kinds[bedrooms[int(rng.integers(len(bedrooms)))]] = "study"
    return kinds


def _office_rects(rng: np.random.Generator, style: IndoorStyle, width: float, depth: float) -> tuple[list, list, list]:
    corridor = float(rng.uniform(*style.corridor_width))
    middle = round(float(depth / 2.0 + rng.uniform(-0.1, 0.1) * depth) / 0.05) * 0.05
    c0, c1 = middle - corridor / 2.0, middle + corridor / 2.0
    rects, kinds, splits = [(0.0, c0, width, c1)], ["corridor"], [(0, c0, (0.0, width)), (0, c1, (0.0, width))]
    for band in ((0.0, c0), (c1, depth)):
        x = 0.0
        cuts = []
        while width - x > style.office_room_width[1] + style.office_room_width[0]:
            x = round(float(x + rng.uniform(*style.office_room_width)) / 0.05) * 0.05
            cuts.append(x)
        edges = [0.0, *cuts, width]
        # merge two neighbours into one open-plan office now and then
        if len(edges) > 3 and rng.random() < 0.5:
            k = int(rng.integers(1, len(edges) - 1))
            edges.pop(k)
        for x0, x1 in zip(edges[:-1], edges[1:]):
            rects.append((x0, band[0], x1, band[1]))
            kinds.append("open_office" if x1 - x0 > 1.6 * style.office_room_width[1] else "office")
        for x in edges[1:-1]:
            splits.append((1, x, band))
    rooms = [i for i in range(1, len(rects)) if kinds[i] == "office"]
    for kind in ("meeting", "kitchenette"):
        if len(rooms) > 1:
            pick = rooms.pop(int(rng.integers(len(rooms))))
            kinds[pick] = kind
    return rects, kinds, splits


def _studio_rects(rng: np.random.Generator, style: IndoorStyle, width: float, depth: float) -> tuple[list, list, list]:
    strip = round(float(rng.uniform(1.8, 2.4)) / 0.05) * 0.05
    bath = round(float(rng.uniform(0.45, 0.6) * depth) / 0.05) * 0.05
    rects = [(strip, 0.0, width, depth), (0.0, 0.0, strip, bath), (0.0, bath, strip, depth)]
    return rects, ["main", "bathroom", "hall"], [(1, strip, (0.0, depth)), (0, bath, (0.0, strip))]


def _mirror(rects: list, splits: list, width: float, depth: float, flip_x: bool, flip_y: bool) -> tuple[list, list]:
    def fx(v: float) -> float:
        return width - v if flip_x else v

    def fy(v: float) -> float:
        return depth - v if flip_y else v

    rects = [(min(fx(r[0]), fx(r[2])), min(fy(r[1]), fy(r[3])), max(fx(r[0]), fx(r[2])), max(fy(r[1]), fy(r[3])))
             for r in rects]
    out = []
    for axis, at, (s0, s1) in splits:
        if axis == 0:
            a, b = sorted((fx(s0), fx(s1)))
            out.append((0, fy(at), (a, b)))
        else:
            a, b = sorted((fy(s0), fy(s1)))
            out.append((1, fx(at), (a, b)))
    return rects, out


def make_plan(rng: np.random.Generator, layout: str, style: IndoorStyle, attempts: int = 20) -> FloorPlan:
    """One floor plan of ``layout`` in ``style`` whose rooms all connect through doors
    (deterministic in the generator's state; a disconnected draw is drawn again)."""
    for _ in range(attempts):
        plan = _draw_plan(rng, layout, style)
        if plan.connected():
            return plan
    raise RuntimeError(f"no connected {layout} plan in {attempts} draws")  # the style's sizes are wrong


def _draw_plan(rng: np.random.Generator, layout: str, style: IndoorStyle) -> FloorPlan:
    (w_lo, w_hi), (d_lo, d_hi) = style.footprint[layout]
    width = round(float(rng.uniform(w_lo, w_hi)) / 0.05) * 0.05
    depth = round(float(rng.uniform(d_lo, d_hi)) / 0.05) * 0.05
    height = round(float(rng.uniform(*style.ceiling)) / 0.01) * 0.01
    if layout == "flat":
        count = int(rng.integers(style.rooms["flat"][0], style.rooms["flat"][1] + 1))
        rects, splits = _split_rooms(rng, (0.0, 0.0, width, depth), count, style.min_room)
        kinds = _name_flat_rooms(rng, rects)
    elif layout in ("office", "building"):
        rects, kinds, splits = _office_rects(rng, style, width, depth)
    else:
        rects, kinds, splits = _studio_rects(rng, style, width, depth)
        rects, splits = _mirror(rects, splits, width, depth, bool(rng.random() < 0.5), bool(rng.random() < 0.5))
    walls = [Wall(0, 0.0, (0.0, width), style.exterior_wall, True), Wall(0, depth, (0.0, width), style.exterior_wall, True),
             Wall(1, 0.0, (0.0, depth), style.exterior_wall, True), Wall(1, width, (0.0, depth), style.exterior_wall, True)]
    walls += [Wall(axis, at, span, style.interior_wall, False) for axis, at, span in splits]
    rooms = [Room(i, kind, rect) for i, (kind, rect) in enumerate(zip(kinds, rects))]
    plan = FloorPlan(layout, width, depth, height, rooms, walls)
    for room in rooms:
        x0, y0, x1, y1 = room.rect
        half = [(style.exterior_wall if abs(v - limit0) < EPS or abs(v - limit1) < EPS else style.interior_wall) / 2.0
                for v, limit0, limit1 in ((x0, 0.0, width), (y0, 0.0, depth), (x1, 0.0, width), (y1, 0.0, depth))]
        room.inner = (x0 + half[0], y0 + half[1], x1 - half[2], y1 - half[3])
    _connect(rng, plan, style)
    return plan


def _connect(rng: np.random.Generator, plan: FloorPlan, style: IndoorStyle) -> None:
    """Doors (spanning tree + extras), the entrance and the windows."""
    n = len(plan.rooms)
    taken: dict = {}
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n) if _shared(plan.rooms[a].rect, plan.rooms[b].rect)]
    kinds = [r.kind for r in plan.rooms]
    if plan.layout in ("office", "building"):
        # every room opens onto the corridor (room 0), open-plan and offices sometimes onto a neighbour
        for b in range(1, n):
            _add_door(rng, plan, style, 0, b, taken)
        for a, b in pairs:
            if 0 not in (a, b) and "office" in kinds[a] and "office" in kinds[b] \
                    and rng.random() < style.extra_door_probability:
                _add_door(rng, plan, style, a, b, taken)
    else:
        tree: set = set()
        failed: set = set()
        passage = [i for i in range(n) if kinds[i] != "bathroom"] or list(range(n))
        reached = {passage[int(rng.integers(len(passage)))]}

        def through(room: int) -> bool:
            return kinds[room] != "bathroom"

        # a tree over the passage rooms, then the bathrooms hung on it; should a bathroom be the
        # only way into a room, any room may pass
        for may_join, may_pass in ((through, through), (lambda r: True, through), (lambda r: True, lambda r: True)):
            while len(reached) < n:
                frontier = [(a, b) for a, b in pairs if (a, b) not in failed and (
                    (a in reached and b not in reached and may_pass(a) and may_join(b))
                    or (b in reached and a not in reached and may_pass(b) and may_join(a)))]
                if not frontier:
                    break
                a, b = frontier[int(rng.integers(len(frontier)))]
                if _add_door(rng, plan, style, a, b, taken):
                    tree.add((a, b))
                    reached |= {a, b}
                else:
                    failed.add((a, b))
        for a, b in pairs:
            if (a, b) not in tree and "bathroom" not in (kinds[a], kinds[b]) \
                    and rng.random() < style.extra_door_probability:
                _add_door(rng, plan, style, a, b, taken)
    entry = {"flat": "living", "office": "corridor", "building": "corridor", "studio": "hall"}[plan.layout]
    entry_room = next(r for r in plan.rooms if r.kind == entry)
    _add_exterior_opening(rng, plan, style, entry_room, "entrance", taken)
    for room in plan.rooms:
        if room.kind in ("corridor", "hall"):
            continue
        sides = _exterior_sides(plan, room)
        windows = 1 + sum(1 for s in sides if s[3] - s[2] > 4.5 and rng.random() < 0.6)
        if room.kind == "bathroom":
            windows = int(rng.random() < 0.5)
        for _ in range(windows):
            _add_exterior_opening(rng, plan, style, room, "window", taken, sides)
