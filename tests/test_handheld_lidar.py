"""The handheld LiDAR building world (uppnet.data.indoor.handheld_lidar): the building floor plan,
the LiDAR's poses from the walk, scans in KITTI layout that lie on the world's surfaces, resume
and the one-line errors. Small: a few dozen scans."""

from __future__ import annotations

import json

import numpy as np
import pytest

from uppnet.data.indoor.handheld import look_at_pose
from uppnet.data.indoor.handheld_lidar import (HandheldLidarConfig, camera_angles, lidar_walk, sensor_pose,
                                              write_building_walk)
from uppnet.data.indoor.styles import get_style
from uppnet.data.indoor.world import IndoorConfig, build_indoor_world
from uppnet.data.kitti_upp import UppCriteria, build_sequence_pairs
from uppnet.data.synth import sequence_seed
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.se3 import transform_points


def test_camera_angles_invert_look_at_and_the_sensor_pose_points_forward():
    yaw = np.array([0.3, 2.0, -2.9])
    pitch = np.array([-0.4, 0.5, 0.0])
    roll = np.array([0.1, -0.2, 0.05])
    cameras = np.stack([look_at_pose(np.zeros(3), a, p, r) for a, p, r in zip(yaw, pitch, roll)])
    got = camera_angles(cameras)
    for want, have in zip((yaw, pitch, roll), got):
        np.testing.assert_allclose(have, want, atol=1e-9)
    pose = sensor_pose(np.array([1.0, 2.0, 1.5]), 0.5, 0.2, 0.0)
    # the sensor's x axis is the viewing direction, raised by the pitch; its y axis stays level
    np.testing.assert_allclose(pose[:3, 0], [np.cos(0.2) * np.cos(0.5), np.cos(0.2) * np.sin(0.5), np.sin(0.2)],
                               atol=1e-12)
    assert abs(pose[2, 1]) < 1e-12
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("style", ["modern", "loft"])
def test_building_floor_is_a_long_corridor_with_many_rooms(style):
    world = build_indoor_world(IndoorConfig(3, style, "building"))
    plan = world.plan
    (w_lo, w_hi), (d_lo, d_hi) = get_style(style).footprint["building"]
    assert w_lo - 0.05 <= plan.width <= w_hi + 0.05 and d_lo - 0.05 <= plan.depth <= d_hi + 0.05
    assert plan.connected()
    kinds = [r.kind for r in plan.rooms]
    assert kinds.count("corridor") == 1 and len(kinds) >= 9
    assert world.counts["desk"] >= 8


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    root = tmp_path_factory.mktemp("handheld")
    sequence = write_building_walk(root, "00", "compact", 40, seed=3, progress=False)
    world_seed = sequence_seed(3, "00")
    world = build_indoor_world(IndoorConfig(world_seed, "compact", "building"))
    return root, sequence, world, lidar_walk(world, 40, world_seed)


def test_scans_lie_on_the_world_and_poses_are_kitti_relative(walk):
    import open3d as o3d

    root, sequence, world, world_poses = walk
    assert sequence.num_frames == 40
    relative = sequence.velodyne_poses
    np.testing.assert_allclose(relative[0], np.eye(4), atol=1e-6)
    np.testing.assert_allclose(world_poses[0] @ relative, world_poses, atol=1e-5)
    scene = world.scene
    for frame in (0, 17, 39):
        path = sequence.scan_path(frame)
        assert path.stat().st_size % 16 == 0
        points = sequence.load_scan(frame)
        ranges = np.linalg.norm(points[:, :3], axis=1)
        assert 5000 < len(points) <= 16 * 1024
        assert ranges.min() > 0.45 and ranges.max() < 30.1
        in_world = transform_points(world_poses[frame], points[:, :3].astype(np.float64)).astype(np.float32)
        distance = scene.compute_distance(o3d.core.Tensor(in_world)).numpy()
        # the sensor's 2 cm range noise: almost every return within 8 cm of a surface
        assert np.quantile(distance, 0.99) < 0.08
    # the puck is carried, not mounted: its up axis leans, up to the scaled camera pitch
    lean = np.degrees(np.arccos(np.clip(world_poses[:, 2, 2], -1.0, 1.0)))
    assert lean.max() > 3.0 and lean.max() < 30.0


def test_the_default_levelling_finds_the_leaning_puck_s_up_axis(walk):
    """The runtime's levelling (``levelling_rotation``, at voxel 0.5 m: the scale ladder doubles
    these scans) on the walk's tipped scans: the floor plane alone tips with the puck (it sees
    little floor), the check against the walls brings the up axis within 5 deg of the truth."""
    from uppnet_runtime.local_frame import UP, LevellingCriteria, bounding_box_centre, levelling_rotation

    _, sequence, _, world_poses = walk
    errors = {"default": [], "plane only": []}
    for frame in range(0, 40, 2):
        points = sequence.load_scan(frame)[:, :3].astype(np.float64)
        points -= bounding_box_centre(points)
        up = world_poses[frame][:3, :3].T @ UP
        for name, criteria in (("default", LevellingCriteria()),
                               ("plane only", LevellingCriteria(structure_band_deg=None))):
            levelled = levelling_rotation(points, 0.5, criteria) @ up
            errors[name].append(float(np.degrees(np.arccos(np.clip(levelled[2], -1.0, 1.0)))))
    default, plane_only = np.asarray(errors["default"]), np.asarray(errors["plane only"])
    # measured: 18 of 20 within 5 deg, median 2.0 deg (one scan is laid on its side by the
    # plane rules, which the check cannot undo); the plane alone: 3 of 20, median 13 deg
    assert (default < 5.0).sum() >= 17 and np.median(default) < 3.0
    assert np.median(plane_only) > 2.0 * np.median(default)


def test_resume_is_byte_identical_and_other_settings_are_refused(walk):
    root, sequence, _, _ = walk
    path = sequence.scan_path(21)
    before = path.read_bytes()
    path.unlink()
    write_building_walk(root, "00", "compact", 40, seed=3, progress=False)
    assert path.read_bytes() == before
    info = json.loads((sequence.folder / "synth.json").read_text())
    assert info["layout"] == "building" and info["sensor"] == "handheld16"
    with pytest.raises(UppnetError, match="other settings"):
        write_building_walk(root, "00", "compact", 40, seed=3, config=HandheldLidarConfig(tilt_scale=0.2),
                            progress=False)


def test_kitti_upp_pairs_of_a_walk_register_under_their_ground_truth(walk, tmp_path):
    from scipy.spatial import cKDTree

    root, sequence, _, _ = walk
    criteria = UppCriteria(range_=20, hop=4, map_voxel=0.05, min_query_distance=0.0, overlap_radius=0.1)
    records = build_sequence_pairs(sequence, tmp_path, criteria)
    assert records
    for record in records:
        query = record.load_query()
        moved = transform_points(record.T, query[:, :3].astype(np.float64))
        distance, _ = cKDTree(record.load_map()[:, :3]).query(moved)
        assert np.median(distance) < 0.05
        assert record.query_frame not in record.map_frames


def test_cli_errors_are_one_line(tmp_path, capsys):
    from uppnet.data.cli import main

    assert main(["indoor", "handheld", "--root", str(tmp_path), "--sequences", "a-b", "--frames", "10"]) == 2
    assert main(["indoor", "handheld", "--root", str(tmp_path), "--frames", "1"]) == 2
    assert main(["indoor", "handheld", "--root", str(tmp_path), "--frames", "10", "--tilt-scale", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all("Traceback" not in line for line in err)
    assert not (tmp_path / "sequences").exists()
