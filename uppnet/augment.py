"""Training-time augmentation of the query, with the ground truth updated to match.

The query is cut to a random range around its sensor origin (optional), rotated about that origin
(a uniform yaw and a roll / pitch from a core-or-full mixture, ``AugmentConfig``) and jittered. If the rigid part of the change is
query' = A query, the new ground truth is T' = T A^-1, so T' query' = T query: the moved query still
lies where the original one did on the map. Jitter and cropping move or drop points without
changing the frame, so they leave T' as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from uppnet.train_config import AugmentConfig


@dataclass(frozen=True)
class AugmentedQuery:
    """One augmented query.

    points:       (M', 3) float32, the new query (M' <= M when it was cropped).
    T:            (4, 4) float64, ground truth query' -> map (T_original A^-1).
    A:            (4, 4) float64, the rigid change applied to the (cropped) query points.
    crop_radius:  the crop radius in metres, or None when the query was not cropped.
    """

    points: np.ndarray
    T: np.ndarray
    A: np.ndarray
    crop_radius: float | None


def tilt_half_width(rng: np.random.Generator, config: AugmentConfig) -> float:
    """The half-width (degrees) of this draw's roll / pitch interval: min(tilt_core_deg,
    max_tilt_deg) with probability ``tilt_core_probability``, else ``max_tilt_deg``. Always
    consumes exactly one uniform draw."""
    core = rng.uniform() < config.tilt_core_probability
    return min(config.tilt_core_deg, config.max_tilt_deg) if core else config.max_tilt_deg


def augmentation_rotation(rng: np.random.Generator, config: AugmentConfig) -> np.ndarray:
    """A random rotation (3, 3) float64: R = Rz(yaw) Ry(pitch) Rx(roll).

    yaw is uniform in [0, 2 pi) when ``config.random_yaw`` (else 0); roll and pitch are each
    uniform in [-h, h] degrees, h from ``tilt_half_width`` (the core / full mixture of
    ``AugmentConfig``). The draws happen in a fixed order (yaw, interval, pitch, roll) so the same
    generator state always gives the same rotation.
    """
    yaw = rng.uniform(0.0, 2.0 * np.pi)
    half_width = tilt_half_width(rng, config)
    pitch, roll = np.deg2rad(rng.uniform(-half_width, half_width, size=2))
    if not config.random_yaw:
        yaw = 0.0
    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def rotation_tilt_deg(rotation: np.ndarray) -> np.ndarray:
    """(2,) float64 (pitch, roll) in degrees of R = Rz(yaw) Ry(pitch) Rx(roll) (3, 3)."""
    _, pitch, roll = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_euler("ZYX")
    return np.rad2deg(np.array([pitch, roll]))


def range_crop_mask(points: np.ndarray, radius: float) -> np.ndarray:
    """(M,) bool: the points of ``points`` (M, 3) within ``radius`` of the origin in the x-y plane."""
    return np.einsum("ij,ij->i", points[:, :2], points[:, :2]) <= radius * radius


def augment_query(query_points: np.ndarray, T: np.ndarray, config: AugmentConfig,
                  rng: np.random.Generator) -> AugmentedQuery:
    """Crop, rotate and jitter a query in its own (sensor) frame; update the ground truth.

    query_points: (M, 3) float, the query in its sensor frame (origin = sensor).
    T:            (4, 4) float, ground truth query -> map.
    Returns an ``AugmentedQuery``; ``T' @ [q'; 1]`` lands where ``T @ [q; 1]`` did, up to the jitter.
    The random draws happen in a fixed order and count, so the result depends only on the
    generator's state.
    """
    points = np.asarray(query_points, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)

    crop_draw = rng.uniform()
    radius_draw = rng.uniform(config.crop_radius_min, config.crop_radius_max)
    if config.short_range_probability > 0.0:
        short_draw = rng.uniform()
        short_radius = rng.uniform(config.short_range_radius_min, config.short_range_radius_max)
        if short_draw < config.short_range_probability:
            crop_draw, radius_draw = -1.0, short_radius
    crop_radius = None
    if crop_draw < config.crop_probability:
        keep = range_crop_mask(points, radius_draw)
        if int(keep.sum()) >= config.crop_min_points:
            points = points[keep]
            crop_radius = float(radius_draw)

    A = np.eye(4)
    A[:3, :3] = augmentation_rotation(rng, config)
    moved = points @ A[:3, :3].T

    noise = rng.normal(0.0, 1.0, size=moved.shape) * config.jitter_sigma
    moved = moved + np.clip(noise, -config.jitter_clip, config.jitter_clip)

    T_new = T @ np.linalg.inv(A)
    return AugmentedQuery(points=moved.astype(np.float32), T=T_new, A=A, crop_radius=crop_radius)


def level_like_runtime(query_points: np.ndarray, T: np.ndarray, model_voxel: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The query (M, 3) turned by the runtime's levelling (``uppnet_runtime.local_frame.
    levelling_rotation`` at ``model_voxel``, the rotation ``uppnet-infer`` applies before the
    network) and the ground truth T (4, 4) query -> map updated to match: (points float32, T')."""
    from uppnet_runtime.local_frame import levelling_rotation

    points = np.asarray(query_points, dtype=np.float64)
    L = np.eye(4)
    L[:3, :3] = levelling_rotation(points, model_voxel)
    return (points @ L[:3, :3].T).astype(np.float32), np.asarray(T, dtype=np.float64) @ L.T


@dataclass(frozen=True)
class ScaledPair:
    """A training pair at the runtime's scale for its query.

    map_points: (N', 3) float64, the map (cut around the query when ``factor`` > 1), times factor.
    query_points: (M, 3) float64, the query times factor.
    T: (4, 4) float64, ground truth query -> map at that scale (the translation times factor).
    factor: the ``ScaleLadder`` factor (1: unchanged).
    """

    map_points: np.ndarray
    query_points: np.ndarray
    T: np.ndarray
    factor: float


def scale_like_runtime(map_points: np.ndarray, query_points: np.ndarray, T: np.ndarray,
                       model_voxel: float, config: AugmentConfig) -> ScaledPair:
    """Both clouds at the scale the runtime registers this query at (``AugmentConfig``).

    The factor is the default ``ScaleLadder``'s choice from the query's extent (``model_voxel``:
    the model's voxel in the clouds' units), exactly as ``uppnet-infer`` picks it. Scaling both
    clouds and T's translation by the same factor keeps ``T @ query`` on the map.
    """
    from uppnet_runtime.scales import ScaleLadder

    T = np.asarray(T, dtype=np.float64)
    query = np.asarray(query_points, dtype=np.float64)
    factor = ScaleLadder().choose(query, model_voxel=model_voxel).factor
    if factor == 1.0:
        return ScaledPair(np.asarray(map_points, dtype=np.float64), query, T, 1.0)
    cloud = np.asarray(map_points, dtype=np.float64)
    near = range_crop_mask(cloud - T[:3, 3], config.scaled_map_radius)
    scaled_T = T.copy()
    scaled_T[:3, 3] *= factor
    return ScaledPair(cloud[near] * factor, query * factor, scaled_T, float(factor))
