"""Final point-to-plane ICP (open3d) that polishes a coarse registration.

The query's level-0 points (source) are aligned to the map's level-0 points (target, with normals
estimated once per map) starting from the coarse transform. The refinement is accepted only when
it does not lower the fraction of source points that have a target point within the ICP distance
(open3d's "fitness"); otherwise the coarse transform is kept.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from uppnet_runtime.config import ModelConfig


@dataclass(frozen=True)
class IcpCriteria:
    """Settings of the final ICP, in units of the model's voxel (config.geometry.voxel).

    distance_voxels: largest source-target distance of a correspondence (x voxel).
    normal_radius_voxels: radius of the map normal estimation (x voxel).
    normal_max_neighbors: most neighbours used per normal.
    max_iterations: ICP iterations.
    relative_fitness / relative_rmse: open3d's convergence thresholds.
    """

    distance_voxels: float = 1.0
    normal_radius_voxels: float = 3.0
    normal_max_neighbors: int = 30
    max_iterations: int = 30
    relative_fitness: float = 1e-6
    relative_rmse: float = 1e-6


@dataclass(frozen=True)
class IcpReport:
    """Before/after numbers of one refinement.

    transformation: (4, 4) float64, the transform kept (refined when accepted, else the coarse).
    fitness_*: fraction of source points with a target point within the ICP distance.
    rmse_*: RMS distance of those correspondences (model units).
    accepted: the refined transform was kept.
    seconds: wall time of the ICP (normals excluded).
    """

    transformation: np.ndarray
    fitness_before: float
    fitness_after: float
    rmse_before: float
    rmse_after: float
    accepted: bool
    seconds: float

    def to_dict(self) -> dict:
        values = asdict(self)
        values["transformation"] = np.asarray(self.transformation, dtype=np.float64).tolist()
        return values


def map_normals(points: np.ndarray, config: ModelConfig, criteria: IcpCriteria = IcpCriteria()
                ) -> np.ndarray:
    """(N, 3) float32 unit normals of the map's level-0 points (N, 3) (hybrid radius/kNN)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=criteria.normal_radius_voxels * config.geometry.voxel,
        max_nn=criteria.normal_max_neighbors))
    return np.asarray(cloud.normals, dtype=np.float32)


def refine_point_to_plane(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray,
                          initial: np.ndarray, config: ModelConfig,
                          criteria: IcpCriteria = IcpCriteria()) -> IcpReport:
    """Point-to-plane ICP of ``source`` (Q, 3) onto ``target`` (N, 3) with ``target_normals``
    (N, 3), from ``initial`` (4, 4) (source -> target). Returns the IcpReport."""
    import open3d as o3d

    started = time.perf_counter()
    registration = o3d.pipelines.registration
    source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(source, np.float64)))
    target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, np.float64)))
    target_cloud.normals = o3d.utility.Vector3dVector(np.asarray(target_normals, np.float64))
    distance = criteria.distance_voxels * config.geometry.voxel
    initial = np.asarray(initial, dtype=np.float64)
    before = registration.evaluate_registration(source_cloud, target_cloud, distance, initial)
    after = registration.registration_icp(
        source_cloud, target_cloud, distance, initial,
        registration.TransformationEstimationPointToPlane(),
        registration.ICPConvergenceCriteria(relative_fitness=criteria.relative_fitness,
                                            relative_rmse=criteria.relative_rmse,
                                            max_iteration=criteria.max_iterations))
    accepted = bool(after.fitness >= before.fitness)
    kept = np.asarray(after.transformation, dtype=np.float64) if accepted else initial.copy()
    return IcpReport(transformation=kept, fitness_before=float(before.fitness),
                     fitness_after=float(after.fitness), rmse_before=float(before.inlier_rmse),
                     rmse_after=float(after.inlier_rmse), accepted=accepted,
                     seconds=time.perf_counter() - started)
