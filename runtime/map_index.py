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

Build (``uppnet_runtime.index_build.build_index``): the map's voxel levels and groups are
computed once for the whole map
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
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.grouping import Grouping
from uppnet_runtime.local_frame import LocalFrame, levelling_key
from uppnet_runtime.map_cache import MapCache
from uppnet_runtime.prepared_cloud import CloudFeatures, PreparedCloud
from uppnet_runtime.pyramid import Pyramid
from uppnet_runtime.place_ranking import MapPlaces
from uppnet_runtime.places import PlaceConfig, QueryPlace, query_place_descriptor
from uppnet_runtime.retrieval import RetrievalConfig, descriptor_of, rank_by_descriptor
from uppnet_runtime.submaps import Submaps, query_half_size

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
    places: the top-down place settings of the retrieval.
    max_memory_mb: a bound (MiB) on the build's resident memory while the backbone runs on
        the tiles (``uppnet-index --max-memory``), or None. The tile edge then shrinks from
        ``tile_size`` by steps of sqrt(2), not below ``min_tile_size``, until the most populated
        tile (with its margin) is estimated to fit beside what the build holds already and the
        feature arrays it fills (``uppnet_runtime.index_build.tile_size_within``).
    tile_kb_per_point: the estimate's backbone transient per level-0 point a tile sees (KiB;
        measured, docs/design.md "Measurements behind runtime defaults").
    min_tile_size: the smallest tile edge ``max_memory_mb`` may choose (model units).
    small_scan_topn: the top N of an index at a ladder factor above 1 (``at_factor``), which
        only small scans reach: their right submap ranks lower (10-15 m crops, 24 per row:
        within the first 3 for 2-17, within 9 for 9-20; results/short_range/dense_ranking-*),
        so it keeps the search's budget of 9 (the real 10 m crops through such an index: 2 of
        6 accepted and right with 3, ``results/short_range/radius-index-real-top3``).
    """

    tile_size: float = 256.0
    margin_factor: float = 1.0
    half_sizes: tuple[float, ...] = (35.0, 50.0, 70.0, 100.0, 140.0)
    feature_chunk: int = 5000
    retrieval: RetrievalConfig = field(default_factory=RetrievalConfig)
    places: PlaceConfig = field(default_factory=PlaceConfig)
    small_scan_topn: int = 9
    max_memory_mb: float | None = None
    tile_kb_per_point: float = 16.0
    min_tile_size: float = 32.0

    def at_factor(self, factor: float) -> "IndexConfig":
        """The config of the index at scale-ladder ``factor`` (``uppnet-index --scales``). The
        scans that reach it are the small ones (their extent asks for ``factor``), so its
        tilings add half-sizes from the smallest divided by ``factor`` up to the smallest, in
        steps of 2^(1/4): a small scan's matching works best on submaps near its own half-size
        (on the real 10 m crop of ``tests/test_short_range.py`` a 17.5 tiling gave a wrong pose
        for the query's 19.5, a 20 tiling the right one), and its retrieval keeps
        ``small_scan_topn`` submaps."""
        if factor == 1.0:
            return self
        smallest = min(self.half_sizes)
        steps = int(math.ceil(4.0 * math.log2(factor) - 1e-9))
        finer = {round(smallest / factor * 2.0 ** (k / 4.0), 3) for k in range(steps)}
        retrieval = replace(self.retrieval, retrieval_topn=max(self.retrieval.retrieval_topn,
                                                               self.small_scan_topn))
        return replace(self, half_sizes=tuple(sorted({*self.half_sizes, *finer})),
                       retrieval=retrieval)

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
        built, wanted = levelling_key(self.meta["levelled"]), levelling_key(level)
        if float(self.meta["scale"]) != float(scale) or built != wanted:
            raise UppnetError(f"map index was built with scale {self.meta['scale']} and "
                              f"levelling '{built}', not {scale} and '{wanted}'", self.path)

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
                 sensor_xy: np.ndarray | None = None, method: str | None = None,
                 places: PlaceConfig | None = None) -> Retrieval:
        """The ``topn`` stored submaps (None: the config's ``retrieval_topn``) that best match
        the query (super features (Q', C), level-0 points (Q, 3) in its levelled frame, the
        sensor's x-y (2,) there; None: the centre of the points' x-y bounding box).
        ``method``: "places" or "features" (None: the config's). ``places``: the place
        settings of this query (None: the index's; they must share its raster)."""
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
            places = self.config.places if places is None else places
            query_place = query_place_descriptor(query_points, sensor_xy, places)
            similarity = self.places.submap_scores(query_place, tiling,
                                                   self.array("super_points"), places)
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
        super_ids = np.union1d(chosen_members[chosen_members < num_super],
                               self._covering_super_ids(tiling.centers[retrieval.retrieved],
                                                        tiling.half_size,
                                                        retrieval.query_half_size))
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

    def _covering_super_ids(self, centers: np.ndarray, half_size: float,
                            query_half_size: float) -> np.ndarray:
        """(K,) int64 ids of the super points within the query's own half-size plus half the
        tiling's (Chebyshev, x-y: a scan centred anywhere in a submap's core) of the retrieved
        submaps' centres (N, 2), when that reaches past the submap's own square: the cut then
        holds all the map such a scan can see, for the ICP and the verification (nothing more
        when the submap itself holds the scan)."""
        reach = query_half_size + 0.5 * half_size        # a scan centred anywhere in the core
        if reach <= half_size or centers.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        xy = np.asarray(self.array("super_points")[:, :2], dtype=np.float64)
        near = np.zeros(xy.shape[0], dtype=bool)
        for centre in np.asarray(centers, dtype=np.float64):
            near |= np.max(np.abs(xy - centre), axis=1) <= reach
        return np.flatnonzero(near).astype(np.int64)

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
                        frame=self.frame, levelled=levelling_key(self.meta["levelled"]),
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
