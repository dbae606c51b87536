"""Top-down overlap of submaps under a pose of the query: the submap a place's pose puts the
scan in.

A pose is a yaw and a sensor x-y on the map. ``submap_coverage`` is the share of the query's
footprint (an even subsample of its points, as offsets from its sensor) that the pose puts in
each submap's square; ``submap_overlap`` is the smaller of that share and the share of the
submap's super points that lie near the placed footprint, the benchmark's min(r_map, r_query)
seen from above; ``best_weighted_overlap`` is the best weighted overlap over many poses, measured
only where it can still win.
"""

from __future__ import annotations

import math

import numpy as np

from uppnet_runtime.submaps import Submaps


def submap_coverage(footprint_xy: np.ndarray, yaws: np.ndarray, sensors_xy: np.ndarray,
                    centers: np.ndarray, half_size: float) -> np.ndarray:
    """(M, S) float32 share of the query's footprint (N, 2) (offsets from its sensor) that
    falls in each submap square (centres (S, 2), half-size v) when the sensor stands at
    ``sensors_xy`` (M, 2) turned by ``yaws`` (M,) rad: the submap a pose puts most of the scan
    in is the one to match (the benchmark's "true submap" under that pose)."""
    from scipy.spatial import cKDTree

    sensors_xy = np.asarray(sensors_xy, dtype=np.float64).reshape(-1, 2)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    coverage = np.zeros((sensors_xy.shape[0], centers.shape[0]), dtype=np.float32)
    if footprint_xy.shape[0] == 0 or centers.shape[0] == 0:
        return coverage
    reach = float(np.max(np.abs(footprint_xy))) * np.sqrt(2.0) + half_size
    near = cKDTree(centers).query_ball_point(sensors_xy, r=reach, p=np.inf)
    for m, (yaw, sensor) in enumerate(zip(np.asarray(yaws, dtype=np.float64), sensors_xy)):
        submaps = np.asarray(near[m], dtype=np.int64)
        if submaps.size == 0:
            continue
        c, s = np.cos(yaw), np.sin(yaw)
        x = c * footprint_xy[:, 0] - s * footprint_xy[:, 1] + sensor[0]
        y = s * footprint_xy[:, 0] + c * footprint_xy[:, 1] + sensor[1]
        inside = ((np.abs(x[None, :] - centers[submaps, 0, None]) <= half_size) &
                  (np.abs(y[None, :] - centers[submaps, 1, None]) <= half_size))
        coverage[m, submaps] = inside.mean(axis=1)
    return coverage


def submap_overlap(footprint_xy: np.ndarray, yaws: np.ndarray, sensors_xy: np.ndarray,
                   submaps: Submaps, super_points: np.ndarray, reach: float) -> np.ndarray:
    """(M, S) float32 top-down overlap of each submap under each pose (``submap_coverage``'s
    poses): min(share of the query's footprint in the submap square, share of the submap's
    super points (P, >= 2, the map's levelled frame; ``submaps.members`` index them) whose x-y
    lies within ``reach`` of the placed footprint); ``reach`` <= 0: the footprint's share
    alone."""
    share = _SubmapShare(footprint_xy, yaws, sensors_xy, submaps, super_points, reach)
    overlap = np.zeros_like(share.coverage)
    for m in range(overlap.shape[0]):
        touched = np.flatnonzero(share.coverage[m] > 0)
        overlap[m, touched] = share.overlap(m, touched)
    return overlap


def best_weighted_overlap(footprint_xy: np.ndarray, yaws: np.ndarray, sensors_xy: np.ndarray,
                          weights: np.ndarray, submaps: Submaps, super_points: np.ndarray,
                          reach: float) -> tuple[np.ndarray, np.ndarray]:
    """((S,) float32 max over the poses of weight (M,) >= 0 times ``submap_overlap``, (S,)
    bool whether any pose puts part of the footprint in the submap). The same values as from
    the full (M, S) overlap, but a pose is measured only on the submaps where weight times its
    footprint share (an upper bound of the overlap) could beat the best so far."""
    share = _SubmapShare(footprint_xy, yaws, sensors_xy, submaps, super_points, reach)
    weights = np.maximum(np.asarray(weights, dtype=np.float32), 0.0)
    bounds = weights[:, None] * share.coverage
    best = np.zeros(share.coverage.shape[1], dtype=np.float32)
    for m in np.argsort(-weights, kind="stable"):
        touched = np.flatnonzero((share.coverage[m] > 0) & (bounds[m] > best))
        if touched.size:
            best[touched] = np.maximum(best[touched], weights[m] * share.overlap(m, touched))
    return best, share.coverage.max(axis=0, initial=0.0) > 0


class _SubmapShare:
    """The two shares of ``submap_overlap`` for a set of poses: the footprint's share per
    (pose, submap) at once (``coverage``), the map's on demand (``overlap``). The super points
    of every submap some pose touches are read once (``super_points`` may be memory-mapped);
    a pose moves those of its submaps within its footprint's reach into the query's frame and
    looks them up in one KD-tree of the footprint."""

    def __init__(self, footprint_xy: np.ndarray, yaws: np.ndarray, sensors_xy: np.ndarray,
                 submaps: Submaps, super_points: np.ndarray, reach: float) -> None:
        from scipy.spatial import cKDTree

        self.footprint = np.asarray(footprint_xy, dtype=np.float64).reshape(-1, 2)
        self.yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
        self.sensors = np.asarray(sensors_xy, dtype=np.float64).reshape(-1, 2)
        self.coverage = submap_coverage(self.footprint, self.yaws, self.sensors,
                                        submaps.centers, submaps.half_size)
        self.reach = float(reach)
        self.tree = cKDTree(self.footprint) if self.footprint.shape[0] else None
        touched = np.flatnonzero(self.coverage.max(axis=0, initial=0.0) > 0)
        self.row_of = np.full(self.coverage.shape[1], -1, dtype=np.int64)
        self.row_of[touched] = np.arange(touched.size)
        self.mask = np.asarray(submaps.mask)[touched]
        members = np.where(self.mask, np.asarray(submaps.members)[touched], 0)
        self.counts = np.maximum(self.mask.sum(axis=1), 1)
        used = np.unique(members[self.mask])                 # every super point in play
        self.positions = np.searchsorted(used, members)      # (T, W) into ``used``
        self.xy = np.asarray(super_points[used], dtype=np.float64)[:, :2] if used.size \
            else np.zeros((0, 2))
        self.footprint_radius = float(np.sqrt((self.footprint ** 2).sum(axis=1).max(initial=0.0)))

    def overlap(self, pose: int, touched: np.ndarray) -> np.ndarray:
        """(T,) float32 the overlap of the ``touched`` submaps (T,) under ``pose``."""
        if self.reach <= 0:                    # the footprint's share alone
            return self.coverage[pose, touched].astype(np.float32)
        if self.tree is None or touched.size == 0 or self.xy.shape[0] == 0:
            return np.zeros(touched.size, dtype=np.float32)
        rows = self.row_of[touched]
        positions, mask = self.positions[rows], self.mask[rows]
        candidate = np.zeros(self.xy.shape[0], dtype=bool)
        candidate[positions[mask]] = True
        ids = np.flatnonzero(candidate)
        offsets = self.xy[ids] - self.sensors[pose]
        within = (offsets ** 2).sum(axis=1) <= (self.footprint_radius + self.reach) ** 2
        ids, offsets = ids[within], offsets[within]
        c, s = math.cos(self.yaws[pose]), math.sin(self.yaws[pose])
        in_query = np.stack([c * offsets[:, 0] + s * offsets[:, 1],
                             -s * offsets[:, 0] + c * offsets[:, 1]], axis=1)
        near = np.zeros(self.xy.shape[0], dtype=bool)
        if ids.size:
            near[ids] = np.isfinite(self.tree.query(in_query, distance_upper_bound=self.reach)[0])
        share = (near[positions] & mask).sum(axis=1) / self.counts[rows]
        return np.minimum(self.coverage[pose, touched], share).astype(np.float32)
