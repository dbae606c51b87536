"""BEV correlative search: a strong classical baseline for outdoor, gravity-aligned LiDAR pairs.

1. **Levelling.** The dominant plane of each cloud (open3d RANSAC plane fit on a downsampled copy,
   seeded) is taken as the ground; the cloud is rotated so that its normal is +z (the sign chosen
   so that most off-plane points lie above it). This makes the search work for queries under an
   arbitrary 3D rotation; for gravity-aligned data it is a small correction.
2. **Ground removal.** A robust local ground height per coarse cell (a low percentile of z);
   points lower than ``ground + ground_clearance`` or higher than ``ground + max_height`` are
   dropped, what is left (walls, poles, vegetation, cars) is projected top-down.
3. **Occupancy grids.** Binary occupancy of the map (dilated to tolerate the yaw step) and of the
   query, at ``cell`` metres.
4. **Correlation.** For every yaw step the rotated query grid is cross-correlated with the map grid
   by FFT (scipy.fft, the map's transform computed once and cached); the score is normalised by
   the map occupancy under the query's footprint (NCC-like, so cluttered map areas do not win by
   density alone). The best peaks of every yaw (with non-maximum suppression) are pooled and the
   best few over all yaws become candidates; the height offset comes from the two ground models.
5. **Verification.** Each candidate is refined by coarse-to-fine point-to-plane ICP against the map
   cropped around it; the candidate with the highest ICP fitness wins.

Everything depending on the map alone (levelling, ground model, grid, its FFT, the ICP cloud with
normals) is done by ``prepare_map`` and can be cached across queries of the same map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d
from scipy import fft as scipy_fft
from scipy import ndimage

from uppnet.bench.classical import IcpParams, refine_icp
from uppnet.bench.method_types import ORIGIN
from uppnet.bench.method_types import (AcceptanceParams, MethodResult, PreparedMapRegistration,
                                       Stopwatch, params_of)
from uppnet_runtime.local_frame import rotation_taking


@dataclass(frozen=True)
class BevParams:
    """Parameters of the BEV correlative search (lengths in metres, angles in degrees).

    level_clouds: rotate each cloud so its dominant plane is horizontal.
    plane_voxel / plane_distance / plane_iterations: RANSAC plane fit of the levelling.
    ground_cell / ground_percentile: local ground height = this percentile of z per cell.
    ground_clearance: points below ground + this are ground and dropped.
    max_height: points above ground + this are dropped (treetops, overhangs differ between views).
    cell: occupancy grid resolution.
    map_dilation: half-width (cells) of the max filter applied to the map grid.
    query_radius_percentile: the query grid covers this percentile of the points' distances to
        the query centre (a few far-away returns do not inflate the grid).
    yaw_step: yaw search step over the full circle.
    peaks_per_yaw: peaks kept per yaw after non-maximum suppression.
    peak_suppression: half-width (cells) of the non-maximum suppression window.
    candidates: candidates over all yaws refined by ICP.
    candidate_separation: two candidates closer than this (m) and yaw_separation (deg) are one.
    icp_voxel / icp_normal_radius: downsampling and normals of the ICP clouds.
    icp_distances / icp_max_iteration: coarse-to-fine point-to-plane ICP schedule.
    icp_crop_margin: map points within query radius + this of the candidate enter ICP.
    fft_workers: threads of scipy.fft.
    """

    level_clouds: bool = True
    plane_voxel: float = 0.5
    plane_distance: float = 0.25
    plane_iterations: int = 300
    ground_cell: float = 4.0
    ground_percentile: float = 10.0
    ground_clearance: float = 0.5
    max_height: float = 8.0
    cell: float = 1.0
    map_dilation: int = 1
    query_radius_percentile: float = 99.0
    yaw_step: float = 2.0
    peaks_per_yaw: int = 2
    peak_suppression: int = 3
    candidates: int = 6
    candidate_separation: float = 3.0
    yaw_separation: float = 6.0
    icp_voxel: float = 0.6
    icp_normal_radius: float = 1.8
    icp_distances: tuple[float, ...] = (2.5, 1.2, 0.6)
    icp_max_iteration: int = 25
    icp_crop_margin: float = 5.0
    fft_workers: int = 1


# ---------------------------------------------------------------------------------------------
# geometry helpers
# ---------------------------------------------------------------------------------------------

def _yaw_rotation(yaw_rad: float) -> np.ndarray:
    cosine, sine = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[cosine, -sine, 0.0], [sine, cosine, 0.0], [0.0, 0.0, 1.0]])


def levelling_rotation(points: np.ndarray, params: BevParams, seed: int) -> np.ndarray:
    """(3, 3) rotation that makes the dominant plane of (N, 3) ``points`` horizontal, its
    normal pointing to the side where most off-plane points lie (up)."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    cloud = cloud.voxel_down_sample(params.plane_voxel)
    if len(cloud.points) < 3:
        return np.eye(3)
    o3d.utility.random.seed(int(seed))
    plane, inliers = cloud.segment_plane(params.plane_distance, 3, params.plane_iterations)
    normal = np.asarray(plane[:3], dtype=np.float64)
    offsets = np.asarray(cloud.points) @ normal + plane[3]
    off_plane = np.ones(offsets.shape[0], dtype=bool)
    off_plane[np.asarray(inliers, dtype=np.int64)] = False
    if off_plane.any() and np.median(offsets[off_plane]) < 0:
        normal = -normal
    return rotation_taking(normal, np.array([0.0, 0.0, 1.0]))


@dataclass
class GroundModel:
    """Local ground height on a coarse grid: heights (H, W) float64 with NaN where no point fell."""

    origin: np.ndarray
    cell: float
    heights: np.ndarray

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Ground height under (K, 2) ``xy``; NaN outside the grid or in empty cells."""
        index = np.floor((xy - self.origin) / self.cell).astype(np.int64)
        inside = ((index >= 0) & (index < np.array(self.heights.shape))).all(axis=1)
        values = np.full(xy.shape[0], np.nan)
        values[inside] = self.heights[index[inside, 0], index[inside, 1]]
        return values


def ground_model(points: np.ndarray, cell: float, percentile: float) -> GroundModel:
    """The ``percentile`` of z in every ``cell`` of (N, 3) ``points`` (levelled)."""
    origin = points[:, :2].min(axis=0)
    index = np.floor((points[:, :2] - origin) / cell).astype(np.int64)
    shape = index.max(axis=0) + 1
    flat = index[:, 0] * shape[1] + index[:, 1]
    order = np.lexsort((points[:, 2], flat))
    flat_sorted = flat[order]
    starts = np.flatnonzero(np.r_[True, flat_sorted[1:] != flat_sorted[:-1]])
    counts = np.diff(np.r_[starts, flat_sorted.size])
    picks = starts + np.floor((counts - 1) * percentile / 100.0).astype(np.int64)
    heights = np.full(int(shape[0] * shape[1]), np.nan)
    heights[flat_sorted[starts]] = points[order[picks], 2]
    return GroundModel(origin, cell, heights.reshape(int(shape[0]), int(shape[1])))


def structure_points(points: np.ndarray, ground: GroundModel, params: BevParams) -> np.ndarray:
    """The (K, 3) points of levelled ``points`` between ground + clearance and ground + max_height."""
    height = points[:, 2] - ground.lookup(points[:, :2])
    keep = (height > params.ground_clearance) & (height < params.max_height)
    return points[keep]


def rasterize(xy: np.ndarray, origin: np.ndarray, cell: float, shape: tuple[int, int]) -> np.ndarray:
    """Binary occupancy (H, W) float32 of (K, 2) ``xy``; points outside the grid are ignored."""
    index = np.floor((xy - origin) / cell).astype(np.int64)
    inside = (index >= 0).all(axis=1) & (index[:, 0] < shape[0]) & (index[:, 1] < shape[1])
    grid = np.zeros(shape, dtype=np.float32)
    grid[index[inside, 0], index[inside, 1]] = 1.0
    return grid


def _cloud_with_normals(points: np.ndarray, voxel: float, normal_radius: float) -> Any:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    return cloud


# ---------------------------------------------------------------------------------------------
# prepared map
# ---------------------------------------------------------------------------------------------

@dataclass
class PreparedBevMap:
    """The map side of the search.

    levelling: (3, 3) rotation, map -> levelled map. ground: its GroundModel (levelled frame).
    grid: (H, W) float32 dilated occupancy, origin (2,) of cell (0, 0) (levelled xy).
    icp_points / icp_normals: (N, 3) float64 downsampled map and normals (map frame);
    icp_xy: (N, 2) their levelled xy, for cropping. spectra: padded shape -> rfft2 of the grid.
    """

    levelling: np.ndarray
    ground: GroundModel
    grid: np.ndarray
    origin: np.ndarray
    icp_points: np.ndarray
    icp_normals: np.ndarray
    icp_xy: np.ndarray
    spectra: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


@dataclass(frozen=True)
class _Candidate:
    score: float
    yaw: float
    shift: tuple[int, int]


class BevCorrelativeSearch(PreparedMapRegistration):
    """The BEV correlative search (see the module docstring). Supports a map cache.

    The score is the winner's ICP fitness; the answer is accepted by ``acceptance`` on it.
    """

    supports_map_cache = True
    score_kind = "fitness"

    def __init__(self, params: BevParams = BevParams(), name: str = "bev",
                 acceptance: AcceptanceParams = AcceptanceParams()) -> None:
        self.name = name
        self.bev = params
        self.acceptance = acceptance

    @property
    def acceptance_rule(self) -> str:
        """One line for the tables: the rule on the winner's ICP fitness."""
        return self.acceptance.rule()

    @property
    def params(self) -> dict:
        return params_of(self.bev, self.acceptance)

    def parameter_sets(self) -> dict[str, str]:
        return {"BevParams": "bev", "AcceptanceParams": "acceptance"}

    # map side -----------------------------------------------------------------------------
    def prepare_map(self, map_points: np.ndarray, timer: Stopwatch | None = None) -> PreparedBevMap:
        p = self.bev
        timer = timer if timer is not None else Stopwatch()
        map_points = np.asarray(map_points, dtype=np.float64)
        with timer.stage("map_level"):
            levelling = levelling_rotation(map_points, p, seed=0) if p.level_clouds else np.eye(3)
            levelled = map_points @ levelling.T
        with timer.stage("map_ground"):
            ground = ground_model(levelled, p.ground_cell, p.ground_percentile)
            structure = structure_points(levelled, ground, p)
        with timer.stage("map_grid"):
            xy = structure[:, :2] if structure.shape[0] else levelled[:, :2]
            origin = xy.min(axis=0) - p.cell
            shape = tuple(int(v) for v in np.ceil((xy.max(axis=0) - origin) / p.cell) + 2)
            grid = rasterize(xy, origin, p.cell, shape)
            if p.map_dilation > 0:
                grid = ndimage.maximum_filter(grid, size=2 * p.map_dilation + 1)
        with timer.stage("map_icp_cloud"):
            cloud = _cloud_with_normals(map_points, p.icp_voxel, p.icp_normal_radius)
            icp_points = np.asarray(cloud.points)
            icp_normals = np.asarray(cloud.normals)
            icp_xy = (icp_points @ levelling.T)[:, :2]
        return PreparedBevMap(levelling, ground, grid, origin, icp_points, icp_normals, icp_xy,
                              timings=dict(timer.timings))

    def _map_spectrum(self, prepared: PreparedBevMap, padded: tuple[int, int],
                      timer: Stopwatch) -> np.ndarray:
        if padded not in prepared.spectra:
            with timer.stage("map_fft"):
                prepared.spectra[padded] = scipy_fft.rfft2(prepared.grid, s=padded,
                                                           workers=self.bev.fft_workers)
        return prepared.spectra[padded]

    # full registration --------------------------------------------------------------------
    def register_prepared(self, prepared: PreparedBevMap, query_points: np.ndarray,
                          seed: int, sensor_origin: tuple | None = ORIGIN) -> MethodResult:
        p = self.bev
        timer = Stopwatch()
        query_points = np.asarray(query_points, dtype=np.float64)
        with timer.stage("query_level"):
            levelling = levelling_rotation(query_points, p, seed) if p.level_clouds else np.eye(3)
            levelled = query_points @ levelling.T
        with timer.stage("query_ground"):
            query_ground = ground_model(levelled, p.ground_cell, p.ground_percentile)
            structure = structure_points(levelled, query_ground, p)
            if structure.shape[0] < 10:
                structure = levelled
            centre = 0.5 * (structure[:, :2].min(axis=0) + structure[:, :2].max(axis=0))
            distances = np.linalg.norm(structure[:, :2] - centre, axis=1)
            radius = float(np.percentile(distances, p.query_radius_percentile)) + p.cell
            structure_xy = structure[distances <= radius, :2] - centre
        with timer.stage("correlation"):
            candidates = self._search(prepared, structure_xy, radius, timer)
        with timer.stage("icp"):
            best, tried = self._verify(prepared, query_points, levelling, levelled, query_ground,
                                       centre, radius, candidates)
        extra = {"candidates": tried, "fitness": best[1], "inlier_rmse": best[2],
                 "query_radius": radius, "map_grid_shape": list(prepared.grid.shape)}
        return MethodResult(best[0], None, timer.timings, extra,
                            accepted=self.acceptance.accepts(best[1]),
                            score=max(float(best[1]), 0.0))  # -1: no candidate was refined

    def _search(self, prepared: PreparedBevMap, structure_xy: np.ndarray, radius: float,
                timer: Stopwatch) -> list[_Candidate]:
        p = self.bev
        side = int(np.ceil(2.0 * radius / p.cell)) + 1
        query_shape = (side, side)
        map_shape = prepared.grid.shape
        padded = (scipy_fft.next_fast_len(map_shape[0] + side, real=True),
                  scipy_fft.next_fast_len(map_shape[1] + side, real=True))
        map_spectrum = self._map_spectrum(prepared, padded, timer)
        query_origin = np.array([-radius, -radius])
        # map occupancy under the (rotation-invariant) disk footprint of the query, per shift
        centres = (np.arange(side) + 0.5) * p.cell - radius
        footprint = (centres[:, None] ** 2 + centres[None, :] ** 2 <= radius ** 2).astype(np.float32)
        energy = scipy_fft.irfft2(np.conj(scipy_fft.rfft2(footprint, s=padded,
                                                          workers=p.fft_workers)) * map_spectrum,
                                  s=padded, workers=p.fft_workers)
        energy = np.maximum(energy, 1.0)
        pooled: list[_Candidate] = []
        for yaw in np.deg2rad(np.arange(0.0, 360.0, p.yaw_step)):
            rotation = _yaw_rotation(yaw)[:2, :2]
            grid = rasterize(structure_xy @ rotation.T, query_origin, p.cell, query_shape)
            count = float(grid.sum())
            if count == 0:
                continue
            correlation = scipy_fft.irfft2(
                np.conj(scipy_fft.rfft2(grid, s=padded, workers=p.fft_workers)) * map_spectrum,
                s=padded, workers=p.fft_workers)
            score = correlation / np.sqrt(energy * count)
            pooled.extend(_Candidate(value, float(yaw), _signed(index, padded, map_shape))
                          for value, index in _top_peaks(score, p.peaks_per_yaw, p.peak_suppression))
        pooled.sort(key=lambda c: -c.score)
        chosen: list[_Candidate] = []
        for candidate in pooled:
            if len(chosen) == p.candidates:
                break
            if not any(self._same(candidate, other) for other in chosen):
                chosen.append(candidate)
        return chosen

    def _same(self, a: _Candidate, b: _Candidate) -> bool:
        p = self.bev
        da = np.subtract(a.shift, b.shift) * p.cell
        yaw_gap = abs((np.rad2deg(a.yaw - b.yaw) + 180.0) % 360.0 - 180.0)
        return bool(np.linalg.norm(da) < p.candidate_separation and yaw_gap < p.yaw_separation)

    def _verify(self, prepared: PreparedBevMap, query_points: np.ndarray, levelling: np.ndarray,
                levelled: np.ndarray, query_ground: GroundModel, centre: np.ndarray, radius: float,
                candidates: list[_Candidate]):
        """Refine every candidate by ICP; return ((4, 4) best T, fitness, rmse), candidates tried."""
        p = self.bev
        query_cloud = _cloud_with_normals(query_points, p.icp_voxel, p.icp_normal_radius)
        ground_points = levelled[levelled[:, 2] - query_ground.lookup(levelled[:, :2])
                                 <= p.ground_clearance]
        best = (np.eye(4), -1.0, float("inf"))
        for candidate in candidates:
            shift = np.asarray(candidate.shift, dtype=np.float64)
            translation_xy = prepared.origin - np.array([-radius, -radius]) + shift * p.cell
            yaw = _yaw_rotation(candidate.yaw)
            # levelled map ~= yaw @ (levelled query - centre) + translation_xy  (in x, y)
            offset = np.zeros(3)
            offset[:2] = translation_xy - yaw[:2, :2] @ centre
            offset[2] = self._height_offset(prepared.ground, ground_points, yaw, offset)
            levelled_pose = np.eye(4)
            levelled_pose[:3, :3] = yaw
            levelled_pose[:3, 3] = offset
            to_levelled_query = np.eye(4)
            to_levelled_query[:3, :3] = levelling
            from_levelled_map = np.eye(4)
            from_levelled_map[:3, :3] = prepared.levelling.T
            initial = from_levelled_map @ levelled_pose @ to_levelled_query
            crop = np.linalg.norm(prepared.icp_xy - translation_xy, axis=1) <= radius + p.icp_crop_margin
            if crop.sum() < 10:
                continue
            target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(prepared.icp_points[crop]))
            target.normals = o3d.utility.Vector3dVector(prepared.icp_normals[crop])
            result = refine_icp(query_cloud, target, initial,
                                IcpParams(distances=tuple(p.icp_distances),
                                          max_iteration=p.icp_max_iteration))
            transformation = np.asarray(result.transformation)
            fitness, rmse = float(result.fitness), float(result.inlier_rmse)
            if fitness > best[1] or (fitness == best[1] and rmse < best[2]):
                best = (np.array(transformation, dtype=np.float64), fitness, rmse)
        return best, len(candidates)

    @staticmethod
    def _height_offset(map_ground: GroundModel, query_ground_points: np.ndarray, yaw: np.ndarray,
                       offset: np.ndarray) -> float:
        """Median (map ground height - query ground height) under the candidate's pose."""
        if query_ground_points.shape[0] == 0:
            return 0.0
        xy = query_ground_points @ yaw.T + offset
        under = map_ground.lookup(xy[:, :2])
        valid = np.isfinite(under)
        if not valid.any():
            return 0.0
        return float(np.median(under[valid] - xy[valid, 2]))


def _signed(shift: tuple[int, int], padded: tuple[int, int],
            map_shape: tuple[int, int]) -> tuple[int, int]:
    """Circular correlation index -> signed shift: indices below the map size are shifts into the
    map, the rest wrap to negative shifts (the padding is at least map + query, so no overlap)."""
    return tuple(int(s) if s < m else int(s) - n for s, n, m in zip(shift, padded, map_shape))


def _top_peaks(score: np.ndarray, count: int, suppression: int) -> list[tuple[float, tuple[int, int]]]:
    """The ``count`` best (value, (row, col)) of a 2-D score with non-maximum suppression."""
    score = score.copy()
    peaks = []
    for _ in range(count):
        flat = int(np.argmax(score))
        row, col = divmod(flat, score.shape[1])
        value = float(score[row, col])
        if not np.isfinite(value) or value <= 0:
            break
        peaks.append((value, (row, col)))
        rows = np.arange(row - suppression, row + suppression + 1) % score.shape[0]
        cols = np.arange(col - suppression, col + suppression + 1) % score.shape[1]
        score[np.ix_(rows, cols)] = -np.inf
    return peaks


__all__ = ["BevParams", "BevCorrelativeSearch", "PreparedBevMap", "GroundModel", "ground_model",
           "levelling_rotation", "structure_points", "rasterize"]
