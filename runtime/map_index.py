"""The prepared map index: everything about a map that does not depend on the query, built once
in tiles and read back memory-mapped, so that a query touches only the submaps it retrieves.

An index is a folder (``map.uppidx``) of ``.npy`` arrays and one ``index.json``:

    index.json        format "uppnet-map-index", version INDEX_VERSION, the model's
                      Manifest.fingerprint(), the map file's sha256, the scale and levelling it
                      was built with, the map's LocalFrame, the IndexConfig, the tilings, the
                      build's tiles and seconds
    points.npy        (N_0, 3) float32 level-0 points (the map's local frame)
    super_points.npy  (M, 3) float32 super points
    point_features    (N_0, point_dim) float32   super_features  (M, super_dim) float32
    neighbor_features (M, point_dim) float32     normals         (N_0, 3) float32 (ICP)
    patches, patch_mask (M, P) int64 / bool      assignment (N_0,) int64
    assigned_order (N_0,) int64, assigned_offsets (M + 1,) int64: the level-0 points of super
                      point m are points[assigned_order[offsets[m]:offsets[m + 1]]]
    tiling_<i>_centers (S_i, 2) float64, tiling_<i>_members (S_i, K_i) int64 (padded with M),
    tiling_<i>_descriptors (S_i, D) float32: the submaps at the i-th stored half-size and their
                      query-independent descriptors (uppnet_runtime.retrieval)
    place_xy (P, 2) float64, place_descriptors (P, R, S) bool: the candidate places and their
                      polar descriptors; place_structure (H, W) bool: the top-down structure
                      raster they come from (corner "place_structure_low" in index.json)

Build (``build_index``): the map's voxel levels and groups are computed once for the whole map
(voxel subsampling and nearest-super-point grouping are cheap and exact); the backbone and the
ICP normals, the expensive and memory-hungry part (32 neighbours per point and level, 64-256
features per point), run tile by tile: a tile is a ``tile_size`` square of the x-y plane plus a
margin of the backbone's receptive field (``receptive_field``), and only the tile's own points
(those inside the square) keep their features, written into memory-mapped arrays. KPConv
neighbourhoods of the kept points are then identical to the whole map's; what still differs is
GroupNorm, whose statistics run over all points of the cloud the network sees (a tile instead of
the whole map): ``tests/test_map_index.py`` measures and bounds the difference.

Query (``MapIndex.local_map``): the stored tiling whose half-size is nearest the query's (log
ratio), the cosine similarity of the query's descriptor with every stored submap descriptor, the
``retrieval_topn`` best; the map cut to the super points of those submaps (and their level-0
points and normals) becomes a small MapCache on which the paper's cross-attention proposal,
matching, RANSAC, ICP and verification run as before.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.grouping import Grouping, group_points
from uppnet_runtime.local_frame import LocalFrame
from uppnet_runtime.map_cache import MapCache, prepare_map_points
from uppnet_runtime.prepared_cloud import CloudFeatures, PreparedCloud, neighbor_features
from uppnet_runtime.pyramid import Pyramid, pyramid_from_levels
from uppnet_runtime.place_ranking import MapPlaces
from uppnet_runtime.places import PlaceConfig, QueryPlace, map_places, query_place_descriptor
from uppnet_runtime.retrieval import RetrievalConfig, descriptor_of, rank_by_descriptor
from uppnet_runtime.subsample import subsample_levels
from uppnet_runtime.submaps import Submaps, query_half_size, tile_at_half_size

INDEX_FORMAT = "uppnet-map-index"
INDEX_VERSION = 2
INDEX_FILE = "index.json"
INDEX_SUFFIX = ".uppidx"


@dataclass(frozen=True)
class IndexConfig:
    """How an index is built.

    tile_size: edge (m, model units) of the square tiles the backbone runs on; inf = the whole
        map at once (the MapCache's computation).
    margin_factor: the tile margin as a multiple of ``receptive_field`` (1 = the whole field).
    half_sizes: the submap half-sizes v (m) whose tilings are stored; a query uses the nearest
        (a raw HDL-64E scan at the 0.9 quantile gives v ~ 70-100 m, a 50 m crop ~ 40 m; the
        paper sizes submaps by the query, so the stored sizes bracket the queries met).
    feature_chunk: super points per chunk when pooling neighbour features.
    retrieval: the descriptor and the top N (uppnet_runtime.retrieval.RetrievalConfig).
    """

    tile_size: float = 256.0
    margin_factor: float = 1.0
    half_sizes: tuple[float, ...] = (35.0, 50.0, 70.0, 100.0, 140.0)
    feature_chunk: int = 20000
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    places: PlaceConfig = field(default_factory=PlaceConfig)

    def to_dict(self) -> dict:
        values = asdict(self)
        values["half_sizes"] = list(self.half_sizes)
        values["tile_size"] = None if math.isinf(self.tile_size) else self.tile_size
        return values

    @classmethod
    def from_dict(cls, values: dict) -> "IndexConfig":
        values = dict(values)
        values["half_sizes"] = tuple(float(v) for v in values["half_sizes"])
        tile = values["tile_size"]
        values["tile_size"] = math.inf if tile is None else float(tile)
        values["retrieval"] = RetrievalConfig(**values["retrieval"])
        values["places"] = PlaceConfig(**values["places"])
        return cls(**values)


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


# --- the folder ---------------------------------------------------------------------------------
def is_index_folder(path: Path) -> bool:
    """True when ``path`` is a folder with an ``index.json`` of this format (any version)."""
    meta = path / INDEX_FILE
    if not (path.is_dir() and meta.is_file()):
        return False
    try:
        return json.loads(meta.read_text()).get("format") == INDEX_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def check_writable(path: Path) -> None:
    """Refuse to write an index over anything that is not an index (one line naming it)."""
    if path.exists() and not is_index_folder(path):
        raise UppnetError("exists and is not a map index; not overwriting it", path)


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
                scale: float = 1.0, level: bool = True, progress: bool = False) -> "MapIndex":
    """Build the index of ``map_points`` (N, 3) float (model units) with ``registrar``'s model
    and write it to ``path`` (module docstring). ``progress``: a tqdm bar over the tiles (on
    stderr). Returns the MapIndex read back from ``path``.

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
    writer = _Writer(path)
    _write_geometry(writer, levels, model, registrar.threads)
    margin = config.margin_factor * receptive_field(model)
    built = _write_tile_features(writer, levels, registrar, config.tile_size, margin, progress)
    _write_neighbor_features(writer, levels, model, config.feature_chunk)
    structure_low = _write_places(writer, levels[0], config.places)
    tilings = _write_tilings(writer, levels[-1], model, config)
    frame = prepared.frame
    meta = {"format": INDEX_FORMAT, "version": INDEX_VERSION,
            "model_fingerprint": registrar.fingerprint,
            "source_sha256": source_sha256, "points_sha256": prepared.points_sha256,
            "scale": float(scale), "levelled": bool(level), "voxel": model.geometry.voxel,
            "origin": np.asarray(frame.origin, dtype=np.float64).tolist(),
            "rotation": np.asarray(frame.rotation, dtype=np.float64).tolist(),
            "config": config.to_dict(), "num_points": int(levels[0].shape[0]),
            "num_super_points": int(levels[-1].shape[0]), "tiles": built, "margin": margin,
            "num_places": int(writer.open("place_xy").shape[0]),
            "place_structure_low": np.asarray(structure_low, dtype=np.float64).tolist(),
            "tilings": tilings, "build_seconds": time.perf_counter() - started}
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


def _write_tile_features(writer: _Writer, levels: list, registrar, tile_size: float,
                         margin: float, progress: bool) -> int:
    """The backbone's features and the ICP normals, tile by tile (module docstring); returns
    the number of tiles built."""
    from tqdm import tqdm

    from uppnet_runtime.refine import map_normals

    model, network = registrar.config, registrar.config.network
    num_points, num_super = levels[0].shape[0], levels[-1].shape[0]
    point_features = writer.memmap("point_features", (num_points, network.point_dim), np.float32)
    super_features = writer.memmap("super_features", (num_super, network.super_dim), np.float32)
    normals = writer.memmap("normals", (num_points, 3), np.float32)
    level_xy = [level[:, :2] for level in levels]
    built = 0
    for tile in tqdm(make_tiles(level_xy[0], tile_size, margin), desc="uppnet-index",
                     unit="tile", disable=not progress, dynamic_ncols=True):
        owned_points = tile.owns(level_xy[0])
        if not owned_points.any():
            continue
        seen = [np.flatnonzero(tile.sees(xy)) for xy in level_xy]
        if any(indices.size == 0 for indices in seen):
            continue
        pyramid = pyramid_from_levels(tuple(levels[l][seen[l]] for l in range(len(levels))),
                                      model, workers=registrar.threads)
        tile_points, tile_super = registrar.blocks.backbone(pyramid)
        keep0 = owned_points[seen[0]]
        point_features[seen[0][keep0]] = tile_points[keep0]
        keep_super = tile.owns(level_xy[-1][seen[-1]])
        super_features[seen[-1][keep_super]] = tile_super[keep_super]
        normals[seen[0][keep0]] = map_normals(pyramid.points[0], model, registrar.icp)[keep0]
        built += 1
        del pyramid, tile_points, tile_super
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


# --- reading and querying -----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Retrieval:
    """What the retrieval chose for one query.

    half_size: the stored tiling's v. tiling: its number. retrieved: (N,) int64 submap indices
    of that tiling, best first. similarities: (N,) float32 cosine similarities. query_half_size:
    the query's own v. scores: (S,) float32 the similarity of every submap of the tiling.
    query_place: the query seen from above (``method="places"``; None for "features").
    """

    half_size: float
    tiling: int
    retrieved: np.ndarray
    similarities: np.ndarray
    query_half_size: float
    scores: np.ndarray
    query_place: QueryPlace | None = None


@dataclass(frozen=True, eq=False)
class LocalMap:
    """The map cut to the retrieved submaps.

    cache: a MapCache of the cut (its cloud's super points are ``super_ids`` of the index, its
    level-0 points ``point_ids``), in the index's local frame. submaps: the N retrieved submaps
    with members renumbered into the cut. retrieval: the Retrieval.
    """

    cache: MapCache
    submaps: Submaps
    retrieval: Retrieval
    super_ids: np.ndarray
    point_ids: np.ndarray


class MapIndex:
    """A map index read back from its folder, arrays memory-mapped (module docstring)."""

    def __init__(self, path: Path, meta: dict):
        self.path = path
        self.meta = meta
        self.config = IndexConfig.from_dict(meta["config"])
        self.frame = LocalFrame(np.asarray(meta["origin"], dtype=np.float64),
                                np.asarray(meta["rotation"], dtype=np.float64))
        self.arrays: dict[str, np.ndarray] = {}

    def array(self, name: str) -> np.ndarray:
        """The memory-mapped array ``name`` (read on first use)."""
        if name not in self.arrays:
            file = self.path / f"{name}.npy"
            try:
                self.arrays[name] = np.load(file, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError):
                raise UppnetError(f"map index lacks or cannot read {file.name}",
                                  self.path) from None
        return self.arrays[name]

    @property
    def model_fingerprint(self) -> str:
        return str(self.meta["model_fingerprint"])

    @property
    def source_sha256(self) -> str:
        return str(self.meta["source_sha256"])

    @property
    def half_sizes(self) -> tuple[float, ...]:
        return tuple(float(t["half_size"]) for t in self.meta["tilings"])

    def check_matches(self, fingerprint: str, source_sha256: str | None, scale: float,
                      level: bool) -> None:
        """Refuse (one line naming the index) an index of another model, map file, scale or
        levelling."""
        if self.model_fingerprint != fingerprint:
            raise UppnetError("map index was built by another model (fingerprint "
                              f"{self.model_fingerprint[:12]}); rebuild it with uppnet-index",
                              self.path)
        if source_sha256 is not None and self.source_sha256 != source_sha256:
            raise UppnetError("map index was built from another map file (sha256 "
                              f"{self.source_sha256[:12]}); rebuild it with uppnet-index",
                              self.path)
        if float(self.meta["scale"]) != float(scale) or bool(self.meta["levelled"]) != bool(level):
            raise UppnetError(f"map index was built with scale {self.meta['scale']} and "
                              f"levelling {self.meta['levelled']}, not {scale} and {level}",
                              self.path)

    def tiling(self, number: int) -> Submaps:
        """The stored tiling ``number`` (members index the index's super points)."""
        members = np.asarray(self.array(f"tiling_{number}_members"))
        return Submaps(centers=np.asarray(self.array(f"tiling_{number}_centers")),
                       half_size=self.half_sizes[number], members=members,
                       mask=members < int(self.meta["num_super_points"]))

    def choose_tiling(self, half_size: float) -> int:
        """The stored tiling whose v is nearest ``half_size`` in log ratio."""
        ratios = [abs(math.log(v / half_size)) for v in self.half_sizes]
        return int(np.argmin(ratios))

    @cached_property
    def places(self) -> MapPlaces:
        """The stored places and structure raster (memory-mapped; the index's local frame;
        one object per open index, so its padded raster is made once)."""
        return MapPlaces(xy=np.asarray(self.array("place_xy")),
                         descriptors=self.array("place_descriptors"),
                         structure=self.array("place_structure"),
                         low=np.asarray(self.meta["place_structure_low"]))

    def retrieve(self, query_super_features: np.ndarray, query_points: np.ndarray,
                 extent_quantile: float, topn: int | None = None,
                 sensor_xy: np.ndarray | None = None, method: str | None = None) -> Retrieval:
        """The ``topn`` stored submaps (None: the config's ``retrieval_topn``) that best match
        the query (super features (Q', C), level-0 points (Q, 3) in its levelled frame, the
        sensor's x-y (2,) there; None: the centre of the points' x-y bounding box).
        ``method``: "places" or "features" (None: the config's)."""
        own = query_half_size(query_points, extent_quantile)
        number = self.choose_tiling(own)
        retrieval = self.config.retrieval
        method = retrieval.method if method is None else method
        topn = retrieval.retrieval_topn if topn is None else int(topn)
        if topn < 1:
            raise UppnetError(f"retrieval_topn must be >= 1, got {topn}")
        query_place = None
        if method == "features":
            query = descriptor_of(np.asarray(query_super_features, dtype=np.float32), retrieval)
            similarity = rank_by_descriptor(
                np.asarray(self.array(f"tiling_{number}_descriptors")), query)[1]
        else:
            xy = np.asarray(query_points[:, :2], dtype=np.float64)
            if sensor_xy is None:
                sensor_xy = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
            tiling = self.tiling(number)
            query_place = query_place_descriptor(query_points, sensor_xy, self.config.places)
            similarity = self.places.submap_scores(query_place, tiling,
                                                   self.array("super_points"),
                                                   self.config.places)
        order = np.argsort(-similarity, kind="stable").astype(np.int64)
        return Retrieval(half_size=self.half_sizes[number], tiling=number,
                         retrieved=order[:topn], similarities=similarity[order[:topn]],
                         query_half_size=own, scores=similarity, query_place=query_place)

    def points_of(self, super_ids: np.ndarray) -> np.ndarray:
        """(N',) int64 ascending ids of the level-0 points assigned to the super points
        ``super_ids`` (ascending, unique)."""
        offsets, order = self.array("assigned_offsets"), self.array("assigned_order")
        starts, ends = np.asarray(offsets[super_ids]), np.asarray(offsets[super_ids + 1])
        if starts.size == 0:
            return np.zeros(0, dtype=np.int64)
        return np.sort(np.concatenate([np.asarray(order[s:e]) for s, e in zip(starts, ends)]))

    def local_map(self, retrieval: Retrieval) -> LocalMap:
        """The map cut to the retrieved submaps' super points (``LocalMap``)."""
        num_super, num_points = int(self.meta["num_super_points"]), int(self.meta["num_points"])
        tiling = self.tiling(retrieval.tiling)
        chosen_members = tiling.members[retrieval.retrieved]
        super_ids = np.unique(chosen_members[chosen_members < num_super])
        point_ids = self.points_of(super_ids)
        patches = np.asarray(self.array("patches")[super_ids])
        patch_mask = np.asarray(self.array("patch_mask")[super_ids])
        local_patches = np.searchsorted(point_ids, np.minimum(patches, num_points - 1))
        local_patches = np.where(patch_mask, local_patches, point_ids.size).astype(np.int64)
        assignment = np.searchsorted(super_ids, np.asarray(self.array("assignment")[point_ids]))
        cache = self._cache_of(point_ids, super_ids, assignment.astype(np.int64),
                               local_patches, patch_mask)
        members = np.searchsorted(super_ids, np.minimum(chosen_members, num_super - 1))
        mask = chosen_members < num_super
        members = np.where(mask, members, super_ids.size).astype(np.int64)
        width = int(mask.sum(axis=1).max())
        submaps = Submaps(centers=tiling.centers[retrieval.retrieved], half_size=tiling.half_size,
                          members=members[:, :width], mask=mask[:, :width])
        return LocalMap(cache=cache, submaps=submaps, retrieval=retrieval, super_ids=super_ids,
                        point_ids=point_ids)

    def whole_cache(self) -> MapCache:
        """The whole map as a MapCache (features only, no KPConv neighbours; for tests and for
        comparing with the untiled pipeline: reads every array)."""
        return self._cache_of(slice(None), slice(None), np.asarray(self.array("assignment")),
                              np.asarray(self.array("patches")),
                              np.asarray(self.array("patch_mask")))

    def _cache_of(self, point_ids, super_ids, assignment: np.ndarray, patches: np.ndarray,
                  patch_mask: np.ndarray) -> MapCache:
        """The MapCache of the stored points ``point_ids`` and super points ``super_ids``
        (index arrays or slices) with their groups (``patches`` indexing the chosen points)."""
        def rows(name, ids):
            return np.asarray(self.array(name)[ids])

        points, super_points = rows("points", point_ids), rows("super_points", super_ids)
        cloud = PreparedCloud(
            pyramid=_points_only_pyramid(points, super_points),
            grouping=Grouping(assignment=assignment, patches=patches, mask=patch_mask),
            features=CloudFeatures(point_features=rows("point_features", point_ids),
                                   super_features=rows("super_features", super_ids),
                                   neighbor_features=rows("neighbor_features", super_ids)))
        return MapCache(cloud=cloud, normals=rows("normals", point_ids),
                        model_fingerprint=self.model_fingerprint,
                        points_sha256=str(self.meta["points_sha256"]),
                        source_sha256=self.source_sha256, scale=float(self.meta["scale"]),
                        frame=self.frame, levelled=bool(self.meta["levelled"]),
                        voxel=float(self.meta["voxel"]))

    def size_bytes(self) -> int:
        """Bytes of the index folder's files."""
        return sum(file.stat().st_size for file in self.path.iterdir() if file.is_file())


def _points_only_pyramid(points: np.ndarray, super_points: np.ndarray) -> Pyramid:
    """A two-level Pyramid holding only the points matching needs (level 0 (N, 3) and the super
    points (M, 3)), with (N, 0) / (M, 0) neighbour and pool arrays and zero upsamples: the
    backbone has already run on the whole map."""
    return Pyramid(points=(points, super_points),
                   neighbors=(np.zeros((points.shape[0], 0), np.int64),
                              np.zeros((super_points.shape[0], 0), np.int64)),
                   pools=(np.zeros((super_points.shape[0], 0), np.int64),),
                   upsamples=(np.zeros(points.shape[0], np.int64),))


def load_index(path: str | Path) -> MapIndex:
    """Open a map index folder.

    Raises:
        UppnetError: missing, not an index, another format version, unreadable metadata.
    """
    path = Path(path)
    if not path.exists():
        raise UppnetError("map index not found", path)
    if not is_index_folder(path):
        raise UppnetError(f"not a map index (a folder with {INDEX_FILE} of format "
                          f"{INDEX_FORMAT!r})", path)
    meta = json.loads((path / INDEX_FILE).read_text())
    if meta.get("version") != INDEX_VERSION:
        raise UppnetError(f"map index version {meta.get('version')} is not supported (expects "
                          f"{INDEX_VERSION}); rebuild it with uppnet-index", path)
    try:
        return MapIndex(path, meta)
    except (KeyError, TypeError, ValueError) as exc:
        raise UppnetError(f"map index metadata is incomplete ({exc})", path) from None
