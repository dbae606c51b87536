"""Final point-to-plane ICP (NumPy/SciPy) that polishes a coarse registration.

The query's level-0 points (source) are aligned to the map's level-0 points (target, with normals
estimated once per map by local PCA) starting from the coarse transform. Each iteration pairs every
moved source point with its nearest target point within the ICP distance (a cKDTree built once per
call), solves the linearised point-to-plane least squares for a small rotation and translation
(6 x 6 normal equations), and applies it; the loop stops after ``max_iterations`` or when fitness
and RMSE change less than the relative thresholds (the same rule and the same numbers as open3d's
``registration_icp``, which this replaces; ``benchmarks/icp_vs_open3d.py`` compares the two).

The linearisation is taken about the centroid of the matched source points, so clouds in survey
coordinates (1e5-1e7 m) give a well-conditioned system. The refinement is accepted unless it
lowers the fraction of source points that have a target point within the ICP distance
("fitness") by more than ``IcpCriteria.fitness_tolerance``; otherwise the coarse transform is kept.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError

# A point-to-plane update has 6 unknowns: fewer correspondences cannot determine it.
MIN_POINT_TO_PLANE_CORRESPONDENCES = 6
# Fewer neighbours than this span no plane: such a point gets DEFAULT_NORMAL (as open3d does).
MIN_NORMAL_NEIGHBORS = 3
DEFAULT_NORMAL = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class IcpCriteria:
    """Settings of the final ICP, in units of the model's voxel (config.geometry.voxel).

    distance_voxels: largest source-target distance of a correspondence (x voxel).
    normal_radius_voxels: radius of the map normal estimation (x voxel).
    normal_max_neighbors: most neighbours used per normal (the nearest within the radius).
    max_iterations: ICP iterations.
    relative_fitness / relative_rmse: stop when an iteration changes fitness and RMSE by less.
    normal_chunk_points: map points whose normals are computed at once (bounds the memory of the
        (chunk, normal_max_neighbors, 3) neighbourhood array).
    workers: cKDTree query threads (-1 = all cores).
    fitness_tolerance: the refined pose is kept unless its fitness drops by more than this (a
        point-to-plane fit may lose a few point-to-point inliers while it gets closer).
    source_stride: the iterations align every ``source_stride``-th source point; the fitness and
        RMSE before and after are still those of every point (1: all points throughout; the
        180-degree twin, a rival that only needs its fitness, uses a coarser stride:
        ``VerificationSettings.twin_stride``).
    """

    distance_voxels: float = 1.0
    normal_radius_voxels: float = 3.0
    normal_max_neighbors: int = 30
    max_iterations: int = 30
    relative_fitness: float = 1e-6
    relative_rmse: float = 1e-6
    normal_chunk_points: int = 65536
    workers: int = 1
    fitness_tolerance: float = 0.01
    source_stride: int = 1

    def __post_init__(self) -> None:
        if not (self.distance_voxels > 0 and self.normal_radius_voxels > 0):
            raise UppnetError("IcpCriteria: distance_voxels and normal_radius_voxels must be > 0")
        if self.normal_max_neighbors < MIN_NORMAL_NEIGHBORS:
            raise UppnetError(f"IcpCriteria: normal_max_neighbors must be >= "
                              f"{MIN_NORMAL_NEIGHBORS}, got {self.normal_max_neighbors}")
        if self.max_iterations < 0 or self.normal_chunk_points < 1:
            raise UppnetError("IcpCriteria: max_iterations must be >= 0 and "
                              "normal_chunk_points >= 1")
        if self.relative_fitness < 0 or self.relative_rmse < 0:
            raise UppnetError("IcpCriteria: relative_fitness and relative_rmse must be >= 0")
        if isinstance(self.source_stride, bool) or not isinstance(self.source_stride, int) or \
                self.source_stride < 1:
            raise UppnetError(f"IcpCriteria: source_stride must be an integer >= 1, got "
                              f"{self.source_stride!r}")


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
    """Unit normals of the map's level-0 points by local PCA.

    Args:
        points: (N, 3) float map points (model units).
        config: the model config (its voxel scales the radius).
        criteria: ``normal_radius_voxels`` and ``normal_max_neighbors`` choose each point's
            neighbourhood: its nearest ``normal_max_neighbors`` points (itself included) within the
            radius.

    Returns:
        (N, 3) float32: per point the eigenvector of the smallest eigenvalue of its neighbourhood's
        covariance (sign arbitrary); DEFAULT_NORMAL where fewer than MIN_NORMAL_NEIGHBORS
        neighbours exist.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.empty(points.shape, dtype=np.float32)
    if points.shape[0] == 0:
        return normals
    origin = points.mean(axis=0)
    local = points - origin  # covariances of survey coordinates lose nothing
    tree = cKDTree(local)
    radius = criteria.normal_radius_voxels * config.geometry.voxel
    k = min(criteria.normal_max_neighbors, points.shape[0])
    for start in range(0, points.shape[0], criteria.normal_chunk_points):
        chunk = local[start:start + criteria.normal_chunk_points]
        distances, indices = tree.query(chunk, k=k, distance_upper_bound=radius,
                                        workers=criteria.workers)
        distances = distances.reshape(chunk.shape[0], k)
        indices = indices.reshape(chunk.shape[0], k)
        valid = np.isfinite(distances)  # (C, k); a missing neighbour has index N
        count = valid.sum(axis=1)
        neighbours = local[np.where(valid, indices, 0)] * valid[..., None]  # (C, k, 3)
        mean = neighbours.sum(axis=1) / np.maximum(count, 1)[:, None]
        centred = (neighbours - mean[:, None, :]) * valid[..., None]
        covariance = np.einsum("cki,ckj->cij", centred, centred)  # (C, 3, 3)
        _, vectors = np.linalg.eigh(covariance)  # eigenvalues ascending
        chunk_normals = vectors[:, :, 0]
        chunk_normals[count < MIN_NORMAL_NEIGHBORS] = DEFAULT_NORMAL
        normals[start:start + chunk.shape[0]] = chunk_normals
    return normals


@dataclass(frozen=True)
class _Evaluation:
    """Correspondences of the moved source under one transform: ``matched`` (S,) bool, ``target``
    (S,) int index of the nearest target point (valid where matched), fitness and RMSE."""

    moved: np.ndarray
    matched: np.ndarray
    target: np.ndarray
    fitness: float
    rmse: float


def _evaluate(tree: cKDTree, source: np.ndarray, transform: np.ndarray, distance: float,
              workers: int) -> _Evaluation:
    moved = source @ transform[:3, :3].T + transform[:3, 3]
    distances, indices = tree.query(moved, k=1, distance_upper_bound=distance, workers=workers)
    matched = np.isfinite(distances)
    count = int(matched.sum())
    fitness = count / max(source.shape[0], 1)
    rmse = float(np.sqrt(np.mean(distances[matched] ** 2))) if count else 0.0
    return _Evaluation(moved=moved, matched=matched, target=indices, fitness=fitness, rmse=rmse)


def _euler_zyx(angles: np.ndarray) -> np.ndarray:
    """(3, 3) rotation Rz(c) Ry(b) Rx(a) of angles (a, b, c) in radians."""
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _point_to_plane_step(moved: np.ndarray, target: np.ndarray, normals: np.ndarray
                         ) -> np.ndarray | None:
    """(4, 4) update that moves ``moved`` (K, 3) towards the planes through ``target`` (K, 3)
    with ``normals`` (K, 3), linearised about the centroid of ``moved``; None when the 6 x 6
    system is singular."""
    centre = moved.mean(axis=0)
    p = moved - centre
    q = target - centre
    residual = np.einsum("ki,ki->k", p - q, normals)  # (K,)
    jacobian = np.hstack([np.cross(p, normals), normals])  # (K, 6)
    try:
        update = np.linalg.solve(jacobian.T @ jacobian, -jacobian.T @ residual)
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(update)):
        return None
    rotation = _euler_zyx(update[:3])
    step = np.eye(4)
    step[:3, :3] = rotation
    step[:3, 3] = update[3:] + centre - rotation @ centre  # about the centroid
    return step


def refine_point_to_plane(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray,
                          initial: np.ndarray, config: ModelConfig,
                          criteria: IcpCriteria = IcpCriteria(),
                          target_tree: cKDTree | None = None) -> IcpReport:
    """Point-to-plane ICP of ``source`` onto ``target``.

    Args:
        source: (Q, 3) float query points.
        target: (N, 3) float map points; target_normals: (N, 3) their unit normals.
        initial: (4, 4) coarse transform (source -> target).
        config: the model config (its voxel scales the ICP distance).
        criteria: the ICP settings.
        target_tree: a cKDTree of exactly ``target`` (e.g. the map cache's verifier's), so
            repeated refinements on one map do not rebuild it; None: built here.

    Returns:
        IcpReport; its transformation is the refined (4, 4) float64 transform when the fitness did
        not drop, else ``initial``.
    """
    started = time.perf_counter()
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    normals = np.asarray(target_normals, dtype=np.float64)
    initial = np.asarray(initial, dtype=np.float64)
    if normals.shape != target.shape:
        raise UppnetError(f"refine: target normals {normals.shape} do not match the target "
                          f"points {target.shape}")
    distance = criteria.distance_voxels * config.geometry.voxel
    tree = cKDTree(target) if target_tree is None else target_tree
    if tree.n != target.shape[0]:
        raise UppnetError(f"refine: the target tree holds {tree.n} points, the target "
                          f"{target.shape[0]}")
    before = _evaluate(tree, source, initial, distance, criteria.workers)
    aligned = source[::criteria.source_stride]
    current = before if criteria.source_stride == 1 else \
        _evaluate(tree, aligned, initial, distance, criteria.workers)
    transform = initial.copy()
    for _ in range(criteria.max_iterations):
        if int(current.matched.sum()) < MIN_POINT_TO_PLANE_CORRESPONDENCES:
            break
        matched = current.target[current.matched]
        step = _point_to_plane_step(current.moved[current.matched], target[matched],
                                    normals[matched])
        if step is None:
            break
        transform = step @ transform
        previous, current = current, _evaluate(tree, aligned, transform, distance,
                                               criteria.workers)
        if abs(previous.fitness - current.fitness) < criteria.relative_fitness and \
                abs(previous.rmse - current.rmse) < criteria.relative_rmse:
            break
    if criteria.source_stride != 1:
        current = _evaluate(tree, source, transform, distance, criteria.workers)
    accepted = bool(current.fitness >= before.fitness - criteria.fitness_tolerance)
    kept = transform if accepted else initial.copy()
    return IcpReport(transformation=kept, fitness_before=before.fitness,
                     fitness_after=current.fitness, rmse_before=before.rmse,
                     rmse_after=current.rmse, accepted=accepted,
                     seconds=time.perf_counter() - started)
