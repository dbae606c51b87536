"""The indoor world (uppnet.data.indoor): plans, furniture, the depth camera, handheld walks, scenes
on disk, ScanNet-style pairs, 3DMatch-style fragments and the held-out style split. Small and fast:
a few tiny scenes at 160 x 120 pixels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from uppnet.data.indoor.camera import DepthCamera, backproject, render_depth
from uppnet.data.indoor.fragments import FragmentCriteria, build_fragment_split, overlap_kind, overlap_ratio
from uppnet.data.indoor.handheld import handheld_trajectory, look_at_pose
from uppnet.data.indoor.materials import IndoorMaterial
from uppnet.data.indoor.scenes import split_scenes, write_scene, write_splits
from uppnet.data.indoor.unbalanced import ScanNetCriteria, build_scannet_split
from uppnet.data.indoor.world import IndoorConfig, build_indoor_world
from uppnet.data.meshes import MeshBuilder, boxes
from uppnet.data.pairs import load_pairs
from uppnet_runtime.se3 import transform_points

SMALL = DepthCamera().scaled(160, 120)


@pytest.fixture(scope="module")
def indoor_root(tmp_path_factory) -> Path:
    """Three tiny scenes: two compact (train / val), one loft (the held-out style)."""
    root = tmp_path_factory.mktemp("indoor")
    for name, style, layout in (("compact_studio_000", "compact", "studio"), ("compact_flat_001", "compact", "flat"),
                                ("loft_studio_000", "loft", "studio")):
        write_scene(root, name, style, layout, 60, seed=0, camera=SMALL, progress=False)
    write_splits(root, holdout_style="loft")
    return root


@pytest.mark.parametrize("layout", ["flat", "office", "studio"])
def test_rooms_connect_and_furniture_stands_on_the_floor_inside_rooms(layout):
    world = build_indoor_world(IndoorConfig(5, "classic", layout))
    plan = world.plan
    assert plan.connected()
    assert sum(o.kind == "entrance" for o in plan.openings) == 1
    assert len(plan.doors()) >= len(plan.rooms) - 1
    assert world.counts["windows"] >= 2
    obstacles = [i for i in world.items if i.obstacle]
    assert len(obstacles) >= 2 * len(plan.rooms) - 2
    for item in world.items:
        if item.kind in ("clutter", "picture", "whiteboard", "mirror"):
            continue
        x0, y0, x1, y1 = item.footprint()
        inside = [r for r in plan.rooms if x0 >= r.inner[0] - 1e-6 and y0 >= r.inner[1] - 1e-6
                  and x1 <= r.inner[2] + 1e-6 and y1 <= r.inner[3] + 1e-6]
        assert inside, f"{item.kind} at {item.center} is in no room"
        if item.parts and item.kind not in ("washbasin", "rug"):
            bottoms = [p[4] if kind == "box" else p[3] if kind == "cyl" else p[2] - p[5] for kind, p, _ in item.parts]
            assert min(bottoms) == pytest.approx(0.0, abs=1e-9), item.kind
        if hasattr(item, "side"):
            # back against a wall: the footprint touches the room's free floor edge on that side
            room = inside[0].inner
            gap = [y0 - room[1], room[2] - x1, room[3] - y1, x0 - room[0]][item.side]
            assert gap < 0.03, (item.kind, gap)


def test_world_is_deterministic():
    a, b = (build_indoor_world(IndoorConfig(3, "modern", "flat")) for _ in range(2))
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)
    assert np.array_equal(a.materials, b.materials)
    c = build_indoor_world(IndoorConfig(4, "modern", "flat"))
    assert not (len(c.vertices) == len(a.vertices) and np.array_equal(c.vertices, a.vertices))


def _wall_scene(distance: float, yaw_deg: float = 0.0):
    """A 20 x 20 m wall whose face is ``distance`` in front of a camera at the origin looking
    along +x, turned by ``yaw_deg`` about the vertical through the point it is seen at."""
    import open3d as o3d

    builder = MeshBuilder()
    yaw = np.deg2rad(yaw_deg)
    normal = np.array([np.cos(yaw), np.sin(yaw)])
    builder.add(boxes([np.array([distance, 0.0]) + 0.5 * normal], [[1.0, 20.0]], [[-10.0, 10.0]], [yaw]),
                IndoorMaterial.PLASTER)
    vertices, triangles, materials = builder.build()
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(vertices)
    mesh.triangle.indices = o3d.core.Tensor(triangles)
    scene.add_triangles(mesh)
    return scene, materials


def _frontal_depth(distance: float, camera: DepthCamera = SMALL, seed: int = 0, yaw: float = 0.0) -> np.ndarray:
    scene, materials = _wall_scene(distance, yaw)
    pose = look_at_pose(np.zeros(3), 0.0, 0.0, 0.0)
    return render_depth(scene, materials, camera, pose, np.random.default_rng(seed))


def test_camera_field_of_view_and_range_limits():
    depth = _frontal_depth(2.0)
    assert np.mean(depth > 0) > 0.95
    points = backproject(depth, SMALL)
    slope_x, slope_y = np.abs(points[:, 0] / points[:, 2]), np.abs(points[:, 1] / points[:, 2])
    assert slope_x.max() <= np.tan(np.deg2rad(29.0)) + 1e-3 and slope_x.max() > 0.97 * np.tan(np.deg2rad(29.0))
    assert slope_y.max() <= np.tan(np.deg2rad(22.5)) + 1e-3 and slope_y.max() > 0.95 * np.tan(np.deg2rad(22.5))
    assert np.count_nonzero(_frontal_depth(6.0)) == 0          # beyond 5 m
    assert np.count_nonzero(_frontal_depth(0.2)) == 0          # nearer than 0.3 m
    assert np.abs(SMALL.intrinsics()[0, 0] - 80.0 / np.tan(np.deg2rad(29.0))) < 1e-9


def test_depth_noise_grows_with_depth_squared():
    spread = {}
    for distance in (1.0, 4.0):
        depth = _frontal_depth(distance, DepthCamera().scaled(320, 240))
        spread[distance] = float(np.std(depth[depth > 0] - distance))
    camera = DepthCamera()
    assert spread[4.0] > 4.0 * spread[1.0]
    assert spread[4.0] == pytest.approx(camera.sigma(4.0), rel=0.25)
    assert spread[1.0] == pytest.approx(np.hypot(camera.sigma(1.0), 0.001 / np.sqrt(12)), rel=0.35)


def test_grazing_surfaces_and_holes_lose_pixels():
    import open3d as o3d

    frontal = np.mean(_frontal_depth(2.0) > 0)
    scene, _ = _wall_scene(2.0, 80.0)
    rays = np.column_stack([np.zeros((SMALL.width * SMALL.height, 3)), SMALL.pixel_rays()[:, [2, 0, 1]]
                            * np.array([1.0, -1.0, -1.0])]).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(hits["t_hit"].numpy())
    directions = rays[:, 3:] / np.linalg.norm(rays[:, 3:], axis=1, keepdims=True)
    incidence = np.degrees(np.arccos(np.abs((hits["primitive_normals"].numpy() * directions).sum(1))))
    grazing = (_frontal_depth(2.0, yaw=80.0) > 0).ravel()
    steep, moderate = hit & (incidence > 79.0), hit & (incidence < 65.0)
    assert steep.sum() > 100 and moderate.sum() > 100
    assert frontal > 0.95 and grazing[moderate].mean() > 0.9 and grazing[steep].mean() < 0.5
    holes = DepthCamera(**{**SMALL.__dict__, "holes": 6.0})
    assert np.mean(_frontal_depth(2.0, holes, seed=1) > 0) < frontal - 0.01


def test_handheld_walk_stays_in_free_space_and_looks_up_and_down():
    world = build_indoor_world(IndoorConfig(8, "compact", "flat"))
    poses = handheld_trajectory(world, 400, seed=8)
    xy = poses[:, :2, 3]
    assert world.clearance_at(xy).min() >= 0.25 - 1e-6
    assert np.linalg.norm(np.diff(xy, axis=0), axis=1).max() < 0.1
    assert len({int(r) for r in world.room_at(xy) if r >= 0}) >= 2
    rotations = poses[:, :3, :3]
    assert np.allclose(np.einsum("nij,nik->njk", rotations, rotations), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(rotations), 1.0)
    forward_z = poses[:, 2, 2]
    assert forward_z.min() < -0.4 and forward_z.max() > 0.2     # looking down and up
    up_in_camera = -rotations[:, 2, 1]                          # world z seen along the camera's -y
    assert np.degrees(np.arccos(np.clip(up_in_camera, -1, 1))).max() > 25.0
    assert 1.1 < poses[:, 2, 3].min() and poses[:, 2, 3].max() < 1.8


def test_scene_bytes_are_deterministic_and_resume(tmp_path):
    def files(root: Path) -> dict:
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    for root in (tmp_path / "a", tmp_path / "b"):
        write_scene(root, "modern_studio_000", "modern", "studio", 12, seed=2, camera=SMALL, progress=False)
    first = files(tmp_path / "a")
    assert first == files(tmp_path / "b") and len([k for k in first if k.startswith("depth/")]) == 0
    assert len([k for k in first if "/depth/" in k]) == 12
    (tmp_path / "b" / "scenes" / "modern_studio_000" / "depth" / "7.png").unlink()
    write_scene(tmp_path / "b", "modern_studio_000", "modern", "studio", 12, seed=2, camera=SMALL, progress=False)
    assert files(tmp_path / "b") == first
    from uppnet_runtime.errors import UppnetError

    with pytest.raises(UppnetError, match="other settings"):
        write_scene(tmp_path / "b", "modern_studio_000", "modern", "studio", 13, seed=2, camera=SMALL, progress=False)


def test_split_by_scene_with_a_held_out_style(indoor_root):
    splits = json.loads((indoor_root / "splits.json").read_text())
    assert splits["test"] == ["loft_studio_000"]
    assert sorted(splits["train"] + splits["val"]) == ["compact_flat_001", "compact_studio_000"]
    assert len(splits["train"]) == 1 and len(splits["val"]) == 1
    names = [(f"s{i:02d}", "a" if i < 12 else "b" if i < 16 else "c") for i in range(19)]
    plain = split_scenes(names)
    assert [len(plain[k]) for k in ("train", "val", "test")] == [12, 2, 5]
    assert sorted(plain["train"] + plain["val"] + plain["test"]) == [n for n, _ in names]
    held = split_scenes(names, holdout_style="c")
    assert held["test"] == [f"s{i:02d}" for i in range(16, 19)]
    assert not {n for n, s in names if s == "c"} & set(held["train"] + held["val"])
    assert [len(held["train"]), len(held["val"])] == [14, 2]


def test_scannet_pairs_ground_truth_and_negatives(indoor_root, tmp_path):
    index = build_scannet_split(indoor_root, tmp_path / "scannet", "all", ScanNetCriteria(query_every=20),
                                progress=False)
    records = load_pairs(index)
    assert len(records) == 9 and {r.sequence for r in records} == {"compact_studio_000", "compact_flat_001",
                                                                   "loft_studio_000"}
    for record in records:
        assert record.extra["kind"] == "scannet" and record.query_frame not in record.map_frames
        map_points, query = record.load_map(), record.load_query()
        distance, _ = cKDTree(map_points).query(transform_points(record.T, query))
        assert np.median(distance) < 0.015, (record.query, np.median(distance))
        assert record.overlap > 0.8 and record.rho_p > 3.0
        # a wrong pose does not lie on the map
        shifted = record.T.copy()
        shifted[:3, 3] += [0.2, 0.2, 0.2]
        assert np.median(cKDTree(map_points).query(transform_points(shifted, query))[0]) > 0.05
    assert build_scannet_split(indoor_root, tmp_path / "scannet", "all", ScanNetCriteria(query_every=20),
                               progress=False) == index
    from uppnet.data.negatives import NegativeConfig, build_negatives

    negatives = load_pairs(build_negatives(index, tmp_path / "negatives", NegativeConfig(count=4, shares=(1.0, 0.0, 0.0)),
                                           progress=False))
    assert len(negatives) == 4 and all(n.negative and n.extra["kind"] == "other_sequence" for n in negatives)
    assert all(n.sequence != n.extra["map_sequence"] for n in negatives)


def test_fragment_pairs_fall_in_their_overlap_classes(indoor_root, tmp_path):
    # a synthetic check of the overlap: a 1 x 1 m plane and a copy moved half out of it
    grid = np.stack(np.meshgrid(np.arange(0, 1, 0.01), np.arange(0, 1, 0.01)), -1).reshape(-1, 2)
    plane = np.column_stack([grid, np.zeros(len(grid))])
    moved = np.eye(4)
    moved[0, 3] = 0.5
    assert overlap_ratio(plane, plane, moved)[0] == pytest.approx(0.5, abs=0.04)
    assert overlap_kind(0.31) == "3dmatch" and overlap_kind(0.3) == "3dlomatch" and overlap_kind(0.1) is None

    criteria = FragmentCriteria(frames_per_fragment=12)
    indexes = build_fragment_split(indoor_root, tmp_path / "fragments", "test", criteria, progress=False)
    assert set(indexes) == {"3dmatch", "3dlomatch"}
    for kind, index in indexes.items():
        for record in load_pairs(index):
            assert record.extra["kind"] == kind and record.sequence == "loft_studio_000"
            low, high = (0.3, 1.0) if kind == "3dmatch" else (0.1, 0.3)
            assert low < record.overlap <= high
            again = overlap_ratio(record.load_map(), record.load_query(), record.T)[0]
            assert again == pytest.approx(record.overlap, abs=1e-9)
            assert record.query.name.startswith("cloud_bin_") and len(record.map_frames) == 12


def test_cli_errors_are_one_line(tmp_path, capsys):
    from uppnet.data.cli import main

    assert main(["indoor", "scenes", "--out", str(tmp_path), "--frames", "0"]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    assert main(["indoor", "scannet-pairs", "--root", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--split", "test"]) == 2
    with pytest.raises(SystemExit):
        main(["indoor", "scenes", "--out", str(tmp_path), "--style", "baroque"])
