"""Indoor styles and layouts: the presets that make one flat, office or studio differ from another.

A *layout* is the kind of floor plan (``LAYOUTS``): ``flat`` (4-6 rooms: living room, kitchen,
bedrooms, bathroom), ``office`` (a corridor with offices, a meeting room, a kitchenette and an
open-plan office along it) and ``studio`` (one main room with a kitchen wall, and a bathroom).
A *style* (``STYLES``) sets the sizes, wall thicknesses, ceiling heights, materials, how full the
rooms are and which furniture variants appear, so that a whole style can be held out of training:

* ``modern``: 2.5-2.7 m ceilings, thin walls, laminate and light furniture on slim legs, few things;
* ``classic``: 2.8-3.2 m ceilings, thick walls, larger rooms, wooden floors, carpets, heavy dark
  furniture (wardrobes, bookcases, sideboards), much clutter;
* ``compact``: small rooms (student flats, small offices), low ceilings, dense furniture;
* ``loft``: few, large rooms under 3.2-3.8 m ceilings, big windows, sparse furniture, leather
  sofas, a kitchen island; the natural held-out style.

Lengths in metres. ``get_style`` / ``get_layout`` raise UppnetError on unknown names.
"""

from __future__ import annotations

from dataclasses import dataclass

from uppnet.data.indoor.materials import IndoorMaterial as M
from uppnet_runtime.errors import UppnetError

LAYOUTS = ("flat", "office", "studio")
# A whole building floor for the handheld LiDAR (``handheld_lidar.py``): the office plan (a corridor,
# bands of offices, meeting rooms, kitchenettes) on a footprint two to three times as long and
# deeper; not among the depth camera's default LAYOUTS.
BUILDING_LAYOUT = "building"


@dataclass(frozen=True)
class IndoorStyle:
    """Parameters of one style (see the module docstring). Ranges are (low, high), uniform.

    footprint: {layout: ((width range), (depth range))} of the outer walls' centre lines;
    rooms: {layout: (fewest, most)} rooms made by splitting (the office's and the building's
    corridor rooms are counted by ``office_room_width``; the building's footprint is
    ``footprint["building"]``); min_room: shortest side of a room; fill: how many of the
    optional furniture items appear (probability scale); clutter: small objects per m^2 of free top
    surface; legged: tables and chairs on legs (else on solid bases / sledges); floor: {room type:
    material}; sofa / bed_frame / cabinet: furniture materials.
    """

    name: str
    footprint: dict
    rooms: dict
    min_room: float
    ceiling: tuple[float, float]
    interior_wall: float
    exterior_wall: float
    door_width: tuple[float, float]
    door_height: tuple[float, float]
    window_width: tuple[float, float]
    window_sill: tuple[float, float]
    window_top: tuple[float, float]
    extra_door_probability: float
    open_leaf_probability: float
    office_room_width: tuple[float, float]
    corridor_width: tuple[float, float]
    fill: float
    clutter: float
    size_scale: float
    legged: bool
    floor: dict
    sofa: int
    bed_frame: int
    cabinet: int
    table: int


STYLES: dict[str, IndoorStyle] = {
    "modern": IndoorStyle(
        name="modern",
        footprint={"flat": ((8.5, 11.5), (7.0, 9.0)), "office": ((13.0, 17.0), (9.0, 11.0)),
                   "studio": ((5.5, 7.0), (4.5, 5.5)), "building": ((30.0, 40.0), (13.0, 16.0))},
        rooms={"flat": (4, 5), "office": (0, 0), "studio": (2, 2)}, min_room=2.3, ceiling=(2.5, 2.7),
        interior_wall=0.1, exterior_wall=0.3, door_width=(0.8, 0.9), door_height=(2.0, 2.1),
        window_width=(1.0, 1.8), window_sill=(0.8, 0.95), window_top=(2.1, 2.25),
        extra_door_probability=0.2, open_leaf_probability=0.6, office_room_width=(3.0, 4.5),
        corridor_width=(1.6, 2.0), fill=0.75, clutter=2.5, size_scale=1.0, legged=True,
        floor={"default": M.WOOD_FLOOR, "bathroom": M.TILE, "kitchen": M.TILE, "kitchenette": M.TILE},
        sofa=M.FABRIC, bed_frame=M.LAMINATE, cabinet=M.LAMINATE, table=M.LAMINATE),
    "classic": IndoorStyle(
        name="classic",
        footprint={"flat": ((10.0, 13.5), (8.0, 10.5)), "office": ((15.0, 19.0), (10.0, 12.0)),
                   "studio": ((6.0, 7.5), (5.0, 6.0)), "building": ((34.0, 44.0), (14.0, 17.0))},
        rooms={"flat": (5, 6), "office": (0, 0), "studio": (2, 2)}, min_room=2.6, ceiling=(2.8, 3.2),
        interior_wall=0.15, exterior_wall=0.4, door_width=(0.8, 0.95), door_height=(2.05, 2.25),
        window_width=(0.9, 1.3), window_sill=(0.75, 0.9), window_top=(2.2, 2.5),
        extra_door_probability=0.35, open_leaf_probability=0.8, office_room_width=(3.5, 5.0),
        corridor_width=(1.8, 2.2), fill=0.95, clutter=5.0, size_scale=1.08, legged=True,
        floor={"default": M.WOOD_FLOOR, "bedroom": M.CARPET, "bathroom": M.TILE, "kitchen": M.TILE,
               "kitchenette": M.TILE, "office": M.CARPET, "meeting": M.CARPET},
        sofa=M.DARK_FABRIC, bed_frame=M.WOOD, cabinet=M.WOOD, table=M.WOOD),
    "compact": IndoorStyle(
        name="compact",
        footprint={"flat": ((7.0, 9.0), (6.0, 7.5)), "office": ((11.0, 14.0), (8.0, 9.5)),
                   "studio": ((4.5, 5.8), (4.0, 5.0)), "building": ((26.0, 34.0), (11.0, 13.0))},
        rooms={"flat": (4, 5), "office": (0, 0), "studio": (2, 2)}, min_room=2.0, ceiling=(2.4, 2.55),
        interior_wall=0.1, exterior_wall=0.25, door_width=(0.8, 0.85), door_height=(2.0, 2.05),
        window_width=(0.8, 1.2), window_sill=(0.85, 1.0), window_top=(2.0, 2.15),
        extra_door_probability=0.1, open_leaf_probability=0.5, office_room_width=(2.6, 3.4),
        corridor_width=(1.4, 1.6), fill=1.0, clutter=4.0, size_scale=0.92, legged=False,
        floor={"default": M.CARPET, "bathroom": M.TILE, "kitchen": M.TILE, "kitchenette": M.TILE},
        sofa=M.FABRIC, bed_frame=M.LAMINATE, cabinet=M.LAMINATE, table=M.LAMINATE),
    "loft": IndoorStyle(
        name="loft",
        footprint={"flat": ((11.0, 14.0), (8.0, 10.0)), "office": ((16.0, 20.0), (10.0, 12.5)),
                   "studio": ((7.0, 9.0), (5.5, 7.0)), "building": ((36.0, 46.0), (15.0, 18.0))},
        rooms={"flat": (3, 4), "office": (0, 0), "studio": (2, 2)}, min_room=3.0, ceiling=(3.2, 3.8),
        interior_wall=0.12, exterior_wall=0.45, door_width=(0.9, 1.0), door_height=(2.1, 2.3),
        window_width=(1.6, 2.6), window_sill=(0.4, 0.6), window_top=(2.6, 3.0),
        extra_door_probability=0.25, open_leaf_probability=0.4, office_room_width=(4.0, 6.0),
        corridor_width=(2.0, 2.6), fill=0.55, clutter=1.5, size_scale=1.12, legged=True,
        floor={"default": M.WOOD_FLOOR, "bathroom": M.TILE},
        sofa=M.LEATHER, bed_frame=M.WOOD, cabinet=M.METAL, table=M.WOOD),
}


def get_style(name: str) -> IndoorStyle:
    """The style called ``name`` (one of STYLES); UppnetError otherwise."""
    if name not in STYLES:
        raise UppnetError(f"unknown indoor style '{name}' (choose from {', '.join(STYLES)})")
    return STYLES[name]


def get_layout(name: str) -> str:
    """``name`` when it is one of LAYOUTS or BUILDING_LAYOUT; UppnetError otherwise."""
    if name not in (*LAYOUTS, BUILDING_LAYOUT):
        raise UppnetError(f"unknown indoor layout '{name}' (choose from {', '.join((*LAYOUTS, BUILDING_LAYOUT))})")
    return name
