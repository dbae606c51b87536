"""Is this pose right? Evidence that does not rest on the learned scores alone, and the calibrated
confidence computed from it (docs/design.md, "Verification and confidence").

After RANSAC (and the final ICP) the winner is checked against the whole map:

* ``inlier_count`` / ``inlier_ratio``: RANSAC's own numbers on the winner's correspondences;
* ``fitness`` / ``rmse``: the share of the voxelised query that lands within ``fit_distance``
  of a map point under the pose, and the RMS distance of those points (voxels);
* ``occupancy``: the share of the query's occupied coarse voxels that fall on occupied map voxels;
* ``margin``: how far the winner's inlier count stands above the best candidate that is *far*
  from it (another pose more than ``far_translation`` / ``far_rotation_deg`` away), relative to
  the winner's count (1.0 when no far alternative exists);
* ``free_space_violations`` / ``free_space_checked``: map points that the pose puts where the
  scan saw through, of the map points in directions the scan saw (``uppnet_runtime.free_space``;
  None when the scan's sensor position is unknown);
* ``extent``: how much of the world the scan sees (``uppnet_runtime.scales.scan_extent``, in
  model voxels at the scan's own scale, before the scale ladder's factor): a small scan fits many
  places of a map, so the calibration weighs its evidence by it.

``Calibration`` turns the evidence into a confidence in [0, 1] with a logistic regression fitted on
validation positives and negatives (``uppnet.calibrate``) and stored in the model's manifest; the
pair is registered when the confidence clears ``Calibration.threshold``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np
from scipy.spatial import cKDTree

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.free_space import ScanRays, map_violations
from uppnet_runtime.metrics import rotation_error_deg
from uppnet_runtime.se3 import transform_points


@dataclass(frozen=True)
class VerificationCriteria:
    """Distances of the verification, in units of the model's voxel.

    fit_distance: a query point within this distance of a map point fits (fitness, rmse).
    occupancy_voxel: the coarse voxel of the occupancy agreement.
    far_translation / far_rotation_deg: a candidate this far from the winner is an alternative.
    """

    fit_distance: float = 1.0
    occupancy_voxel: float = 2.0
    far_translation: float = 3.0
    far_rotation_deg: float = 10.0


@dataclass(frozen=True)
class Evidence:
    """What speaks for (and against) one pose; every field is a plain number (JSON).
    place_score: the scan seen from above at the pose against the map's structure raster
    (``uppnet_runtime.place_ranking.pose_place_score``); None: not measured. extent: the
    scan's extent (module docstring); None: not measured."""

    inlier_count: int
    inlier_ratio: float
    fitness: float
    rmse: float
    occupancy: float
    margin: float
    free_space_violations: int | None = None
    free_space_checked: int | None = None
    place_score: float | None = None
    extent: float | None = None

    @property
    def free_space_percent(self) -> float | None:
        """100 x violations / checked (0.0 when nothing was checked; None when not measured)."""
        if self.free_space_violations is None or self.free_space_checked is None:
            return None
        return 100.0 * self.free_space_violations / max(self.free_space_checked, 1)

    def to_dict(self) -> dict:
        return {name: (None if value is None else
                       int(value) if isinstance(value, (int, np.integer)) else float(value))
                for name, value in asdict(self).items()}


@dataclass(frozen=True, eq=False)
class MapVerifier:
    """The query-independent half of the verification for one map (its level-0 points).

    tree: cKDTree of the points. occupied: sorted int64 keys of the occupied coarse voxels.
    voxel: the model's voxel (the unit of ``criteria``).
    """

    tree: cKDTree
    occupied: np.ndarray
    voxel: float
    criteria: VerificationCriteria

    @classmethod
    def build(cls, map_points: np.ndarray, voxel: float,
              criteria: VerificationCriteria = VerificationCriteria()) -> "MapVerifier":
        points = np.asarray(map_points, dtype=np.float64)
        keys = _voxel_keys(points, criteria.occupancy_voxel * voxel)
        return cls(tree=cKDTree(points), occupied=np.unique(keys), voxel=float(voxel),
                   criteria=criteria)

    def fit(self, query_points: np.ndarray, transformation: np.ndarray) -> tuple[float, float, float]:
        """(fitness, rmse in voxels, occupancy) of (Q, 3) query points moved by the (4, 4) pose."""
        moved = transform_points(np.asarray(transformation, np.float64),
                                 np.asarray(query_points, np.float64))
        if moved.shape[0] == 0:
            return 0.0, math.inf, 0.0
        distance = self.criteria.fit_distance * self.voxel
        gaps, _ = self.tree.query(moved, k=1, distance_upper_bound=distance)
        close = np.isfinite(gaps)
        fitness = float(close.mean())
        rmse = float(np.sqrt(np.mean(np.square(gaps[close])))) / self.voxel if close.any() \
            else math.inf
        keys = np.unique(_voxel_keys(moved, self.criteria.occupancy_voxel * self.voxel))
        position = np.searchsorted(self.occupied, keys).clip(max=self.occupied.size - 1)
        occupancy = float(np.mean(self.occupied[position] == keys)) if self.occupied.size else 0.0
        return fitness, rmse, occupancy


def _voxel_keys(points: np.ndarray, size: float) -> np.ndarray:
    """(N,) int64 keys of the voxels of edge ``size`` that hold (N, 3) points (21 bits a
    coordinate, offset so that +-1e6 voxels fit)."""
    cells = np.floor(points / size).astype(np.int64) + (1 << 20)
    return (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]


def margin_to_far_alternative(winner: int, transformations: list, inlier_counts: list,
                              criteria: VerificationCriteria, voxel: float) -> float:
    """(winner count - best far candidate's count) / winner count, in [0, 1]; 1.0 when no
    other candidate is far from the winner; 0.0 when the winner has no inliers or is the only
    candidate (one submap tried says nothing about a look-alike elsewhere: with the search's
    first round of one submap a scan of another place scored a margin of 1.0 and passed)."""
    best = inlier_counts[winner]
    if best <= 0 or len(inlier_counts) < 2:
        return 0.0
    rivals = [count for index, (pose, count) in enumerate(zip(transformations, inlier_counts))
              if index != winner and _far(pose, transformations[winner], criteria, voxel)]
    return float(max(0, best - max(rivals))) / best if rivals else 1.0


def _far(pose: np.ndarray, other: np.ndarray, criteria: VerificationCriteria, voxel: float) -> bool:
    gap = float(np.linalg.norm(np.asarray(pose)[:3, 3] - np.asarray(other)[:3, 3]))
    turn = rotation_error_deg(np.asarray(pose)[:3, :3], np.asarray(other)[:3, :3])
    return gap > criteria.far_translation * voxel or turn > criteria.far_rotation_deg


# --- the calibrated confidence --------------------------------------------------------------
# evidence where a larger value speaks against the pose
WORSE_WHEN_HIGHER = ("rmse", "free_space_violations", "free_space_percent")
FEATURE_NAMES = ("log1p_inlier_count", "inlier_ratio", "fitness", "rmse", "occupancy", "margin",
                 "log1p_free_space_percent")
# the features of calibrations fitted before the free-space check (still read)
FEATURE_NAMES_V1 = FEATURE_NAMES[:6]
# ... and with the top-down place score of the pose
FEATURE_NAMES_PLACES = FEATURE_NAMES + ("place_score",)
# ... and with the scan's extent (fitted on scans of every size)
FEATURE_NAMES_EXTENT = FEATURE_NAMES_PLACES + ("log_extent",)
KNOWN_FEATURE_SETS = (FEATURE_NAMES_EXTENT, FEATURE_NAMES_PLACES, FEATURE_NAMES, FEATURE_NAMES_V1)


def evidence_features(evidence: Evidence, names: tuple[str, ...] = FEATURE_NAMES,
                      missing_percent: float = 0.0, missing_place: float = 0.0,
                      missing_extent: float = 1.0) -> np.ndarray:
    """The logistic model's inputs, (F,) float64 in ``names`` order (one of
    KNOWN_FEATURE_SETS); evidence without the free-space check (sensor unknown) counts
    ``missing_percent`` per cent of violations, evidence without a place score
    ``missing_place``, evidence without an extent ``missing_extent``."""
    rmse = evidence.rmse if math.isfinite(evidence.rmse) else 1.0
    percent = evidence.free_space_percent
    values = {"log1p_inlier_count": math.log1p(max(evidence.inlier_count, 0)),
              "inlier_ratio": evidence.inlier_ratio, "fitness": evidence.fitness, "rmse": rmse,
              "occupancy": evidence.occupancy, "margin": evidence.margin,
              "log1p_free_space_percent": math.log1p(
                  missing_percent if percent is None else percent),
              "place_score": missing_place if evidence.place_score is None
              else evidence.place_score,
              "log_extent": math.log(max(missing_extent if evidence.extent is None
                                         else evidence.extent, 1.0))}
    return np.array([values[name] for name in names], dtype=np.float64)


@dataclass(frozen=True)
class Calibration:
    """A logistic regression from evidence features to P(pose right), and the acceptance threshold.

    weights: (F,) per ``feature_names`` (one of KNOWN_FEATURE_SETS: FEATURE_NAMES_PLACES,
    FEATURE_NAMES for calibrations fitted before the place score, FEATURE_NAMES_V1 before the
    free-space check; None: the one with as many names as weights); bias. threshold: the least
    confidence that registers. Evidence without the free-space check (the scan's sensor
    unknown) or without a place score counts the value of the median right pose of the fit
    (``fitted_on["positive_medians"]``): neither for nor against.
    fitted_on: what it was fitted on (indexes, counts, the false-accept rate, the command).
    feature_ranges: (F,) (least, most) of each feature over the evidence the fit saw; features are
        clipped into it before the regression, so evidence outside what the calibration saw is
        not extrapolated (a clutter scan with a handful of correspondences can have an inlier
        ratio far above any the fit saw: unclipped, its ratio weight alone made it
        "confident"). None (calibrations written before): no clipping.
    """

    weights: tuple[float, ...]
    bias: float
    threshold: float
    feature_names: tuple[str, ...] | None = None
    fitted_on: dict = field(default_factory=dict)
    feature_ranges: tuple[tuple[float, float], ...] | None = None

    def __post_init__(self) -> None:
        if self.feature_names is None:     # named by the number of weights
            by_count = {len(names): names for names in KNOWN_FEATURE_SETS}
            object.__setattr__(self, "feature_names",
                               by_count.get(len(self.weights), FEATURE_NAMES))
        names = tuple(self.feature_names)
        if names not in KNOWN_FEATURE_SETS or len(self.weights) != len(names):
            raise UppnetError(f"calibration: expects features {list(FEATURE_NAMES_EXTENT)} (or "
                              f"the first {len(FEATURE_NAMES_PLACES)}, {len(FEATURE_NAMES)} or "
                              f"{len(FEATURE_NAMES_V1)}), got "
                              f"{list(self.feature_names)} with {len(self.weights)} weights")
        if not 0.0 <= self.threshold <= 1.0:
            raise UppnetError(f"calibration: threshold must be in [0, 1], got {self.threshold}")
        if self.feature_ranges is not None and (
                len(self.feature_ranges) != len(names)
                or any(len(r) != 2 or r[0] > r[1] for r in self.feature_ranges)):
            raise UppnetError(f"calibration: feature_ranges must hold {len(names)} "
                              "(least, most) pairs")

    def features(self, evidence: Evidence) -> np.ndarray:
        """(F,) the regression's inputs of ``evidence`` (before clipping)."""
        medians = self.fitted_on.get("positive_medians", {})
        typical = medians.get("free_space_percent")
        place = medians.get("place_score")
        return evidence_features(evidence, tuple(self.feature_names),
                                 0.0 if typical is None else float(typical),
                                 0.0 if place is None else float(place),
                                 float(medians.get("extent") or 1.0))

    @property
    def uses_place_score(self) -> bool:
        return "place_score" in self.feature_names

    def confidence(self, evidence: Evidence) -> float:
        features = self.features(evidence)
        if self.feature_ranges is not None:
            ranges = np.asarray(self.feature_ranges, np.float64)
            features = np.clip(features, ranges[:, 0], ranges[:, 1])
        logit = float(np.dot(self.weights, features) + self.bias)
        return float(1.0 / (1.0 + math.exp(-max(min(logit, 60.0), -60.0))))

    def to_dict(self) -> dict:
        values = {"weights": [float(w) for w in self.weights], "bias": float(self.bias),
                  "threshold": float(self.threshold), "feature_names": list(self.feature_names),
                  "fitted_on": self.fitted_on}
        if self.feature_ranges is not None:
            values["feature_ranges"] = [[float(a), float(b)] for a, b in self.feature_ranges]
        return values

    @classmethod
    def from_dict(cls, values: dict, source: object = "calibration") -> "Calibration":
        if not isinstance(values, dict):
            raise UppnetError("calibration must be an object", source)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise UppnetError(f"calibration has unknown keys {unknown}", source)
        try:
            return cls(weights=tuple(float(w) for w in values["weights"]),
                       bias=float(values["bias"]), threshold=float(values["threshold"]),
                       feature_names=None if values.get("feature_names") is None else
                       tuple(values["feature_names"]),
                       fitted_on=dict(values.get("fitted_on", {})),
                       feature_ranges=None if values.get("feature_ranges") is None else
                       tuple((float(a), float(b)) for a, b in values["feature_ranges"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise UppnetError(f"calibration is malformed ({exc})", source) from None


def fit_logistic(features: np.ndarray, labels: np.ndarray, l2: float = 1e-2,
                 iterations: int = 200) -> tuple[np.ndarray, float]:
    """Regularised logistic regression by Newton's method on standardised features.

    features (N, F) float64, labels (N,) {0, 1}. Returns (weights (F,), bias) in the original
    feature units.
    """
    x = np.asarray(features, np.float64)
    y = np.asarray(labels, np.float64)
    if x.ndim != 2 or x.shape[0] != y.shape[0] or not (0 < y.sum() < y.size):
        raise UppnetError("calibration needs positives and negatives with one feature row each")
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale[scale == 0] = 1.0
    z = np.c_[(x - mean) / scale, np.ones(len(x))]
    theta = np.zeros(z.shape[1])
    penalty = np.r_[np.full(z.shape[1] - 1, l2), 0.0]
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(z @ theta, -60, 60)))
        gradient = z.T @ (p - y) + penalty * theta
        hessian = (z * (p * (1 - p))[:, None]).T @ z + np.diag(penalty + 1e-9)
        step = np.linalg.solve(hessian, gradient)
        theta -= step
        if np.max(np.abs(step)) < 1e-10:
            break
    weights = theta[:-1] / scale
    return weights, float(theta[-1] - np.dot(weights, mean))


def acceptance_threshold(negative_confidences: np.ndarray, max_false_accept: float = 0.01,
                         floor: float = 0.5) -> float:
    """The least threshold (>= ``floor``) that accepts at most ``max_false_accept`` of the
    negatives: above the (1 - rate) quantile of their confidences."""
    values = np.sort(np.asarray(negative_confidences, np.float64))
    allowed = int(math.floor(max_false_accept * values.size))
    if values.size == 0:
        return floor
    kth = values[values.size - allowed - 1]     # accepting only above this keeps `allowed` FAs
    return float(min(max(floor, np.nextafter(kth, 1.0)), 1.0))


def decide(evidence: Evidence, calibration: Calibration | None, pose,
           min_confidence: float | None = None) -> tuple[bool, float | None, str]:
    """(registered, confidence or None, one-line reason).

    A winner with fewer than ``pose.min_inliers`` RANSAC inliers is never registered. Beyond
    that, with a calibration: registered when confidence >= ``min_confidence`` (None: the
    calibration's threshold); the reason names the evidence that fell below its median on the
    calibration's positives. Without one: the other minimums of ``pose`` (a PoseConfig), the
    first that fails named.
    """
    if evidence.inlier_count < pose.min_inliers:      # too few to be a pose, whatever the rest
        return False, None if calibration is None else calibration.confidence(evidence), (
            f"not registered: {evidence.inlier_count} RANSAC inliers < min_inliers "
            f"{pose.min_inliers}")
    if calibration is None:
        for name, least in (("inlier_ratio", pose.min_inlier_ratio),
                            ("fitness", pose.min_fitness), ("occupancy", pose.min_occupancy)):
            value = getattr(evidence, name)
            if value < least:
                return False, None, f"not registered: {name} {value:.3f} < minimum {least}"
        return True, None, (f"registered: {evidence.inlier_count} inliers, inlier ratio "
                            f"{evidence.inlier_ratio:.3f}, fitness {evidence.fitness:.3f}, "
                            f"occupancy {evidence.occupancy:.3f}")
    confidence = calibration.confidence(evidence)
    threshold = calibration.threshold if min_confidence is None else float(min_confidence)
    summary = (f"{evidence.inlier_count} inliers, fitness {evidence.fitness:.2f}, occupancy "
               f"{evidence.occupancy:.2f}, margin {evidence.margin:.2f}"
               + ("" if evidence.free_space_percent is None else
                  f", {evidence.free_space_percent:.1f}% of the map in the scan's free space"))
    if confidence >= threshold:
        return True, confidence, f"registered: confidence {confidence:.3f} >= {threshold:.3f} ({summary})"
    medians = calibration.fitted_on.get("positive_medians", {})
    values = dict(evidence.to_dict(), free_space_percent=evidence.free_space_percent)
    counts = ("free_space_violations", "free_space_checked")   # the percent speaks for them
    known = {name: value for name, value in values.items()
             if name not in counts and value is not None and medians.get(name) is not None}
    weak = [name for name, value in known.items()
            if name not in WORSE_WHEN_HIGHER and value < medians[name]]
    weak += [name for name, value in known.items()          # these read: above the median
             if name in WORSE_WHEN_HIGHER and value > medians[name]]
    detail = f"; weak: {', '.join(weak)}" if weak else ""
    return False, confidence, (f"not registered: confidence {confidence:.3f} < {threshold:.3f} "
                               f"({summary}{detail})")


def translation_constraint(normals: np.ndarray) -> tuple[float, np.ndarray]:
    """How well point-to-plane residuals fix the translation: the smallest eigenvalue of
    sum(n n^T) / N over (N, 3) unit normals, and its eigenvector (the weakest direction).
    About 1/3 for normals spread over the sphere; ~0 for one plane or a straight corridor."""
    normals = np.asarray(normals, np.float64)
    if normals.shape[0] == 0:
        return 0.0, np.array([1.0, 0.0, 0.0])
    moments = normals.T @ normals / normals.shape[0]
    values, vectors = np.linalg.eigh(moments)
    return float(values[0]), vectors[:, 0]


def verify_pair(verifier: MapVerifier, query_points: np.ndarray, pair, transformation: np.ndarray,
                calibration: Calibration | None, pose,
                min_confidence: float | None = None,
                rays: ScanRays | None = None,
                places=None, extent: float | None = None) -> tuple[bool, float | None, str, dict]:
    """The decision on a ``PairRegistration``'s winner under ``transformation`` (its refined
    pose, (4, 4), local frames) from its evidence; the runner-up (the candidate with the most
    inliers after the winner) gets its evidence too. query_points: (Q, 3) level-0 query points.
    rays: the scan's free space in the query's local frame (None: sensor unknown, no
    free-space evidence). places: the query's place match (``uppnet_runtime.ranking.QueryPlaces``),
    whose ``score`` of a (4, 4) pose is the place evidence (None: not measured). extent: the
    scan's extent (``Evidence.extent``).
    Returns (registered, confidence or None, reason, {"winner": ..., "runner_up": ... or None})."""
    candidates = list(pair.candidates)
    poses = [np.asarray(c.ransac.transformation) for c in candidates]
    counts = [int(c.ransac.inlier_count) for c in candidates]
    winner = candidates.index(pair.chosen)

    def evidence_of(index: int, pose_matrix: np.ndarray) -> Evidence:
        ransac = candidates[index].ransac
        free_space = (None, None) if rays is None else map_violations(
            rays, verifier.tree, pose_matrix)
        return Evidence(int(ransac.inlier_count), float(ransac.inlier_ratio),
                        *verifier.fit(query_points, pose_matrix),
                        margin_to_far_alternative(index, poses, counts, verifier.criteria,
                                                  verifier.voxel), *free_space,
                        None if places is None else float(places.score(pose_matrix)), extent)

    evidence = evidence_of(winner, transformation)
    others = [i for i in range(len(candidates)) if i != winner]
    second = max(others, key=lambda i: (counts[i], -i)) if others else None
    runner_up = None if second is None else evidence_of(second, poses[second])
    registered, confidence, reason = decide(evidence, calibration, pose, min_confidence)
    return registered, confidence, reason, {
        "winner": evidence.to_dict(),
        "runner_up": None if runner_up is None else runner_up.to_dict()}
