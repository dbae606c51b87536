"""Readers of the real indoor layouts (uppnet.data.threedmatch, uppnet.data.scannet) on tiny
fixtures this file writes in the datasets' own formats: a 3DMatch scene (3 fragments as binary and
ASCII PLY, gt.log and gt.info as the 3DMatch toolbox prints them, a 3DLoMatch benchmark folder) and
a ScanNet scene (a wall mesh as ScanNet's PLY, 16-bit depth PNGs, SensReader-style poses with an
invalid -inf pose, intrinsic_depth.txt)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from uppnet.data.pairs import load_pairs
from uppnet.data.scannet import (CameraIntrinsics, ScanNetSettings, build_scannet_index, depth_to_points,
                                 find_scannet_scenes, read_depth_png, read_intrinsics, read_mesh, read_pose,
                                 sample_mesh_surface)
from uppnet.data.threedmatch import LogEntry, build_3dmatch_index, format_log, read_gt_info, read_gt_log
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.metrics_indoor import information_matrix

REPO = Path(__file__).resolve().parents[1]


def _pose(seed: int, translation_scale: float = 1.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    pose[:3, 3] = np.random.default_rng(seed).normal(size=3) * translation_scale
    return pose


def _move(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


# ------------------------------------------------------------------------------------------------
# 3DMatch fixture
# ------------------------------------------------------------------------------------------------
SCENE = "7-scenes-tiny"


def _room(rng: np.random.Generator) -> np.ndarray:
    """A corner of a room: floor and two walls, 3 x 3 x 2.5 m, 2400 points."""
    u, v = rng.random((2, 800)) * 3.0, rng.random((2, 800)) * 2.5
    floor = np.column_stack([u[0], u[1], np.zeros(800)])
    wall_x = np.column_stack([np.zeros(800), u[0][::-1], v[0]])
    wall_y = np.column_stack([u[1][::-1], np.zeros(800), v[1]])
    return np.vstack([floor, wall_x, wall_y])


def _write_binary_ply(path: Path, points: np.ndarray, byte_order: str = "<") -> None:
    vertex = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    vertex["red"] = vertex["green"] = vertex["blue"] = 128
    PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order=byte_order).write(str(path))


def _write_ascii_ply(path: Path, points: np.ndarray) -> None:
    header = f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty float x\nproperty float y\n" \
             "property float z\nend_header\n"
    path.write_text(header + "".join(f"{x:.7f} {y:.7f} {z:.7f}\n" for x, y, z in points))


def _toolbox_block(i: int, j: int, n: int, matrix: np.ndarray) -> str:
    """One block as the 3DMatch toolbox's getGtInfoLog.m prints it ('%d\\t %d\\t %d\\t' and '%15.8e\\t ')."""
    head = f"{i}\t {j}\t {n}\t\n"
    return head + "".join("".join(f"{v:15.8e}\t " for v in row).rstrip(" ") + "\n" for row in matrix)


@pytest.fixture
def threedmatch(tmp_path: Path) -> dict:
    rng = np.random.default_rng(0)
    world = _room(rng)
    poses = {k: _pose(10 + k) for k in range(3)}  # fragment k's camera -> world
    root = tmp_path / "3dmatch"
    scene = root / SCENE
    scene.mkdir(parents=True)
    fragments = {}
    for k in range(3):
        keep = rng.random(len(world)) < 0.8
        fragments[k] = _move(np.linalg.inv(poses[k]), world[keep])  # fragment k in its own frame
    _write_binary_ply(scene / "cloud_bin_0.ply", fragments[0])
    _write_ascii_ply(scene / "cloud_bin_1.ply", fragments[1])
    _write_binary_ply(scene / "cloud_bin_2.ply", fragments[2], byte_order=">")
    truth = {(i, j): np.linalg.inv(poses[i]) @ poses[j] for i, j in ((0, 1), (0, 2), (1, 2))}
    infos = {pair: information_matrix(_move(t, fragments[pair[1]][:50])) for pair, t in truth.items()}
    evaluation = root / f"{SCENE}-evaluation"
    evaluation.mkdir()
    (evaluation / "gt.log").write_text("".join(_toolbox_block(i, j, 3, t) for (i, j), t in truth.items()))
    (evaluation / "gt.info").write_text("".join(_toolbox_block(i, j, 3, m) for (i, j), m in infos.items()))
    lo = tmp_path / "benchmarks" / "3DLoMatch" / SCENE
    lo.mkdir(parents=True)
    (lo / "gt.log").write_text(_toolbox_block(0, 2, 3, truth[(0, 2)]))
    (lo / "gt.info").write_text(_toolbox_block(0, 2, 3, infos[(0, 2)]))
    (lo / "gt_overlap.log").write_text("0,1,0.6100\n0,2,0.2150\n1,2,0.5000\n")
    return {"root": root, "scene": scene, "truth": truth, "infos": infos, "fragments": fragments,
            "evaluation": evaluation, "lo_root": tmp_path / "benchmarks" / "3DLoMatch"}


def test_gt_log_and_info_read_back_exactly(threedmatch):
    entries = read_gt_log(threedmatch["evaluation"] / "gt.log")
    assert [(e.i, e.j, e.n) for e in entries] == [(0, 1, 3), (0, 2, 3), (1, 2, 3)]
    for entry in entries:
        assert np.allclose(entry.matrix, threedmatch["truth"][(entry.i, entry.j)], rtol=1e-7, atol=1e-8)
    infos = read_gt_info(threedmatch["evaluation"] / "gt.info")
    for pair, info in threedmatch["infos"].items():
        assert np.allclose(infos[pair], info, rtol=1e-7)
    # our writer's text reads back the same
    again = threedmatch["evaluation"] / "est.log"
    again.write_text(format_log([LogEntry(e.i, e.j, e.n, e.matrix) for e in entries]))
    assert all(np.array_equal(a.matrix, b.matrix) for a, b in zip(read_gt_log(again), entries))


def test_3dmatch_index_maps_fragment_j_into_fragment_i(threedmatch, tmp_path):
    out = tmp_path / "index"
    index = build_3dmatch_index(threedmatch["root"], out, progress=False)
    records = load_pairs(index)
    assert [(r.extra["fragment_map"], r.query_frame) for r in records] == [(0, 1), (0, 2), (1, 2)]
    assert sorted(p.name for p in out.iterdir()) == ["build.json", "pairs.jsonl"]  # no copies
    for record in records:
        i, j = record.map_frames[0], record.query_frame
        assert record.map == (threedmatch["scene"] / f"cloud_bin_{i}.ply").resolve()
        assert record.query == (threedmatch["scene"] / f"cloud_bin_{j}.ply").resolve()
        assert np.allclose(record.T, threedmatch["truth"][(i, j)], rtol=1e-7, atol=1e-8)
        assert np.allclose(record.extra["info"], threedmatch["infos"][(i, j)], rtol=1e-7)
        assert record.extra["consecutive"] == (j == i + 1) and record.sequence == SCENE
        # map ~= T @ query: the moved query lies on the map (the fragments share 80% x 80% of the room)
        distance, _ = cKDTree(record.load_map()).query(_move(record.T, record.load_query()))
        assert np.median(distance) < 1e-4
        assert 0.3 < record.overlap <= 1.0 and record.extra["overlap_source"] == "computed"
    line = json.loads(index.read_text().splitlines()[0])
    assert line["map"] == f"../3dmatch/{SCENE}/cloud_bin_0.ply"
    stamp = index.stat().st_mtime_ns
    assert build_3dmatch_index(threedmatch["root"], out, progress=False) == index  # resumed: not rebuilt
    assert index.stat().st_mtime_ns == stamp


def test_3dlomatch_pairs_come_from_the_benchmark_folder(threedmatch, tmp_path):
    with pytest.raises(UppnetError, match="no 3DLoMatch gt.log"):
        build_3dmatch_index(threedmatch["root"], tmp_path / "lo-missing", "3DLoMatch", progress=False)
    index = build_3dmatch_index(threedmatch["scene"], tmp_path / "lo", "3DLoMatch", gt_root=threedmatch["lo_root"],
                                progress=False)
    (record,) = load_pairs(index)
    assert (record.map_frames, record.query_frame, record.hop) == ((0,), 2, 2)
    assert np.allclose(record.T, threedmatch["truth"][(0, 2)], rtol=1e-7, atol=1e-8)
    assert record.overlap == pytest.approx(0.215) and record.extra["overlap_source"] == "gt_overlap.log"
    assert record.extra["benchmark"] == "3DLoMatch"


@pytest.mark.parametrize("damage, message", [
    (lambda t: t.replace("0\t 2\t 3\t", "0\t 2\t"), "line 6: expected 'i j n'"),
    (lambda t: "\n".join(t.splitlines()[:-2]) + "\n", "pair 1 2 has 2 of its 4 matrix rows"),
    (lambda t: t.replace("\t 3\t", "\t 9\t").replace("0\t 1\t", "0\t 7\t"), "missing from the scene folder .first: cloud_bin_7.ply"),
    (lambda t: t.replace("e", "x", 40), "values are not numbers"),
])
def test_bad_gt_log_is_one_line_naming_the_file(threedmatch, tmp_path, damage, message):
    log = threedmatch["evaluation"] / "gt.log"
    log.write_text(damage(log.read_text()))
    with pytest.raises(UppnetError, match=message) as error:
        build_3dmatch_index(threedmatch["root"], tmp_path / "bad", progress=False)
    assert str(log) in str(error.value) and "\n" not in str(error.value)


def test_non_rigid_gt_and_missing_info_pair(threedmatch, tmp_path):
    truth = threedmatch["truth"][(0, 1)].copy()
    truth[:3, :3] *= 1.1
    log = threedmatch["evaluation"] / "gt.log"
    log.write_text(_toolbox_block(0, 1, 3, truth))
    with pytest.raises(UppnetError, match=r"gt.log: pair 0 1: the matrix is not a rigid transform"):
        read_gt_log(log)
    log.write_text(_toolbox_block(1, 2, 3, threedmatch["truth"][(1, 2)]))
    info = threedmatch["evaluation"] / "gt.info"
    info.write_text(_toolbox_block(0, 1, 3, threedmatch["infos"][(0, 1)]))
    with pytest.raises(UppnetError, match=r"gt.info: gt.info has no matrix for pair 1 2"):
        build_3dmatch_index(threedmatch["root"], tmp_path / "bad", progress=False)


def _uppnet_data(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uppnet.data.cli", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=120)


def _error_lines(stderr: str) -> list[str]:
    """The ``error:`` lines of a command's stderr (the progress bars write there too)."""
    return [line for line in stderr.splitlines() if line.startswith("error:")]


def test_3dmatch_command_and_its_errors(threedmatch, tmp_path):
    done = _uppnet_data("3dmatch", str(threedmatch["root"]), "--out", str(tmp_path / "cli"))
    assert done.returncode == 0, done.stderr
    assert "3DMatch:" in done.stdout and "(3 pairs)" in done.stdout
    (threedmatch["scene"] / "cloud_bin_1.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\n")
    failed = _uppnet_data("3dmatch", str(threedmatch["root"]), "--out", str(tmp_path / "cli-bad"))
    assert failed.returncode == 2 and "Traceback" not in failed.stderr
    (line,) = _error_lines(failed.stderr)
    assert "cloud_bin_1.ply" in line


# ------------------------------------------------------------------------------------------------
# ScanNet fixture
# ------------------------------------------------------------------------------------------------
NAME = "scene0000_00"
INTRINSICS = CameraIntrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5)
WIDTH, HEIGHT = 64, 48
WALL_X = 3.0


def _grid(first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 5 cm grid of vertices over two coordinate ranges and its triangles (two per cell)."""
    grid_a, grid_b = np.meshgrid(first, second, indexing="ij")
    index = np.arange(grid_a.size).reshape(grid_a.shape)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    return np.column_stack([grid_a.ravel(), grid_b.ravel()]), np.concatenate(
        [np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def _room_mesh(path: Path) -> None:
    """A wall (x = 3 m, y in [-4, 4], z in [0, 4]) on a floor (z = 0, x in [-1, 3], y in [-4, 4]) as
    ScanNet's binary PLY (float xyz, uchar rgba, uchar-count int faces), 5 cm grids of vertices."""
    ys = np.linspace(-4.0, 4.0, 161)
    wall_yz, wall_faces = _grid(ys, np.linspace(0.0, 4.0, 81))
    floor_xy, floor_faces = _grid(np.linspace(-1.0, 3.0, 81), ys)
    points = np.vstack([np.column_stack([np.full(len(wall_yz), WALL_X), wall_yz]),
                        np.column_stack([floor_xy, np.zeros(len(floor_xy))])])
    triangles = np.vstack([wall_faces, floor_faces + len(wall_yz)])
    vertex = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"),
                                          ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = points.T
    vertex["red"] = vertex["green"] = vertex["blue"] = vertex["alpha"] = 255
    face = np.empty(len(triangles), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = triangles
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")], text=False).write(str(path))


def _camera_pose(yaw: float, pitch: float, position) -> np.ndarray:
    """Camera-to-world of a camera looking along +x (turned by yaw about z, pitch about its x axis):
    camera x (right) = world -y, camera y (down) = world -z, camera z (forward) = world +x."""
    look = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    rotation = Rotation.from_euler("z", yaw).as_matrix() @ look @ Rotation.from_euler("x", pitch).as_matrix()
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    return pose


def _depth_of_room(pose: np.ndarray) -> np.ndarray:
    """Millimetre depth (uint16) of the room seen from ``pose``: per pixel ray d = ((u-cx)/fx, (v-cy)/fy, 1)
    in world R d, the nearest of its hits on the wall and on the floor (z = t since d_z = 1); beyond
    4.5 m or no hit is 0 (no return)."""
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    rays = np.stack([(u - INTRINSICS.cx) / INTRINSICS.fx, (v - INTRINSICS.cy) / INTRINSICS.fy, np.ones(u.shape)], -1)
    world, origin = rays @ pose[:3, :3].T, pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = (WALL_X - origin[0]) / world[..., 0]
        t_floor = -origin[2] / world[..., 2]
    hit_wall, hit_floor = origin + world * t_wall[..., None], origin + world * t_floor[..., None]
    t_wall[~((t_wall > 0) & (np.abs(hit_wall[..., 1]) <= 4) & (hit_wall[..., 2] >= 0) & (hit_wall[..., 2] <= 4))] = np.inf
    t_floor[~((t_floor > 0) & (np.abs(hit_floor[..., 1]) <= 4) & (hit_floor[..., 0] >= -1)
              & (hit_floor[..., 0] <= WALL_X))] = np.inf
    z = np.minimum(t_wall, t_floor)
    z[~(z <= 4.5)] = 0
    return np.round(z * 1000.0).astype(np.uint16)


def _write_matrix(path: Path, matrix: np.ndarray) -> None:
    path.write_text("".join(" ".join(f"{v:f}" for v in row) + "\n" for row in matrix))  # as SensReader


@pytest.fixture
def scannet(tmp_path: Path) -> dict:
    from PIL import Image

    root = tmp_path / "scans"
    scene = root / NAME
    frames = scene / "exported"
    for sub in ("depth", "pose", "intrinsic"):
        (frames / sub).mkdir(parents=True)
    _room_mesh(scene / f"{NAME}_vh_clean_2.ply")
    camera = np.eye(4)
    camera[0, 0], camera[1, 1], camera[0, 2], camera[1, 2] = INTRINSICS.fx, INTRINSICS.fy, INTRINSICS.cx, INTRINSICS.cy
    _write_matrix(frames / "intrinsic" / "intrinsic_depth.txt", camera)
    poses = {n: _camera_pose(0.15 * n - 0.3, -0.05 * n - 0.2, [0.1 * n, -0.2, 1.4]) for n in range(6)}
    for n, pose in poses.items():
        Image.fromarray(_depth_of_room(pose)).save(frames / "depth" / f"{n}.png")
        if n != 4:  # frame 4 has no pose file
            _write_matrix(frames / "pose" / f"{n}.txt", pose)
    (frames / "pose" / "2.txt").write_text("-inf -inf -inf -inf\n" * 4)  # lost tracking, as ScanNet writes it
    return {"root": root, "scene": scene, "frames": frames, "poses": poses}


def test_depth_frame_back_projects_by_hand():
    depth = np.array([[1.0, 0.0, 2.0], [0.5, 9.0, 3.0]])  # metres; 0 = no return, 9 beyond the range
    camera = CameraIntrinsics(fx=2.0, fy=4.0, cx=1.0, cy=0.5)
    points = depth_to_points(depth, camera, min_depth=0.4, max_depth=5.0)
    expected = [[(0 - 1) * 1 / 2, (0 - 0.5) * 1 / 4, 1.0],   # (v 0, u 0)
                [(2 - 1) * 2 / 2, (0 - 0.5) * 2 / 4, 2.0],   # (v 0, u 2)
                [(0 - 1) * 0.5 / 2, (1 - 0.5) * 0.5 / 4, 0.5],  # (v 1, u 0)
                [(2 - 1) * 3 / 2, (1 - 0.5) * 3 / 4, 3.0]]   # (v 1, u 2)
    assert np.allclose(points, expected)
    assert len(depth_to_points(depth, camera, min_depth=0.6, max_depth=2.5)) == 2


def test_scannet_readers(scannet, tmp_path):
    from PIL import Image

    raw = read_depth_png(scannet["frames"] / "depth" / "0.png")
    assert raw.dtype == np.uint16 and raw.shape == (HEIGHT, WIDTH)
    assert np.array_equal(raw, _depth_of_room(scannet["poses"][0]))
    assert read_intrinsics(scannet["frames"] / "intrinsic" / "intrinsic_depth.txt") == INTRINSICS
    assert np.allclose(read_pose(scannet["frames"] / "pose" / "1.txt"), scannet["poses"][1], atol=1e-6)
    assert read_pose(scannet["frames"] / "pose" / "2.txt") is None
    vertices, triangles = read_mesh(scannet["scene"] / f"{NAME}_vh_clean_2.ply")
    assert vertices.shape == (161 * 81 + 81 * 161, 3) and triangles.shape == (4 * 160 * 80, 3)
    surface = sample_mesh_surface(vertices, triangles, density=100.0, seed=4)
    assert len(surface) == (8 * 4 + 4 * 8) * 100  # 64 square metres
    on_wall, on_floor = np.isclose(surface[:, 0], WALL_X), np.isclose(surface[:, 2], 0.0)
    assert (on_wall | on_floor).all() and 0.4 < on_wall.mean() < 0.6
    assert np.array_equal(surface, sample_mesh_surface(vertices, triangles, density=100.0, seed=4))
    quads = tmp_path / "quads.ply"  # an ASCII mesh of one quad and one triangle: the quad is fan-split
    quads.write_text("ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
                     "property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
                     "0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n4 0 1 2 3\n3 0 1 4\n")
    assert read_mesh(quads)[1].tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 4]]
    cut = tmp_path / "cut.ply"
    cut.write_bytes((scannet["scene"] / f"{NAME}_vh_clean_2.ply").read_bytes()[:-1000])
    with pytest.raises(UppnetError, match="cut.ply: could not read the PLY mesh"):
        read_mesh(cut)
    eight_bit = tmp_path / "8bit.png"
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(eight_bit)
    with pytest.raises(UppnetError, match="8bit.png: not a 16-bit depth image"):
        read_depth_png(eight_bit)
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"\x89PNG not really")
    with pytest.raises(UppnetError, match="garbage.png: not a readable PNG image"):
        read_depth_png(garbage)
    short = tmp_path / "pose.txt"
    short.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(UppnetError, match=r"pose.txt: expected 4 lines of 4 numbers, got 3 lines"):
        read_pose(short)


def test_scannet_index_skips_invalid_poses_and_puts_frames_on_the_mesh(scannet, tmp_path):
    out = tmp_path / "pairs"
    index = build_scannet_index(scannet["root"], out, settings=ScanNetSettings(frame_step=1, min_points=100),
                                progress=False)
    records = load_pairs(index)
    assert [r.query_frame for r in records] == [0, 1, 3, 5]
    skipped = json.loads((out / "skipped.json").read_text())
    assert [(s["frame"], s["reason"]) for s in skipped] == [
        (2, "invalid pose (non-finite or not rigid)"), (4, "no pose file")]
    mesh = (scannet["scene"] / f"{NAME}_vh_clean_2.ply").resolve()
    for record in records:
        assert record.map == mesh and record.map_frames == (-1,) and record.sequence == NAME
        assert record.query == (out / "queries" / NAME / f"{record.query_frame:06d}.npy").resolve()
        assert np.allclose(record.T, scannet["poses"][record.query_frame], atol=1e-6)
        query = record.load_query()
        assert query.shape == (np.count_nonzero(_depth_of_room(scannet["poses"][record.query_frame])), 3)
        moved = _move(record.T, query)
        off_mesh = np.minimum(np.abs(moved[:, 0] - WALL_X), np.abs(moved[:, 2]))
        assert off_mesh.max() < 0.005  # on the wall or the floor, to the millimetre rounding
        assert (np.abs(moved[:, 2]) < 0.005).any() and (np.abs(moved[:, 0] - WALL_X) < 0.005).any()
        assert record.overlap > 0.95 and record.extra["depth"] == f"../scans/{NAME}/exported/depth/" \
                                                                  f"{record.query_frame}.png"
    stepped = load_pairs(build_scannet_index(scannet["root"], tmp_path / "step2",
                                             settings=ScanNetSettings(frame_step=2, min_points=100), progress=False))
    assert [r.query_frame for r in stepped] == [0]  # frames 0, 2, 4 of which 2 and 4 have no valid pose
    faces = load_pairs(build_scannet_index(scannet["root"], tmp_path / "faces", settings=ScanNetSettings(
        frame_step=3, min_points=100, map_sampling="faces", map_density=50.0), progress=False))
    assert faces[0].map == (tmp_path / "faces" / "maps" / f"{NAME}.npy").resolve()
    assert faces[0].load_map().shape == (3200, 3)


def test_scannet_command_and_its_errors(scannet, tmp_path):
    done = _uppnet_data("scannet", str(scannet["root"]), "--out", str(tmp_path / "cli"), "--scenes", NAME,
                        "--frame-step", "1", "--min-points", "100")
    assert done.returncode == 0, done.stderr
    assert "(4 pairs)" in done.stdout
    missing = _uppnet_data("scannet", str(scannet["root"]), "--out", str(tmp_path / "x"), "--scenes", "scene0999_00")
    assert missing.returncode == 2 and "scene0999_00: scene folder not found" in missing.stderr
    (scannet["frames"] / "intrinsic" / "intrinsic_depth.txt").write_text("500 0 320\n0 500\n")
    failed = _uppnet_data("scannet", str(scannet["root"]), "--out", str(tmp_path / "y"))
    assert failed.returncode == 2 and "Traceback" not in failed.stderr
    (line,) = _error_lines(failed.stderr)
    assert "intrinsic_depth.txt: expected 4 lines of 4 numbers" in line
    assert not (tmp_path / "y" / "build.json").exists()  # a bad layout does not claim the output folder


def test_scannet_scene_without_exported_frames(tmp_path):
    scene = tmp_path / NAME
    scene.mkdir()
    _room_mesh(scene / f"{NAME}_vh_clean_2.ply")
    (scene_obj,) = find_scannet_scenes(scene)
    with pytest.raises(UppnetError, match="no exported frames .depth/, pose/, intrinsic/."):
        scene_obj.frames
