"""Short-range scans: the scale ladder, the map side per scale, the 180-degree twin, the extent in
the evidence, and a real 10 m crop registered at the scale its extent asks for."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.scales import (MapScales, ScaleLadder, fixed_scale, scaled_cache_path,
                                   scan_extent)
from uppnet_runtime.verification import (FEATURE_NAMES_EXTENT, Calibration, Evidence,
                                         evidence_features)

REPO = Path(__file__).resolve().parents[1]
MODEL_DIR = REPO / "models" / "uppnet-default"


def _disc(radius: float, count: int = 20000, seed: int = 0) -> np.ndarray:
    """Points spread evenly over a flat disc of ``radius`` with a little height."""
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(size=count))
    angle = rng.uniform(0.0, 2.0 * np.pi, size=count)
    return np.stack([r * np.cos(angle), r * np.sin(angle), rng.uniform(0, 2, count)], axis=1)


def test_the_ladder_gives_a_small_scan_the_smallest_factor_that_reaches_the_minimum_extent():
    ladder = ScaleLadder(factors=(1.0, 2.0, 4.0), min_extent=16.0)
    extents = {radius: scan_extent(_disc(radius), 1.0, ladder) for radius in (40.0, 10.0, 5.0)}
    # the 90th percentile of the distance from the centre of an even disc is sqrt(0.9) R
    for radius, extent in extents.items():
        assert abs(extent - np.sqrt(0.9) * radius) < 0.08 * radius
    assert ladder.choose(_disc(40.0)).factor == 1.0
    assert ladder.choose(_disc(10.0)).factor == 2.0
    assert ladder.choose(_disc(5.0)).factor == 4.0
    assert ladder.choose(_disc(2.0)).factor == 4.0          # none reaches: the largest
    # the base scale (--voxel) multiplies in: a cloud in centimetres
    choice = ladder.choose(_disc(10.0) * 100.0, base=0.01)
    assert choice.factor == 2.0 and choice.scale == pytest.approx(0.02)
    assert fixed_scale(_disc(10.0), 1.0, "--voxel").factor == 1.0
    # a model at a 0.05 m voxel (indoor): a room-sized scan of radius 0.5 m is 10 of its voxels
    indoor = ladder.choose(_disc(10.0) * 0.05, model_voxel=0.05)
    assert indoor.extent == pytest.approx(extents[10.0], rel=0.02) and indoor.factor == 2.0
    assert scan_extent(_disc(10.0) * 0.05, 1.0, ladder) < 1.0    # in metres it would be under 1


def test_bad_ladders_are_refused():
    for factors in ((2.0, 1.0), (), (0.0, 1.0), (1.0, 1.0)):
        with pytest.raises(UppnetError):
            ScaleLadder(factors=factors)


def test_each_scale_of_the_map_is_made_once_and_its_cache_lives_beside_the_file():
    made = []
    sides = MapScales(lambda scale: made.append(scale) or f"map at {scale}")
    assert sides.at(2.0) == "map at 2.0" and sides.at(2.0) == "map at 2.0"
    assert sides.at(1.0) == "map at 1.0" and made == [2.0, 1.0] and sides.scales == [1.0, 2.0]
    assert scaled_cache_path("out/map.cache.npz", 1.0) == Path("out/map.cache.npz")
    assert scaled_cache_path("out/map.cache.npz", 2.0) == Path("out/map.cache.x2.npz")


def test_the_extent_is_a_calibration_feature():
    evidence = Evidence(100, 0.2, 0.9, 0.4, 0.9, 0.5, 3, 1000, 0.7, extent=20.0)
    features = evidence_features(evidence, FEATURE_NAMES_EXTENT)
    assert features[-1] == pytest.approx(np.log(20.0))
    calibration = Calibration(tuple([0.0] * 8) + (1.0,), 0.0, 0.5,
                              feature_names=FEATURE_NAMES_EXTENT,
                              fitted_on={"positive_medians": {"extent": 50.0}})
    assert Calibration.from_dict(calibration.to_dict()).feature_names == FEATURE_NAMES_EXTENT
    # a larger scan is more confident under a positive weight; missing: the median's
    small, large = (Evidence(100, 0.2, 0.9, 0.4, 0.9, 0.5, extent=e) for e in (8.0, 50.0))
    assert calibration.confidence(small) < calibration.confidence(large)
    assert calibration.confidence(Evidence(100, 0.2, 0.9, 0.4, 0.9, 0.5)) == \
        pytest.approx(calibration.confidence(large))


def _yard(corners: list, floors: list, rng) -> np.ndarray:
    """Walls 3 m high along the closed polyline ``corners`` and a floor over the rectangles
    ``floors`` ((x0, y0, x1, y1) each), 4000 points a wall and a floor rectangle."""
    parts = []
    for (x0, y0), (x1, y1) in zip(corners, corners[1:]):
        t, z = rng.uniform(size=(2, 4000, 1))
        parts.append(np.concatenate([x0 + t * (x1 - x0), y0 + t * (y1 - y0), 3.0 * z], axis=1))
    for x0, y0, x1, y1 in floors:
        u, v = rng.uniform(size=(2, 4000, 1))
        parts.append(np.concatenate([x0 + u * (x1 - x0), y0 + v * (y1 - y0), 0 * u], axis=1))
    return np.concatenate(parts)


def test_a_pose_whose_180_degree_twin_fits_as_well_is_ambiguous():
    """A rectangular yard looks the same turned by 180 degrees about its centre; an L-shaped one
    does not: the twin's ICP fitness matches the pose's in the first and falls short in the
    second (the rule of ``VerificationSettings.twin_margin``)."""
    from uppnet_runtime.pipeline import Registrar
    from uppnet_runtime.rounds import Refiner

    if not (MODEL_DIR / "manifest.json").is_file():
        pytest.skip("no shipped model")
    registrar = Registrar(MODEL_DIR, threads=1)
    margin = registrar.settings.verification.twin_margin
    rng = np.random.default_rng(3)
    rectangle = _yard([(-10, -6), (10, -6), (10, 6), (-10, 6), (-10, -6)],
                      [(-10, -6, 10, 6)], rng)
    l_shape = _yard([(-10, -6), (10, -6), (10, 0), (0, 0), (0, 6), (-10, 6), (-10, -6)],
                    [(-10, -6, 10, 0), (-10, 0, 0, 6)], rng)
    leads = []
    for cloud in (rectangle, l_shape):
        cache = registrar.index_map(cloud)
        query = registrar.prepare_query(cloud, level=False, sensor_origin=None)
        refiner = Refiner(cache, query.points, registrar.config, registrar.icp)
        # local frames: the map's and the query's frames of the same cloud differ only by
        # their centring, so the true pose is the map frame's view of the query frame
        truth = cache.frame.caller_to_local() @ query.frame.local_to_caller()
        right = refiner.refine(truth)
        twin = refiner.refine_twin(truth)
        leads.append(right.fitness_after - twin.fitness_after)
        # a later round with the same winner reads its twin's ICP instead of running it again
        assert refiner.refine_twin(truth.copy()) is twin
        assert refiner.refine_twin(truth, stride=2) is not twin
    assert leads[0] < margin, leads
    assert leads[1] > 2 * margin, leads  # the L turned leaves its floor and walls


def test_a_real_10_m_crop_registers_at_twice_the_model_scale(kitti_excerpt: Path):
    """A KITTI scan cropped to 10 m against the map of the other frames: refused at the model's
    own scale before this (too few voxels), registered at the factor its extent chooses."""
    from uppnet.bench.real import RealPairParams, real_pairs
    from uppnet_runtime.metrics import rotation_error_deg, translation_error
    from uppnet_runtime.pipeline import Registrar
    from uppnet_runtime.se3 import scale_transform

    if not (MODEL_DIR / "manifest.json").is_file():
        pytest.skip("no shipped model")
    pair = real_pairs(kitti_excerpt, RealPairParams(crop_radius=10.0))[1]
    registrar = Registrar(MODEL_DIR, threads=2)
    query = np.asarray(pair.load_query(), dtype=np.float64)
    choice = registrar.settings.geometry.scales.choose(query)
    assert choice.factor == 2.0 and 9.0 < choice.extent < 10.5
    cache = registrar.index_map(np.asarray(pair.load_map(), np.float64) * choice.scale)
    outcome = registrar.register_detailed(None, query * choice.scale, map_cache=cache,
                                          sensor_origin=np.asarray(pair.sensor_origin) *
                                          choice.scale, scale_factor=choice.factor)
    estimate = scale_transform(outcome.result.transformation, 1.0 / choice.scale)
    assert rotation_error_deg(estimate[:3, :3], pair.T[:3, :3]) < 2.0
    assert translation_error(estimate[:3, 3], pair.T[:3, 3]) < 0.6
    assert outcome.result.evidence["winner"]["extent"] == pytest.approx(choice.extent, rel=0.1)


def test_infer_names_the_scale_and_refuses_a_bad_ladder(tmp_path: Path, torch_free_env: dict):
    example = REPO / "examples"
    if not (MODEL_DIR / "manifest.json").is_file() or not (example / "map.ply").is_file():
        pytest.skip("no shipped model or example")
    out = tmp_path / "answer.json"
    done = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(example / "map.ply"),
                           str(example / "scan.bin"), "--json", str(out), "--threads", "1"],
                          env=torch_free_env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    choice = json.loads(out.read_text())["scale_choice"]
    assert choice["chosen_by"] == "extent" and choice["factor"] == 1.0
    assert choice["scan_extent"] > 40.0 and "scale: scan extent" in done.stdout
    bad = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(example / "map.ply"),
                          str(example / "scan.bin"), "--scales", "2,1"],
                         env=torch_free_env, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--scales" in bad.stderr and "Traceback" not in bad.stderr


def test_cropped_pairs_keep_the_ground_truth_and_the_sensor():
    from uppnet.bench.evaluate import BenchPair
    from uppnet.bench.radius import cropped_pairs, source_of, summarize_radius
    from uppnet_runtime.se3 import make_transform, rotation_about_z, transform_points

    rng = np.random.default_rng(0)
    query = rng.uniform(-30, 30, size=(5000, 3)).astype(np.float32)
    truth = make_transform(rotation_about_z(0.7), np.array([100.0, -40.0, 2.0]))
    pair = BenchPair(pair_id="a", index="sim/pairs.jsonl", load_map=lambda: query,
                     load_query=lambda: query, T=truth, map_key="m")
    negative = BenchPair(pair_id="n", index="sim-negatives/pairs.jsonl", load_map=lambda: query,
                         load_query=lambda: query, T=None, map_key="m", negative=True)
    cropped, cropped_negative = cropped_pairs([pair, negative], 10.0, seed=3)
    moved = cropped.load_query().astype(np.float64)
    inside = query[np.linalg.norm(query[:, :2], axis=1) <= 10.0].astype(np.float64)
    assert moved.shape == inside.shape and cropped.labels["crop_radius"] == 10.0
    # the cropped query under the new truth lands where the crop lands under the old one
    np.testing.assert_allclose(transform_points(cropped.T, moved), transform_points(truth, inside),
                               atol=1e-3)
    sensor = np.asarray(cropped.sensor_origin)
    np.testing.assert_allclose(transform_points(cropped.T, sensor[None])[0], truth[:3, 3],
                               atol=1e-9)
    assert cropped_negative.negative and cropped_negative.T is None
    assert cropped.index == "sim/pairs.jsonl:r10" and source_of(cropped.index) == "sim/pairs.jsonl"
    rows = [{"method": "m", "index": cropped.index, "pair_id": str(i), "crop_radius": 10.0,
             "negative": False, "registered": right, "accepted": accepted,
             "latency_cached_s": 1.0, "latency_cold_s": 2.0, "extra": {"scale": 2.0},
             "re_deg": 0.1, "te_m": 0.1}
            for i, (right, accepted) in enumerate([(True, True), (False, True), (False, False)])]
    (row,) = summarize_radius(rows, ["m"])
    assert (row["num_positives"], row["num_accepted_right"], row["num_wrong_accepted"]) == (3, 1, 1)
    assert row["scales"] == [2.0]


def test_calibration_crops_are_short_range_copies_with_their_own_keys():
    from uppnet.calibrate import CroppedRecord, cropped_records, evidence_key

    class Record:
        map, query, negative, T = Path("m.npy"), Path("q.bin"), False, np.eye(4)

        def load_query(self):
            return np.array([[1.0, 0.0, 0.0], [12.0, 0.0, 5.0], [0.0, -9.0, 1.0]])

    crops = cropped_records([Record()], [], "10,15", 5)
    assert [c.radius for c in crops] == [10.0, 15.0]
    assert isinstance(crops[0], CroppedRecord) and crops[0].load_query().shape == (2, 3)
    assert crops[1].load_query().shape == (3, 3)
    keys = {evidence_key(c.map, c.query, c.negative) for c in crops}
    assert len(keys) == 2 and all("#r1" in key for key in keys)
    with pytest.raises(UppnetError):
        cropped_records([Record()], [], "10,-1", 5)


def _real_10_m_crop_files(kitti_excerpt: Path, tmp_path: Path):
    """(pair, scan .bin, map .ply) of the second real 10 m crop, written under ``tmp_path``
    (skips without the shipped model)."""
    from uppnet.bench.real import RealPairParams, real_pairs
    from uppnet_runtime.io import write_point_cloud

    if not (MODEL_DIR / "manifest.json").is_file():
        pytest.skip("no shipped model")
    pair = real_pairs(kitti_excerpt, RealPairParams(crop_radius=10.0))[1]
    scan = np.asarray(pair.load_query(), dtype=np.float32)
    scan_file, map_file = tmp_path / "crop.bin", tmp_path / "map.ply"
    np.concatenate([scan, np.zeros((len(scan), 1), np.float32)], axis=1).tofile(scan_file)
    write_point_cloud(map_file, pair.load_map())
    return pair, scan_file, map_file


def test_infer_keeps_the_small_scan_s_map_cache_beside_the_named_file(kitti_excerpt: Path,
                                                                      tmp_path: Path,
                                                                      torch_free_env: dict):
    """A 10 m crop through uppnet-infer --map-cache: the map at twice the scale is written to
    FILE.x2.npz on the first run and reused on the second, with the same right answer."""
    from uppnet_runtime.metrics import rotation_error_deg, translation_error

    pair, scan_file, map_file = _real_10_m_crop_files(kitti_excerpt, tmp_path)
    cache, answer = tmp_path / "map.cache.npz", tmp_path / "answer.json"
    origin = ",".join(f"{v:.9f}" for v in pair.sensor_origin)
    answers = []
    for _ in range(2):
        done = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(map_file),
                               str(scan_file), "--map-cache", str(cache), "--json", str(answer),
                               "--sensor-origin", origin, "--threads", "2"],
                              env=torch_free_env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        answers.append(json.loads(answer.read_text()))
        if len(answers) == 1:
            built = (tmp_path / "map.cache.x2.npz").stat().st_mtime_ns
    assert not cache.exists() and (tmp_path / "map.cache.x2.npz").stat().st_mtime_ns == built
    first, second = answers
    assert first["scale_choice"]["factor"] == 2.0 and first["map_cache"].endswith("map.cache.x2.npz")
    estimate = np.asarray(second["transformation"])
    np.testing.assert_allclose(estimate, np.asarray(first["transformation"]), atol=1e-6)
    assert rotation_error_deg(estimate[:3, :3], pair.T[:3, :3]) < 2.0
    assert translation_error(estimate[:3, 3], pair.T[:3, 3]) < 0.6


def test_a_failed_pair_s_error_holds_no_machine_path():
    from uppnet.bench.evaluate import error_line

    error = RuntimeError("\x1b[1;31m[Open3D Error] (void f()) /opt/Open3D/cpp/open3d/geometry/"
                         "EstimateNormals.cpp:330: No normals in the PointCloud.\x1b[0;m\nnext")
    assert error_line(error) == ("RuntimeError: [Open3D Error] (void f()) EstimateNormals.cpp:330: "
                                 "No normals in the PointCloud.")


def test_a_5_m_crop_is_refused_as_too_small(kitti_excerpt: Path):
    from uppnet.bench.real import RealPairParams, real_pairs
    from uppnet_runtime.pipeline import Registrar

    if not (MODEL_DIR / "manifest.json").is_file():
        pytest.skip("no shipped model")
    registrar = Registrar(MODEL_DIR, threads=1)
    ladder = registrar.settings.geometry.scales
    for pair in real_pairs(kitti_excerpt, RealPairParams(crop_radius=5.0))[:2]:
        query = np.asarray(pair.load_query(), dtype=np.float64)
        choice = ladder.choose(query)
        assert choice.factor == 2.0 and choice.extent < ladder.min_registrable_extent
        cache = registrar.index_map(np.asarray(pair.load_map(), np.float64) * choice.scale)
        outcome = registrar.register_detailed(None, query * choice.scale, map_cache=cache,
                                              scale_factor=choice.factor, sensor_origin=None)
        assert not outcome.result.registered and outcome.submaps_tried == 0
        assert "sees too little" in outcome.result.reason


def test_every_way_of_fixing_the_scale_is_described():
    for how in ("--voxel", "index", "fixed"):
        line = fixed_scale(_disc(10.0), 1.0, how).describe(1.0, 1.0)
        assert line.startswith("scale: scan extent ") and "x1 the model's" in line
    assert "from the scan's extent" in ScaleLadder().choose(_disc(10.0)).describe(1.0, 1.0)


def test_an_index_built_at_both_scales_answers_a_10_m_crop_at_twice_the_scale(
        kitti_excerpt: Path, tmp_path: Path, torch_free_env: dict):
    """``uppnet-index --scales 1,2`` writes FILE and FILE.x2 beside it; ``uppnet-infer --index
    FILE`` answers a 10 m crop from the x2 index, right; without FILE.x2 it answers at the
    index's scale and says which factor the scan asked for."""
    import shutil

    from uppnet_runtime.map_index import load_index
    from uppnet_runtime.metrics import rotation_error_deg, translation_error

    pair, scan_file, map_file = _real_10_m_crop_files(kitti_excerpt, tmp_path)
    index = tmp_path / "map.uppidx"
    refused = subprocess.run([sys.executable, "-m", "uppnet_runtime.index_cli", str(map_file),
                              "--out", str(index), "--scales", "2"], env=torch_free_env,
                             capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "--scales must hold 1" in refused.stderr
    assert "Traceback" not in refused.stderr and not index.exists()
    built = subprocess.run([sys.executable, "-m", "uppnet_runtime.index_cli", str(map_file),
                            "--out", str(index), "--scales", "1,2", "--threads", "2",
                            "--no-progress"], env=torch_free_env, capture_output=True,
                           text=True, timeout=600)
    assert built.returncode == 0, built.stderr
    doubled = tmp_path / "map.x2.uppidx"
    assert load_index(index).meta["scale"] == 1.0 and load_index(doubled).meta["scale"] == 2.0
    assert load_index(doubled).meta["num_points"] > 2 * load_index(index).meta["num_points"]

    def infer(codes=(0,)) -> dict:
        answer = tmp_path / "answer.json"
        done = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(map_file),
                               str(scan_file), "--index", str(index), "--json", str(answer),
                               "--sensor-origin", ",".join(f"{v:.9f}" for v in pair.sensor_origin),
                               "--threads", "2"], env=torch_free_env, capture_output=True,
                              text=True, timeout=300)
        assert done.returncode in codes, done.stderr
        return json.loads(answer.read_text()) | {"stdout": done.stdout}

    first = infer()
    assert first["scale_choice"]["factor"] == 2.0 and first["scale_choice"]["chosen_by"] == "extent"
    estimate = np.asarray(first["transformation"])
    assert rotation_error_deg(estimate[:3, :3], pair.T[:3, :3]) < 2.0
    assert translation_error(estimate[:3, 3], pair.T[:3, 3]) < 0.6
    shutil.rmtree(doubled)
    second = infer(codes=(0, 1))                  # at the model's scale it may be refused
    assert "asks for x2, which the index was not built at" in second["stdout"]
    assert second["scale_choice"]["factor"] == 1.0 and second["scale_choice"]["chosen_by"] == "index"
    assert second["scale_choice"]["wanted_factor"] == 2.0
