"""Tests of the world styles, vegetation and clutter, the LiDAR realism options, maps from another
sensor than the query, and negative pairs (values, not "it ran")."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from uppnet.data.check import alignment_medians, check_index
from uppnet.data.kitti_upp import UppCriteria, build_split
from uppnet.data.lidar import SENSORS, RealismConfig, ray_box_entry, simulate_scan
from uppnet.data.materials import Material
from uppnet.data.negatives import NegativeConfig, build_negatives
from uppnet.data.pairs import load_pairs
from uppnet.data.scan_stats import scan_statistics
from uppnet.data.styles import STYLES, world_config
from uppnet.data.synth import synthesize_sequence
from uppnet.data.trajectory import drive
from uppnet.data.world import build_world
from uppnet.data.world_parts import WorldConfig
from uppnet_runtime.errors import UppnetError

SEED = 11
FRAMES = (10, 60)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uppnet.data.cli", *args], capture_output=True, text=True)


def _style_scans(style: str, realism: RealismConfig | None) -> tuple[dict, list[np.ndarray]]:
    world = build_world(world_config(style, (2, 2), seed=SEED))
    poses = drive(world.roads, world.terrain, max(FRAMES) + 1, seed=SEED)
    scans = [simulate_scan(world.scene, world.materials, SENSORS["hdl64"], poses[f], np.random.default_rng(f), 1,
                           realism) for f in FRAMES]
    share = {m: float(np.mean(world.materials == m)) for m in Material}
    return {"counts": world.counts, "materials": share}, scans


@pytest.fixture(scope="module")
def style_scans():
    realism = RealismConfig()
    return {style: _style_scans(style, realism) for style in ("urban", "suburban")}


def test_urban_preset_is_the_old_default_and_clutter_keeps_the_buildings():
    assert world_config("urban") == WorldConfig()
    plain = build_world(world_config("urban", (2, 2), seed=SEED))
    modest = build_world(world_config("urban", (2, 2), clutter="modest", seed=SEED))
    assert not {"bushes", "bikes", "bins"} & set(plain.counts)
    for part in ("buildings", "cars", "poles", "trees", "walls"):
        assert modest.counts[part] == plain.counts[part], part
    assert modest.counts["bushes"] > 0 and modest.counts["bins"] > 0 and modest.counts["bikes"] > 0
    assert (modest.materials == Material.FOLIAGE).sum() > 5 * (plain.materials == Material.FOLIAGE).sum()
    with pytest.raises(UppnetError, match="unknown world style 'moon'"):
        world_config("moon")
    with pytest.raises(UppnetError, match="unknown clutter level"):
        world_config("urban", clutter="lots")


def test_suburban_scan_is_more_vegetated_and_scattered_than_urban(style_scans):
    urban_info, urban = style_scans["urban"]
    suburban_info, suburban = style_scans["suburban"]
    urban_stats = [scan_statistics(s) for s in urban]
    suburban_stats = [scan_statistics(s) for s in suburban]
    urban_scattering = np.mean([s.scattering for s in urban_stats])
    suburban_scattering = np.mean([s.scattering for s in suburban_stats])
    assert suburban_scattering > 1.4 * urban_scattering, (urban_scattering, suburban_scattering)
    assert suburban_info["materials"][Material.FOLIAGE] > 5 * urban_info["materials"][Material.FOLIAGE]
    assert suburban_info["counts"]["hedges"] > 0 and suburban_info["counts"]["yard_trees"] > 20
    # smaller houses than the city's
    assert STYLES["suburban"].building_height[1] < STYLES["urban"].building_height[1] / 2


def test_other_styles_have_their_character():
    rural = build_world(world_config("rural", (2, 2), seed=SEED))
    industrial = build_world(world_config("industrial", (2, 2), seed=SEED))
    square = build_world(world_config("square", (2, 2), seed=SEED))
    urban = build_world(world_config("urban", (2, 2), seed=SEED))
    def per_road_km(world, part):
        km = sum(np.linalg.norm(np.diff(world.roads.nodes[e], axis=0)) for e in world.roads.edges) / 1000.0
        return world.counts.get(part, 0) / km

    # rural: far fewer buildings per km of road, tree lines, no sidewalks
    assert per_road_km(rural, "buildings") < 0.2 * per_road_km(urban, "buildings")
    assert rural.counts["tree_line_trees"] > 20
    assert not (rural.materials == Material.CONCRETE).any() or \
        (rural.materials == Material.CONCRETE).sum() < 0.1 * (urban.materials == Material.CONCRETE).sum()
    # industrial: containers, fewer (bigger) buildings per km of road
    assert industrial.counts["containers"] > 20
    assert per_road_km(industrial, "buildings") < 0.6 * per_road_km(urban, "buildings")
    # square: paved plazas and street furniture
    assert (square.materials == Material.PAVING).sum() > 1000
    assert square.counts["benches"] > 20 and square.counts["bins"] > 20


def test_ray_box_entry_by_hand():
    directions = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])
    entry = ray_box_entry(directions, np.array([2.0, -1, -1]), np.array([4.0, 1, 1]))
    assert entry[0] == pytest.approx(2.0) and np.isinf(entry[1:]).all()
    inside = ray_box_entry(directions, np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    assert np.all(inside == 0.0)


def test_ego_shadow_min_and_usable_range(style_scans):
    realism = RealismConfig()
    low, high = np.array(realism.ego_box_min), np.array(realism.ego_box_max)
    limit = realism.range_limit(SENSORS["hdl64"])
    assert limit == 80.0
    _, scans = style_scans["urban"]
    for scan in scans:
        xyz = scan[:, :3]
        assert not np.all((xyz > low) & (xyz < high), axis=1).any()
        distance = np.linalg.norm(xyz, axis=1)
        assert distance.min() > realism.min_range - 0.2 and distance.max() < limit + 0.2
        # like KITTI's HDL-64E: ground from about 4 m on, not blocked by the car
        assert len(scan) > 80_000
    world = build_world(world_config("urban", (2, 2), seed=SEED))
    pose = drive(world.roads, world.terrain, FRAMES[0] + 1, seed=SEED)[FRAMES[0]]
    plain = simulate_scan(world.scene, world.materials, SENSORS["hdl64"], pose, np.random.default_rng(FRAMES[0]), 1)
    assert np.linalg.norm(plain[:, :3], axis=1).max() > limit + 5.0
    # the box blocks rays: a box reaching up to just below the sensor leaves no return from below -3 deg
    tall = replace(realism, ego_box_max=(1.85, 1.0, -0.05))
    blocked = simulate_scan(world.scene, world.materials, SENSORS["hdl64"], pose, np.random.default_rng(0), 1, tall)
    elevation = np.degrees(np.arctan2(blocked[:, 2], np.linalg.norm(blocked[:, :2], axis=1)))
    assert elevation.min() > -3.0 and len(blocked) < 0.5 * len(plain)


def test_scan_statistics_by_hand():
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.uniform(-20, 20, (20000, 2)), np.zeros(20000)])
    stats = scan_statistics(plane)
    assert stats.ground_share == 1.0
    bush = rng.uniform(0, 1, (3000, 3)) * [4, 4, 2] + [5, 5, 0.6]
    wall = np.column_stack([np.full(6000, -6.0), rng.uniform(-5, 5, 6000), rng.uniform(0.5, 5, 6000)])
    mixed = scan_statistics(np.vstack([plane, bush]))
    flat = scan_statistics(np.vstack([plane, wall]))
    assert mixed.scattering > 0.3 and flat.scattering < 0.05
    assert 0.5 < mixed.ground_share < 1.0


@pytest.fixture(scope="module")
def two_sensors(tmp_path_factory):
    """Sequences 08 (160 frames) and 09 (60) simulated twice (queries: VLP-16, maps: VLP-32C) and
    their KITTI-UPP test split."""
    base = tmp_path_factory.mktemp("cross")
    world = world_config("urban", (2, 2))
    for root, sensor in ((base / "q", "vlp16"), (base / "m", "vlp32")):
        for name, frames in (("08", 160), ("09", 60)):
            synthesize_sequence(root, name, frames, sensor, seed=SEED, world_config=world, progress=False,
                                realism="kitti")
    criteria = UppCriteria(range_=24, hop=4)
    index = build_split(base / "q", base / "upp", "test", criteria, sequences=["08", "09"], progress=False,
                        map_root=base / "m")
    same = build_split(base / "q", base / "upp_same", "test", criteria, sequences=["08"], progress=False)
    return base, index, same


def test_maps_from_another_sensor_check_out(two_sensors):
    base, index, same = two_sensors
    records = load_pairs(index)
    assert len(records) >= 6 and {r.sequence for r in records} == {"08", "09"}
    q, m = (json.loads((base / r / "sequences" / "08" / "synth.json").read_text()) for r in ("q", "m"))
    assert (q["sensor"], m["sensor"]) == ("vlp16", "vlp32") and q["realism"] == "kitti"
    assert (base / "q" / "poses" / "08.txt").read_text() == (base / "m" / "poses" / "08.txt").read_text()
    same_maps = {r.map.name: r.extra["n_map"] for r in load_pairs(same)}
    for record in records:
        assert alignment_medians(record.load_map(), record.load_query(), record.T)[1] < 0.2
        if record.map.name in same_maps:  # the VLP-32C map holds more points than the VLP-16 one
            assert record.extra["n_map"] > 1.3 * same_maps[record.map.name]
    report = check_index(index, progress=False)
    assert report.all_passed


def test_map_root_of_another_drive_is_refused(two_sensors, tmp_path):
    base, _, _ = two_sensors
    synthesize_sequence(tmp_path / "other", "08", 160, "vlp16", seed=SEED + 1, world_config=world_config("urban", (2, 2)),
                        progress=False)
    result = _cli("kitti-upp", "--root", str(base / "q"), "--map-root", str(tmp_path / "other"), "--range", "24",
                  "--hop", "4", "--split", "test", "--sequences", "08", "--out", str(tmp_path / "upp"))
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert result.stderr.startswith("error: ") and "other/poses/08.txt" in result.stderr and "not the same drive" in result.stderr


def test_negatives_have_no_overlap_and_the_right_counts(two_sensors, tmp_path):
    base, index, _ = two_sensors
    config = NegativeConfig(count=12, seed=3, far_distance=60.0, clutter_points=(5000, 6000))
    out = tmp_path / "neg"
    target = build_negatives(index, out, config, progress=False)
    records = load_pairs(target)
    kinds = [r.extra["kind"] for r in records]
    assert len(records) == 12 and all(r.negative and r.T is None for r in records)
    quotas = config.quotas()
    assert kinds.count("other_sequence") == quotas[0]
    assert kinds.count("far_same_sequence") == quotas[1]
    clutter = [r for r in records if r.extra["kind"].startswith("clutter")]
    assert len(clutter) == quotas[2] and {r.extra["kind"] for r in clutter} == {"clutter_points", "clutter_boxes"}
    for record in records:
        if record.extra["kind"] == "other_sequence":
            assert record.extra["map_sequence"] != record.sequence
        if record.extra["kind"] == "far_same_sequence":
            assert record.extra["map_sequence"] == record.sequence and record.extra["min_distance"] >= 60.0
            assert record.overlap <= config.max_overlap
            # under the true pose, almost no query point has a map point within 1 m
            distance = alignment_medians(record.load_map(), record.load_query(), np.array(record.extra["T_reference"]))
            assert distance[0] > 3.0
        if record.extra["kind"] == "clutter_points":
            points = record.load_query()
            assert 5000 <= len(points) <= 6000 and record.extra["n_query"] == len(points)
        if record.extra["kind"] == "clutter_boxes":
            assert len(record.load_query()) > 10_000
    assert json.loads(target.read_text().splitlines()[0])["map"].startswith("../")
    result = _cli("check", str(target))
    assert result.returncode == 0 and "12/12 negatives verified" in result.stdout
    with pytest.raises(UppnetError, match="holds no pairs"):
        load_pairs(target, include_negatives=False)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    assert build_negatives(index, out, config, progress=False) == target
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before
    with pytest.raises(UppnetError, match="other settings"):
        build_negatives(index, out, replace(config, count=13), progress=False)


def test_negative_lines_are_validated(tmp_path):
    index = tmp_path / "pairs.jsonl"
    good = {"map": "m.npy", "query": "q.bin", "T": None, "negative": True, "rho_s": 2.0, "rho_p": 3.0,
            "overlap": 0.0, "sequence": "00", "query_frame": 5, "map_frames": [0, 10], "range": 20, "hop": 10,
            "kind": "other_sequence"}
    index.write_text(json.dumps(good) + "\n")
    record = load_pairs(index)[0]
    assert record.negative and record.T is None and record.extra["kind"] == "other_sequence"
    assert record.to_json(tmp_path) == good
    for bad, message in (({**good, "T": np.eye(4).tolist()}, "a negative pair must have 'T': null"),
                         ({**good, "negative": False}, "'T' is null but the pair is not marked"),
                         ({**good, "negative": "yes"}, "'negative' must be true or false")):
        index.write_text(json.dumps(good) + "\n" + json.dumps(bad) + "\n")
        with pytest.raises(UppnetError, match=f"pairs.jsonl: line 2: {message}"):
            load_pairs(index)


def test_merged_index_keeps_every_pair_and_its_roots(two_sensors, tmp_path):
    from uppnet.data.negatives import _index_roots
    from uppnet.data.pairs import merge_indexes

    base, index, same = two_sensors
    merged = merge_indexes([index, same], tmp_path / "all" / "train.jsonl")
    records = load_pairs(merged)
    sources = load_pairs(index) + load_pairs(same)
    assert len(records) == len(sources)
    for record, source in zip(records, sources):
        assert record.map == source.map and record.query == source.query and np.array_equal(record.T, source.T)
    assert _index_roots(merged) == [base / "q"]
    mtime = merged.stat().st_mtime_ns
    assert merge_indexes([index, same], merged) == merged and merged.stat().st_mtime_ns == mtime


def test_check_counts_only_what_the_map_covers():
    from uppnet.data.check import CoverageConfig, covered_by_map

    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(-20, 20, (40000, 2)), np.zeros(40000)])

    def wall(top: float, n: int) -> np.ndarray:
        return np.column_stack([np.full(n, 9.0), rng.uniform(-15, 15, n), rng.uniform(0, top, n)])

    # the map saw the wall up to 3 m (a sensor looking 2 deg up), the query up to 10 m
    map_points = np.vstack([ground, wall(3.0, 20000), np.column_stack([rng.uniform(-20, 20, (5000, 2)),
                                                                       np.full(5000, 0.0)])])
    query = np.vstack([ground[::4], wall(10.0, 20000)]) + rng.normal(0, 0.01, (30000, 3))
    covered = covered_by_map(map_points, query)
    assert covered[:10000].mean() > 0.99 and 0.2 < covered[10000:].mean() < 0.45  # the wall up to 3.5 m of 10
    plain = alignment_medians(map_points, query, np.eye(4))
    counted = alignment_medians(map_points, query, np.eye(4), coverage=CoverageConfig())
    assert plain[1] > 1.0 and counted[1] < 0.2
    slid = np.eye(4)
    slid[0, 3] = 1.0  # the wall 1 m off: still caught
    assert alignment_medians(map_points, query, slid, coverage=CoverageConfig())[1] > 0.5
