"""Indoor registration metrics of the paper's appendix, as the 3DMatch literature computes them.

* **RMSE** of a pair: the root mean square distance between the ground-truth correspondences
  moved by the estimate and by the ground truth. With a 3DMatch ``gt.info`` it is the closed
  form of the Redwood / 3DMatch protocol (Choi et al. 2015, ``mrEvaluateRegistration.m`` of
  ElasticReconstruction; the same formula in the 3DMatch toolbox and in Predator's
  ``lib/benchmark.py``)::

      E   = T_gt^-1 @ T_est                        (relative error transform)
      e   = [t_E ; q_E.xyz]                        (translation, vector part of E's unit
                                                    quaternion with w >= 0)
      p   = e^T Info e / Info[0, 0]                (Info[0, 0] = number of correspondences)
      RMSE = sqrt(p)

  ``Info`` is the 6x6 information matrix sum_k G_k^T G_k, G_k = [I | -[q_k]x], over the
  ground-truth correspondences q_k (``information_matrix``). The formula is a first-order
  approximation, reproduced exactly (the vector part of the quaternion, not the rotation angle)
  so the numbers compare with published ones. Without an information matrix,
  ``correspondence_rmse`` measures the RMSE directly over given ground-truth correspondence points.
* **RR**: share of pairs with RMSE < 0.2 m. The official 3DMatch / 3DLoMatch protocol leaves the
  pairs of consecutive fragments (j = i + 1) out of RR and averages the per-scene recalls;
  ``summarize_indoor`` reports that figure beside the plain share over all pairs.
* **IR**: share of a method's correspondences whose residual under the ground truth is below
  0.1 m. **FMR**: share of pairs whose IR exceeds 5 %.

Transforms follow the project convention: ``map ~= T @ query`` (for 3DMatch: map = fragment i,
query = fragment j, T = the gt.log matrix of the pair "i j").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.metrics import feature_matching_recall, inlier_ratio, points_array
from uppnet_runtime.se3 import transform_points

RMSE_THRESHOLD = 0.2  # metres: a pair is registered when its correspondence RMSE is below this
INDOOR_INLIER_THRESHOLD = 0.1  # metres: a correspondence is an inlier under T_gt within this
INDOOR_MIN_INLIER_RATIO = 0.05  # FMR: a pair counts when its inlier ratio exceeds this
MAX_GT_CORRESPONDENCES = 5000  # the 3DMatch toolbox keeps at most this many per pair


def _transform(value: np.ndarray, name: str) -> np.ndarray:
    matrix = np.asarray(value, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise UppnetError(f"{name} must be a finite (4, 4) transform, got shape {matrix.shape}")
    return matrix


def rotation_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix (or a (4, 4) transform), w >= 0.

    The component of largest magnitude is found first (w, x, y or z) and the others are taken
    from the matrix's off-diagonal sums and differences, which keeps it accurate for every angle.
    """
    matrix = np.asarray(rotation, dtype=np.float64)
    if matrix.shape == (4, 4):
        matrix = matrix[:3, :3]
    if matrix.shape != (3, 3) or not np.isfinite(matrix).all():
        raise UppnetError(f"rotation must be a finite (3, 3) matrix, got shape {matrix.shape}")
    m = matrix
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    candidates = (trace, m[0, 0], m[1, 1], m[2, 2])
    largest = int(np.argmax(candidates))
    if largest == 0:
        s = 2.0 * np.sqrt(max(1.0 + trace, 0.0))
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif largest == 1:
        s = 2.0 * np.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif largest == 2:
        s = 2.0 * np.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = 2.0 * np.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    quaternion = np.array(q, dtype=np.float64)
    quaternion /= np.linalg.norm(quaternion)
    return -quaternion if quaternion[0] < 0 else quaternion


def information_matrix(points: np.ndarray) -> np.ndarray:
    """The 6x6 information matrix sum_k G_k^T G_k, G_k = [I | -[q_k]x], of correspondence points
    ``q_k`` (K, 3), as the 3DMatch toolbox writes it to gt.info (``getGtInfoLog.m``).

    Its top-left 3x3 block is K I, so ``Info[0, 0]`` is the number of correspondences.
    """
    q = points_array(points, "points")
    if q.shape[0] == 0:
        raise UppnetError("an information matrix needs at least one correspondence point")
    skew_sum = np.array([[0.0, -q[:, 2].sum(), q[:, 1].sum()],
                         [q[:, 2].sum(), 0.0, -q[:, 0].sum()],
                         [-q[:, 1].sum(), q[:, 0].sum(), 0.0]])
    # [q]x^T [q]x = |q|^2 I - q q^T, summed over the points
    skew_gram = np.eye(3) * float(np.sum(q * q)) - q.T @ q
    info = np.zeros((6, 6))
    info[:3, :3] = np.eye(3) * q.shape[0]
    info[:3, 3:] = -skew_sum
    info[3:, :3] = -skew_sum.T
    info[3:, 3:] = skew_gram
    return info


def check_information(information: np.ndarray, name: str = "information") -> np.ndarray:
    """(6, 6) float64 information matrix, finite, symmetric and with Info[0, 0] > 0."""
    info = np.asarray(information, dtype=np.float64)
    if info.shape != (6, 6) or not np.isfinite(info).all():
        raise UppnetError(f"{name} must be a finite (6, 6) matrix, got shape {info.shape}")
    if not info[0, 0] > 0:
        raise UppnetError(f"{name}[0, 0] (the number of correspondences) must be positive, got {info[0, 0]}")
    if not np.allclose(info, info.T, rtol=1e-6, atol=1e-6 * abs(info[0, 0])):
        raise UppnetError(f"{name} must be symmetric")
    return info


def information_rmse(transform: np.ndarray, transform_gt: np.ndarray, information: np.ndarray) -> float:
    """The 3DMatch / Redwood RMSE of an estimate from the pair's gt.info matrix (see the module
    docstring): ``sqrt(e^T Info e / Info[0, 0])`` for ``E = T_gt^-1 T_est``.

    Args:
        transform: (4, 4) estimate, query -> map; transform_gt: (4, 4) ground truth.
        information: (6, 6) information matrix of the pair (gt.info).
    """
    estimate = _transform(transform, "transform")
    truth = _transform(transform_gt, "transform_gt")
    info = check_information(information)
    error = np.linalg.solve(truth, estimate)
    vector = np.concatenate([error[:3, 3], rotation_quaternion(error[:3, :3])[1:]])
    value = float(vector @ info @ vector) / float(info[0, 0])
    return float(np.sqrt(max(value, 0.0)))


def correspondence_rmse(transform: np.ndarray, transform_gt: np.ndarray, points: np.ndarray) -> float:
    """RMSE of ground-truth correspondences under the estimate: ``sqrt(mean_k |T p_k - T_gt p_k|^2)``.

    Args:
        transform, transform_gt: (4, 4) estimate and ground truth, query -> map.
        points: (K, 3) query-frame points of the ground-truth correspondences (K >= 1), e.g.
            ``ground_truth_correspondences``.
    """
    estimate = _transform(transform, "transform")
    truth = _transform(transform_gt, "transform_gt")
    query = points_array(points, "points")
    if query.shape[0] == 0:
        raise UppnetError("correspondence RMSE needs at least one ground-truth correspondence")
    residual = transform_points(estimate, query) - transform_points(truth, query)
    return float(np.sqrt(np.mean(np.sum(residual * residual, axis=1))))


def ground_truth_correspondences(map_points: np.ndarray, query_points: np.ndarray, transform_gt: np.ndarray,
                                 radius: float, max_count: int | None = MAX_GT_CORRESPONDENCES,
                                 seed: int = 0) -> np.ndarray:
    """The query points of the overlap: those that, moved by ``transform_gt``, have a map point
    within ``radius`` (metres). At most ``max_count`` of them, drawn without replacement with
    ``seed`` (None keeps all). Returns (K, 3) float64 query-frame points (K may be 0)."""
    from scipy.spatial import cKDTree

    truth = _transform(transform_gt, "transform_gt")
    map_cloud = points_array(map_points, "map_points")
    query = points_array(query_points, "query_points")
    if not radius > 0:
        raise UppnetError(f"correspondence radius must be positive, got {radius}")
    if map_cloud.shape[0] == 0 or query.shape[0] == 0:
        return np.zeros((0, 3))
    distance, _ = cKDTree(map_cloud).query(transform_points(truth, query), distance_upper_bound=radius)
    overlap = query[np.isfinite(distance)]
    if max_count is not None and overlap.shape[0] > max_count:
        keep = np.random.default_rng(seed).choice(overlap.shape[0], size=int(max_count), replace=False)
        overlap = overlap[np.sort(keep)]
    return overlap


def pair_rmse(transform: np.ndarray, transform_gt: np.ndarray, information: np.ndarray | None = None,
              gt_points: np.ndarray | None = None) -> float:
    """The pair's RMSE: from ``information`` (gt.info) when given, else over ``gt_points``."""
    if information is not None:
        return information_rmse(transform, transform_gt, information)
    if gt_points is None:
        raise UppnetError("the RMSE needs an information matrix (gt.info) or ground-truth correspondence points")
    return correspondence_rmse(transform, transform_gt, gt_points)


@dataclass(frozen=True)
class IndoorPairMetrics:
    """The indoor metrics of one pair.

    Attributes:
        rmse: RMSE of the ground-truth correspondences under the estimate (metres).
        registered: rmse < the RMSE threshold (0.2 m).
        inlier_ratio: IR of the method's correspondences at 0.1 m, or None when none were given.
    """

    rmse: float
    registered: bool
    inlier_ratio: float | None = None


def evaluate_indoor_pair(transform: np.ndarray, transform_gt: np.ndarray, information: np.ndarray | None = None,
                         gt_points: np.ndarray | None = None, src_corr: np.ndarray | None = None,
                         dst_corr: np.ndarray | None = None, rmse_threshold: float = RMSE_THRESHOLD,
                         inlier_threshold: float = INDOOR_INLIER_THRESHOLD) -> IndoorPairMetrics:
    """RMSE, the registered flag and (with correspondences) IR of one pair.

    Args:
        transform: (4, 4) estimate, query -> map; transform_gt: (4, 4) ground truth.
        information: the pair's (6, 6) gt.info matrix; else ``gt_points`` (K, 3) query-frame
            ground-truth correspondence points give the RMSE directly.
        src_corr / dst_corr: optional (K, 3) query / map points of the method's correspondences.
    """
    if (src_corr is None) != (dst_corr is None):
        raise UppnetError("give both src_corr and dst_corr, or neither")
    rmse = pair_rmse(transform, transform_gt, information, gt_points)
    ratio = None
    if src_corr is not None:
        ratio = inlier_ratio(src_corr, dst_corr, transform_gt, threshold=inlier_threshold)
    return IndoorPairMetrics(rmse=rmse, registered=bool(rmse < rmse_threshold), inlier_ratio=ratio)


@dataclass(frozen=True)
class IndoorSummary:
    """Benchmark row over many pairs.

    Attributes:
        num_pairs: all pairs given.
        registration_recall: RR over all pairs.
        num_counted: pairs the official protocol counts for RR (non-consecutive fragments).
        registration_recall_counted: RR over those (NaN when there are none).
        scene_registration_recall: the mean over scenes of the per-scene RR of the counted pairs,
            as the 3DMatch benchmark scripts report it (NaN when there are none).
        mean_inlier_ratio: IR averaged over the pairs that have one (NaN when none has).
        feature_matching_recall: FMR over the pairs that have an IR (NaN when none has).
    """

    num_pairs: int
    registration_recall: float
    num_counted: int
    registration_recall_counted: float
    scene_registration_recall: float
    mean_inlier_ratio: float
    feature_matching_recall: float


def summarize_indoor(results: Sequence[IndoorPairMetrics], scenes: Sequence[str] | None = None,
                     counted: Sequence[bool] | None = None,
                     min_inlier_ratio: float = INDOOR_MIN_INLIER_RATIO) -> IndoorSummary:
    """Aggregate per-pair indoor metrics.

    Args:
        results: one IndoorPairMetrics per pair (at least one).
        scenes: the scene of each pair (default: all in one scene).
        counted: whether each pair counts for the official RR (3DMatch: not consecutive
            fragments; default: all count).
    """
    if len(results) == 0:
        raise UppnetError("cannot summarise zero indoor results")
    scenes = [""] * len(results) if scenes is None else list(scenes)
    counted = [True] * len(results) if counted is None else [bool(c) for c in counted]
    if len(scenes) != len(results) or len(counted) != len(results):
        raise UppnetError("scenes and counted need one entry per result")
    registered = np.array([r.registered for r in results], dtype=bool)
    mask = np.array(counted, dtype=bool)
    nan = float("nan")
    per_scene = []
    for scene in dict.fromkeys(s for s, c in zip(scenes, counted) if c):
        chosen = mask & np.array([s == scene for s in scenes])
        per_scene.append(float(registered[chosen].mean()))
    ratios = [r.inlier_ratio for r in results if r.inlier_ratio is not None]
    return IndoorSummary(
        num_pairs=len(results),
        registration_recall=float(registered.mean()),
        num_counted=int(mask.sum()),
        registration_recall_counted=float(registered[mask].mean()) if mask.any() else nan,
        scene_registration_recall=float(np.mean(per_scene)) if per_scene else nan,
        mean_inlier_ratio=float(np.mean(ratios)) if ratios else nan,
        feature_matching_recall=feature_matching_recall(ratios, min_inlier_ratio) if ratios else nan,
    )
