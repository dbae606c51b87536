"""Top-down place descriptors: where a scanner could stand on a map, and how well a query fits
there.

The map and the query are seen from above as a structure raster (``structure_raster``: a cell
holds structure when its points span a height, ground when it has points but no structure). A
place is a ground cell of the map on a regular grid (``map_places``); its polar descriptor
(``polar_descriptors``) marks the rings x sectors bins around it that hold structure. The query
gets the same descriptor around its sensor, split into structure and free ground
(``query_place_descriptor``, a ``QueryPlace``). ``place_scores`` scores every place for the
query, best over the sector shifts (the query's unknown yaw); ``align_places`` (``align_on`` on a
``PaddedRaster``) re-scores candidate places cell by cell on the map's raster, over small yaw
offsets and cell shifts, and gives each its yaw and sensor position. Everything is
parameterised by ``PlaceConfig``. The submaps' overlap under a place's pose is in
``uppnet_runtime.place_overlap``, the map's places and the submap ranking by them in
``uppnet_runtime.place_ranking``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uppnet_runtime.errors import UppnetError


@dataclass(frozen=True)
class PlaceConfig:
    """A training-free place descriptor (in the spirit of Scan Context) of the structure around
    a point of the ground plane, used to retrieve submaps by the places they contain.

    cell: edge (m) of the top-down raster. structure_extent: a cell holds structure when its
    points span at least this height (m): walls, poles, cars, trees, not the ground.
    rings / sectors / radius: the polar grid around a place (radius m); a bin is 1 when any of
    its cells holds structure. The default radius is about the range of the simulated HDL-64E,
    so that a place's descriptor covers what a scan taken there sees. place_stride: spacing (m)
    of the candidate places on the map; a place is kept where its own cell holds ground points
    but no structure (a road or an open space, where a scanner stands). free_weight: weight of
    the penalty for map structure in bins the query sees as free ground (``place_scores``).

    The polar bins are coarse (a sector widens with the distance from the place), so the
    ``aligned_places`` best places (0: none) are re-scored by ``align_places`` on the top-down
    raster itself: the query's structure and free-ground cells, turned by the place's polar yaw
    plus offsets out to ``align_yaw_reach_deg`` in steps of ``align_yaw_step_deg`` and moved by
    whole cells out to ``align_reach`` (m; half the place stride reaches every point between
    places). A submap then scores the best, over the aligned places, of the place's score times
    the overlap that the place's pose gives the submap: the smaller of the share of the query
    (``footprint_points`` of its points) it puts in the submap's square and the share of the
    submap's super points within ``overlap_reach`` (m; <= 0: the query's share alone) of those
    points, the benchmark's min(r_map, r_query) seen from above (``submap_overlap``). The
    query's share alone ties every submap that holds the whole scan; the map's share tells them
    apart. ``benchmarks/place_overlap_reach.py`` reruns the choice of ``overlap_reach`` on the
    benchmark's pairs.

    On a large map the polar score's best places may all be look-alikes: on a map of more than
    ``coarse_places`` places (0: never), that many polar-best places are first aligned coarsely,
    on every ``coarse_cell_stride``-th query cell, yaw steps of ``coarse_yaw_step_deg`` and
    shifts of ``coarse_shift_cells`` cells, and the ``aligned_places`` best of those get the
    full alignment. On small maps the coarse stage brought no gain, hence the size rule.

    An aligned place is also a coarse pose (``uppnet_runtime.place_pose``): when the learned
    rounds register nothing, the Registrar refines the ``pose_hypotheses`` best (0: none) by
    ICP, first out to ``pose_reach_voxels`` voxels (the alignment is good to about a cell and a
    yaw step), with the height from the ground within ``pose_height_radius`` (m) of both
    sensors, and matches the ``pose_submaps`` submaps under that pose again with the query
    turned to the place's yaw (0: not).

    A small query (the ``dense_radius_quantile`` share of its structure cells within
    ``dense_query_radius``, model units; 0: never) on a map raster of at most ``dense_max_cells`` cells skips the polar prefilter: its
    alignment score is computed at every cell and every ``dense_yaw_step_deg`` of yaw by FFT
    (``uppnet_runtime.place_search``), and the best local maxima are aligned instead. Only for
    scans processed at a scale-ladder factor up to ``dense_max_factor`` (``for_factor``): on
    20-30 m crops (factor 1) it put the right submap within the search's 9 tries for 85 of 96
    crops against 77 for the polar prefilter, on 10-15 m crops (factor 2, a raster of half
    the cell on the ground) for 48 against 54 (``scripts/compare_small_scan_ranking.py``, the
    validation and held-out industrial pairs, ``results/short_range/dense_ranking-*.json``).

    The measurements behind the defaults are in docs/design.md ("Measurements behind runtime
    defaults").
    """

    cell: float = 2.0
    structure_extent: float = 1.0
    rings: int = 16
    sectors: int = 60
    radius: float = 120.0
    place_stride: float = 8.0
    free_weight: float = 0.5
    aligned_places: int = 64
    align_reach: float = 4.0
    align_yaw_reach_deg: float = 4.0
    align_yaw_step_deg: float = 2.0
    footprint_points: int = 2000
    overlap_reach: float = 2.0
    coarse_places: int = 1024
    coarse_cell_stride: int = 2
    coarse_yaw_step_deg: float = 4.0
    coarse_shift_cells: int = 2
    pose_hypotheses: int = 1
    pose_submaps: int = 1
    pose_reach_voxels: float = 3.0
    pose_height_radius: float = 20.0
    dense_query_radius: float = 40.0
    dense_radius_quantile: float = 0.9
    dense_yaw_step_deg: float = 3.0
    dense_max_cells: int = 1_000_000
    dense_max_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.aligned_places < 0:
            raise UppnetError(f"aligned_places must be >= 0, got {self.aligned_places}")
        if self.align_reach < 0 or self.align_yaw_reach_deg < 0 or self.align_yaw_step_deg <= 0:
            raise UppnetError("align_reach and align_yaw_reach_deg must be >= 0 and "
                              "align_yaw_step_deg > 0")
        if self.coarse_places < 0 or self.coarse_cell_stride < 1 \
                or self.coarse_yaw_step_deg <= 0 or self.coarse_shift_cells < 1:
            raise UppnetError("coarse_places must be >= 0, coarse_cell_stride and "
                              "coarse_shift_cells >= 1, coarse_yaw_step_deg > 0")
        if self.dense_yaw_step_deg <= 0 or self.dense_max_cells < 0 \
                or not 0 < self.dense_radius_quantile <= 1:
            raise UppnetError("dense_yaw_step_deg must be > 0, dense_max_cells >= 0 and "
                              "dense_radius_quantile in (0, 1]")
        if self.pose_hypotheses < 0 or self.pose_submaps < 0 or self.pose_reach_voxels <= 0 \
                or self.pose_height_radius <= 0:
            raise UppnetError("pose_hypotheses and pose_submaps must be >= 0, "
                              "pose_reach_voxels and pose_height_radius > 0")

    @property
    def map_key(self) -> tuple:
        """The settings a map's places depend on (``map_places``): configs of equal key share
        them."""
        return (self.cell, self.structure_extent, self.rings, self.sectors, self.radius,
                self.place_stride)

    def for_factor(self, factor: float) -> "PlaceConfig":
        """These settings for a scan processed at scale-ladder ``factor``
        (``uppnet_runtime.scales``): the dense search only up to ``dense_max_factor``."""
        if factor <= self.dense_max_factor or self.dense_query_radius <= 0:
            return self
        return replace(self, dense_query_radius=0.0)

    def yaw_offsets(self) -> np.ndarray:
        """(Y,) float64 yaw offsets (rad) tried about each place's polar yaw."""
        steps = int(np.floor(self.align_yaw_reach_deg / self.align_yaw_step_deg + 1e-9))
        return np.deg2rad(np.arange(-steps, steps + 1) * self.align_yaw_step_deg)

    def shift_cells(self, step: int = 1) -> np.ndarray:
        """(T, 2) int64 raster offsets tried about each place (within ``align_reach``, every
        ``step``-th cell, always 0)."""
        reach = int(np.floor(self.align_reach / self.cell + 1e-9))
        steps = np.concatenate([-np.arange(step, reach + 1, step)[::-1],
                                np.arange(0, reach + 1, step)])
        di, dj = np.meshgrid(steps, steps, indexing="ij")
        return np.stack([di.ravel(), dj.ravel()], axis=1)


def structure_raster(points: np.ndarray, cell: float, extent: float,
                     low: np.ndarray | None = None, shape: tuple[int, int] | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Top-down raster of (N, 3) points: (structure (H, W) bool, ground (H, W) bool, low (2,)):
    a cell holds structure when its points span >= ``extent`` in z, ground when it has points
    but no structure. ``low``/``shape``: the raster's corner and size (default: the points')."""
    xy = np.asarray(points[:, :2], dtype=np.float64)
    low = xy.min(axis=0) if low is None else np.asarray(low, dtype=np.float64)
    cells = np.floor((xy - low) / cell).astype(np.int64)
    if shape is None:
        shape = tuple(int(v) for v in cells.max(axis=0) + 1)
    inside = np.all((cells >= 0) & (cells < shape), axis=1)
    flat = cells[inside, 0] * shape[1] + cells[inside, 1]
    z = np.asarray(points[inside, 2], dtype=np.float64)
    top = np.full(shape[0] * shape[1], -np.inf)
    bottom = np.full(shape[0] * shape[1], np.inf)
    np.maximum.at(top, flat, z)
    np.minimum.at(bottom, flat, z)
    occupied = np.isfinite(top)
    structure = occupied & (top - bottom >= extent)
    return (structure.reshape(shape), (occupied & ~structure).reshape(shape), low)


def _polar_offsets(config: PlaceConfig) -> tuple[np.ndarray, np.ndarray]:
    """Cell offsets (K, 2) within ``radius`` and their polar bin (K,) (ring * sectors + sector)."""
    reach = int(np.ceil(config.radius / config.cell))
    di, dj = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1), indexing="ij")
    dx, dy = di.ravel() * config.cell, dj.ravel() * config.cell
    distance = np.hypot(dx, dy)
    keep = (distance < config.radius) & (distance > 0)
    ring = (distance[keep] / config.radius * config.rings).astype(np.int64)
    angle = np.mod(np.arctan2(dy[keep], dx[keep]), 2 * np.pi)
    sector = np.minimum((angle / (2 * np.pi) * config.sectors).astype(np.int64), config.sectors - 1)
    return np.stack([di.ravel()[keep], dj.ravel()[keep]], axis=1), ring * config.sectors + sector


def polar_descriptors(structure: np.ndarray, centres: np.ndarray,
                      config: PlaceConfig = PlaceConfig(), chunk: int = 512) -> np.ndarray:
    """(P, rings, sectors) bool polar descriptors of raster cells ``centres`` (P, 2) int: a bin
    is set when any raster cell in it is (one gather of the cells within the radius per chunk
    of places, OR-reduced over the cells of each bin, which are contiguous after a sort)."""
    offsets, bins = _polar_offsets(config)
    order = np.argsort(bins, kind="stable")
    offsets, bins = offsets[order], bins[order]
    num_bins = config.rings * config.sectors
    starts = np.minimum(np.searchsorted(bins, np.arange(num_bins)), bins.size - 1)
    present = np.isin(np.arange(num_bins), bins)        # bins holding at least one cell
    shift = int(np.ceil(config.radius / config.cell)) + 1
    padded = np.pad(structure, shift)
    out = np.zeros((centres.shape[0], num_bins), dtype=bool)
    for start in range(0, centres.shape[0], chunk):
        block = centres[start:start + chunk] + shift
        values = padded[block[:, None, 0] + offsets[None, :, 0],
                        block[:, None, 1] + offsets[None, :, 1]]                  # (B, K)
        out[start:start + chunk] = np.logical_or.reduceat(values, starts, axis=1) & present
    return out.reshape(-1, config.rings, config.sectors)


def place_scores(map_descriptors: np.ndarray, query_structure: np.ndarray,
                 query_free: np.ndarray, free_weight: float, chunk: int = 8192
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(P,) float32 score of every map place (P, R, S) bool for the query's polar structure and
    free-ground bins (R, S) bool, best over the S sector shifts (the query's unknown yaw), and
    (P,) int64 the best shift k (the map sees the query turned by k 2 pi / S about the place):
    share of the query's structure bins that the place has too, minus ``free_weight`` x share of
    the query's free bins where the place has structure. A single scan sees less than the map
    (occlusion), so the score asks "is what the scan sees there", not "are the two equal".
    Places are scored ``chunk`` at a time (memory bounded for memory-mapped descriptors)."""
    sectors = query_structure.shape[1]
    seen = max(int(query_structure.sum()), 1)
    free = max(int(query_free.sum()), 1)
    shifted = np.stack(
        [np.roll(query_structure, shift, axis=1).reshape(-1) for shift in range(sectors)]
        + [np.roll(query_free, shift, axis=1).reshape(-1) for shift in range(sectors)],
        axis=1).astype(np.float32)                                          # (R S, 2 S)
    weights = np.concatenate([np.full(sectors, 1.0 / seen), np.full(sectors, -free_weight / free)])
    shifted *= weights.astype(np.float32)
    total = map_descriptors.shape[0]
    best = np.empty(total, dtype=np.float32)
    shifts = np.empty(total, dtype=np.int64)
    for start in range(0, total, chunk):
        block = np.asarray(map_descriptors[start:start + chunk]).reshape(
            -1, shifted.shape[0]).astype(np.float32)
        both = block @ shifted                                              # (chunk, 2 S)
        per_shift = both[:, :sectors] + both[:, sectors:]
        shifts[start:start + chunk] = per_shift.argmax(axis=1)
        best[start:start + chunk] = per_shift.max(axis=1)
    return best, shifts


@dataclass(frozen=True, eq=False)
class QueryPlace:
    """The query seen from above, around its sensor.

    seen / free: polar structure and free-ground bins (R, S) bool (``polar_descriptors``).
    structure_xy / free_xy: (K, 2) / (F, 2) float64 offsets from the sensor of the raster cells
    within the radius that hold structure / only ground (the input of ``align_places``).
    footprint_xy: (N, 2) float64 offsets from the sensor of an even subsample (at most
    ``PlaceConfig.footprint_points``) of the query's points (``submap_coverage``).
    sensor_xy: (2,) float64 the sensor in the query's levelled frame.
    """

    seen: np.ndarray
    free: np.ndarray
    structure_xy: np.ndarray
    free_xy: np.ndarray
    footprint_xy: np.ndarray
    sensor_xy: np.ndarray


def query_place_descriptor(points: np.ndarray, sensor_xy: np.ndarray,
                           config: PlaceConfig = PlaceConfig()) -> QueryPlace:
    """The query's ``QueryPlace`` around ``sensor_xy`` (2,) from its level-0 points (Q, 3), in
    the query's levelled frame."""
    reach = int(np.ceil(config.radius / config.cell)) + 1
    low = np.asarray(sensor_xy, dtype=np.float64) - (reach + 0.5) * config.cell
    structure, ground, _ = structure_raster(points, config.cell, config.structure_extent, low,
                                            (2 * reach + 1, 2 * reach + 1))
    centre = np.array([[reach, reach]])
    seen = polar_descriptors(structure, centre, config)[0]
    free = polar_descriptors(ground, centre, config)[0] & ~seen

    def offsets(cells: np.ndarray) -> np.ndarray:
        xy = (np.argwhere(cells) - reach).astype(np.float64) * config.cell
        return xy[np.hypot(xy[:, 0], xy[:, 1]) < config.radius]

    xy = np.asarray(points[:, :2], dtype=np.float64) - np.asarray(sensor_xy, dtype=np.float64)
    stride = max(1, int(np.ceil(xy.shape[0] / max(config.footprint_points, 1))))
    return QueryPlace(seen=seen, free=free, structure_xy=offsets(structure),
                      free_xy=offsets(ground), footprint_xy=xy[::stride],
                      sensor_xy=np.asarray(sensor_xy, dtype=np.float64).copy())


@dataclass(frozen=True, eq=False)
class PaddedRaster:
    """A structure raster grown by ``pad`` cells of no structure on every side, flattened, so
    that ``align_places`` looks cells up without a bounds test: flat (H' W',) bool, stride W',
    origin (2,) float64 the padded raster's corner, limit (2,) the largest row and column."""

    flat: np.ndarray
    stride: int
    origin: np.ndarray
    limit: np.ndarray

    @classmethod
    def of(cls, structure: np.ndarray, low: np.ndarray,
           config: PlaceConfig = PlaceConfig()) -> "PaddedRaster":
        """Pad (H, W) ``structure`` (corner ``low``) by the query's reach (``config.radius``:
        no query cell lies farther from its sensor) plus the alignment's shifts."""
        pad = int(np.ceil(config.radius / config.cell)) + \
            int(np.floor(config.align_reach / config.cell + 1e-9)) + 2
        height, width = structure.shape
        padded = np.zeros((height + 2 * pad, width + 2 * pad), dtype=bool)
        padded[pad:pad + height, pad:pad + width] = np.asarray(structure, dtype=bool)
        return cls(flat=padded.ravel(), stride=padded.shape[1],
                   origin=np.asarray(low, dtype=np.float64) - pad * config.cell,
                   limit=np.array([padded.shape[0] - 1, padded.shape[1] - 1]))


def align_places(structure: np.ndarray, low: np.ndarray, places_xy: np.ndarray,
                 yaws: np.ndarray, query: QueryPlace, config: PlaceConfig = PlaceConfig()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-score candidate places on the map's top-down structure raster (H, W) bool (corner
    ``low`` (2,), cell ``config.cell``).

    Each candidate (``places_xy`` (M, 2), polar yaw ``yaws`` (M,) rad) is tried at the yaw
    offsets and cell shifts of ``config``; a pose's score is the share of the query's structure
    cells that land on map structure minus ``free_weight`` x the share of its free-ground cells
    that do (the polar score's two terms, cell by cell). Returns the best score (M,) float32 and
    its yaw (M,) float64 and sensor x-y (M, 2) float64 in the map's frame.
    """
    return align_on(PaddedRaster.of(structure, low, config), places_xy, yaws, query, config)


def align_on(raster: PaddedRaster, places_xy: np.ndarray, yaws: np.ndarray, query: QueryPlace,
             config: PlaceConfig = PlaceConfig(), shift_step: int = 1
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``align_places`` on a raster padded once (``PaddedRaster.of``; ``MapPlaces`` keeps it),
    with shifts every ``shift_step``-th cell."""
    places_xy = np.asarray(places_xy, dtype=np.float64).reshape(-1, 2)
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    count = places_xy.shape[0]
    best = np.full(count, -np.inf, dtype=np.float32)
    best_yaw, best_xy = yaws.copy(), places_xy.copy()
    if count == 0 or query.structure_xy.shape[0] == 0:
        return best, best_yaw, best_xy
    offsets, shifts = config.yaw_offsets(), config.shift_cells(shift_step)
    flat, stride = raster.flat, raster.stride
    shift_flat = (shifts[:, 0] * stride + shifts[:, 1]).astype(np.int64)     # (T,)
    terms = [(query.structure_xy, 1.0 / query.structure_xy.shape[0])]
    if query.free_xy.shape[0] and config.free_weight:
        terms.append((query.free_xy, -config.free_weight / query.free_xy.shape[0]))
    for m in range(count):
        angles = yaws[m] + offsets                                          # (Y,)
        cos, sin = np.cos(angles)[:, None], np.sin(angles)[:, None]
        corner = (places_xy[m] - raster.origin) / config.cell
        score = np.zeros((angles.size, shifts.shape[0]), dtype=np.float64)  # (Y, T)
        for cells_xy, weight in terms:
            u, v = cells_xy[None, :, 0] / config.cell, cells_xy[None, :, 1] / config.cell
            i = np.floor(cos * u - sin * v + corner[0]).astype(np.int64)    # (Y, K)
            j = np.floor(sin * u + cos * v + corner[1]).astype(np.int64)
            # a candidate outside the raster (a pose far off the map) may reach past the
            # padding: clip those cells onto its outermost ring, which holds no structure
            np.clip(i, 0, raster.limit[0], out=i)
            np.clip(j, 0, raster.limit[1], out=j)
            base = i * stride + j
            hits = flat[np.clip(base[:, None, :] + shift_flat[None, :, None], 0,
                                flat.size - 1)]                             # (Y, T, K)
            score += weight * hits.sum(axis=2)
        y_best, t_best = np.unravel_index(int(np.argmax(score)), score.shape)
        best[m] = score[y_best, t_best]
        best_yaw[m] = angles[y_best]
        best_xy[m] = places_xy[m] + shifts[t_best] * config.cell
    return best, best_yaw, best_xy


def map_places(points: np.ndarray, config: PlaceConfig = PlaceConfig()
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The map's places and their descriptors: (P, 2) float64 x-y, (P, R, S) bool, and the
    structure raster (H, W) bool they come from with its corner (2,) float64 (the input of
    ``align_places``), from its level-0 points (N, 3) in the map's levelled frame."""
    structure, ground, low = structure_raster(points, config.cell, config.structure_extent)
    step = max(1, int(round(config.place_stride / config.cell)))
    rows, cols = np.meshgrid(np.arange(0, structure.shape[0], step),
                             np.arange(0, structure.shape[1], step), indexing="ij")
    cells = np.stack([rows.ravel(), cols.ravel()], axis=1)
    cells = cells[ground[cells[:, 0], cells[:, 1]]]
    return (low + (cells + 0.5) * config.cell, polar_descriptors(structure, cells, config),
            structure, low)
