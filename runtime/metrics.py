"""Registration metrics of the paper, with the KITTI conventions.

* RE = arccos((tr(R^T R_gt) - 1) / 2) in degrees, TE = ||t - t_gt|| in metres.
* A pair is registered when RE < 5 deg and TE < 2 m; RR = registered / all pairs; RE and TE are
  averaged over the registered pairs.
* IR = fraction of correspondences (query point -> map point) within 0.6 m under the ground truth;
  FMR = fraction of pairs whose IR exceeds 5 %.
* rho_s = V(map) / V(query) (axis-aligned bounding-box volumes), rho_p = n_map / n_query.

Transforms follow the project convention: ``map ~= T @ query``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.se3 import transform_points

DEFAULT_MAX_RE_DEG = 5.0  # KITTI registration criterion: rotation error below 5 degrees
DEFAULT_MAX_TE = 2.0  # KITTI registration criterion: translation error below 2 m
DEFAULT_INLIER_THRESHOLD = 0.6  # metres; a correspondence is an inlier under T_gt within this
DEFAULT_MIN_INLIER_RATIO = 0.05  # FMR: a pair counts when its inlier ratio exceeds this


def _rotation_block(matrix: np.ndarray, name: str) -> np.ndarray:
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape == (4, 4):
        return matrix[:3, :3]
    if matrix.shape != (3, 3):
        raise UppnetError(f"{name} must be a (3, 3) rotation or (4, 4) transform, got {matrix.shape}")
    return matrix


def _translation_part(value: np.ndarray, name: str) -> np.ndarray:
    value = np.asarray(value, dtype=np.float64)
    if value.shape == (4, 4):
        return value[:3, 3]
    value = value.reshape(-1)
    if value.shape != (3,):
        raise UppnetError(f"{name} must be a 3-vector or a (4, 4) transform, got {value.shape}")
    return value


def points_array(values: np.ndarray, name: str) -> np.ndarray:
    """(N, 3) float64 points; UppnetError naming ``name`` for another shape."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != 3:
        raise UppnetError(f"{name} must have shape (N, 3), got {values.shape}")
    return values


def rotation_error_deg(rotation: np.ndarray, rotation_gt: np.ndarray) -> float:
    """Relative rotation error RE in degrees, in [0, 180].

    Args:
        rotation: ``(3, 3)`` estimated rotation (or a ``(4, 4)`` transform).
        rotation_gt: ``(3, 3)`` ground-truth rotation (or a ``(4, 4)`` transform).
    """
    estimate = _rotation_block(rotation, "rotation")
    truth = _rotation_block(rotation_gt, "rotation_gt")
    cosine = np.clip((np.trace(estimate.T @ truth) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosine)))


def translation_error(translation: np.ndarray, translation_gt: np.ndarray) -> float:
    """Relative translation error TE = ||t - t_gt|| (metres).

    Args:
        translation: ``(3,)`` estimated translation (or a ``(4, 4)`` transform).
        translation_gt: ``(3,)`` ground-truth translation (or a ``(4, 4)`` transform).
    """
    estimate = _translation_part(translation, "translation")
    truth = _translation_part(translation_gt, "translation_gt")
    return float(np.linalg.norm(estimate - truth))


def is_registered(
    transform: np.ndarray,
    transform_gt: np.ndarray,
    max_re_deg: float = DEFAULT_MAX_RE_DEG,
    max_te: float = DEFAULT_MAX_TE,
) -> bool:
    """Whether an estimate counts as registered: RE < ``max_re_deg`` and TE < ``max_te`` (strict).

    Args:
        transform: ``(4, 4)`` estimate; transform_gt: ``(4, 4)`` ground truth.
    """
    return bool(
        rotation_error_deg(transform, transform_gt) < max_re_deg
        and translation_error(transform, transform_gt) < max_te
    )


def registration_recall(flags: Iterable[bool]) -> float:
    """RR: the fraction of pairs registered.

    Args:
        flags: one bool per pair (at least one).
    """
    values = np.asarray(list(flags), dtype=bool)
    if values.size == 0:
        raise UppnetError("registration recall needs at least one pair")
    return float(values.mean())


def inlier_ratio(
    src: np.ndarray,
    dst: np.ndarray,
    transform_gt: np.ndarray,
    threshold: float = DEFAULT_INLIER_THRESHOLD,
) -> float:
    """IR: the fraction of correspondences whose residual ``||T_gt src_i - dst_i||`` is below
    ``threshold``.

    Args:
        src: ``(K, 3)`` query points of the correspondences.
        dst: ``(K, 3)`` map points of the correspondences.
        transform_gt: ``(4, 4)`` ground truth (query -> map).
        threshold: inlier distance in metres.

    Returns:
        a float in [0, 1]; 0.0 when there are no correspondences.
    """
    src = points_array(src, "src")
    dst = points_array(dst, "dst")
    if src.shape != dst.shape:
        raise UppnetError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    if src.shape[0] == 0:
        return 0.0
    residuals = np.linalg.norm(transform_points(transform_gt, src) - dst, axis=1)
    return float(np.mean(residuals < threshold))


def feature_matching_recall(
    inlier_ratios: Iterable[float], min_ratio: float = DEFAULT_MIN_INLIER_RATIO
) -> float:
    """FMR: the fraction of pairs whose inlier ratio exceeds ``min_ratio``.

    Args:
        inlier_ratios: one IR per pair (at least one).
    """
    values = np.asarray(list(inlier_ratios), dtype=np.float64)
    if values.size == 0:
        raise UppnetError("feature matching recall needs at least one pair")
    return float(np.mean(values > min_ratio))


def bounding_box_volume(points: np.ndarray) -> float:
    """Volume of the axis-aligned bounding box of ``(N, 3)`` points (cubic metres)."""
    points = points_array(points, "points")
    if points.shape[0] == 0:
        raise UppnetError("bounding box of an empty point cloud")
    extent = points.max(axis=0) - points.min(axis=0)
    return float(np.prod(extent))


def spatial_imbalance(map_points: np.ndarray, query_points: np.ndarray) -> float:
    """rho_s = V(map) / V(query), the ratio of axis-aligned bounding-box volumes.

    Args:
        map_points: ``(N, 3)`` map cloud; query_points: ``(M, 3)`` query cloud.

    Raises:
        UppnetError: when either bounding box has zero volume (a flat or degenerate cloud).
    """
    map_volume = bounding_box_volume(map_points)
    query_volume = bounding_box_volume(query_points)
    for name, volume in (("map", map_volume), ("query", query_volume)):
        if not volume > 0.0:
            raise UppnetError(
                f"spatial imbalance undefined: the {name} cloud's bounding box has zero volume "
                f"(all points on a plane, a line or a point)"
            )
    return map_volume / query_volume


def point_imbalance(map_points: np.ndarray, query_points: np.ndarray) -> float:
    """rho_p = n_map / n_query.

    Args:
        map_points: ``(N, 3)`` map cloud; query_points: ``(M, 3)`` query cloud (M >= 1).
    """
    map_count = points_array(map_points, "map_points").shape[0]
    query_count = points_array(query_points, "query_points").shape[0]
    if query_count == 0:
        raise UppnetError("point imbalance undefined: the query cloud has no points")
    return map_count / query_count


@dataclass(frozen=True)
class RegistrationMetrics:
    """The metrics of one registered pair.

    Attributes:
        rotation_error_deg: RE in degrees.
        translation_error: TE in metres.
        registered: RE < max_re_deg and TE < max_te.
        inlier_ratio: IR of the given correspondences, or None when none were given.
    """

    rotation_error_deg: float
    translation_error: float
    registered: bool
    inlier_ratio: float | None = None


def evaluate_registration(
    transform: np.ndarray,
    transform_gt: np.ndarray,
    src_corr: np.ndarray | None = None,
    dst_corr: np.ndarray | None = None,
    max_re_deg: float = DEFAULT_MAX_RE_DEG,
    max_te: float = DEFAULT_MAX_TE,
    inlier_threshold: float = DEFAULT_INLIER_THRESHOLD,
) -> RegistrationMetrics:
    """RE, TE, the registered flag and (with correspondences) IR of one pair.

    Args:
        transform: ``(4, 4)`` estimate (query -> map); transform_gt: ``(4, 4)`` ground truth.
        src_corr: optional ``(K, 3)`` query points of the final correspondences.
        dst_corr: optional ``(K, 3)`` map points of the final correspondences.
    """
    if (src_corr is None) != (dst_corr is None):
        raise UppnetError("give both src_corr and dst_corr, or neither")
    rotation_error = rotation_error_deg(transform, transform_gt)
    translation = translation_error(transform, transform_gt)
    ratio = None
    if src_corr is not None:
        ratio = inlier_ratio(src_corr, dst_corr, transform_gt, threshold=inlier_threshold)
    return RegistrationMetrics(
        rotation_error_deg=rotation_error,
        translation_error=translation,
        registered=bool(rotation_error < max_re_deg and translation < max_te),
        inlier_ratio=ratio,
    )


@dataclass(frozen=True)
class RegistrationSummary:
    """Benchmark row over many pairs.

    Attributes:
        num_pairs: number of pairs.
        registration_recall: RR.
        mean_rotation_error_deg: RE averaged over registered pairs (NaN when none registered).
        mean_translation_error: TE averaged over registered pairs (NaN when none registered).
        mean_inlier_ratio: IR averaged over the pairs that have one (NaN when none has).
        feature_matching_recall: FMR over the pairs that have an IR (NaN when none has).
    """

    num_pairs: int
    registration_recall: float
    mean_rotation_error_deg: float
    mean_translation_error: float
    mean_inlier_ratio: float
    feature_matching_recall: float


def summarize_registrations(
    results: Sequence[RegistrationMetrics], min_inlier_ratio: float = DEFAULT_MIN_INLIER_RATIO
) -> RegistrationSummary:
    """Aggregate per-pair metrics the way the paper reports them (RE/TE over registered pairs)."""
    if len(results) == 0:
        raise UppnetError("cannot summarise zero registration results")
    registered = [result for result in results if result.registered]
    ratios = [result.inlier_ratio for result in results if result.inlier_ratio is not None]
    nan = float("nan")
    return RegistrationSummary(
        num_pairs=len(results),
        registration_recall=registration_recall(result.registered for result in results),
        mean_rotation_error_deg=float(np.mean([r.rotation_error_deg for r in registered]))
        if registered else nan,
        mean_translation_error=float(np.mean([r.translation_error for r in registered]))
        if registered else nan,
        mean_inlier_ratio=float(np.mean(ratios)) if ratios else nan,
        feature_matching_recall=feature_matching_recall(ratios, min_inlier_ratio) if ratios else nan,
    )
