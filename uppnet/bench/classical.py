"""Classical global registration baselines with open3d: FPFH + RANSAC, FPFH + FGR, each with an
optional point-to-plane ICP refinement (the paper's appendix rows "RANSAC", "RANSAC+ICP", "FGR",
"FGR+ICP").

Both clouds are voxel-downsampled, get normals and 33-d FPFH descriptors. RANSAC runs on the
putative correspondences "nearest map descriptor of every query descriptor" (what open3d's
feature-matching RANSAC builds internally without the mutual filter), so those correspondences are
known and give the inlier ratio. FGR runs on the descriptors (with its own mutual and tuple tests);
its inlier ratio is measured on the same putative correspondences, computed after the timed
stages. Everything that depends on the map alone is done by ``prepare_map`` and can be cached.

A +ICP row refines the same global answer as its row without ICP: the global stage of a pair
(query features, putative correspondences, the solver's pose) is kept in a small store
(``GlobalStageStore``) keyed by the solver, its parameters, the seed and the two clouds, and the
second row takes it from there instead of solving again. Its latency still counts the global
stage (``MethodResult.reused_s``), so both rows report what the method costs a user.

Every parameter lives in a frozen dataclass with documented defaults and is written to the output.
"""

from __future__ import annotations

import hashlib
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from uppnet.bench.method_types import ORIGIN
from uppnet.bench.method_types import (AcceptanceParams, MethodResult, PreparedMapRegistration,
                                       Stopwatch, params_of)

reg = o3d.pipelines.registration


@dataclass(frozen=True)
class FeatureParams:
    """Downsampling, normals and FPFH (lengths in metres).

    voxel: voxel size of the downsampling (1.0 m = UPPNet's input voxel on KITTI-UPP).
    normal_radius / normal_max_nn: hybrid search of the normal estimation.
    orient_normals_up: flip normals towards +z (consistent ground normals for z-up LiDAR data;
        walls stay ambiguous either way).
    fpfh_radius / fpfh_max_nn: hybrid search of the FPFH histograms (5 x voxel).
    matching_workers: threads of the descriptor nearest-neighbour search.
    """

    voxel: float = 1.0
    normal_radius: float = 2.5
    normal_max_nn: int = 30
    orient_normals_up: bool = True
    fpfh_radius: float = 5.0
    fpfh_max_nn: int = 100
    matching_workers: int = 1


@dataclass(frozen=True)
class RansacParams:
    """open3d RANSAC on putative correspondences.

    max_correspondence_distance: inlier threshold of a correspondence under a hypothesis (m).
    ransac_n: correspondences per hypothesis.
    edge_length_ratio: pruning of hypotheses whose edge lengths disagree (open3d checker).
    max_iteration / confidence: open3d's RANSACConvergenceCriteria (the paper used 4M iterations;
        the default here keeps a full test split within minutes on 2 cores).
    """

    max_correspondence_distance: float = 1.5
    ransac_n: int = 3
    edge_length_ratio: float = 0.9
    max_iteration: int = 400_000
    confidence: float = 0.999


@dataclass(frozen=True)
class FgrParams:
    """open3d FastGlobalRegistrationOption (Zhou et al. 2016)."""

    maximum_correspondence_distance: float = 1.5
    iteration_number: int = 64
    tuple_scale: float = 0.95
    maximum_tuple_count: int = 1000
    division_factor: float = 1.4
    decrease_mu: bool = True
    use_absolute_scale: bool = True


@dataclass(frozen=True)
class IcpParams:
    """Coarse-to-fine point-to-plane ICP on the downsampled clouds.

    distances: max correspondence distance of each stage (m), coarse to fine.
    max_iteration: iterations per stage.
    """

    distances: tuple[float, ...] = (3.0, 1.5, 0.75)
    max_iteration: int = 30


@dataclass
class PreparedCloud:
    """A downsampled cloud with normals and FPFH: points (N, 3) float64, features (N, 33) float32."""

    cloud: Any
    points: np.ndarray
    features: np.ndarray
    fpfh: Any
    feature_tree: cKDTree | None = None
    timings: dict[str, float] = field(default_factory=dict)


def compute_features(points: np.ndarray, params: FeatureParams, timer: Stopwatch,
                     prefix: str, build_tree: bool) -> PreparedCloud:
    """Downsample (N, 3) ``points``, estimate normals and FPFH; stage names start with ``prefix``."""
    with timer.stage(f"{prefix}downsample"):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        cloud = cloud.voxel_down_sample(params.voxel)
    with timer.stage(f"{prefix}normals"):
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
            radius=params.normal_radius, max_nn=params.normal_max_nn))
        if params.orient_normals_up:
            cloud.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0]))
    with timer.stage(f"{prefix}fpfh"):
        fpfh = reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(
            radius=params.fpfh_radius, max_nn=params.fpfh_max_nn))
        features = np.ascontiguousarray(np.asarray(fpfh.data).T, dtype=np.float32)
    prepared = PreparedCloud(cloud, np.asarray(cloud.points), features, fpfh)
    if build_tree:
        with timer.stage(f"{prefix}feature_tree"):
            prepared.feature_tree = cKDTree(features)
    return prepared


def putative_correspondences(query: PreparedCloud, map_cloud: PreparedCloud,
                             workers: int) -> np.ndarray:
    """(K, 2) int32 pairs (query index, map index): the nearest map FPFH of every query FPFH."""
    tree = map_cloud.feature_tree if map_cloud.feature_tree is not None else cKDTree(map_cloud.features)
    _, nearest = tree.query(query.features, k=1, workers=workers)
    return np.column_stack([np.arange(query.features.shape[0]), nearest]).astype(np.int32)


def refine_icp(query_cloud: Any, map_cloud: Any, initial: np.ndarray, params: IcpParams):
    """Point-to-plane ICP of ``query_cloud`` onto ``map_cloud`` (normals needed) from the (4, 4)
    ``initial``; returns the last open3d RegistrationResult."""
    transformation = np.asarray(initial, dtype=np.float64)
    result = None
    for distance in params.distances:
        result = reg.registration_icp(
            query_cloud, map_cloud, distance, transformation,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=params.max_iteration))
        transformation = np.asarray(result.transformation)
    return result


@dataclass
class GlobalStage:
    """The global stage of one pair: the query's features, the putative correspondences
    ((K, 2) int32, query index, map index), the solver's (4, 4) pose and fitness, the stage
    timings and the wall seconds it took."""

    query: PreparedCloud
    pairs: np.ndarray
    transformation: np.ndarray
    fitness: float
    timings: dict[str, float]
    seconds: float


class GlobalStageStore:
    """The last ``capacity`` global stages, oldest dropped first (a grid cell runs all its pairs
    with one method before the next method, so the capacity covers a cell of 50-100 pairs)."""

    def __init__(self, capacity: int = 128) -> None:
        self.capacity = int(capacity)
        self._stages: OrderedDict[str, GlobalStage] = OrderedDict()

    @staticmethod
    def key(settings: object, seed: int, map_points: np.ndarray, query_points: np.ndarray) -> str:
        """A digest of the solver settings, the seed and the bytes of both clouds."""
        digest = hashlib.blake2b(repr((settings, int(seed))).encode(), digest_size=16)
        for cloud in (map_points, query_points):
            array = np.ascontiguousarray(cloud)
            digest.update(repr((array.shape, array.dtype.str)).encode())
            digest.update(array.tobytes())
        return digest.hexdigest()

    def get(self, key: str) -> GlobalStage | None:
        return self._stages.get(key)

    def put(self, key: str, stage: GlobalStage) -> None:
        self._stages[key] = stage
        self._stages.move_to_end(key)
        while len(self._stages) > self.capacity:
            self._stages.popitem(last=False)

    def __len__(self) -> int:
        return len(self._stages)


# Shared by the methods of one process (fpfh_ransac and fpfh_ransac_icp, fgr and fgr_icp).
GLOBAL_STAGES = GlobalStageStore()


class FeatureRegistration(PreparedMapRegistration):
    """FPFH + RANSAC or FPFH + FGR, optionally + ICP. Supports a map cache.

    The score is the final stage's fitness (the ICP's when it ran, else the global solver's);
    the answer is accepted by ``acceptance`` (``AcceptanceParams``) on that fitness.

    Args:
        name: row name.
        solver: "ransac" or "fgr".
        icp: run the ICP refinement after the global stage.
        global_stages: where global stages are kept for the row with (or without) ICP on the same
            pair (module docstring); None solves every call afresh.
    """

    supports_map_cache = True
    score_kind = "fitness"

    def __init__(self, name: str, solver: str, icp: bool,
                 features: FeatureParams = FeatureParams(), ransac: RansacParams = RansacParams(),
                 fgr: FgrParams = FgrParams(), icp_params: IcpParams = IcpParams(),
                 acceptance: AcceptanceParams = AcceptanceParams(),
                 global_stages: GlobalStageStore | None = GLOBAL_STAGES) -> None:
        if solver not in ("ransac", "fgr"):
            raise ValueError(f"solver must be 'ransac' or 'fgr', got {solver!r}")
        self.name, self.solver, self.icp = name, solver, icp
        self.features, self.ransac, self.fgr, self.icp_params = features, ransac, fgr, icp_params
        self.acceptance = acceptance
        self.global_stages = global_stages

    @property
    def acceptance_rule(self) -> str:
        """One line for the tables: the rule on the final fitness."""
        return self.acceptance.rule()

    @property
    def params(self) -> dict:
        parts: list[object] = [self.features, self.ransac if self.solver == "ransac" else self.fgr]
        if self.icp:
            parts.append(self.icp_params)
        parts.append(self.acceptance)
        return {"solver": self.solver, "icp": self.icp, **params_of(*parts)}

    def parameter_sets(self) -> dict[str, str]:
        """Attribute name of each parameter dataclass, keyed by its class name (for overrides)."""
        return {"FeatureParams": "features", "RansacParams": "ransac", "FgrParams": "fgr",
                "IcpParams": "icp_params", "AcceptanceParams": "acceptance"}

    def prepare_map(self, map_points: np.ndarray, timer: Stopwatch | None = None) -> PreparedCloud:
        timer = timer if timer is not None else Stopwatch()
        prepared = compute_features(map_points, self.features, timer, "map_",
                                    build_tree=self.solver == "ransac")
        prepared.timings = dict(timer.timings)
        return prepared

    def register_prepared(self, prepared_map: PreparedCloud, query_points: np.ndarray,
                          seed: int, sensor_origin: tuple | None = ORIGIN) -> MethodResult:
        settings = (self.solver, self.features,
                    self.ransac if self.solver == "ransac" else self.fgr)
        key = GlobalStageStore.key(settings, seed, prepared_map.points, query_points)
        stage = self.global_stages.get(key) if self.global_stages is not None else None
        reused_s = 0.0
        if stage is None:
            stage = self.global_stage(prepared_map, query_points, seed)
            if self.global_stages is not None:
                self.global_stages.put(key, stage)
        else:
            reused_s = stage.seconds
        timer = Stopwatch()
        timer.timings.update(stage.timings)
        query = stage.query
        extra: dict[str, Any] = {"query_points_down": int(query.points.shape[0]),
                                 "map_points_down": int(prepared_map.points.shape[0]),
                                 "global_stage_reused": bool(reused_s)}
        transformation = stage.transformation.copy()
        extra["global_fitness"] = fitness = stage.fitness
        if self.icp:
            with timer.stage("icp"):
                refined = refine_icp(query.cloud, prepared_map.cloud, transformation, self.icp_params)
            transformation = np.asarray(refined.transformation, dtype=np.float64).copy()
            extra["icp_fitness"] = fitness = float(refined.fitness)
        correspondences = (query.points[stage.pairs[:, 0]], prepared_map.points[stage.pairs[:, 1]])
        return MethodResult(transformation, correspondences, timer.timings, extra,
                            accepted=self.acceptance.accepts(fitness), score=fitness,
                            reused_s=reused_s)

    def global_stage(self, prepared_map: PreparedCloud, query_points: np.ndarray,
                     seed: int) -> GlobalStage:
        """Query features, putative correspondences and the global solver on one pair."""
        start, timer = time.perf_counter(), Stopwatch()
        o3d.utility.random.seed(int(seed))
        query = compute_features(query_points, self.features, timer, "query_", build_tree=False)
        if self.solver == "ransac":
            with timer.stage("feature_matching"):
                pairs = putative_correspondences(query, prepared_map, self.features.matching_workers)
            with timer.stage("ransac"):
                criteria = self.ransac
                result = reg.registration_ransac_based_on_correspondence(
                    query.cloud, prepared_map.cloud, o3d.utility.Vector2iVector(pairs),
                    criteria.max_correspondence_distance,
                    reg.TransformationEstimationPointToPoint(False), criteria.ransac_n,
                    [reg.CorrespondenceCheckerBasedOnEdgeLength(criteria.edge_length_ratio),
                     reg.CorrespondenceCheckerBasedOnDistance(criteria.max_correspondence_distance)],
                    reg.RANSACConvergenceCriteria(criteria.max_iteration, criteria.confidence))
            seconds = time.perf_counter() - start
        else:
            with timer.stage("fgr"):
                option = reg.FastGlobalRegistrationOption(
                    division_factor=self.fgr.division_factor,
                    use_absolute_scale=self.fgr.use_absolute_scale,
                    decrease_mu=self.fgr.decrease_mu,
                    maximum_correspondence_distance=self.fgr.maximum_correspondence_distance,
                    iteration_number=self.fgr.iteration_number,
                    tuple_scale=self.fgr.tuple_scale,
                    maximum_tuple_count=self.fgr.maximum_tuple_count)
                result = reg.registration_fgr_based_on_feature_matching(
                    query.cloud, prepared_map.cloud, query.fpfh, prepared_map.fpfh, option)
            seconds = time.perf_counter() - start
            # Outside the timed stages: the putative matches FGR starts from, for the inlier ratio.
            pairs = putative_correspondences(query, prepared_map, self.features.matching_workers)
        return GlobalStage(query, pairs, np.asarray(result.transformation, dtype=np.float64).copy(),
                           float(result.fitness), dict(timer.timings), seconds)


def build(kind: str) -> FeatureRegistration:
    """The method registered as ``kind``: fpfh_ransac, fpfh_ransac_icp, fgr, fgr_icp."""
    table = {"fpfh_ransac": ("ransac", False), "fpfh_ransac_icp": ("ransac", True),
             "fgr": ("fgr", False), "fgr_icp": ("fgr", True)}
    solver, icp = table[kind]
    return FeatureRegistration(kind, solver, icp)


__all__ = ["FeatureParams", "RansacParams", "FgrParams", "IcpParams", "FeatureRegistration",
           "GlobalStage", "GlobalStageStore", "GLOBAL_STAGES",
           "PreparedCloud", "compute_features", "putative_correspondences", "refine_icp", "build"]
