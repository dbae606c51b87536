"""Retrieval before attention: a query-independent descriptor per submap and a nearest-neighbour
search over them, so that the paper's cross-attention proposal runs on a few submaps only.

The descriptor is built from the exported backbone alone (no trained retrieval head): the super
point features (M, C) of a submap's members (or of the whole query) are pooled over the points
and L2-normalised; submaps are ranked by cosine similarity. ``pooling``:

    "mean"  the mean feature
    "gem"   generalised mean (1/K sum max(x, eps)^p)^(1/p) per channel, p = ``gem_p``
    "max"   the per-channel maximum
    "mean_max"  mean and maximum, each normalised, concatenated (2 C)

``uppnet-bench city`` measures the recall@N of the chosen pooling (README, "City-scale maps").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.submaps import Submaps

POOLINGS = ("mean", "gem", "max", "mean_max")


METHODS = ("places", "features")


@dataclass(frozen=True)
class RetrievalConfig:
    """method: "places" (submaps ranked by the top-down place descriptors of ``PlaceConfig``)
    or "features" (by the pooled backbone super point features, ``pooling``). pooling: one of
    POOLINGS. gem_p: GeM exponent. gem_eps: lower clamp before x^p. retrieval_topn: submaps
    kept for the cross-attention proposal (the paper's top-k of ``submap_topk`` is then taken
    among these; measured with ``uppnet-bench city`` on the 3 x 3 block city, 12 queries:
    N = 3 RR 67%, median 5.5 s; N = 6 RR 42%, 7.3 s; N = 24 RR 42%, 14 s; N = 6 matching all
    six (``--topk 6``) RR 75%, 17.5 s: among look-alikes the cross-attention proposal ranks
    worse than the place descriptors). Both descriptors are stored in an index; ``method``
    picks the one used."""

    method: str = "places"
    pooling: str = "gem"
    gem_p: float = 3.0
    gem_eps: float = 1e-6
    retrieval_topn: int = 3

    def __post_init__(self) -> None:
        if self.pooling not in POOLINGS:
            raise UppnetError(f"retrieval pooling must be one of {POOLINGS}, got {self.pooling!r}")
        if self.method not in METHODS:
            raise UppnetError(f"retrieval method must be one of {METHODS}, got {self.method!r}")


def _unit(vector: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector / norm if norm > 0 else vector


def descriptor_of(features: np.ndarray, config: RetrievalConfig = RetrievalConfig()) -> np.ndarray:
    """The unit descriptor (D,) float32 of one set of super point features (K, C), K >= 1
    (D = C, or 2 C for "mean_max")."""
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or features.shape[0] == 0:
        raise UppnetError(f"descriptor_of: need (K >= 1, C) features, got {features.shape}")
    if config.pooling == "mean":
        pooled = features.mean(axis=0)
    elif config.pooling == "max":
        pooled = features.max(axis=0)
    elif config.pooling == "gem":
        clamped = np.maximum(features, config.gem_eps)
        pooled = np.mean(clamped ** config.gem_p, axis=0) ** (1.0 / config.gem_p)
    else:
        pooled = np.concatenate([_unit(features.mean(axis=0)), _unit(features.max(axis=0))])
    return _unit(pooled).astype(np.float32)


def rank_by_descriptor(descriptors: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Submap descriptors (S, D) and the query's (D,) (unit vectors) -> (order (S,) int64 best
    first, cosine similarities (S,) float32)."""
    similarity = (np.asarray(descriptors, dtype=np.float32) @
                  np.asarray(query, dtype=np.float32)).astype(np.float32)
    return np.argsort(-similarity, kind="stable").astype(np.int64), similarity


# --- place descriptors from the map's top-down structure ------------------------------------------
@dataclass(frozen=True)
class PlaceConfig:
    """A training-free place descriptor (in the spirit of Scan Context) of the structure around
    a point of the ground plane, used to retrieve submaps by the places they contain.

    cell: edge (m) of the top-down raster. structure_extent: a cell holds structure when its
    points span at least this height (m): walls, poles, cars, trees, not the ground.
    rings / sectors / radius: the polar grid around a place (radius m); a bin is 1 when any of
    its cells holds structure. The radius is the simulated HDL-64E's range: measured on the 12
    queries of the 7 x 7 block city (1.07 km^2, 7,663 places), a place within 12 m of the truth
    ranked first for 8% / 33% / 75% / 50% of the queries at radius 48 / 64 / 120 / 160 m, and
    in the top 10 for 50% / 42% / 83% / 67% (on the 3 x 3 block city at 64 / 120 m: 75% / 100%);
    chosen on these same queries, no held-out set. place_stride: spacing (m) of the candidate
    places on the map; a place is kept where its own cell holds ground points but no structure
    (a road or an open space, where a scanner stands). free_weight: weight of the penalty for
    map structure in bins the query sees as free ground (``place_scores``; measured on the
    3 x 3 block city at radius 64 m: with 0 / 0.5 / 1 / 2 a place within 12 m of the truth was
    in the top 3 for 3 / 7 / 7 / 4 of the 12 queries, in the top 10 for 7 / 9 / 8 / 5).

    The polar bins are coarse (a 6 deg sector is 10 m wide at 100 m), so the ``aligned_places``
    best places (0: none) are re-scored by ``align_places`` on the top-down raster itself: the
    query's structure and free-ground cells, turned by the place's polar yaw plus offsets out to
    ``align_yaw_reach_deg`` in steps of ``align_yaw_step_deg`` and moved by whole cells out to
    ``align_reach`` (m; half the place stride reaches every point between places). A submap
    then scores the best, over the aligned places, of the place's score times the overlap that
    the place's pose gives the submap: the smaller of the share of the query
    (``footprint_points`` of its points) it puts in the submap's square and the share of the
    submap's super points within ``overlap_reach`` (m; <= 0: the query's share alone) of those
    points, the benchmark's min(r_map, r_query) seen from above (``submap_overlap``). The
    query's share alone ties every submap that holds the whole scan. With the map's share too, the submap of largest
    true overlap ranked first for 74 of the 100 held-out industrial pairs of ``uppnet-bench
    run`` and in the first 3 for 95, against 38 and 84 by the query's share (the shipped
    model's search registered 93 either way). ``overlap_reach`` was chosen on the rankings of
    the first 100 industrial pairs and 40 val pairs, so the industrial style is not a held-out
    check of it; ``benchmarks/place_overlap_reach.py`` (``results/place_overlap_reach.json``)
    reruns the sweep on the benchmark's pairs: best submap first / in the first 3 at 0 (the
    query's share alone), 1.5, 2, 3, 4 m: industrial 38/84, 75/94, 74/95, 68/92, 58/90%; all 88
    val pairs 45/86, 75/99, 80/99, 78/99, 78/97%.

    On a large map the polar score's best places may all be look-alikes: on a map of more than
    ``coarse_places`` places (0: never), that many polar-best places are first aligned coarsely,
    on every ``coarse_cell_stride``-th query cell, yaw steps of ``coarse_yaw_step_deg`` and
    shifts of ``coarse_shift_cells`` cells, and the ``aligned_places`` best of those get the
    full alignment. Measured on the 40 queries of the 7 x 7 block city (1.07 km^2, 7,663
    places; ``uppnet-bench city``): recall@3 of the best submap 90% with 64 aligned places
    (0.12 s), 97.5% with 1,024 coarse then 64 (0.29 s; cell stride 4: 95%, 0.24 s; 4,096
    coarse: 92.5%) and 97.5% with 1,024 fully aligned (0.89 s), under load. On maps of a few
    hundred places it changed nothing for the better (held-out industrial best@3 80% -> 77.5%,
    val equal), hence the size rule.

    An aligned place is also a coarse pose (``uppnet_runtime.place_pose``): when the learned
    rounds register nothing, the Registrar refines the ``pose_hypotheses`` best (0: none) by
    ICP, first out to ``pose_reach_voxels`` voxels (the alignment is good to about a cell and a
    yaw step: 0.3-0.5 m and 0.3-0.8 deg on the 3 simulated grid pairs whose matching failed),
    with the height from the ground within ``pose_height_radius`` (m) of both sensors, and
    matches the ``pose_submaps`` submaps under that pose again with the query turned to the
    place's yaw (0: not).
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
        if self.pose_hypotheses < 0 or self.pose_submaps < 0 or self.pose_reach_voxels <= 0 \
                or self.pose_height_radius <= 0:
            raise UppnetError("pose_hypotheses and pose_submaps must be >= 0, "
                              "pose_reach_voxels and pose_height_radius > 0")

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


def submap_coverage(footprint_xy: np.ndarray, yaws: np.ndarray, sensors_xy: np.ndarray,
                    centers: np.ndarray, half_size: float) -> np.ndarray:
    """(M, S) float32 share of the query's footprint (N, 2) (offsets from its sensor) that
    falls in each submap square (centres (S, 2), half-size v) when the sensor stands at
    ``sensors_xy`` (M, 2) turned by ``yaws`` (M,) rad: the submap a pose puts most of the scan
    in is the one to match (the benchmark's "true submap" under that pose)."""
    from scipy.spatial import cKDTree

    sensors_xy = np.asarray(sensors_xy, dtype=np.float64).reshape(-1, 2)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    coverage = np.zeros((sensors_xy.shape[0], centers.shape[0]), dtype=np.float32)
    if footprint_xy.shape[0] == 0 or centers.shape[0] == 0:
        return coverage
    reach = float(np.max(np.abs(footprint_xy))) * np.sqrt(2.0) + half_size
    near = cKDTree(centers).query_ball_point(sensors_xy, r=reach, p=np.inf)
    for m, (yaw, sensor) in enumerate(zip(np.asarray(yaws, dtype=np.float64), sensors_xy)):
        submaps = np.asarray(near[m], dtype=np.int64)
        if submaps.size == 0:
            continue
        c, s = np.cos(yaw), np.sin(yaw)
        x = c * footprint_xy[:, 0] - s * footprint_xy[:, 1] + sensor[0]
        y = s * footprint_xy[:, 0] + c * footprint_xy[:, 1] + sensor[1]
        inside = ((np.abs(x[None, :] - centers[submaps, 0, None]) <= half_size) &
                  (np.abs(y[None, :] - centers[submaps, 1, None]) <= half_size))
        coverage[m, submaps] = inside.mean(axis=1)
    return coverage


def submap_overlap(footprint_xy: np.ndarray, yaws: np.ndarray, sensors_xy: np.ndarray,
                   submaps: Submaps, super_points: np.ndarray, reach: float) -> np.ndarray:
    """(M, S) float32 top-down overlap of each submap under each pose (``submap_coverage``'s
    poses): min(share of the query's footprint in the submap square, share of the submap's
    super points (P, >= 2, the map's levelled frame; ``submaps.members`` index them) whose x-y
    lies within ``reach`` of the placed footprint); ``reach`` <= 0: the footprint's share
    alone."""
    share = _SubmapShare(footprint_xy, yaws, sensors_xy, submaps, super_points, reach)
    overlap = np.zeros_like(share.coverage)
    for m in range(overlap.shape[0]):
        touched = np.flatnonzero(share.coverage[m] > 0)
        overlap[m, touched] = share.overlap(m, touched)
    return overlap


def best_weighted_overlap(footprint_xy: np.ndarray, yaws: np.ndarray, sensors_xy: np.ndarray,
                          weights: np.ndarray, submaps: Submaps, super_points: np.ndarray,
                          reach: float) -> tuple[np.ndarray, np.ndarray]:
    """((S,) float32 max over the poses of weight (M,) >= 0 times ``submap_overlap``, (S,)
    bool whether any pose puts part of the footprint in the submap). The same values as from
    the full (M, S) overlap, but a pose is measured only on the submaps where weight times its
    footprint share (an upper bound of the overlap) could beat the best so far."""
    share = _SubmapShare(footprint_xy, yaws, sensors_xy, submaps, super_points, reach)
    weights = np.maximum(np.asarray(weights, dtype=np.float32), 0.0)
    bounds = weights[:, None] * share.coverage
    best = np.zeros(share.coverage.shape[1], dtype=np.float32)
    for m in np.argsort(-weights, kind="stable"):
        touched = np.flatnonzero((share.coverage[m] > 0) & (bounds[m] > best))
        if touched.size:
            best[touched] = np.maximum(best[touched], weights[m] * share.overlap(m, touched))
    return best, share.coverage.max(axis=0, initial=0.0) > 0


class _SubmapShare:
    """The two shares of ``submap_overlap`` for a set of poses: the footprint's share per
    (pose, submap) at once (``coverage``), the map's on demand (``overlap``). The super points
    of every submap some pose touches are read once (``super_points`` may be memory-mapped);
    a pose moves those of its submaps within its footprint's reach into the query's frame and
    looks them up in one KD-tree of the footprint."""

    def __init__(self, footprint_xy: np.ndarray, yaws: np.ndarray, sensors_xy: np.ndarray,
                 submaps: Submaps, super_points: np.ndarray, reach: float) -> None:
        from scipy.spatial import cKDTree

        self.footprint = np.asarray(footprint_xy, dtype=np.float64).reshape(-1, 2)
        self.yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
        self.sensors = np.asarray(sensors_xy, dtype=np.float64).reshape(-1, 2)
        self.coverage = submap_coverage(self.footprint, self.yaws, self.sensors,
                                        submaps.centers, submaps.half_size)
        self.reach = float(reach)
        self.tree = cKDTree(self.footprint) if self.footprint.shape[0] else None
        touched = np.flatnonzero(self.coverage.max(axis=0, initial=0.0) > 0)
        self.row_of = np.full(self.coverage.shape[1], -1, dtype=np.int64)
        self.row_of[touched] = np.arange(touched.size)
        self.mask = np.asarray(submaps.mask)[touched]
        members = np.where(self.mask, np.asarray(submaps.members)[touched], 0)
        self.counts = np.maximum(self.mask.sum(axis=1), 1)
        used = np.unique(members[self.mask])                 # every super point in play
        self.positions = np.searchsorted(used, members)      # (T, W) into ``used``
        self.xy = np.asarray(super_points[used], dtype=np.float64)[:, :2] if used.size \
            else np.zeros((0, 2))
        self.footprint_radius = float(np.sqrt((self.footprint ** 2).sum(axis=1).max(initial=0.0)))

    def overlap(self, pose: int, touched: np.ndarray) -> np.ndarray:
        """(T,) float32 the overlap of the ``touched`` submaps (T,) under ``pose``."""
        if self.reach <= 0:                    # the footprint's share alone
            return self.coverage[pose, touched].astype(np.float32)
        if self.tree is None or touched.size == 0 or self.xy.shape[0] == 0:
            return np.zeros(touched.size, dtype=np.float32)
        rows = self.row_of[touched]
        positions, mask = self.positions[rows], self.mask[rows]
        candidate = np.zeros(self.xy.shape[0], dtype=bool)
        candidate[positions[mask]] = True
        ids = np.flatnonzero(candidate)
        offsets = self.xy[ids] - self.sensors[pose]
        within = (offsets ** 2).sum(axis=1) <= (self.footprint_radius + self.reach) ** 2
        ids, offsets = ids[within], offsets[within]
        c, s = math.cos(self.yaws[pose]), math.sin(self.yaws[pose])
        in_query = np.stack([c * offsets[:, 0] + s * offsets[:, 1],
                             -s * offsets[:, 0] + c * offsets[:, 1]], axis=1)
        near = np.zeros(self.xy.shape[0], dtype=bool)
        if ids.size:
            near[ids] = np.isfinite(self.tree.query(in_query, distance_upper_bound=self.reach)[0])
        share = (near[positions] & mask).sum(axis=1) / self.counts[rows]
        return np.minimum(self.coverage[pose, touched], share).astype(np.float32)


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


def submap_scores(place_xy: np.ndarray, scores: np.ndarray, centers: np.ndarray,
                  half_size: float) -> np.ndarray:
    """(S,) float32 score of each submap: the best score of the places (P, 2) in its core, the
    square of half-size v/2 about its centre (S, 2) (with 50% overlap the cores tile the plane,
    and a query standing in the core lies well inside the submap); -inf for a core without
    places."""
    from scipy.spatial import cKDTree

    best = np.full(centers.shape[0], -np.inf, dtype=np.float32)
    if place_xy.shape[0] == 0:
        return best
    found = cKDTree(np.asarray(centers, dtype=np.float64)).query(
        np.asarray(place_xy, dtype=np.float64), k=1, p=np.inf)
    gaps, owner = np.asarray(found[0]), np.asarray(found[1])
    inside = gaps <= 0.5 * half_size + 1e-9
    np.maximum.at(best, owner[inside], np.asarray(scores, dtype=np.float32)[inside])
    return best


@dataclass(frozen=True, eq=False)
class MapPlaces:
    """A map's candidate places and the raster they come from (``map_places``), possibly
    memory-mapped: xy (P, 2) float64, descriptors (P, R, S) bool, structure (H, W) bool with its
    corner low (2,) float64."""

    xy: np.ndarray
    descriptors: np.ndarray
    structure: np.ndarray
    low: np.ndarray
    _padded: dict = field(default_factory=dict, repr=False)

    @classmethod
    def build(cls, points: np.ndarray, config: PlaceConfig = PlaceConfig()) -> "MapPlaces":
        """From the map's level-0 points (N, 3) in its levelled frame."""
        return cls(*map_places(points, config))

    def align(self, places_xy: np.ndarray, yaws: np.ndarray, query: QueryPlace,
              config: PlaceConfig = PlaceConfig(), raster_config: PlaceConfig | None = None,
              shift_step: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``align_places`` on this map's raster, padded once per ``raster_config`` (None:
        ``config``) and kept; shifts every ``shift_step``-th cell."""
        raster_config = config if raster_config is None else raster_config
        if raster_config not in self._padded:
            self._padded[raster_config] = PaddedRaster.of(np.asarray(self.structure), self.low,
                                                          raster_config)
        return align_on(self._padded[raster_config], places_xy, yaws, query, config,
                        shift_step)

    def best_aligned(self, query: QueryPlace, config: PlaceConfig = PlaceConfig()
                     ) -> "AlignedPlaces":
        """The ``config.aligned_places`` places of best polar score (``place_scores``) for the
        query, re-scored on the raster (``align_places``), best aligned score first."""
        scores, shifts = place_scores(self.descriptors, query.seen, query.free,
                                      config.free_weight)
        count = min(config.aligned_places, scores.size)
        if count == 0:
            return AlignedPlaces(scores, np.zeros(0, np.float32), np.zeros(0), np.zeros((0, 2)))
        # the coarse stage only where it cuts: on maps of more places than coarse_places
        wide = config.coarse_places if scores.size > config.coarse_places else 0
        chosen = np.argpartition(-scores, max(count, wide) - 1)[:max(count, wide)]
        yaws = shifts[chosen] * (2.0 * np.pi / config.sectors)
        if wide > count:                                  # the coarse stage keeps ``count``
            stride = config.coarse_cell_stride
            sparse = replace(query, structure_xy=query.structure_xy[::stride],
                             free_xy=query.free_xy[::stride])
            coarse = replace(config, align_yaw_step_deg=config.coarse_yaw_step_deg)
            rough = self.align(self.xy[chosen], yaws, sparse, coarse, config,
                               shift_step=config.coarse_shift_cells)[0]
            kept = np.argsort(-rough, kind="stable")[:count]
            chosen, yaws = chosen[kept], yaws[kept]
        aligned, aligned_yaws, aligned_xy = self.align(self.xy[chosen], yaws, query, config)
        order = np.argsort(-aligned, kind="stable")
        return AlignedPlaces(scores, aligned[order], aligned_yaws[order], aligned_xy[order])

    def submap_scores(self, query: QueryPlace, submaps: Submaps, super_points: np.ndarray,
                      config: PlaceConfig = PlaceConfig(),
                      aligned: "AlignedPlaces | None" = None) -> np.ndarray:
        """(S,) float32 score of each of the ``submaps`` (members indexing the map's
        ``super_points`` (P, 3)) for the query (``query_place_descriptor`` with the same
        ``config``); higher is better.

        Every place gets its polar score (``place_scores``) and a submap the best score of the
        places in its core (``submap_scores``). The ``aligned_places`` best places are then
        re-scored on the raster (``best_aligned``; pass ``aligned`` when already computed); a
        submap that an aligned place's pose puts part of the query in scores
        2 + free_weight + the best, over those places, of the aligned score times the overlap
        that pose gives it (``submap_overlap``): > 1, above every polar-only submap (polar
        scores are <= 1).
        """
        aligned = self.best_aligned(query, config) if aligned is None else aligned
        similarity = submap_scores(self.xy, aligned.polar_scores, submaps.centers,
                                   submaps.half_size)
        if aligned.scores.size == 0:
            return similarity
        verified, covered = best_weighted_overlap(query.footprint_xy, aligned.yaws,
                                                  aligned.sensors_xy, aligned.scores, submaps,
                                                  super_points, config.overlap_reach)
        offset = 2.0 + config.free_weight
        return np.where(covered, offset + verified, similarity).astype(np.float32)


@dataclass(frozen=True, eq=False)
class AlignedPlaces:
    """A query's candidate places on a map after ``align_places`` (``MapPlaces.best_aligned``).

    polar_scores: (P,) float32 every place's polar score. scores: (M,) float32 the aligned
    places' scores, best first; yaws: (M,) float64 the query's yaw there (rad, query -> map,
    both levelled); sensors_xy: (M, 2) float64 where the query's sensor lands on the map.
    """

    polar_scores: np.ndarray
    scores: np.ndarray
    yaws: np.ndarray
    sensors_xy: np.ndarray


def place_ranks(places: MapPlaces, query: QueryPlace, submaps: Submaps,
                super_points: np.ndarray, config: PlaceConfig = PlaceConfig(),
                aligned: AlignedPlaces | None = None) -> np.ndarray | None:
    """(S,) float64 ranks of the submaps (members indexing ``super_points`` (P, 3); smaller
    first: the negated ``MapPlaces.submap_scores``; a submap without any place last), or None
    when no submap has a place (no open ground in the map: nothing to rank by)."""
    scores = places.submap_scores(query, submaps, super_points, config, aligned)
    if not np.isfinite(scores).any():
        return None
    return -np.where(np.isfinite(scores), scores, -1e9).astype(np.float64)


def pose_place_score(places: MapPlaces, query: QueryPlace, transformation: np.ndarray,
                     config: PlaceConfig = PlaceConfig()) -> float:
    """The top-down consistency of a pose: ``align_places``'s score of the query (its cells
    around its sensor at ``query.sensor_xy``) placed by ``transformation`` (4, 4, query ->
    map, both levelled local frames) on the map's structure raster, with no search around it.
    A right pose scores about as its place does (0.66-0.81 on 12 held-out industrial pairs); a
    look-alike that fools the 3D checks scores low (-0.04-0.25 on the 9 industrial negatives
    the shipped model accepted without it); -free_weight, the lowest score, for a scan
    without structure cells."""
    transformation = np.asarray(transformation, dtype=np.float64)
    sensor = transformation[:2, :2] @ query.sensor_xy + transformation[:2, 3]
    yaw = math.atan2(transformation[1, 0], transformation[0, 0])
    exact = replace(config, align_reach=0.0, align_yaw_reach_deg=0.0)
    score, _, _ = places.align(sensor[None], np.array([yaw]), query, exact, config)
    # a scan without structure cells has nothing to place: the lowest score a pose can get
    return float(score[0]) if np.isfinite(score[0]) else -float(config.free_weight)
