"""Rigid transforms in 3D: 4x4 homogeneous matrices (float64) and rotations (3x3 float64).

Convention of the project: a transform T takes query coordinates into map coordinates,
``map ~= T @ query`` (points as homogeneous column vectors).
"""

from __future__ import annotations

import numpy as np

from uppnet_runtime.errors import UppnetError


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build a homogeneous transform.

    Args:
        rotation: ``(3, 3)`` rotation matrix.
        translation: ``(3,)`` translation vector.

    Returns:
        ``(4, 4) float64`` matrix ``[[R, t], [0, 1]]``.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64).reshape(-1)
    if rotation.shape != (3, 3):
        raise UppnetError(f"rotation must have shape (3, 3), got {rotation.shape}")
    if translation.shape != (3,):
        raise UppnetError(f"translation must have 3 values, got {translation.shape[0]}")
    transform = np.eye(4, dtype=np.float64)
    transform[:3, :3] = rotation
    transform[:3, 3] = translation
    return transform


def _checked_transform(transform: np.ndarray) -> np.ndarray:
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4):
        raise UppnetError(f"a transform must have shape (4, 4), got {transform.shape}")
    return transform


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, ``[[R^T, -R^T t], [0, 1]]``.

    Args:
        transform: ``(4, 4)`` rigid transform.

    Returns:
        ``(4, 4) float64``.
    """
    transform = _checked_transform(transform)
    rotation_t = transform[:3, :3].T
    return make_transform(rotation_t, -rotation_t @ transform[:3, 3])


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a transform to points: ``R @ p + t`` for every row ``p``.

    Args:
        transform: ``(4, 4)`` rigid transform.
        points: ``(N, 3)`` real array.

    Returns:
        ``(N, 3)`` array, computed in float64 and returned as float32 for float32 input, float64
        otherwise.
    """
    transform = _checked_transform(transform)
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise UppnetError(f"points must have shape (N, 3), got {points.shape}")
    moved = points.astype(np.float64, copy=False) @ transform[:3, :3].T + transform[:3, 3]
    return moved.astype(np.result_type(points.dtype, np.float32), copy=False)


def axis_angle_rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` (right hand) about ``axis`` (Rodrigues' formula).

    Args:
        axis: ``(3,)`` non-zero vector (normalised here).
        angle_rad: rotation angle in radians.

    Returns:
        ``(3, 3) float64`` rotation matrix.
    """
    axis = np.asarray(axis, dtype=np.float64).reshape(-1)
    norm = np.linalg.norm(axis) if axis.shape == (3,) else 0.0
    if not norm > 0.0:
        raise UppnetError("a rotation axis must be a non-zero 3-vector")
    x, y, z = axis / norm
    cross = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle_rad) * cross + (1.0 - np.cos(angle_rad)) * (cross @ cross)


def random_rotation(rng: np.random.Generator | int | None, max_angle_deg: float = 180.0) -> np.ndarray:
    """A random rotation: axis uniform on the unit sphere, angle uniform in [0, max_angle_deg].

    Args:
        rng: a NumPy Generator (or a seed for one).
        max_angle_deg: the largest rotation angle, in degrees (180 covers all rotations).

    Returns:
        ``(3, 3) float64`` rotation matrix.
    """
    rng = np.random.default_rng(rng)
    axis = rng.normal(size=3)
    while not np.linalg.norm(axis) > 0.0:
        axis = rng.normal(size=3)
    angle = np.deg2rad(rng.uniform(0.0, float(max_angle_deg)))
    return axis_angle_rotation(axis, angle)


def rotation_about_z(yaw_rad: float) -> np.ndarray:
    """Rotation by ``yaw_rad`` about the vertical z axis.

    Returns:
        ``(3, 3) float64`` rotation matrix.
    """
    cos_yaw, sin_yaw = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[cos_yaw, -sin_yaw, 0.0], [sin_yaw, cos_yaw, 0.0], [0.0, 0.0, 1.0]])


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a rotation, ``arccos((tr(R) - 1) / 2)`` in degrees, in [0, 180].

    Args:
        rotation: ``(3, 3)`` rotation matrix.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape != (3, 3):
        raise UppnetError(f"rotation must have shape (3, 3), got {rotation.shape}")
    cosine = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosine)))


def scale_transform(transform: np.ndarray, factor: float) -> np.ndarray:
    """(4, 4) rigid transform of clouds scaled by ``factor``: same rotation, translation x factor."""
    scaled = np.array(transform, dtype=np.float64)
    scaled[:3, 3] *= factor
    return scaled
