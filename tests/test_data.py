"""Tests of the simulated world, the LiDAR simulator, the KITTI reader/writer and KITTI-UPP."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from uppnet.data import synthetic_pair
from uppnet.data.aggregate import aggregate_scans
from uppnet.data.check import alignment_medians
from uppnet.data.kitti import KittiSequence, read_calib, write_sequence_metadata
from uppnet.data.kitti_upp import (UppCriteria, pair_queries, pair_statistics, plan_maps, plan_windows,
                                   select_queries)
from uppnet.data.lidar import SENSORS, simulate_scan
from uppnet.data.pairs import load_pairs
from uppnet.data.trajectory import drive
from uppnet.data.world import build_world
from uppnet.data.world_parts import WorldConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.se3 import make_transform, rotation_about_z, transform_points

SMALL_WORLD = WorldConfig(seed=3, blocks=(2, 2), block_spacing=110.0)


@pytest.fixture(scope="module")
def small_world():
    return build_world(SMALL_WORLD)


@pytest.fixture(scope="module")
def pair():
    return synthetic_pair(seed=0)


def test_world_has_all_parts_and_is_deterministic(small_world):
    again = build_world(SMALL_WORLD)
    assert np.array_equal(small_world.vertices, again.vertices)
    assert np.array_equal(small_world.materials, again.materials)
    for part in ("buildings", "cars", "poles", "trees", "walls"):
        assert small_world.counts[part] > 0, part
    assert small_world.triangles.max() < len(small_world.vertices)
    extent = np.ptp(small_world.vertices[:, :2], axis=0)
    assert (extent > 200).all() and np.ptp(small_world.vertices[:, 2]) < 40.0


@pytest.mark.parametrize("sensor", ["hdl64", "vlp16"])
def test_scan_lies_on_world_mesh(small_world, sensor):
    import open3d as o3d

    poses = drive(small_world.roads, small_world.terrain, 30, seed=1)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert 0.8 < steps.mean() < 1.2
    model = SENSORS[sensor]
    scan = simulate_scan(small_world.scene, small_world.materials, model, poses[20],
                         np.random.default_rng(0), threads=1)
    assert scan.dtype == np.float32 and scan.shape[1] == 4
    assert 0.4 * model.beams * model.azimuth_steps < len(scan) < model.beams * model.azimuth_steps
    assert scan[:, 3].min() >= 0.0 and scan[:, 3].max() <= 1.0
    assert np.linalg.norm(scan[:, :3], axis=1).max() < model.max_range + 0.2
    in_world = transform_points(poses[20], scan[:, :3]).astype(np.float32)
    distance = small_world.scene.compute_distance(o3d.core.Tensor(in_world), nthreads=1).numpy()
    assert np.median(distance) < 0.05
    # the sensor rides 1.73 m above the road: the lowest dense returns are the road
    assert abs(np.percentile(scan[:, 2], 5) + 1.73) < 0.25


def test_synthetic_pair_ground_truth(pair):
    map_points, query_points, transform = pair
    assert map_points.dtype == np.float32 and query_points.dtype == np.float32
    assert transform.shape == (4, 4) and len(map_points) > 20_000 and len(query_points) > 50_000
    all_points, structure = alignment_medians(map_points, query_points, transform)
    assert all_points < 0.2 and structure < 0.2
    shifted = transform @ make_transform(np.eye(3), np.array([3.0, 0.0, 0.0]))
    turned = transform @ make_transform(rotation_about_z(np.deg2rad(10.0)), np.zeros(3))
    for wrong in (shifted, turned):
        assert alignment_medians(map_points, query_points, wrong)[1] > 0.2
    # the same query in a camera-like frame (z along the old x axis: no gravity in its own
    # frame) splits ground from structure in the map's frame and gives the same medians
    camera = make_transform(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
                            np.zeros(3))
    in_camera = transform_points(camera, query_points.astype(np.float64))
    medians = alignment_medians(map_points, in_camera, transform @ np.linalg.inv(camera))
    np.testing.assert_allclose(medians, (all_points, structure), rtol=1e-5, atol=1e-6)
    assert alignment_medians(map_points, in_camera,
                             shifted @ np.linalg.inv(camera))[1] > 0.2


@pytest.mark.parametrize("range_,hop", [(100, 1), (100, 10), (300, 10), (500, 25), (200, 5), (120, 2)])
def test_plan_never_puts_a_query_in_its_map(range_, hop):
    frames = 1300
    arc = np.cumsum(np.random.default_rng(hop).uniform(0.6, 1.3, frames))
    positions = np.column_stack([arc * np.cos(arc / 300), arc * np.sin(arc / 300), np.zeros(frames)])
    criteria = UppCriteria(range_=range_, hop=hop)
    queries = select_queries(positions, criteria)
    windows = plan_maps(frames, queries, criteria)
    owners = pair_queries(positions, queries, windows)
    covered = set()
    for window in windows:
        assert window.start % hop == 0 and window.frames[-1] - window.start < range_
        assert not set(window.frames) & set(queries)
        covered.update(range(window.start, window.start + range_))
    assert covered >= set(range(frames))
    assert all(np.linalg.norm(positions[a] - positions[b]) >= 10.0 for a, b in zip(queries, queries[1:]))
    assert len(queries) > frames / (2 * max(hop, 11))
    assert all(q not in windows[o].frames for q, o in zip(queries, owners))
    if hop > 1:
        assert all(q % hop == hop // 2 for q in queries)
    assert plan_windows(frames, criteria)[:2] == [0, criteria.stride]


def test_pair_statistics_match_hand_computation():
    grid = np.stack(np.meshgrid(np.arange(5.0), np.arange(3.0), [0.0, 1.0], indexing="ij"), -1).reshape(-1, 3)
    map_points = grid.astype(np.float32)  # 30 points spanning 4 x 2 x 1 m: volume 8
    query = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1], [0.5, 0.5, 0.5]], dtype=np.float32)
    transform = make_transform(np.eye(3), np.array([3.0, 1.0, 0.0]))
    stats = pair_statistics(map_points, cKDTree(map_points), query, transform, UppCriteria(map_voxel=0.2))
    assert stats["rho_s"] == pytest.approx(8.0 / 1.0)
    assert stats["rho_p"] == pytest.approx(30 / 5)
    # moved by (3, 1, 0): four query points land on map points, (3.5, 1.5, 0.5) is 0.866 m away
    assert stats["overlap"] == pytest.approx(1.0)
    # moved by (3.7, 1, 0): (3.7,1,0) and (3.7,2,0) are 0.3 m from the map; (4.7,1,0), (4.7,2,1)
    # are 0.7 m and (4.2,1.5,0.5) is 0.735 m away: 5/5 within 1 m, 2/5 within 0.5 m
    far = make_transform(np.eye(3), np.array([3.7, 1.0, 0.0]))
    for radius, expected in ((1.0, 1.0), (0.5, 2 / 5)):
        criteria = UppCriteria(map_voxel=0.2, overlap_radius=radius)
        stats = pair_statistics(map_points, cKDTree(map_points), query, far, criteria)
        assert stats["overlap"] == pytest.approx(expected)


def test_kitti_writer_round_trip_and_calib_by_key(tmp_path):
    rng = np.random.default_rng(0)
    poses = np.stack([make_transform(rotation_about_z(0.1 * i), rng.normal(0, 5, 3)) for i in range(4)])
    poses = np.linalg.inv(poses[0]) @ poses
    write_sequence_metadata(tmp_path, "07", poses)
    sequence = KittiSequence(tmp_path, "07")
    assert np.allclose(sequence.velodyne_poses, poses, atol=1e-7)
    times = np.loadtxt(tmp_path / "sequences" / "07" / "times.txt")
    assert np.allclose(times, [0.0, 0.1, 0.2, 0.3])
    full = tmp_path / "calib_full.txt"
    tr = (tmp_path / "sequences" / "07" / "calib.txt").read_text()
    full.write_text("".join(f"P{i}: " + " ".join(["1.0"] * 12) + "\n" for i in range(4)) + tr)
    entries = read_calib(full)
    assert sorted(entries) == ["P0", "P1", "P2", "P3", "Tr"]
    assert np.allclose(entries["Tr"].reshape(3, 4), sequence.tr[:3])
    (tmp_path / "bad.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(UppnetError, match="bad.txt.*Tr"):
        read_calib(tmp_path / "bad.txt")


def test_reader_on_real_kitti_excerpt(kitti_excerpt):
    sequence = KittiSequence(kitti_excerpt, "00")
    assert sequence.num_frames == 6
    scans = [sequence.load_scan(f) for f in range(5)]
    map_points, _ = aggregate_scans(scans, list(sequence.velodyne_poses[:5]), 0.1)
    query = sequence.load_scan(5)[:, :3]
    moved = transform_points(sequence.velodyne_poses[5], query)
    distance, _ = cKDTree(map_points).query(moved, workers=1)
    assert np.median(distance) < 0.3
    assert 3.5 < np.linalg.norm(sequence.velodyne_poses[5][:3, 3]) < 5.0  # about 0.86 m per frame


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uppnet.data.cli", *args], capture_output=True, text=True)


def _mtimes(folder: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def test_cli_end_to_end_and_resumable(tmp_path):
    root, out = tmp_path / "sim", tmp_path / "upp"
    synth = ("synth", "--root", str(root), "--sequences", "08", "--frames", "44", "--blocks", "2", "2")
    upp = ("kitti-upp", "--root", str(root), "--range", "24", "--hop", "4", "--split", "test", "--out", str(out))
    first = _cli(*synth)
    assert first.returncode == 0, first.stderr
    assert len(list((root / "sequences" / "08" / "velodyne").glob("*.bin"))) == 44
    second = _cli(*upp)
    assert second.returncode == 0, second.stderr
    records = load_pairs(out / "test" / "pairs.jsonl")
    assert len(records) >= 3
    for record in records:
        assert record.query_frame not in record.map_frames and record.query_frame % 4 == 2
        assert record.T.shape == (4, 4) and record.range == 24 and record.hop == 4
        assert record.rho_s > 0.9 and record.rho_p > 0.5 and 0.5 < record.overlap <= 1.0
        assert alignment_medians(record.load_map(), record.load_query(), record.T)[1] < 0.2
    check = _cli("check", str(out / "test" / "pairs.jsonl"))
    assert check.returncode == 0 and "pairs pass" in check.stdout
    before = _mtimes(tmp_path)
    assert _cli(*synth).returncode == 0 and _cli(*upp).returncode == 0
    assert _mtimes(tmp_path) == before
    failed = _cli("kitti-upp", "--root", str(tmp_path / "nowhere"), "--out", str(out))
    assert failed.returncode == 2 and failed.stderr.startswith("error: ") and "Traceback" not in failed.stderr


def test_load_pairs_names_file_and_line(tmp_path, pair):
    index = tmp_path / "pairs.jsonl"
    good = {"map": "m.npy", "query": "q.bin", "T": np.eye(4).tolist(), "rho_s": 2.0, "rho_p": 3.0,
            "overlap": 0.9, "sequence": "00", "query_frame": 5, "map_frames": [0, 10], "range": 20, "hop": 10}
    bad = {**good, "T": [[1, 0, 0], [0, 1, 0]]}
    index.write_text(json.dumps(good) + "\n" + json.dumps(bad) + "\n")
    with pytest.raises(UppnetError, match=r"pairs.jsonl: line 2: 'T'"):
        load_pairs(index)
    index.write_text(json.dumps(good) + "\n{not json\n")
    with pytest.raises(UppnetError, match=r"pairs.jsonl: line 2: not valid JSON"):
        load_pairs(index)
    index.write_text(json.dumps({k: v for k, v in good.items() if k != "overlap"}) + "\n")
    with pytest.raises(UppnetError, match=r"line 1: missing keys \['overlap'\]"):
        load_pairs(index)
    index.write_text(json.dumps(good) + "\n")
    record = load_pairs(index)[0]
    assert record.map == (tmp_path / "m.npy").resolve() and record.T.dtype == np.float64
