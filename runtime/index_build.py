"""Building a map index (``uppnet_runtime.map_index``, whose docstring describes the folder): the
map's voxel levels and groups for the whole map, then the backbone and the ICP normals tile by
tile into memory-mapped arrays, the pooled neighbour features, the places and the tilings."""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.grouping import group_points
from uppnet_runtime.local_frame import levelling_key
from uppnet_runtime.map_cache import prepare_map_points
from uppnet_runtime.map_index import (INDEX_FILE, INDEX_FORMAT, INDEX_VERSION, IndexConfig,
                                      MapIndex, check_writable, load_index)
from uppnet_runtime.places import PlaceConfig, map_places
from uppnet_runtime.prepared_cloud import neighbor_features
from uppnet_runtime.pyramid import pyramid_from_levels
from uppnet_runtime.retrieval import descriptor_of
from uppnet_runtime.subsample import subsample_levels
from uppnet_runtime.timing import proc_status_kb
from uppnet_runtime.submaps import tile_at_half_size

__all__ = ["Tile", "TileFeatures", "build_index", "local_tiles", "make_tiles", "receptive_field",
           "tile_features"]


def receptive_field(config: ModelConfig) -> float:
    """An upper bound (model units) on how far a point's backbone features see.

    Every KPConv at level l reaches ``level_radii[l]``: the first (strided, pooling from level
    l-1 within ``level_radii[l-1]``) and ``encoder_blocks[l]`` residual ones; the decoder's nearest
    upsampling reaches at most one coarse voxel diagonal per level.
    """
    geometry, network = config.geometry, config.network
    radii = geometry.level_radii
    reach = radii[0] * (1 + network.encoder_blocks[0])
    for level in range(1, geometry.num_levels):
        reach += radii[level - 1] + radii[level] * (1 + network.encoder_blocks[level])
    reach += sum(voxel * math.sqrt(3.0) for voxel in geometry.level_voxels[1:])
    return float(reach)


@dataclass(frozen=True)
class Tile:
    """One tile: x-y square [low, high) that keeps its features, and its margin in model units."""

    low: tuple[float, float]
    high: tuple[float, float]
    margin: float

    def owns(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: points (N, 2) inside the tile's square."""
        return np.all((xy >= self.low) & (xy < self.high), axis=1)

    def sees(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: points (N, 2) inside the square grown by the margin."""
        low, high = np.subtract(self.low, self.margin), np.add(self.high, self.margin)
        return np.all((xy >= low) & (xy < high), axis=1)


def make_tiles(xy: np.ndarray, tile_size: float, margin: float) -> list[Tile]:
    """Tiles of ``tile_size`` covering the x-y bounding box of (N, 2) points (one when inf);
    empty tiles are kept out by the caller."""
    low, high = xy.min(axis=0).astype(np.float64), xy.max(axis=0).astype(np.float64)
    if math.isinf(tile_size):
        return [Tile((-math.inf, -math.inf), (math.inf, math.inf), 0.0)]
    counts = np.maximum(1, np.ceil((high - low) / tile_size + 1e-9).astype(int))
    tiles = []
    for i in range(counts[0]):
        for j in range(counts[1]):
            start = low + tile_size * np.array([i, j])
            end = start + tile_size
            end = np.where(np.array([i, j]) == counts - 1, math.inf, end)
            start = np.where(np.array([i, j]) == 0, -math.inf, start)
            tiles.append(Tile((float(start[0]), float(start[1])),
                              (float(end[0]), float(end[1])), margin))
    return tiles


def build_memory(levels: list, model: ModelConfig) -> BuildMemory:
    """This process's BuildMemory before the tiles of ``levels`` (0 where /proc/self/status
    has no VmRSS / VmHWM)."""
    network = model.network
    outputs = 4.0 * (levels[0].shape[0] * (network.point_dim + 3)
                     + levels[-1].shape[0] * network.super_dim) / 2 ** 20
    return BuildMemory(resident=(proc_status_kb("VmRSS") or 0.0) / 1024.0,
                       peak=(proc_status_kb("VmHWM") or 0.0) / 1024.0, outputs=outputs)


def peak_mb() -> float | None:
    """This process's resident high-water mark (MiB; None where there is none)."""
    peak = proc_status_kb("VmHWM")
    return None if peak is None else peak / 1024.0


def seen_counts(xy: np.ndarray, tiles: list[Tile]) -> np.ndarray:
    """(T,) int64: how many of the points (N, 2) each tile sees (its square and margin), by
    sorted searches instead of one pass over the points per tile."""
    order = np.argsort(xy[:, 0], kind="stable")
    xs, ys = xy[order, 0], xy[order, 1]
    counts = np.zeros(len(tiles), dtype=np.int64)
    columns: dict[tuple[float, float], list[int]] = {}
    for number, tile in enumerate(tiles):
        columns.setdefault((tile.low[0] - tile.margin, tile.high[0] + tile.margin), []).append(number)
    for (x_low, x_high), numbers in columns.items():
        start, stop = np.searchsorted(xs, [x_low, x_high], side="left")
        column = np.sort(ys[start:stop])
        for number in numbers:
            tile = tiles[number]
            low, high = np.searchsorted(column, [tile.low[1] - tile.margin,
                                                 tile.high[1] + tile.margin], side="left")
            counts[number] = high - low
    return counts


@dataclass(frozen=True)
class TileChoice:
    """The tile edge a build runs at and why: ``tile_size`` (model units), the most level-0
    points one tile sees at it, and under a memory bound (MiB, else None) what the build held
    before the tiles, what its memory-mapped outputs add and the estimated peak."""

    tile_size: float
    most_seen: int
    max_memory_mb: float | None = None
    resident_mb: float | None = None
    outputs_mb: float | None = None
    estimated_peak_mb: float | None = None


@dataclass(frozen=True)
class BuildMemory:
    """What a build holds when the tiles start (MiB): ``resident`` now, ``peak`` so far (the
    map's own preparation), and ``outputs``, the memory-mapped feature arrays the tiles fill
    (their written pages count as resident)."""

    resident: float
    peak: float
    outputs: float


def tile_size_within(xy: np.ndarray, config: IndexConfig, margin: float,
                     memory: BuildMemory) -> TileChoice:
    """The tile edge for (N, 2) level-0 points: ``config.tile_size`` without a memory bound;
    under ``config.max_memory_mb`` the largest edge of tile_size x 2^(-k/2), not below
    ``config.min_tile_size``, whose most populated tile is estimated to fit: what the build
    holds plus its outputs plus ``config.tile_kb_per_point`` per point the tile sees.

    Raises:
        UppnetError: the map's preparation already went past the bound, or not even the
            smallest edge fits (one line with the numbers).
    """
    def most_seen(size: float) -> int:
        return int(seen_counts(xy, make_tiles(xy, size, margin)).max(initial=0))

    bound = config.max_memory_mb
    if bound is None:
        return TileChoice(config.tile_size, most_seen(config.tile_size))
    if memory.peak > bound:
        raise UppnetError(f"--max-memory {bound:g} MiB cannot be met: preparing the whole map's "
                          f"levels already took {memory.peak:.0f} MiB")
    for size in _tile_ladder(config):
        seen = most_seen(size)
        estimate = memory.resident + memory.outputs + seen * config.tile_kb_per_point / 1024.0
        if estimate <= bound:
            return TileChoice(size, seen, bound, memory.resident, memory.outputs, estimate)
    raise UppnetError(f"--max-memory {bound:g} MiB cannot be met: the build holds "
                      f"{memory.resident + memory.outputs:.0f} MiB before the tiles, and even "
                      f"{size:.0f}-unit tiles (up to {seen} points each with the margin) need "
                      f"about {estimate:.0f} MiB")


def _tile_ladder(config: IndexConfig) -> list[float]:
    """The tile edges a memory bound may choose, largest first: ``tile_size`` (an unbounded one,
    then from the default 256), each next smaller by sqrt(2), down to ``min_tile_size``."""
    sizes = [config.tile_size] if math.isinf(config.tile_size) else []
    size = IndexConfig().tile_size if math.isinf(config.tile_size) else config.tile_size
    sizes.append(size)
    while size / math.sqrt(2.0) >= config.min_tile_size:
        size /= math.sqrt(2.0)
        sizes.append(size)
    return sizes


class _Writer:
    """Arrays of an index being built in a temporary folder beside ``path``."""

    def __init__(self, path: Path):
        self.path = path
        self.temporary = path.with_name(path.name + ".partial")
        if self.temporary.exists():
            shutil.rmtree(self.temporary)
        self.temporary.mkdir(parents=True)

    def save(self, name: str, array: np.ndarray) -> None:
        np.save(self.temporary / f"{name}.npy", np.ascontiguousarray(array))

    def memmap(self, name: str, shape: tuple, dtype) -> np.ndarray:
        return np.lib.format.open_memmap(self.temporary / f"{name}.npy", mode="w+", dtype=dtype,
                                         shape=shape)

    def open(self, name: str) -> np.ndarray:
        return np.load(self.temporary / f"{name}.npy", mmap_mode="r")

    def finish(self, meta: dict) -> None:
        (self.temporary / INDEX_FILE).write_text(json.dumps(meta, indent=1) + "\n")
        if self.path.exists():
            shutil.rmtree(self.path)
        self.temporary.rename(self.path)


def build_index(registrar, map_points: np.ndarray, path: str | Path,
                config: IndexConfig = IndexConfig(), source_sha256: str = "",
                scale: float = 1.0, level: bool = True, progress: bool = False,
                tile_runner=None) -> "MapIndex":
    """Build the index of ``map_points`` (N, 3) float (model units) with ``registrar``'s model
    and write it to ``path`` (module docstring). ``progress``: a tqdm bar over the tiles (on
    stderr). ``tile_runner``: who runs the backbone on the tiles (``_write_tile_features``;
    default this process, ``uppnet_runtime.ray_index`` a Ray cluster). Returns the MapIndex
    read back from ``path``.

    Raises:
        UppnetError: ``path`` exists and is not an index; the map is unusable.
    """
    path = Path(path)
    check_writable(path)
    started = time.perf_counter()
    model = registrar.config
    prepared = prepare_map_points(map_points, model, level)
    del map_points
    levels = subsample_levels(prepared.local, model.geometry.level_voxels)
    margin = config.margin_factor * receptive_field(model)
    try:                        # before anything is written
        choice = tile_size_within(levels[0][:, :2], config, margin,
                                  build_memory(levels, model))
    except UppnetError as exc:
        raise UppnetError(str(exc), path) from None
    writer = _Writer(path)
    _write_geometry(writer, levels, model, registrar.threads)
    built = _write_tile_features(writer, levels, registrar, choice.tile_size, margin, progress,
                                 tile_runner)
    _write_neighbor_features(writer, levels, model, config.feature_chunk)
    structure_low = _write_places(writer, levels[0], config.places)
    tilings = _write_tilings(writer, levels[-1], model, config)
    frame = prepared.frame
    meta = {"format": INDEX_FORMAT, "version": INDEX_VERSION,
            "model_fingerprint": registrar.fingerprint,
            "source_sha256": source_sha256, "points_sha256": prepared.points_sha256,
            "scale": float(scale), "levelled": levelling_key(level), "voxel": model.geometry.voxel,
            "origin": np.asarray(frame.origin, dtype=np.float64).tolist(),
            "rotation": np.asarray(frame.rotation, dtype=np.float64).tolist(),
            "config": config.to_dict(), "num_points": int(levels[0].shape[0]),
            "num_super_points": int(levels[-1].shape[0]), "tiles": built, "margin": margin,
            "num_places": int(writer.open("place_xy").shape[0]),
            "place_structure_low": np.asarray(structure_low, dtype=np.float64).tolist(),
            "tilings": tilings, "build_seconds": time.perf_counter() - started,
            "tile_choice": asdict(choice), "build_peak_rss_mb": peak_mb()}
    writer.finish(meta)
    return load_index(path)


def _write_geometry(writer: _Writer, levels: list, model: ModelConfig, threads: int) -> None:
    """The level-0 points, the super points, their groups and the points of each group."""
    grouping = group_points(levels[0], levels[-1], model.geometry.patch_size, workers=threads)
    writer.save("points", levels[0])
    writer.save("super_points", levels[-1])
    writer.save("patches", grouping.patches)
    writer.save("patch_mask", grouping.mask)
    writer.save("assignment", grouping.assignment)
    writer.save("assigned_order", np.argsort(grouping.assignment, kind="stable"))
    sizes = np.bincount(grouping.assignment, minlength=levels[-1].shape[0])
    writer.save("assigned_offsets", np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64))


@dataclass(frozen=True, eq=False)
class TileFeatures:
    """What one tile gives the index: the rows of the level-0 and super point arrays it owns
    (int64) and their backbone features and ICP normals (float32), row for row."""

    point_rows: np.ndarray
    point_features: np.ndarray
    normals: np.ndarray
    super_rows: np.ndarray
    super_features: np.ndarray


def tile_features(levels: list, tile: Tile, registrar) -> TileFeatures | None:
    """The backbone over the points ``tile`` sees (its square and margin, every level of
    ``levels``) and the ICP normals, kept for the points the tile owns; None for a tile that
    owns no point or sees an empty level. The same for any caller, in any order: the tiles own
    disjoint rows."""
    from uppnet_runtime.refine import map_normals

    model = registrar.config
    level_xy = [level[:, :2] for level in levels]
    owned_points = tile.owns(level_xy[0])
    if not owned_points.any():
        return None
    seen = [np.flatnonzero(tile.sees(xy)) for xy in level_xy]
    if any(indices.size == 0 for indices in seen):
        return None
    pyramid = pyramid_from_levels(tuple(levels[l][seen[l]] for l in range(len(levels))),
                                  model, workers=registrar.threads)
    tile_points, tile_super = registrar.blocks.backbone(pyramid)
    keep0 = owned_points[seen[0]]
    keep_super = tile.owns(level_xy[-1][seen[-1]])
    normals = map_normals(pyramid.points[0], model, registrar.icp)[keep0]
    return TileFeatures(point_rows=seen[0][keep0], point_features=tile_points[keep0],
                        normals=normals, super_rows=seen[-1][keep_super],
                        super_features=tile_super[keep_super])


def local_tiles(registrar):
    """The tile runner of one process: ``tile_features`` of each tile in turn, with
    ``registrar``'s blocks."""
    def run(levels: list, tiles: list[Tile]):
        return (tile_features(levels, tile, registrar) for tile in tiles)
    return run


def _write_tile_features(writer: _Writer, levels: list, registrar, tile_size: float,
                         margin: float, progress: bool, tile_runner=None) -> int:
    """The backbone's features and the ICP normals, tile by tile (module docstring), by
    ``tile_runner(levels, tiles)``: an iterable of one TileFeatures (or None) per tile, in any
    order (default ``local_tiles``); returns the number of tiles built."""
    from tqdm import tqdm

    network = registrar.config.network
    num_points, num_super = levels[0].shape[0], levels[-1].shape[0]
    point_features = writer.memmap("point_features", (num_points, network.point_dim), np.float32)
    super_features = writer.memmap("super_features", (num_super, network.super_dim), np.float32)
    normals = writer.memmap("normals", (num_points, 3), np.float32)
    tiles = make_tiles(levels[0][:, :2], tile_size, margin)
    runner = local_tiles(registrar) if tile_runner is None else tile_runner
    built = 0
    for features in tqdm(runner(levels, tiles), total=len(tiles), desc="uppnet-index",
                         unit="tile", disable=not progress, dynamic_ncols=True):
        if features is None:
            continue
        point_features[features.point_rows] = features.point_features
        super_features[features.super_rows] = features.super_features
        normals[features.point_rows] = features.normals
        built += 1
        del features
    point_features.flush(), super_features.flush(), normals.flush()
    return built


def _write_neighbor_features(writer: _Writer, levels: list, model: ModelConfig,
                             chunk: int) -> None:
    """The point features max-pooled over each super point's group, ``chunk`` groups at a time."""
    num_points, num_super = levels[0].shape[0], levels[-1].shape[0]
    point_features = writer.open("point_features")
    patches, patch_mask = writer.open("patches"), writer.open("patch_mask")
    pooled = writer.memmap("neighbor_features", (num_super, model.network.point_dim), np.float32)
    for start in range(0, num_super, chunk):
        rows = slice(start, start + chunk)
        block_patches = np.asarray(patches[rows])
        used = np.unique(block_patches[block_patches < num_points])
        local = np.searchsorted(used, np.minimum(block_patches, num_points))
        local = np.where(block_patches < num_points, local, used.size)
        pooled[rows] = neighbor_features(np.asarray(point_features[used]), local,
                                         np.asarray(patch_mask[rows]))
    pooled.flush()


def _write_places(writer: _Writer, points: np.ndarray, places: PlaceConfig) -> np.ndarray:
    """The map's places (``map_places``); returns the structure raster's low corner."""
    place_xy, place_descriptors, place_structure, structure_low = map_places(points, places)
    writer.save("place_xy", place_xy)
    writer.save("place_descriptors", place_descriptors)
    writer.save("place_structure", place_structure)
    return structure_low


def _write_tilings(writer: _Writer, super_points: np.ndarray, model: ModelConfig,
                   config: IndexConfig) -> list[dict]:
    """The stored tilings (one per half-size) and their submap descriptors."""
    num_super = super_points.shape[0]
    super_features = writer.open("super_features")
    tilings = []
    for number, half_size in enumerate(config.half_sizes):
        submaps = tile_at_half_size(super_points, half_size, model.matching.submap_overlap)
        descriptors = np.stack([
            descriptor_of(np.asarray(super_features[row[row < num_super]]), config.retrieval)
            for row in submaps.members])
        writer.save(f"tiling_{number}_centers", submaps.centers)
        writer.save(f"tiling_{number}_members", submaps.members)
        writer.save(f"tiling_{number}_descriptors", descriptors.astype(np.float32))
        tilings.append({"half_size": float(half_size), "submaps": submaps.num_submaps,
                        "max_members": submaps.max_members})
    return tilings
