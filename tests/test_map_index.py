"""The prepared map index (uppnet_runtime.map_index): round trip, refusals, tiled-vs-whole
feature parity, retrieval, and ``uppnet-index`` / ``uppnet-infer --index`` without torch."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.local_frame import LevellingCriteria
from uppnet_runtime.index_build import (BuildMemory, make_tiles, receptive_field, seen_counts,
                                        tile_size_within)
from uppnet_runtime.map_index import INDEX_FILE, IndexConfig, check_writable, load_index
from uppnet_runtime.metrics import rotation_error_deg, translation_error
from uppnet_runtime.submaps import tile_at_half_size, tile_submaps

REPO = Path(__file__).resolve().parents[1]
MODEL_DIR = REPO / "models" / "uppnet-default"
MAP_FILE = REPO / "examples" / "map.ply"
SCAN_FILE = REPO / "examples" / "scan.bin"
GROUND_TRUTH_FILE = REPO / "examples" / "scan_gt.json"
WHOLE = IndexConfig(tile_size=float("inf"))


@pytest.fixture(scope="module")
def registrar():
    from uppnet_runtime.pipeline import Registrar

    if not (MODEL_DIR / "manifest.json").is_file() or not MAP_FILE.is_file():
        pytest.skip("shipped model or example pair missing")
    return Registrar(MODEL_DIR, threads=1)


@pytest.fixture(scope="module")
def example_points():
    from uppnet_runtime.io import read_point_cloud

    return (read_point_cloud(MAP_FILE, dtype=np.float64),
            read_point_cloud(SCAN_FILE, dtype=np.float64),
            np.asarray(json.loads(GROUND_TRUTH_FILE.read_text())["T"], dtype=np.float64))


@pytest.fixture(scope="module")
def whole_index(registrar, tmp_path_factory):
    return registrar.build_index(MAP_FILE, tmp_path_factory.mktemp("idx") / "map.uppidx", WHOLE)


@pytest.fixture(scope="module")
def cache(registrar, example_points):
    return registrar.index_map(example_points[0])


def test_untiled_index_round_trip_equals_the_map_cache(whole_index, cache, registrar):
    index = load_index(whole_index.path)
    assert isinstance(index.array("point_features"), np.memmap)
    stored = index.whole_cache()
    for name in ("point_features", "super_features", "neighbor_features"):
        np.testing.assert_array_equal(getattr(stored.cloud.computed, name),
                                      getattr(cache.cloud.computed, name))
    np.testing.assert_array_equal(stored.cloud.points, cache.cloud.points)
    np.testing.assert_array_equal(stored.cloud.super_points, cache.cloud.super_points)
    np.testing.assert_array_equal(stored.cloud.patches, cache.cloud.patches)
    np.testing.assert_array_equal(stored.normals, cache.normals)
    np.testing.assert_array_equal(index.frame.origin, cache.frame.origin)
    assert index.meta["model_fingerprint"] == registrar.manifest.fingerprint()
    assert len(index.meta["source_sha256"]) == 64
    # the CSR of the groups lists every level-0 point once, under its super point
    offsets, order = index.array("assigned_offsets"), index.array("assigned_order")
    assignment = index.array("assignment")
    assert offsets[-1] == assignment.shape[0]
    assert np.all(assignment[order] == np.repeat(np.arange(offsets.size - 1), np.diff(offsets)))


def test_stored_tilings_equal_the_query_tiling(whole_index):
    super_points = np.asarray(whole_index.array("super_points"))
    for number, half_size in enumerate(whole_index.half_sizes):
        stored = whole_index.tiling(number)
        fake_query = np.array([[-half_size, 0.0, 0.0], [half_size, 0.0, 0.0]])
        direct = tile_submaps(super_points, fake_query, overlap=0.5, extent_quantile=1.0)
        np.testing.assert_allclose(stored.centers, direct.centers)
        np.testing.assert_array_equal(stored.members, direct.members)
        again = tile_at_half_size(super_points, half_size)
        np.testing.assert_array_equal(again.members, stored.members)


def test_refuses_another_model_another_map_and_non_index_files(whole_index, registrar, tmp_path):
    other_map = tmp_path / "other.npy"
    np.save(other_map, np.random.default_rng(0).uniform(0, 50, (2000, 3)))
    with pytest.raises(UppnetError, match="another map file") as raised:
        registrar.open_index(other_map, whole_index.path)
    assert str(whole_index.path) in str(raised.value) and "\n" not in str(raised.value)
    registrar.open_index(MAP_FILE, whole_index.path)       # the right file passes
    # another levelling (the tilt prior of --max-tilt) is refused, naming both
    with pytest.raises(UppnetError, match="levelling 'plane', not 1.0 and 'plane, max tilt 40 deg'"):
        registrar.open_index(MAP_FILE, whole_index.path, level=LevellingCriteria(max_tilt_deg=40.0))

    forged = tmp_path / "forged.uppidx"
    forged.mkdir()
    meta = dict(whole_index.meta, model_fingerprint="0" * 64)
    (forged / INDEX_FILE).write_text(json.dumps(meta))
    with pytest.raises(UppnetError, match="another model"):
        registrar.open_index(MAP_FILE, forged)
    (forged / INDEX_FILE).write_text(json.dumps(dict(meta, version=999)))
    with pytest.raises(UppnetError, match="version 999"):
        load_index(forged)
    with pytest.raises(UppnetError, match="another model"):
        registrar.register(None, np.zeros((100, 3)), map_index=_forged_fingerprint(whole_index))

    user_file = tmp_path / "notes.txt"
    user_file.write_text("mine")
    with pytest.raises(UppnetError, match="not a map index; not overwriting"):
        check_writable(user_file)
    with pytest.raises(UppnetError, match="not a map index; not overwriting"):
        registrar.build_index(MAP_FILE, user_file, WHOLE)
    assert user_file.read_text() == "mine"
    user_folder = tmp_path / "folder"
    user_folder.mkdir()
    (user_folder / "keep.txt").write_text("mine")
    with pytest.raises(UppnetError, match="not overwriting"):
        registrar.build_index(MAP_FILE, user_folder, WHOLE)
    assert (user_folder / "keep.txt").read_text() == "mine"
    with pytest.raises(UppnetError, match="not a map index"):
        load_index(user_folder)


def _forged_fingerprint(index):
    from uppnet_runtime.map_index import MapIndex

    return MapIndex(index.path, dict(index.meta, model_fingerprint="f" * 64))


def test_tiles_cover_every_point_once():
    xy = np.random.default_rng(1).uniform(-300, 500, (5000, 2))
    tiles = make_tiles(xy, 128.0, 40.0)
    owners = np.stack([tile.owns(xy) for tile in tiles])
    assert np.all(owners.sum(axis=0) == 1)
    assert all(np.all(tile.sees(xy)[tile.owns(xy)]) for tile in tiles)


def test_seen_counts_equal_each_tiles_own_count():
    rng = np.random.default_rng(4)
    xy = np.concatenate([rng.uniform(-300, 500, (4000, 2)), rng.normal(50, 20, (3000, 2))])
    for size, margin in ((128.0, 40.0), (90.0, 43.0), (1000.0, 10.0), (float("inf"), 0.0)):
        tiles = make_tiles(xy, size, margin)
        expected = [int(tile.sees(xy).sum()) for tile in tiles]
        assert seen_counts(xy, tiles).tolist() == expected


def test_a_memory_bound_picks_the_largest_tile_that_fits_or_refuses():
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 1000, (20000, 2))
    config = IndexConfig(tile_kb_per_point=1024.0)        # 1 MiB per point seen: easy sums
    margin = 40.0
    memory = BuildMemory(resident=100.0, peak=300.0, outputs=20.0)

    def most_seen(size):
        return max(int(tile.sees(xy).sum()) for tile in make_tiles(xy, size, margin))

    unbounded = tile_size_within(xy, config, margin, memory)
    assert (unbounded.tile_size, unbounded.max_memory_mb) == (256.0, None)
    assert unbounded.most_seen == most_seen(256.0)
    ladder = [256.0 / 2 ** (k / 2) for k in range(6)]     # 256, 181, 128, 90.5, 64, 45.3
    budget = 120.0 + most_seen(ladder[3])                  # the fourth step fits, not the third
    assert 120.0 + most_seen(ladder[2]) > budget
    choice = tile_size_within(xy, replace(config, max_memory_mb=budget), margin, memory)
    assert choice.tile_size == pytest.approx(ladder[3])
    assert choice.most_seen == most_seen(ladder[3])
    assert choice.estimated_peak_mb == pytest.approx(120.0 + choice.most_seen)
    assert choice.estimated_peak_mb <= budget
    assert (choice.resident_mb, choice.outputs_mb) == (100.0, 20.0)
    with pytest.raises(UppnetError) as info:
        tile_size_within(xy, replace(config, max_memory_mb=350.0), margin, memory)
    message = str(info.value)
    assert "--max-memory 350 MiB cannot be met" in message and "120 MiB before the tiles" in message
    assert "45-unit tiles" in message and "\n" not in message
    with pytest.raises(UppnetError, match="levels already took 300 MiB"):
        tile_size_within(xy, replace(config, max_memory_mb=250.0), margin, memory)


def test_index_cli_max_memory_records_its_choice_and_refuses_before_writing(tmp_path):
    from uppnet_runtime.index_cli import main

    out = tmp_path / "map.uppidx"
    assert main([str(MAP_FILE), "--out", str(out), "--max-memory", "4000", "--threads", "1",
                 "--no-progress"]) == 0
    choice = json.loads((out / INDEX_FILE).read_text())["tile_choice"]
    assert choice["tile_size"] == 256.0 and choice["max_memory_mb"] == 4000.0
    assert 0 < choice["resident_mb"] < choice["estimated_peak_mb"] <= 4000.0
    assert choice["outputs_mb"] == pytest.approx(4 * (14383 * 35 + 1608 * 256) / 2 ** 20)
    refused = tmp_path / "small.uppidx"
    assert main([str(MAP_FILE), "--out", str(refused), "--max-memory", "50", "--threads", "1",
                 "--no-progress"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.uppidx"]


# Measured on the example map (87k points at 0.3 m, 14k level-0 points, 250 x 190 m): mean
# relative difference of the tiled features to the whole map's (mean over points of
# |f_tiled - f_whole| / mean |f_whole|) with 64 m tiles and the full margin / half of it / none.
# The shipped (retrained) model: point features 0.57 / 0.86 / 0.68 (128 m tiles: 0.55), super
# point features 0.20 / 0.29 / 0.49; the first model: 0.22 / 0.35 / 0.63 and 0.21 / 0.28 / 0.50.
# The margin makes every KPConv neighbourhood of a kept point the whole map's; what is left is
# GroupNorm, whose statistics run over the tile instead of the whole map (exact parity would need
# the whole map's statistics inside the exported graphs). The retrained decoder is far more
# sensitive to them: its point features differ by 0.57 even with the full margin.
PARITY_BOUND = {"point_features": 0.60, "super_features": 0.25}
NO_MARGIN_AT_LEAST = 0.45


def _relative_difference(tiled: np.ndarray, whole: np.ndarray) -> float:
    return float(np.linalg.norm(tiled - whole, axis=1).mean()
                 / np.linalg.norm(whole, axis=1).mean())


@pytest.mark.slow
def test_tiled_features_match_the_whole_map_within_the_parity_bound(registrar, cache, tmp_path):
    whole = cache.cloud.computed
    tiled = registrar.build_index(MAP_FILE, tmp_path / "tiled.uppidx",
                                  replace(WHOLE, tile_size=64.0, half_sizes=(50.0,)))
    assert tiled.meta["tiles"] >= 9
    assert tiled.meta["margin"] == pytest.approx(receptive_field(registrar.config))
    features = tiled.whole_cache().cloud.computed
    for name, bound in PARITY_BOUND.items():
        assert _relative_difference(getattr(features, name), getattr(whole, name)) <= bound, name
    # without the margin the same tiles are much farther off: the margin is doing its work
    bare = registrar.build_index(MAP_FILE, tmp_path / "bare.uppidx",
                                 replace(WHOLE, tile_size=64.0, margin_factor=0.0,
                                         half_sizes=(50.0,)))
    bare_features = bare.whole_cache().cloud.computed
    for name in PARITY_BOUND:
        assert _relative_difference(getattr(bare_features, name), getattr(whole, name)) \
            >= NO_MARGIN_AT_LEAST, name
    # ICP normals are local PCA: with the margin they are the whole map's exactly
    np.testing.assert_allclose(np.abs(np.sum(tiled.whole_cache().normals * cache.normals,
                                             axis=1)), 1.0, atol=1e-5)


def _true_submap(index, tiling: int, world_points: np.ndarray) -> tuple[int, np.ndarray]:
    from uppnet.bench.city import true_submap_counts

    counts = true_submap_counts(index, tiling, world_points, 1.0)
    return int(np.argmax(counts)), counts


def test_retrieval_keeps_the_true_submap_of_the_example_pair(registrar, whole_index,
                                                             example_points):
    from uppnet_runtime.local_frame import make_frame
    from uppnet_runtime.query import sensor_xy
    from uppnet_runtime.prepared_cloud import prepare_cloud

    _, scan, truth = example_points
    # the scan cut to 50 m: v ~ 40 m, the stored tiling of v = 35 m has 48 submaps
    crop = scan[np.linalg.norm(scan[:, :2], axis=1) < 50.0]
    frame = make_frame(crop, 1.0, True)
    cloud = prepare_cloud(frame.to_local(crop).astype(np.float32), registrar.config,
                          registrar.blocks.backbone)
    sensor = sensor_xy(frame, cloud.points)
    places = whole_index.retrieve(cloud.computed.super_features, cloud.points, 0.9, topn=3,
                                  sensor_xy=sensor)
    assert places.half_size == 35.0 and places.scores.shape == (48,)
    best, counts = _true_submap(whole_index, places.tiling, crop @ truth[:3, :3].T + truth[:3, 3])
    assert counts[best] == counts.max() > 100
    assert best in places.retrieved                      # measured: ranked 2nd of 48
    features = whole_index.retrieve(cloud.computed.super_features, cloud.points, 0.9, topn=3,
                                    sensor_xy=sensor, method="features")
    # the pooled backbone features are the weak untrained option (measured: 37th of 48)
    assert int(np.sum(features.scores > features.scores[best])) > \
        int(np.sum(places.scores > places.scores[best]))

    outcome = registrar.register_detailed(None, scan, map_index=whole_index, retrieval_topn=2)
    assert outcome.retrieval.retrieved.shape == (2,) and outcome.retrieval.half_size == 100.0
    transform = outcome.result.transformation
    assert rotation_error_deg(transform[:3, :3], truth[:3, :3]) < 1.0
    assert translation_error(transform[:3, 3], truth[:3, 3]) < 0.3
    assert outcome.result.submap_index in outcome.retrieval.retrieved


def test_true_submap_overlaps_equal_the_whole_map_computation(whole_index, example_points):
    from uppnet.bench.city import true_submap_overlaps
    from uppnet.bench.proposal import overlaps_of_members
    from uppnet_runtime.subsample import voxel_subsample

    _, scan, truth = example_points
    crop = scan[np.linalg.norm(scan[:, :2], axis=1) < 50.0]
    world = crop @ truth[:3, :3].T + truth[:3, 3]
    tiling = whole_index.choose_tiling(35.0)
    overlap, counts = true_submap_overlaps(whole_index, tiling, world, 1.0)
    # the same overlaps from every map point and every submap at once, without the cut
    cloud = whole_index.whole_cache().cloud
    submaps = whole_index.tiling(tiling)
    moved = voxel_subsample(whole_index.frame.to_local(world).astype(np.float32), 1.0)
    whole = overlaps_of_members(np.asarray(moved, np.float64),
                                np.asarray(cloud.points, np.float64), cloud.grouping.assignment,
                                submaps.member_matrix(cloud.super_points.shape[0]), 1.0)
    np.testing.assert_allclose(overlap, whole, atol=1e-12)
    assert ((overlap > 0) <= (counts > 0)).all() and 0.05 < overlap.max() <= 1.0
    # a submap holding many of the scan's points is not always the one of largest overlap,
    # but the best by overlap holds some of the scan
    assert counts[int(np.argmax(overlap))] > 0


def test_index_cli_and_infer_with_index_match_infer_without(torch_free_env, tmp_path):
    index_path = tmp_path / "map.uppidx"
    built = subprocess.run([sys.executable, "-m", "uppnet_runtime.index_cli", str(MAP_FILE),
                            "--out", str(index_path), "--threads", "1", "--no-progress"],
                           env=torch_free_env, capture_output=True, text=True, cwd=tmp_path)
    assert built.returncode == 0, built.stderr
    assert "super points" in built.stdout and (index_path / INDEX_FILE).is_file()
    answers = {}
    for name, extra in (("plain", []), ("index", ["--index", str(index_path)])):
        run = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(MAP_FILE),
                              str(SCAN_FILE), "--threads", "1", "--json",
                              str(tmp_path / f"{name}.json"), *extra],
                             env=torch_free_env, capture_output=True, text=True, cwd=tmp_path)
        assert run.returncode == 0, run.stderr
        answers[name] = json.loads((tmp_path / f"{name}.json").read_text())
    plain = np.asarray(answers["plain"]["transformation"])
    indexed = np.asarray(answers["index"]["transformation"])
    assert rotation_error_deg(indexed[:3, :3], plain[:3, :3]) < 0.1
    assert translation_error(indexed[:3, 3], plain[:3, 3]) < 0.05
    assert answers["index"]["retrieval"]["half_size"] == 100.0

    # another map file: one line naming the index, exit 2
    other = tmp_path / "other.npy"
    np.save(other, np.random.default_rng(0).uniform(0, 50, (2000, 3)).astype(np.float32))
    refused = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(other),
                              str(SCAN_FILE), "--index", str(index_path)],
                             env=torch_free_env, capture_output=True, text=True, cwd=tmp_path)
    assert refused.returncode == 2
    assert refused.stderr.count("\n") == 1 and str(index_path) in refused.stderr
    assert "another map file" in refused.stderr
    # a user's file at --out is never overwritten
    mine = tmp_path / "mine.txt"
    mine.write_text("mine")
    kept = subprocess.run([sys.executable, "-m", "uppnet_runtime.index_cli", str(MAP_FILE),
                           "--out", str(mine)], env=torch_free_env, capture_output=True,
                          text=True, cwd=tmp_path)
    assert kept.returncode == 2 and "not overwriting" in kept.stderr
    assert mine.read_text() == "mine"
