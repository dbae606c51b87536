"""The KITTI odometry pairwise protocol's pair builder (uppnet.data.kitti_pairwise)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from uppnet.data.kitti import KittiSequence, format_poses, velodyne_to_cam_poses, write_scan, write_sequence_metadata
from uppnet.data.kitti_pairwise import PairwiseCriteria, build_pairwise_split, select_pairwise_frames
from uppnet.data.pairs import load_pairs
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.se3 import make_transform, rotation_about_z, transform_points

SPACING = 0.8   # metres between frames
FRAMES = 40
SCAN_RADIUS = 30.0


def test_frames_pair_with_the_first_scan_far_enough_and_never_twice():
    line = np.stack([np.arange(FRAMES) * SPACING, np.zeros(FRAMES), np.zeros(FRAMES)], axis=1)
    # 0.8 m apart: frame 13 is the first 10 m from frame 0 (10.4 m); the walk goes on at 14
    assert select_pairwise_frames(line, 10.0) == [(0, 13), (14, 27)]
    assert select_pairwise_frames(line, 100.0) == []
    # a path that turns back: distance from frame 0 is not monotone along the walk
    back = np.array([[0, 0, 0], [6, 0, 0], [11, 0, 0], [6, 0, 0], [0, 0, 0], [0, 10, 0]], dtype=float)
    assert select_pairwise_frames(back, 10.0) == [(0, 2), (3, 5)]


def _world(rng: np.random.Generator) -> np.ndarray:
    """(N,3) points on a ground plane, two walls at angles and a few poles along a 40 m road."""
    ground = np.column_stack([rng.uniform(-20, 60, 20000), rng.uniform(-20, 20, 20000), np.zeros(20000)])
    wall_a = np.column_stack([rng.uniform(-20, 60, 8000), np.full(8000, 12.0), rng.uniform(0, 6, 8000)])
    along = rng.uniform(0, 30, 6000)
    wall_b = np.column_stack([5 + along * 0.8, -10 - along * 0.6, rng.uniform(0, 4, 6000)])
    poles = np.concatenate([np.column_stack([np.full(300, x) + rng.normal(0, 0.1, 300),
                                             np.full(300, y) + rng.normal(0, 0.1, 300), rng.uniform(0, 5, 300)])
                            for x, y in ((3, 6), (17, -4), (29, 8), (41, -6), (52, 3))])
    return np.concatenate([ground, wall_a, wall_b, poles])


def _make_root(root, rng: np.random.Generator) -> np.ndarray:
    """A KITTI-layout root with sequence 08: scans cut from one world, exact poses. Returns the
    Velodyne poses (FRAMES,4,4)."""
    world = _world(rng)
    poses = np.stack([make_transform(rotation_about_z(0.01 * i), np.array([SPACING * i, 0.2 * np.sin(i), 1.7]))
                      for i in range(FRAMES)])
    poses = np.linalg.inv(poses[0]) @ poses
    write_sequence_metadata(root, "08", poses)
    for frame, pose in enumerate(poses):
        local = transform_points(np.linalg.inv(pose), world)
        seen = local[np.linalg.norm(local[:, :2], axis=1) < SCAN_RADIUS]
        write_scan(root / "sequences" / "08" / "velodyne" / f"{frame:06d}.bin",
                   np.column_stack([seen, np.zeros(len(seen))]).astype(np.float32))
    return poses


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    folder = tmp_path_factory.mktemp("kitti")
    poses = _make_root(folder, np.random.default_rng(0))
    return folder, poses


def test_pairs_hold_exact_ground_truth_and_name_the_scans_in_place(root, tmp_path):
    folder, poses = root
    index = build_pairwise_split(folder, tmp_path / "pairs", "test", PairwiseCriteria())
    records = load_pairs(index)
    expected = select_pairwise_frames(poses[:, :3, 3], 10.0)
    assert [(r.map_frames[0], r.query_frame) for r in records] == expected == [(0, 13), (14, 27)]
    for record, (first, second) in zip(records, expected):
        assert record.map == (folder / "sequences" / "08" / "velodyne" / f"{first:06d}.bin").resolve()
        np.testing.assert_allclose(record.T, np.linalg.inv(poses[first]) @ poses[second], atol=1e-9)
        assert 10.0 <= record.extra["distance_m"] < 10.0 + SPACING + 0.5
        assert record.range == 1 and record.hop == 1 and record.extra["frames_apart"] == second - first
        moved = transform_points(record.T, record.load_query())
        distance, _ = cKDTree(record.load_map()).query(moved)
        assert np.median(distance) < 1e-3   # the same world points, exactly where the map has them
        assert 0.3 < record.overlap <= 1.0 and 0.5 < record.rho_p < 2.0
    assert not list((tmp_path / "pairs").rglob("*.bin"))   # nothing copied


def test_build_resumes_and_refuses_other_settings(root, tmp_path):
    folder, _ = root
    index = build_pairwise_split(folder, tmp_path, "test", PairwiseCriteria())
    before = index.read_text()
    assert build_pairwise_split(folder, tmp_path, "test", PairwiseCriteria()).read_text() == before
    with pytest.raises(UppnetError, match="other settings"):
        build_pairwise_split(folder, tmp_path, "test", PairwiseCriteria(min_distance=12.0))
    with pytest.raises(UppnetError, match="no two scans 100 m apart"):
        build_pairwise_split(folder, tmp_path / "far", "test", PairwiseCriteria(min_distance=100.0))


def test_refinement_recovers_the_true_transform_from_perturbed_poses(root, tmp_path):
    folder, poses = root
    perturbed_root = tmp_path / "perturbed"
    (perturbed_root / "sequences").mkdir(parents=True)
    (perturbed_root / "sequences" / "08").symlink_to(folder / "sequences" / "08", target_is_directory=True)
    wrong = poses.copy()
    wrong[13] = wrong[13] @ make_transform(rotation_about_z(np.radians(0.8)), np.array([0.25, -0.2, 0.05]))
    tr = KittiSequence(folder, "08").tr
    (perturbed_root / "poses").mkdir()
    (perturbed_root / "poses" / "08.txt").write_text(format_poses(velodyne_to_cam_poses(wrong, tr)))
    plain = load_pairs(build_pairwise_split(perturbed_root, tmp_path / "plain", "test", PairwiseCriteria()))[0]
    refined = load_pairs(build_pairwise_split(perturbed_root, tmp_path / "refined", "test",
                                              PairwiseCriteria(refine_ground_truth=True)))[0]
    truth = np.linalg.inv(poses[0]) @ poses[13]
    assert np.linalg.norm(plain.T[:3, 3] - truth[:3, 3]) > 0.3
    assert np.linalg.norm(refined.T[:3, 3] - truth[:3, 3]) < 0.05
    assert refined.extra["gt_refine_shift_m"] > 0.25


def test_cli_writes_the_index_and_reports_a_bad_root_in_one_line(root, tmp_path):
    folder, _ = root
    command = [sys.executable, "-m", "uppnet.data.cli", "kitti-pairwise"]
    done = subprocess.run([*command, "--root", str(folder), "--out", str(tmp_path / "cli"), "--sequences", "08"],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "(2 pairs)" in done.stdout
    failed = subprocess.run([*command, "--root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")],
                            capture_output=True, text=True, check=False)
    assert failed.returncode == 2
    assert failed.stderr.strip().count("\n") == 0 and "nowhere" in failed.stderr
    assert "Traceback" not in failed.stderr
