"""The free-space evidence: map points where the scan saw through, counted exactly on built scenes."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from uppnet_runtime.free_space import FreeSpaceCriteria, ScanRays, map_violations
from uppnet_runtime.se3 import make_transform, random_rotation, transform_points
from uppnet_runtime.verification import (FEATURE_NAMES, FEATURE_NAMES_V1, Calibration, Evidence,
                                         evidence_features)

CRITERIA = FreeSpaceCriteria()          # 0.5 x 0.25 deg bins, 1 voxel + 20%, 1 deg from horizon
VOXEL = 1.0


def directions(elevations_deg, step_deg=0.1):
    """(K, 3) unit vectors on an azimuth grid at the given elevations (bin centres are hit)."""
    azimuth = np.radians(np.arange(-180.0 + step_deg / 2, 180.0, step_deg))
    out = []
    for elevation in np.radians(np.asarray(elevations_deg, float)):
        out.append(np.c_[np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                         np.full(azimuth.size, np.sin(elevation))])
    return np.concatenate(out)


def sphere_scan(radius=20.0):
    """A scan that sees a wall at ``radius`` in every direction of elevations -20..20 deg."""
    return directions(np.arange(-19.875, 20.0, 0.25)) * radius


def off_horizon(points):
    """How many of (N, 3) points (seen from the origin) are checked: >= 1 deg from the horizon."""
    elevation = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points, axis=1)))
    return int(np.count_nonzero(np.abs(elevation) >= CRITERIA.min_elevation_deg))


def test_a_scan_checked_against_itself_has_no_violations():
    scan = sphere_scan()
    rays = ScanRays.build(scan, np.zeros(3), VOXEL, CRITERIA)
    assert rays is not None and rays.max_range == pytest.approx(20.0)
    assert rays.violations(scan) == (0, off_horizon(scan))
    assert off_horizon(scan) == scan.shape[0] - 8 * 3600     # 8 of 160 rings within 1 deg


def test_points_in_front_of_the_returns_are_counted_exactly():
    rays = ScanRays.build(sphere_scan(20.0), np.zeros(3), VOXEL, CRITERIA)
    # free up to 20 - (1 + 0.2 * 20) = 15 m: 14.9 m violates, 15.1 m and 25 m (behind) do not
    inside = directions([5.1, -7.1, 12.3], step_deg=7.0) * 14.9
    at_the_edge = directions([5.1], step_deg=7.0) * 15.1
    behind = directions([3.1], step_deg=7.0) * 25.0
    assert rays.violations(inside) == (inside.shape[0], inside.shape[0])
    assert rays.violations(at_the_edge) == (0, at_the_edge.shape[0])
    assert rays.violations(behind) == (0, behind.shape[0])
    everything = np.concatenate([inside, at_the_edge, behind])
    assert rays.violations(everything) == (inside.shape[0], everything.shape[0])


def test_grazing_directions_and_unseen_directions_are_not_checked():
    rays = ScanRays.build(sphere_scan(20.0), np.zeros(3), VOXEL, CRITERIA)
    near_horizon = directions([0.5, -0.5], step_deg=5.0) * 5.0      # within 1 deg of it
    above_the_scan = directions([35.0], step_deg=5.0) * 5.0         # no return up there
    assert rays.violations(near_horizon) == (0, 0)
    assert rays.violations(above_the_scan) == (0, 0)


def test_a_bin_keeps_its_nearest_return():
    far = directions([10.1], step_deg=0.5) * 30.0
    near = far[:1] / 30.0 * 10.0                 # one ray of the same bin stops at 10 m
    rays = ScanRays.build(np.concatenate([far, near]), np.zeros(3), VOXEL, CRITERIA)
    # in that bin free space ends at 10 - 3 = 7 m, so a point at 9 m is no violation there,
    # while the same 9 m in the next bin (free to 23 m) is
    probe = np.concatenate([far[:1] / 30.0 * 9.0, far[1:2] / 30.0 * 9.0])
    assert rays.violations(probe[:1]) == (0, 1)
    assert rays.violations(probe[1:]) == (1, 1)


def test_a_sensor_outside_its_scan_is_no_sensor():
    scan = sphere_scan(20.0) + np.array([100.0, 0.0, 0.0])
    assert ScanRays.build(scan, np.zeros(3), VOXEL, CRITERIA) is None
    assert ScanRays.build(scan, np.array([100.0, 0.0, 0.0]), VOXEL, CRITERIA) is not None
    assert ScanRays.build(np.zeros((0, 3)), np.zeros(3), VOXEL, CRITERIA) is None


def test_returns_on_the_vehicle_carry_no_free_space():
    vehicle = directions([-10.1], step_deg=0.5) * 1.5          # nearer than min_range (2 voxels)
    rays = ScanRays.build(np.concatenate([vehicle, sphere_scan(20.0)]), np.zeros(3), VOXEL,
                          CRITERIA)
    assert rays.violations(directions([-10.1], step_deg=0.5) * 10.0) == (vehicle.shape[0],) * 2


def test_map_violations_follow_the_pose():
    """The map holds the scan's wall plus a pillar in its free space; moved by a known pose the
    count is the pillar's points, whatever the pose, and from a wrong pose it is not zero."""
    rng = np.random.default_rng(3)
    scan = sphere_scan(20.0)
    pillar = directions([2.1, 4.1, 6.1], step_deg=30.0) * 8.0
    pose = make_transform(random_rotation(rng, 180.0), np.array([500.0, -40.0, 3.0]))
    map_points = transform_points(pose, np.concatenate([scan, pillar]))
    tree = cKDTree(map_points)
    rays = ScanRays.build(scan, np.zeros(3), VOXEL, CRITERIA)
    # every map point off the horizon is in a direction the scan saw (the wall's own on it)
    assert map_violations(rays, tree, pose) == (
        pillar.shape[0], off_horizon(np.concatenate([scan, pillar])))
    shifted = pose @ make_transform(np.eye(3), np.array([12.0, 0.0, 0.0]))
    assert map_violations(rays, tree, shifted)[0] > pillar.shape[0]


def test_evidence_features_and_calibrations_of_both_versions():
    evidence = Evidence(40, 0.05, 0.8, 0.4, 0.8, 0.5, free_space_violations=20,
                        free_space_checked=1000)
    assert evidence.free_space_percent == pytest.approx(2.0)
    features = evidence_features(evidence)
    assert features.shape == (len(FEATURE_NAMES),)
    assert features[-1] == pytest.approx(math.log1p(2.0))
    assert evidence_features(evidence, FEATURE_NAMES_V1).shape == (6,)
    # an old (six-feature) calibration still reads and ignores the new evidence
    old = Calibration(weights=(1.0, 0, 0, 0, 0, 0), bias=-math.log1p(40), threshold=0.5,
                      feature_names=FEATURE_NAMES_V1)
    assert old.confidence(evidence) == pytest.approx(0.5)
    # a new one: unknown sensor counts as the positives' median number of violations
    new = Calibration(weights=(0, 0, 0, 0, 0, 0, -1.0), bias=math.log1p(0.5), threshold=0.5,
                      fitted_on={"positive_medians": {"free_space_percent": 0.5}})
    assert new.confidence(Evidence(40, 0.05, 0.8, 0.4, 0.8, 0.5)) == pytest.approx(0.5)
    assert new.confidence(evidence) < 0.5
    assert new.confidence(Evidence(40, 0.05, 0.8, 0.4, 0.8, 0.5, 1, 1000)) > 0.5
    assert Calibration.from_dict(new.to_dict()).feature_names == FEATURE_NAMES


def test_the_reason_names_the_free_space_share_not_its_counts():
    from types import SimpleNamespace

    from uppnet_runtime.verification import decide

    medians = {"inlier_count": 40, "fitness": 0.8, "free_space_violations": 60,
               "free_space_checked": 20000, "free_space_percent": 0.3}
    calibration = Calibration(weights=(0, 0, 0, 0, 0, 0, -1.0), bias=0.0, threshold=0.9,
                              fitted_on={"positive_medians": medians})
    pose = SimpleNamespace(min_inliers=10)
    evidence = Evidence(50, 0.05, 0.9, 0.4, 0.9, 0.5, free_space_violations=50,
                        free_space_checked=1000)              # 5% of a small check
    registered, confidence, reason = decide(evidence, calibration, pose)
    assert not registered and confidence == pytest.approx(1 / (1 + math.exp(math.log1p(5.0))))
    assert "5.0% of the map in the scan's free space" in reason
    assert reason.endswith("weak: free_space_percent)")
