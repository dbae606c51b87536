"""The frames the pipeline works in: float32 coordinates around a float64 origin, levelled so that
gravity points along -z (docs/design.md, "Beyond the paper": local frame, gravity).

A ``LocalFrame`` maps caller coordinates to local ones, ``local = rotation @ (caller - origin)``.
The origin keeps survey coordinates (UTM: 1e5-1e7 m) exact; the rotation levels a tipped cloud
(a handheld scanner, a tilted mount), because the submap tiling measures extents in the ground
plane and the network was trained on nearly upright clouds. The levelling comes from the cloud's
dominant plane (``levelling_rotation``, a seeded RANSAC plane fit on a coarse voxel grid, its
normal turned to the side where most off-plane points lie) or from a gravity vector the caller
gives (an IMU).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.subsample import first_in_each_voxel

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class LevellingCriteria:
    """The dominant-plane fit, lengths in units of the model's voxel.

    plane_voxel: the voxel grid the plane is fitted on. plane_distance: inlier distance.
    iterations: RANSAC hypotheses (scored ``chunk`` at a time). max_points: voxels kept for the
    fit (a random subset of larger clouds). min_plane_share: with fewer plane inliers than this
    share of the voxels the cloud is left as it is (no trustworthy ground). seed: the RANSAC seed.
    max_tilt_deg: None takes the largest plane at any tilt (a scan tipped by 90 deg levels). A
    number is a prior for sensors known to stay within that tilt of upright (a handheld puck, a
    robot's tilted mount): the ground is then the largest plane whose normal, turned to the side
    where most off-plane points lie, is within this angle of the cloud's own z. Indoors the largest
    plane is often a corridor's wall or the ceiling (whose normal turns down), which level a scan
    on its side or upside down (``scripts/handheld_levelling.py``).
    """

    plane_voxel: float = 1.0
    plane_distance: float = 0.3
    iterations: int = 400
    chunk: int = 50
    max_points: int = 20000
    min_plane_share: float = 0.1
    seed: int = 0
    max_tilt_deg: float | None = None

    def __post_init__(self) -> None:
        if self.max_tilt_deg is not None and not 0.0 < self.max_tilt_deg <= 180.0:
            raise UppnetError(f"levelling: max_tilt_deg must lie in (0, 180], got {self.max_tilt_deg}")


@dataclass(frozen=True)
class LocalFrame:
    """local = rotation @ (caller - origin); origin (3,) float64, rotation (3, 3) float64."""

    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) caller points -> (N, 3) float64 local points."""
        return (np.asarray(points, np.float64) - self.origin) @ np.asarray(self.rotation).T

    def local_to_caller(self) -> np.ndarray:
        """(4, 4) transform taking local coordinates back to the caller's."""
        matrix = np.eye(4)
        matrix[:3, :3] = np.asarray(self.rotation).T
        matrix[:3, 3] = self.origin
        return matrix

    def caller_to_local(self) -> np.ndarray:
        """(4, 4) transform taking caller coordinates to local ones."""
        matrix = np.eye(4)
        matrix[:3, :3] = self.rotation
        matrix[:3, 3] = -np.asarray(self.rotation) @ self.origin
        return matrix


def between_frames(local: np.ndarray, map_frame: LocalFrame, query_frame: LocalFrame) -> np.ndarray:
    """A (4, 4) query-local -> map-local transform as caller query -> caller map coordinates."""
    return map_frame.local_to_caller() @ np.asarray(local, np.float64) @ query_frame.caller_to_local()


def bounding_box_centre(points: np.ndarray) -> np.ndarray:
    """(3,) float64 centre of the bounding box of (N, 3) points, rounded to whole units."""
    points = np.asarray(points, np.float64)
    return np.round((points.min(axis=0) + points.max(axis=0)) / 2.0)


def rotation_taking(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The smallest (3, 3) rotation that turns unit vector ``source`` onto ``target``."""
    a = np.asarray(source, np.float64) / np.linalg.norm(source)
    b = np.asarray(target, np.float64) / np.linalg.norm(target)
    axis, cosine = np.cross(a, b), float(np.dot(a, b))
    if np.linalg.norm(axis) < 1e-12:
        if cosine > 0:
            return np.eye(3)
        other = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(a, other)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + skew + skew @ skew / (1.0 + cosine)


def gravity_rotation(gravity: np.ndarray) -> np.ndarray:
    """(3, 3) rotation that turns the measured gravity (pointing down, any length) onto -z."""
    gravity = np.asarray(gravity, np.float64)
    if gravity.shape != (3,) or not np.all(np.isfinite(gravity)) or np.linalg.norm(gravity) == 0:
        raise UppnetError(f"gravity must be three finite numbers, not all zero; got {gravity}")
    return rotation_taking(-gravity, UP)


def dominant_plane(points: np.ndarray, voxel: float,
                   criteria: LevellingCriteria = LevellingCriteria()) -> tuple[np.ndarray, float]:
    """(unit normal (3,), inlier share) of the largest plane of (N, 3) points, the normal turned
    to the side where most off-plane points lie; with ``criteria.max_tilt_deg`` the largest of
    the planes whose turned normal lies within that angle of +z. Share 0.0 for fewer than 3
    voxels or no plane within the tilt."""
    points = np.asarray(points, np.float64)
    sample = points[first_in_each_voxel(points, criteria.plane_voxel * voxel)]
    if sample.shape[0] < 3:
        return UP.copy(), 0.0
    rng = np.random.default_rng(criteria.seed)
    if sample.shape[0] > criteria.max_points:
        sample = sample[rng.choice(sample.shape[0], criteria.max_points, replace=False)]
    triples = rng.integers(0, sample.shape[0], size=(criteria.iterations, 3))
    a, b, c = sample[triples[:, 0]], sample[triples[:, 1]], sample[triples[:, 2]]
    normals = np.cross(b - a, c - a)
    lengths = np.linalg.norm(normals, axis=1)
    valid = lengths > 1e-9
    if not valid.any():
        return UP.copy(), 0.0
    normals, a = normals[valid] / lengths[valid, None], a[valid]
    offsets_h = np.sum(normals * a, axis=1)
    distance = criteria.plane_distance * voxel
    prior = criteria.max_tilt_deg is not None
    counts, sides = [], []
    for i in range(0, normals.shape[0], criteria.chunk):
        offsets = sample @ normals[i:i + criteria.chunk].T - offsets_h[i:i + criteria.chunk]
        counts.append((np.abs(offsets) < distance).sum(axis=0))
        if prior:
            # more off-plane points below the plane than above: the normal turns over
            below = (offsets <= -distance).sum(axis=0)
            sides.append(np.where(below > (offsets >= distance).sum(axis=0), -1.0, 1.0))
    counts = np.concatenate(counts)
    if prior:
        turned = normals * np.concatenate(sides)[:, None]
        within = turned @ UP >= np.cos(np.radians(criteria.max_tilt_deg)) - 1e-12
        if not within.any():
            return UP.copy(), 0.0
        best = int(np.flatnonzero(within)[np.argmax(counts[within])])
        return turned[best], float(counts[best]) / sample.shape[0]
    best = int(np.argmax(counts))
    normal = normals[best]
    offsets = sample @ normal - float(np.dot(normal, a[best]))
    off_plane = np.abs(offsets) >= distance
    if off_plane.any() and np.median(offsets[off_plane]) < 0:
        normal = -normal
    return normal, float(counts[best]) / sample.shape[0]


def levelling_rotation(points: np.ndarray, voxel: float,
                       criteria: LevellingCriteria = LevellingCriteria()) -> np.ndarray:
    """(3, 3) rotation that makes the dominant plane of (N, 3) points horizontal (normal up);
    the identity when that plane holds less than ``min_plane_share`` of the voxels."""
    normal, share = dominant_plane(points, voxel, criteria)
    if share < criteria.min_plane_share:
        return np.eye(3)
    return rotation_taking(normal, UP)


def levelling_criteria(level: bool | LevellingCriteria) -> LevellingCriteria | None:
    """The criteria a ``level`` argument stands for: False (no levelling: None), True (the
    default criteria, the largest plane) or a LevellingCriteria itself (e.g. a tilt prior)."""
    if isinstance(level, LevellingCriteria):
        return level
    return LevellingCriteria() if level else None


def levelling_key(level) -> str:
    """What a map side records of its levelling, compared on reuse: "off", "plane" (the
    default criteria) or "plane, max tilt T deg"; a stored bool (caches and indexes written
    before the tilt prior) reads as "plane" / "off"."""
    if isinstance(level, str):
        return level
    if isinstance(level, (bool, np.bool_)):
        return "plane" if level else "off"
    criteria = levelling_criteria(level)
    if criteria is None:
        return "off"
    if criteria.max_tilt_deg is None:
        return "plane"
    return f"plane, max tilt {criteria.max_tilt_deg:g} deg"


def make_frame(points: np.ndarray, voxel: float, level: bool | LevellingCriteria,
               gravity: np.ndarray | None = None) -> LocalFrame:
    """The LocalFrame of (N, 3) caller points: the bounding-box centre as origin, levelled by
    ``gravity`` when given, else by the dominant plane under ``level``'s criteria (True: the
    defaults), else (False) not rotated."""
    origin = bounding_box_centre(points)
    if gravity is not None:
        return LocalFrame(origin, gravity_rotation(gravity))
    criteria = levelling_criteria(level)
    if criteria is None:
        return LocalFrame(origin, np.eye(3))
    return LocalFrame(origin, levelling_rotation(np.asarray(points, np.float64) - origin, voxel,
                                                 criteria))


def to_caller_frames(result, map_frame: LocalFrame, query_frame: LocalFrame):
    """A RegistrationResult computed in local frames, with its transform and correspondences in
    the caller's frames."""
    from dataclasses import replace

    from uppnet_runtime.se3 import transform_points

    src, dst = result.correspondences
    return replace(result,
                   transformation=between_frames(result.transformation, map_frame, query_frame),
                   correspondences=(
                       transform_points(query_frame.local_to_caller(), np.asarray(src, np.float64)),
                       transform_points(map_frame.local_to_caller(), np.asarray(dst, np.float64))))
