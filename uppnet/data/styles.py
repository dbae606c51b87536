"""World styles: seeded presets of ``WorldConfig`` (and its ``ClutterConfig``) for other kinds of place.

``world_config(style, ...)`` is the one factory: it returns the preset of a style, optionally with
another world size and another clutter level, so the rest of the simulator only ever sees a
``WorldConfig``. ``urban`` is exactly the default ``WorldConfig()`` (the world of the first data
set: its scans stay byte-identical). The others:

* ``suburban``: small detached houses, often rows of one design (estates), set back behind front
  yards with hedges, bushes and many trees whose crowns are leaf clouds; few walls.
* ``rural``: a sparse road grid with long straight roads, no sidewalks, few buildings (farms,
  barns), fields, tree lines and hedgerows, hillier terrain.
* ``industrial``: yards with rows of repeated large sheds, stacked containers, long fences, few
  trees.
* ``square``: open paved plazas along the roads (buildings far back), benches, bins, signs, bikes,
  some trees, few walls.

Clutter levels (``CLUTTER_LEVELS``): ``style`` = the style's own vegetation and clutter, ``none``
= none at all, ``modest`` = a modest amount for any style (the way to give urban some bushes,
bikes, bins and signs and leaf-cloud crowns without changing its default).
"""

from __future__ import annotations

from dataclasses import replace

from uppnet.data.world_parts import ClutterConfig, WorldConfig
from uppnet_runtime.errors import UppnetError

MODEST_CLUTTER = ClutterConfig(scattered_crowns=True, bush_spacing=40.0, hedge_probability=0.15,
                               bike_spacing=90.0, bin_spacing=70.0, sign_spacing=80.0, bench_spacing=150.0)

STYLES: dict[str, WorldConfig] = {
    "urban": WorldConfig(),
    "suburban": WorldConfig(
        style="suburban", block_spacing=120.0, building_length=(8.0, 14.0), building_depth=(7.0, 12.0),
        building_height=(3.5, 8.0), building_setback=(5.0, 11.0), building_gap=(4.0, 12.0),
        lookalike_row_probability=0.45, lookalike_row_length=(3, 6), balcony_probability=0.1,
        wall_probability=0.15, car_probability=0.25, pole_spacing=45.0, tree_spacing=(7.0, 14.0),
        tree_side_probability=0.8,
        clutter=ClutterConfig(scattered_crowns=True, yard_tree_spacing=6.0, yard_depth=(1.5, 12.0),
                              bush_spacing=4.0, hedge_probability=0.9, hedge_length=(10.0, 40.0), bike_spacing=120.0,
                              bin_spacing=45.0, sign_spacing=110.0)),
    "rural": WorldConfig(
        style="rural", blocks=(4, 4), block_spacing=240.0, junction_jitter=30.0, drop_fraction=0.45,
        road_half_width=3.5, sidewalks=False, terrain_amplitude=4.0, terrain_wavelength=650.0,
        building_length=(10.0, 30.0), building_depth=(8.0, 18.0), building_height=(4.0, 10.0),
        building_setback=(6.0, 25.0), building_gap=(20.0, 80.0), building_probability=0.12,
        lookalike_row_probability=0.1, lookalike_row_length=(2, 3), balcony_probability=0.0,
        wall_probability=0.3, car_probability=0.02, pole_spacing=55.0, pole_height=(7.0, 10.0),
        tree_spacing=(10.0, 30.0), tree_side_probability=0.3, tree_crown_radius=(2.0, 4.5),
        clutter=ClutterConfig(scattered_crowns=True, yard_tree_spacing=40.0, yard_depth=(2.0, 40.0),
                              tree_line_probability=0.5, tree_line_offset=(3.0, 15.0),
                              bush_spacing=14.0, bush_radius=(0.5, 1.6), hedge_probability=0.45,
                              hedge_length=(20.0, 80.0), sign_spacing=250.0)),
    "industrial": WorldConfig(
        style="industrial", block_spacing=160.0, building_length=(25.0, 60.0), building_depth=(15.0, 35.0),
        building_height=(6.0, 14.0), building_setback=(6.0, 18.0), building_gap=(6.0, 20.0),
        lookalike_templates=3, lookalike_row_probability=0.7, lookalike_row_length=(2, 5),
        balcony_probability=0.0, wall_probability=0.85, car_probability=0.2, pole_spacing=40.0,
        tree_side_probability=0.15,
        clutter=ClutterConfig(container_spacing=14.0, yard_depth=(3.0, 20.0), bush_spacing=60.0,
                              sign_spacing=90.0, bin_spacing=120.0)),
    "square": WorldConfig(
        style="square", block_spacing=140.0, building_length=(12.0, 36.0), building_depth=(10.0, 24.0),
        building_height=(8.0, 24.0), building_setback=(14.0, 32.0), building_gap=(6.0, 30.0),
        building_probability=0.6, lookalike_row_probability=0.2, wall_probability=0.08,
        car_probability=0.15, pole_spacing=25.0, tree_side_probability=0.4, paved_width=45.0,
        clutter=ClutterConfig(scattered_crowns=True, yard_tree_spacing=25.0, yard_depth=(3.0, 24.0),
                              bush_spacing=40.0, bike_spacing=25.0, bin_spacing=18.0, sign_spacing=30.0,
                              bench_spacing=12.0)),
}
CLUTTER_LEVELS = ("style", "none", "modest")
# Realism preset each style uses unless told otherwise (urban keeps the first data set's sensor).
DEFAULT_REALISM = {"urban": "off", "suburban": "kitti", "rural": "kitti", "industrial": "kitti", "square": "kitti"}


def world_config(style: str = "urban", blocks: tuple[int, int] | None = None, clutter: str = "style",
                 seed: int = 0) -> WorldConfig:
    """The ``WorldConfig`` of ``style`` (one of STYLES) with ``seed``, optionally another size in
    street blocks and another clutter level (one of CLUTTER_LEVELS); UppnetError on unknown names."""
    if style not in STYLES:
        raise UppnetError(f"unknown world style '{style}' (choose from {', '.join(STYLES)})")
    if clutter not in CLUTTER_LEVELS:
        raise UppnetError(f"unknown clutter level '{clutter}' (choose from {', '.join(CLUTTER_LEVELS)})")
    config = replace(STYLES[style], seed=seed)
    if blocks is not None:
        if len(blocks) != 2 or min(blocks) < 1:
            raise UppnetError(f"--blocks needs two positive numbers, got {list(blocks)}")
        config = replace(config, blocks=(int(blocks[0]), int(blocks[1])))
    if clutter == "none":
        config = replace(config, clutter=ClutterConfig())
    elif clutter == "modest":
        config = replace(config, clutter=MODEST_CLUTTER)
    return config
