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

from dataclasses import dataclass, field, replace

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
    share of the voxels the cloud keeps its own z (no trustworthy ground). seed: the RANSAC seed.
    max_tilt_deg: None takes the largest plane at any tilt (a scan tipped by 90 deg levels). A
    number is a prior for sensors known to stay within that tilt of upright (a handheld puck, a
    robot's tilted mount): the ground is then the largest plane whose normal, turned to the side
    where most off-plane points lie, is within this angle of the cloud's own z. Indoors the largest
    plane is often a corridor's wall or the ceiling (whose normal turns down), which level a scan
    on its side or upside down (``scripts/handheld_levelling.py``).
    Without a tilt prior, two rules keep a wall from levelling an upright cloud. A dominant plane
    further than ``horizontal_deg`` from the cloud's own z (a wall, or the ground of a cloud
    tipped beyond it) yields to the largest plane within ``upright_rival_deg`` of that z (its
    normal turned to the off-plane side) when that plane holds ``upright_rival_share`` of its
    inliers or more: an upright sparse scan beside a shed wall sees about as much ground as wall
    (0.8-0.9), a street scan tipped by 60-90 deg sees little upright plane (at most 0.35;
    ``scripts/enclosure_ratios.py``). And a cloud enclosed by a plane parallel to its dominant one
    (a ceiling over a floor, a corridor's far wall) cannot tell from its off-plane points which of
    the two is the ground. ``enclosure_ratio`` measures it: the inliers of the largest plane
    parallel to the dominant one (within ``enclosure_parallel_deg``), at least ``enclosure_gap``
    beyond it on the side of the off-plane points, as a share of the dominant plane's. At or above
    ``ceiling_enclosure_ratio``, a dominant plane within ``horizontal_deg`` of the cloud's own z
    axis (a floor, or a ceiling that would turn the cloud upside down) takes its up side from that
    axis; at or above ``wall_enclosure_ratio``, a wall with no upright rival leaves the cloud as
    it is. None: never. Measured (``scripts/enclosure_ratios.py``): 0.7-1.0 median on the
    handheld building world's scans and maps, at most 0.59 on simulated vehicle scans and 0.39 on
    real ones (the top beam's cone and raised ground are their rivals); a vehicle scan's ground
    normal lies along its own z, so only a cloud the plane would lay on its side or turn over is
    affected.
    The up axis the plane gives is then checked against the cloud's upright structure
    (``structure_up``): walls, poles and the sides of things are vertical, so their normals are
    perpendicular to gravity, while floors, ceilings and table tops are parallel to it. Each
    sample point's normal (of at most ``structure_max_points``, evenly strided) comes from its
    ``structure_neighbors`` nearest sample points within ``structure_radius``; points whose
    neighbourhood is planar (planarity >= ``structure_planarity``) and whose normal lies within
    ``structure_band_deg`` of horizontal (a wall) or of vertical (a floor) take part. The up
    axis that fits both best replaces the plane's when it differs from it by
    ``structure_min_turn_deg`` or more and at most ``structure_max_turn_deg``, and the fit is
    determined (the gap between its two smallest eigenvalues at least ``structure_min_gap`` of
    the points taking part; a corridor's walls alone leave the turn about their normal open). A
    handheld puck sees its walls with every beam and the floor with a few, so the plane fitted to
    the floor tips with the puck. ``structure_band_deg`` None: the plane's axis is kept.
    """

    plane_voxel: float = 1.0
    plane_distance: float = 0.3
    iterations: int = 400
    chunk: int = 50
    max_points: int = 20000
    min_plane_share: float = 0.1
    seed: int = 0
    max_tilt_deg: float | None = None
    wall_enclosure_ratio: float | None = 0.6
    ceiling_enclosure_ratio: float | None = 0.15
    horizontal_deg: float = 45.0
    upright_rival_share: float | None = 0.6
    upright_rival_deg: float = 30.0
    enclosure_gap: float = 1.2
    enclosure_parallel_deg: float = 10.0
    structure_band_deg: float | None = 30.0
    structure_radius: float = 3.0
    structure_neighbors: int = 12
    structure_max_points: int = 2000
    structure_planarity: float = 0.5
    structure_min_gap: float = 0.05
    structure_min_turn_deg: float = 2.0
    structure_max_turn_deg: float = 30.0

    def __post_init__(self) -> None:
        if self.max_tilt_deg is not None and not 0.0 < self.max_tilt_deg <= 180.0:
            raise UppnetError(f"levelling: max_tilt_deg must lie in (0, 180], got {self.max_tilt_deg}")
        for name in ("wall_enclosure_ratio", "ceiling_enclosure_ratio", "upright_rival_share"):
            value = getattr(self, name)
            if value is not None and value <= 0.0:
                raise UppnetError(f"levelling: {name} must be positive, got {value}")
        if self.structure_band_deg is not None and not 0.0 < self.structure_band_deg < 90.0:
            raise UppnetError(f"levelling: structure_band_deg must lie in (0, 90), got "
                              f"{self.structure_band_deg}")
        for name in ("structure_neighbors", "structure_max_points"):
            if int(getattr(self, name)) < 3:
                raise UppnetError(f"levelling: {name} must be at least 3, got {getattr(self, name)}")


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


def plane_sample(points: np.ndarray, voxel: float,
                 criteria: LevellingCriteria) -> tuple[np.ndarray, np.random.Generator]:
    """(M, 3) float64 points the plane fits use (one per ``plane_voxel`` cell, at most
    ``max_points``) and the seeded generator that drew them, for the fit's hypotheses."""
    points = np.asarray(points, np.float64)
    sample = points[first_in_each_voxel(points, criteria.plane_voxel * voxel)]
    rng = np.random.default_rng(criteria.seed)
    if sample.shape[0] > criteria.max_points:
        sample = sample[rng.choice(sample.shape[0], criteria.max_points, replace=False)]
    return sample, rng


def plane_hypotheses(points: np.ndarray, count: int,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Planes through ``count`` random triples of (M, 3) points: unit normals (K, 3) and offsets
    (K,) (plane: x . normal = offset), degenerate triples dropped (K <= count)."""
    triples = rng.integers(0, points.shape[0], size=(count, 3))
    a, b, c = points[triples[:, 0]], points[triples[:, 1]], points[triples[:, 2]]
    normals = np.cross(b - a, c - a)
    lengths = np.linalg.norm(normals, axis=1)
    valid = lengths > 1e-9
    normals = normals[valid] / lengths[valid, None]
    return normals, np.sum(normals * a[valid], axis=1)


def signed_distances(points: np.ndarray, normals: np.ndarray, offsets: np.ndarray, chunk: int):
    """(M, <=chunk) signed distances of (M, 3) points to ``chunk`` of the (K, 3) / (K,) planes at
    a time (x . normal - offset), the planes in order: the fits' scoring, bounded in memory."""
    for i in range(0, normals.shape[0], chunk):
        yield points @ normals[i:i + chunk].T - offsets[i:i + chunk]


@dataclass(frozen=True)
class Plane:
    """A fitted plane: unit normal (3,) (x . normal = offset), its inliers' share of the sample."""

    normal: np.ndarray
    offset: float
    share: float


def largest_plane(sample: np.ndarray, rng: np.random.Generator, voxel: float,
                  criteria: LevellingCriteria) -> Plane | None:
    """The largest plane of the (M, 3) ``plane_sample``, its normal turned to the side where most
    off-plane points lie; with ``criteria.max_tilt_deg`` the largest of the planes whose turned
    normal lies within that angle of +z. None for fewer than 3 points or no plane within the tilt."""
    if sample.shape[0] < 3:
        return None
    normals, offsets_h = plane_hypotheses(sample, criteria.iterations, rng)
    if normals.shape[0] == 0:
        return None
    distance = criteria.plane_distance * voxel
    prior = criteria.max_tilt_deg is not None
    counts, sides = [], []
    for offsets in signed_distances(sample, normals, offsets_h, criteria.chunk):
        counts.append((np.abs(offsets) < distance).sum(axis=0))
        if prior:
            # more off-plane points below the plane than above: the normal turns over
            below = (offsets <= -distance).sum(axis=0)
            sides.append(np.where(below > (offsets >= distance).sum(axis=0), -1.0, 1.0))
    counts = np.concatenate(counts)
    if prior:
        turned = np.concatenate(sides)
        within = (normals * turned[:, None]) @ UP >= np.cos(np.radians(criteria.max_tilt_deg)) - 1e-12
        if not within.any():
            return None
        best = int(np.flatnonzero(within)[np.argmax(counts[within])])
        sign = turned[best]
    else:
        best = int(np.argmax(counts))
        offsets = sample @ normals[best] - offsets_h[best]
        off_plane = np.abs(offsets) >= distance
        sign = -1.0 if off_plane.any() and np.median(offsets[off_plane]) < 0 else 1.0
    return Plane(normals[best] * sign, float(offsets_h[best] * sign), float(counts[best]) / sample.shape[0])


def enclosure_ratio(sample: np.ndarray, rng: np.random.Generator, plane: Plane, voxel: float,
                    criteria: LevellingCriteria) -> float:
    """Inliers of the largest plane parallel to ``plane`` (within ``enclosure_parallel_deg``) and
    at least ``enclosure_gap`` beyond it on its normal's side (a ceiling over a floor), as a share
    of ``plane``'s inliers; 0.0 when no such plane is found among ``iterations`` hypotheses drawn
    from the (M, 3) sample's points beyond the gap."""
    beyond = sample[sample @ plane.normal - plane.offset > criteria.enclosure_gap * voxel]
    if beyond.shape[0] < 3 or plane.share == 0.0:
        return 0.0
    normals, offsets = plane_hypotheses(beyond, criteria.iterations, rng)
    parallel = np.abs(normals @ plane.normal) >= np.cos(np.radians(criteria.enclosure_parallel_deg))
    if not parallel.any():
        return 0.0
    distance = criteria.plane_distance * voxel
    best = max(int((np.abs(chunk) < distance).sum(axis=0).max())
               for chunk in signed_distances(beyond, normals[parallel], offsets[parallel], criteria.chunk))
    return best / (plane.share * sample.shape[0])


def levelling_rotation(points: np.ndarray, voxel: float,
                       criteria: LevellingCriteria = LevellingCriteria()) -> np.ndarray:
    """(3, 3) rotation that makes the dominant plane of (N, 3) points horizontal (normal up);
    without a trustworthy plane (fewer inliers than ``min_plane_share`` of the voxels, none
    within the tilt prior) the cloud's own z stands for it. Without a tilt prior, a wall yields
    to an upright rival plane, an enclosed cloud takes a horizontal plane's up side from its own
    z, and an enclosed cloud whose plane is a wall keeps its own z. That up axis is then checked
    against the cloud's upright structure (``structure_up``; ``LevellingCriteria``)."""
    sample, rng = plane_sample(points, voxel, criteria)
    plane = largest_plane(sample, rng, voxel, criteria)
    if plane is not None and plane.share < criteria.min_plane_share:
        plane = None
    if plane is not None and criteria.max_tilt_deg is None:
        plane = _ground_plane(sample, rng, plane, voxel, criteria)
    up = UP if plane is None else plane.normal
    return rotation_taking(structure_up(sample, up, voxel, criteria), UP)


def structure_normals(sample: np.ndarray, voxel: float, criteria: LevellingCriteria) -> np.ndarray:
    """(P, 3) unit normals of every ``stride``-th point of the (M, 3) sample (at most
    ``structure_max_points``) whose neighbourhood (its ``structure_neighbors`` nearest sample
    points within ``structure_radius``) is planar: planarity
    (l2 - l3) / l1 of the covariance's eigenvalues l1 >= l2 >= l3 at least
    ``structure_planarity``. The sign of each normal is arbitrary."""
    from scipy.spatial import cKDTree

    k = min(int(criteria.structure_neighbors), sample.shape[0])
    if k < 3:
        return np.empty((0, 3))
    stride = -(-sample.shape[0] // int(criteria.structure_max_points))
    distances, indices = cKDTree(sample).query(
        sample[::stride], k=k, distance_upper_bound=criteria.structure_radius * voxel)
    valid = np.isfinite(distances)                                   # (P, k); a miss: index M
    enough = valid.sum(axis=1) >= 3
    valid, indices = valid[enough], indices[enough]
    neighbours = sample[np.where(valid, indices, 0)] * valid[..., None]      # (P, k, 3)
    count = valid.sum(axis=1)[:, None]
    centred = (neighbours - (neighbours.sum(axis=1) / count)[:, None, :]) * valid[..., None]
    values, vectors = np.linalg.eigh(np.einsum("pki,pkj->pij", centred, centred))  # ascending
    spread = np.maximum(values[:, 2], 1e-12)
    planar = values[:, 1] - values[:, 0] >= criteria.structure_planarity * spread
    return vectors[planar, :, 0]


def structure_up(sample: np.ndarray, up: np.ndarray, voxel: float,
                 criteria: LevellingCriteria) -> np.ndarray:
    """The up axis (3,) of the (M, 3) sample, starting from ``up`` (the levelling plane's unit
    normal): the unit u that makes the planar normals near horizontal (walls) perpendicular to
    it and those near vertical (floors) parallel, i.e. the eigenvector of the smallest eigenvalue
    of sum_walls n n^T - sum_floors n n^T, with the bands narrowed at each of three passes
    (``structure_band_deg``, half, a quarter). ``up`` itself when the criteria turn it off, the
    fit is not determined or turns it by less than ``structure_min_turn_deg`` or more than
    ``structure_max_turn_deg`` (``LevellingCriteria``)."""
    up = np.asarray(up, np.float64)
    if criteria.structure_band_deg is None:
        return up
    normals = structure_normals(sample, voxel, criteria)
    estimate = up
    for band in criteria.structure_band_deg / np.array([1.0, 2.0, 4.0]):
        along = np.abs(normals @ estimate)
        walls = normals[along <= np.sin(np.radians(band))]
        floors = normals[along >= np.cos(np.radians(band))]
        if walls.shape[0] + floors.shape[0] < 3:
            return up
        values, vectors = np.linalg.eigh(walls.T @ walls - floors.T @ floors)
        if values[1] - values[0] < criteria.structure_min_gap * (walls.shape[0] + floors.shape[0]):
            return up
        estimate = vectors[:, 0] if vectors[:, 0] @ up >= 0.0 else -vectors[:, 0]
    turn = float(np.degrees(np.arccos(np.clip(estimate @ up, -1.0, 1.0))))
    if not criteria.structure_min_turn_deg <= turn <= criteria.structure_max_turn_deg:
        return up
    return estimate


def _ground_plane(sample: np.ndarray, rng: np.random.Generator, plane: Plane, voxel: float,
                     criteria: LevellingCriteria) -> Plane | None:
    """The plane that levels a cloud whose largest plane is ``plane``, under the rules of
    ``LevellingCriteria`` against walls and ceilings; None: keep the cloud's own z."""
    horizontal = abs(float(plane.normal @ UP)) >= np.cos(np.radians(criteria.horizontal_deg))
    if horizontal:
        if plane.normal @ UP >= 0.0 or criteria.ceiling_enclosure_ratio is None:
            return plane
        if enclosure_ratio(sample, rng, plane, voxel, criteria) >= criteria.ceiling_enclosure_ratio:
            return Plane(-plane.normal, -plane.offset, plane.share)
        return plane
    if criteria.upright_rival_share is not None:
        rival = largest_plane(sample, rng, voxel, replace(criteria, max_tilt_deg=criteria.upright_rival_deg))
        if rival is not None and rival.share >= criteria.upright_rival_share * plane.share:
            return rival
    if (criteria.wall_enclosure_ratio is not None and
            enclosure_ratio(sample, rng, plane, voxel, criteria) >= criteria.wall_enclosure_ratio):
        return None
    return plane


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


def turned_deg(frame: LocalFrame) -> float:
    """The angle (deg) of the frame's rotation: how far its levelling turned the cloud."""
    cosine = (float(np.trace(np.asarray(frame.rotation))) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def levelling_report(map_frame: LocalFrame, query_frame: LocalFrame) -> dict:
    """{"query_turned_deg", "map_turned_deg"}: how far each cloud was turned to level it."""
    return {"query_turned_deg": round(turned_deg(query_frame), 2),
            "map_turned_deg": round(turned_deg(map_frame), 2)}


def to_caller_frames(result, map_frame: LocalFrame, query_frame: LocalFrame):
    """A RegistrationResult computed in local frames, with its transform and correspondences in
    the caller's frames and its ``levelling`` report."""
    from uppnet_runtime.se3 import transform_points

    src, dst = result.correspondences
    return replace(result, levelling=levelling_report(map_frame, query_frame),
                   transformation=between_frames(result.transformation, map_frame, query_frame),
                   correspondences=(
                       transform_points(query_frame.local_to_caller(), np.asarray(src, np.float64)),
                       transform_points(map_frame.local_to_caller(), np.asarray(dst, np.float64))))
