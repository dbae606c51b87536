"""The aligned place's pose as a registration hypothesis (uppnet_runtime.place_pose): it
recovers a known scanner pose on a synthetic town (after the staged ICP, to the ICP's
accuracy), counts the learned correspondences it explains, and the Registrar tries it only
when no learned round registered; the calibration's replay follows the same rule."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from test_retrieval import _scan, _town
from uppnet.calibrate import replay_search
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.metrics import rotation_error_deg, translation_error
from uppnet_runtime.submaps import Submaps
from uppnet_runtime.place_pose import (place_pose, place_submap_ranks, supported_candidate,
                                       turned_candidate)
from uppnet_runtime.pose import Candidate
from uppnet_runtime.ransac import RansacResult
from uppnet_runtime.refine import IcpCriteria, map_normals, refine_point_to_plane
from uppnet_runtime.place_ranking import MapPlaces
from uppnet_runtime.places import PlaceConfig, query_place_descriptor
from uppnet_runtime.se3 import make_transform, rotation_about_z


def _turn(yaw: float, xyz) -> np.ndarray:
    return make_transform(rotation_about_z(yaw), np.asarray(xyz, dtype=np.float64))


@pytest.mark.parametrize("seed,yaw_deg", [(0, 37.0), (2, 170.0)])
def test_place_pose_and_staged_icp_recover_the_scanner_pose(seed, yaw_deg):
    config = PlaceConfig(radius=80.0)
    town = _town(seed)
    sensor, yaw, height = np.array([163.0, 151.0]), np.deg2rad(yaw_deg), 1.7
    scan = _scan(town, sensor, yaw, 80.0) - [0.0, 0.0, height]   # the scanner 1.7 m up
    truth = _turn(yaw, [sensor[0], sensor[1], height])           # scan -> town
    query = query_place_descriptor(scan, np.zeros(2), config)
    places = MapPlaces.build(town, config)
    aligned = places.best_aligned(query, config)
    assert aligned.scores.size == config.aligned_places
    assert np.all(np.diff(aligned.scores) <= 0)                  # best first

    coarse = place_pose(aligned, 0, query, town, scan, config.pose_height_radius)
    # the alignment is good to a cell and a yaw step; the height to the ground's median
    assert rotation_error_deg(coarse[:3, :3], truth[:3, :3]) <= config.align_yaw_step_deg
    assert np.linalg.norm(coarse[:2, 3] - truth[:2, 3]) <= 1.5 * config.cell
    assert abs(coarse[2, 3] - height) < 0.2

    model = ModelConfig()
    icp = IcpCriteria()
    normals = map_normals(town, model, icp)
    wide = refine_point_to_plane(scan, town, normals, coarse, model,
                                 replace(icp, distance_voxels=config.pose_reach_voxels))
    fine = refine_point_to_plane(scan, town, normals, wide.transformation, model, icp)
    assert rotation_error_deg(fine.transformation[:3, :3], truth[:3, :3]) < 0.2
    assert translation_error(fine.transformation[:3, 3], truth[:3, 3]) < 0.1


def test_place_pose_without_ground_near_either_sensor_keeps_height_zero():
    config = PlaceConfig(radius=80.0)
    town = _town(0)
    scan = _scan(town, np.array([163.0, 151.0]), 0.3, 80.0)
    query = query_place_descriptor(scan, np.zeros(2), config)
    aligned = MapPlaces.build(town, config).best_aligned(query, config)
    far_map = town + [1000.0, 0.0, 5.0]                            # nothing near the place
    assert place_pose(aligned, 0, query, far_map, scan, 20.0)[2, 3] == 0.0


def _candidate(submap: int, src: np.ndarray, dst: np.ndarray) -> Candidate:
    ransac = RansacResult(np.eye(4), 0, 0.0, 1, np.zeros(src.shape[0], dtype=bool))
    return Candidate(submap_index=submap, ransac=ransac, src=src, dst=dst)


def test_supported_candidate_counts_the_correspondences_the_pose_explains():
    rng = np.random.default_rng(0)
    pose = _turn(0.4, [5.0, -2.0, 0.5])
    src = rng.uniform(-30, 30, size=(50, 3))
    right = src @ pose[:3, :3].T + pose[:3, 3]
    wrong = rng.uniform(-30, 30, size=(50, 3))
    first = _candidate(3, src, np.where(np.arange(50)[:, None] < 12, right, wrong))
    second = _candidate(7, src, np.where(np.arange(50)[:, None] < 20, right, wrong))
    chosen = supported_candidate([first, second], pose, threshold=0.6)
    assert chosen.submap_index == 7 and chosen.ransac.inlier_count == 20
    assert chosen.ransac.inlier_ratio == pytest.approx(20 / 50)
    assert np.array_equal(np.flatnonzero(chosen.ransac.inliers), np.arange(20))
    assert np.array_equal(chosen.ransac.transformation, pose)
    with pytest.raises(ValueError):
        supported_candidate([], pose, threshold=0.6)


def test_turned_candidate_is_the_same_correspondence_for_the_unturned_query():
    rng = np.random.default_rng(1)
    truth = _turn(0.7, [3.0, 1.0, -0.5])                      # query -> map
    query = rng.uniform(-20, 20, size=(30, 3))
    dst = query @ truth[:3, :3].T + truth[:3, 3]
    turn = make_transform(rotation_about_z(0.65), np.zeros(3))
    turned_query = query @ turn[:3, :3].T
    found = truth @ np.linalg.inv(turn)                      # the turned query's pose
    turned = _candidate(4, turned_query, dst)
    turned = Candidate(4, RansacResult(found, 30, 1.0, 5, np.ones(30, bool)), turned.src, dst)
    back = turned_candidate(turned, turn)
    assert np.allclose(back.ransac.transformation, truth)
    assert np.allclose(back.src, query) and back.submap_index == 4
    assert back.ransac.inlier_count == 30 and back.ransac.iterations == 5


def test_place_submap_ranks_put_the_submaps_under_the_pose_first():
    from uppnet_runtime.place_ranking import AlignedPlaces
    from uppnet_runtime.places import QueryPlace
    footprint = np.random.default_rng(2).uniform(-10, 10, size=(400, 2))
    query = QueryPlace(np.zeros((1, 1), bool), np.zeros((1, 1), bool), np.zeros((0, 2)),
                       np.zeros((0, 2)), footprint, np.zeros(2))
    aligned = AlignedPlaces(np.zeros(1, np.float32), np.array([0.9, 0.5], np.float32),
                            np.array([0.0, 1.0]), np.array([[100.0, 0.0], [0.0, 0.0]]))
    centers = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    # each submap holds a 5 x 5 grid of super points 5 m apart about its centre
    offsets = np.stack(np.meshgrid(np.arange(-10.0, 11.0, 5.0), np.arange(-10.0, 11.0, 5.0)),
                       axis=-1).reshape(-1, 2)
    super_points = np.concatenate([np.c_[c + offsets, np.zeros(25)] for c in centers])
    members = np.arange(75).reshape(3, 25)
    submaps = Submaps(centers=centers, half_size=15.0, members=members,
                      mask=np.ones((3, 25), bool))
    ranks = place_submap_ranks(aligned, 0, query, submaps, super_points)
    assert np.argmin(ranks) == 1 and ranks[0] == 0.0 == ranks[2] and ranks[1] < 0
    assert np.argmin(place_submap_ranks(aligned, 1, query, submaps, super_points)) == 0


def test_replay_reaches_a_place_round_only_when_no_earlier_round_registered():
    # a learned round registered (0.7 >= 0.6) but below the stop confidence: the runtime
    # answers with it and never tries the place pose
    assert replay_search([(0.7, True), (0.99, False, True)], 0.6, 0.95) == (True, True)
    # nothing registered: the place round decides
    assert replay_search([(0.3, False), (0.99, True, True)], 0.6, 0.95) == (True, True)
    assert replay_search([(0.3, False), (0.99, False, True)], 0.6, 0.95) == (True, False)
    # a learned round of the same (confidence, right) is always reached
    assert replay_search([(0.7, True), (0.99, False)], 0.6, 0.95) == (True, False)


def test_registrar_tries_the_place_pose_when_no_learned_round_registers(shipped_example):
    from uppnet_runtime.pipeline import Registrar
    from uppnet_runtime.settings import RuntimeConfig

    model, map_points, scan, truth = shipped_example
    registrar = Registrar(model, threads=1)
    cache = registrar.index_map(map_points)
    # no confidence clears 1.5: every learned round is refused, then the place pose is tried
    outcome = registrar.register_detailed(None, scan, map_cache=cache, min_confidence=1.5)
    sources = [r.source for r in outcome.rounds]
    assert sources[-1] == "places" and set(sources[:-1]) == {"matching"}
    assert not outcome.result.registered
    place = outcome.rounds[-1]
    # refused, the place round does not answer: the learned search's last round does
    last = outcome.rounds[-2]
    assert np.array_equal(outcome.result.transformation, last.transformation)
    assert outcome.result.reason == last.reason
    assert "top-down place match" in place.reason
    assert rotation_error_deg(place.transformation[:3, :3], truth[:3, :3]) < 1.0
    assert translation_error(place.transformation[:3, 3], truth[:3, 3]) < 0.3
    assert place.evidence["winner"]["inlier_count"] >= 10      # the learned matches agree

    # the default threshold registers a learned round: no place round; and 0 hypotheses: none
    assert all(r.source == "matching"
               for r in registrar.register_detailed(None, scan, map_cache=cache).rounds)
    off = Registrar(model, RuntimeConfig(places=PlaceConfig(pose_hypotheses=0)), threads=1)
    refused = off.register_detailed(None, scan, map_cache=cache, min_confidence=1.5)
    assert [r.source for r in refused.rounds] == sources[:-1]


def test_place_config_refuses_bad_pose_settings():
    from uppnet_runtime.errors import UppnetError
    for bad in ({"pose_hypotheses": -1}, {"pose_submaps": -1}, {"pose_reach_voxels": 0.0},
                {"pose_height_radius": -1.0}):
        with pytest.raises(UppnetError):
            PlaceConfig(**bad)
