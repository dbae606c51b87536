"""Export parity: an untrained, seeded UPPNet exported with `uppnet-export`, against torch.

* every block, at the export size and at a second size: max abs and relative diff <= 1e-4;
* every graph input dimension declared dynamic is symbolic in the ONNX file;
* the ONNX pipeline (``Registrar``) against ``register_reference`` on a simulated pair and on a
  real KITTI pair: same chosen submap, transforms within 1 mm / 0.01 deg (final ICP off; with an
  untrained model the registration may fail, parity is about both returning the same);
* the map cache gives the same result as the uncached run, and refuses another model or map;
* `uppnet-export` refuses to overwrite a folder and writes nothing when parity fails.

One export (about a minute on one core) is shared by the whole module.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from uppnet.checkpoint import load_model_from_checkpoint, save_checkpoint
from uppnet.data import synthetic_pair
from uppnet.data.aggregate import aggregate_scans
from uppnet.data.kitti import KittiSequence
from uppnet.model import UPPNet
from uppnet.pipeline import register_reference
from uppnet_export import cli as export_cli
from uppnet_export.blocks import ExampleSettings, block_examples, crop_ground_radius, scaled_synthetic_pair
from uppnet_export.model_export import ParityCriteria, ParityError, export_model
from uppnet_export.pipeline_parity import compare_results
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import load_model_dir, sha256_file
from uppnet_runtime.map_cache import load_map_cache
from uppnet_runtime.onnx_blocks import OnnxBlocks, block_names
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.se3 import make_transform, rotation_about_z, transform_points
from uppnet_runtime.subsample import voxel_subsample

BLOCK_MAX_ABS = 1e-4
BLOCK_MAX_REL = 1e-4
MAX_TRANSLATION_M = 1e-3
MAX_ROTATION_DEG = 1e-2
MODEL_SEED = 0
KITTI_MAP_FRAMES = (0, 1, 2, 3, 4)
KITTI_QUERY_FRAME = 5
KITTI_CROP_RADIUS = 25.0
KITTI_MAP_VOXEL = 0.3


@dataclasses.dataclass(frozen=True)
class Exported:
    model: UPPNet
    model_dir: Path
    checkpoint: Path
    export_output: str
    map_points: np.ndarray
    query_points: np.ndarray


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Exported:
    """An untrained seeded UPPNet saved as a training checkpoint and exported by the CLI."""
    folder = tmp_path_factory.mktemp("export")
    torch.manual_seed(MODEL_SEED)
    config = ModelConfig()
    model = UPPNet(config).eval()
    checkpoint = save_checkpoint(folder / "untrained.pt", {
        "step": 0, "model": model.state_dict(), "model_config": config.to_dict()})
    out_dir = folder / "models" / "untrained"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = export_cli.main([str(checkpoint), "--out", str(out_dir)])
    assert code == 0
    map_points, query_points, _ = synthetic_pair(seed=ExampleSettings().pair_seed)
    loaded, _, _ = load_model_from_checkpoint(checkpoint)
    return Exported(model=loaded, model_dir=out_dir, checkpoint=checkpoint,
                    export_output=printed.getvalue(), map_points=map_points,
                    query_points=query_points)


@pytest.fixture(scope="module")
def examples(exported: Exported) -> list:
    """The BlockExamples of the exported model on the same pair the export used."""
    return block_examples(exported.model, exported.map_points, exported.query_points)


def test_cli_writes_a_complete_manifest(exported: Exported):
    manifest = load_model_dir(exported.model_dir)
    assert list(manifest.graphs) == list(block_names(manifest.config.geometry.num_levels))
    assert manifest.config == exported.model.config
    assert manifest.checkpoint == {"file": "untrained.pt",
                                   "sha256": sha256_file(exported.checkpoint)}
    assert manifest.torch_version == torch.__version__
    assert manifest.opset >= 17
    model = exported.model
    assert manifest.constants["super_slack"] == pytest.approx(model.super_matching.slack.item())
    assert manifest.constants["point_slack"] == pytest.approx(model.point_matching.slack.item())
    assert manifest.constants["submap_slack"] == pytest.approx(model.proposal.slack.item())
    assert manifest.constants["submap_score_scale"] == pytest.approx(
        model.proposal.score_scale().item())
    for name, record in manifest.parity["blocks"].items():
        assert record["max_abs"] <= BLOCK_MAX_ABS and record["max_rel"] <= BLOCK_MAX_REL, name
        assert len(record["sizes"]) == 2
    assert sorted(p.name for p in exported.model_dir.iterdir()) == sorted(
        ["manifest.json"] + [spec.file for spec in manifest.graphs.values()])
    assert not list(exported.model_dir.parent.glob(".*"))  # no staging folder left behind
    assert "block parity" in exported.export_output


def test_graph_inputs_are_symbolic_where_declared_dynamic(exported: Exported):
    manifest = load_model_dir(exported.model_dir)
    for name, spec in manifest.graphs.items():
        graph = onnx.load(str(exported.model_dir / spec.file))
        for value, declared in zip(graph.graph.input, spec.inputs):
            dims = value.type.tensor_type.shape.dim
            assert len(dims) == len(declared.shape), (name, value.name)
            for dim, expected in zip(dims, declared.shape):
                if isinstance(expected, str):
                    assert dim.HasField("dim_param"), (name, value.name, expected)
                else:
                    assert dim.dim_value == expected, (name, value.name)


def test_every_block_matches_torch_at_two_sizes(exported: Exported, examples: list):
    """Recomputed here through OnnxBlocks (not the numbers the export recorded)."""
    blocks = OnnxBlocks(load_model_dir(exported.model_dir), threads=1)
    for example in examples:
        sizes = set()
        for inputs in (example.export_inputs, example.check_inputs):
            with torch.no_grad():
                expected = example.module(*inputs)
            expected = (expected,) if isinstance(expected, torch.Tensor) else expected
            got = blocks.run(example.name, {n: t.numpy() for n, t in
                                            zip(example.input_names, inputs)})
            for reference, value in zip(expected, got):
                reference = reference.numpy()
                assert value.shape == reference.shape, example.name
                difference = float(np.max(np.abs(value - reference))) if value.size else 0.0
                scale = max(float(np.max(np.abs(reference))) if value.size else 0.0, 1e-6)
                assert difference <= BLOCK_MAX_ABS, (example.name, difference)
                assert difference / scale <= BLOCK_MAX_REL, (example.name, difference / scale)
            sizes.add(tuple(int(t.shape[0]) for t in inputs))
        assert len(sizes) == 2, example.name  # really two different input sizes


def _assert_same_registration(onnx_result, torch_result, need_inliers: bool = True) -> dict:
    """Same submaps, decision, pose, counts; ``need_inliers``: RANSAC must have found >= 3
    inliers (False where random-weight matches hold no rigid triple: the rigidity pre-check
    then leaves RANSAC without a hypothesis on both sides)."""
    comparison = compare_results(onnx_result, torch_result)
    assert comparison["same_submaps"], comparison
    assert comparison["same_registered"], comparison
    assert comparison["translation_m"] <= MAX_TRANSLATION_M, comparison
    assert comparison["rotation_deg"] <= MAX_ROTATION_DEG, comparison
    assert onnx_result.inlier_count == torch_result.inlier_count
    assert onnx_result.num_correspondences == torch_result.num_correspondences
    # both empty would compare equal: parity needs real correspondences on both sides
    assert onnx_result.num_correspondences >= 3
    assert onnx_result.inlier_count >= 3 or not need_inliers
    src_onnx, dst_onnx = onnx_result.correspondences
    src_torch, dst_torch = torch_result.correspondences
    assert np.allclose(src_onnx, src_torch, atol=1e-4) and np.allclose(dst_onnx, dst_torch, atol=1e-4)
    return comparison


def test_export_recorded_pipeline_parity(exported: Exported):
    records = load_model_dir(exported.model_dir).parity["pipeline"]
    assert len(records) == 1
    assert records[0]["same_submaps"] and records[0]["same_registered"]
    assert records[0]["translation_m"] <= MAX_TRANSLATION_M
    assert records[0]["rotation_deg"] <= MAX_ROTATION_DEG


def test_onnx_pipeline_matches_reference_on_a_simulated_pair(exported: Exported):
    """Other options than the export's own check: 20 m crop, the ablations without submap
    proposal (one submap: the graphs run at s = 1) and without structured matching."""
    query = crop_ground_radius(exported.query_points, ExampleSettings().export_radius)
    registrar = Registrar(exported.model_dir, threads=1)
    options = dict(seed=3, use_submaps=False, use_structured=False)
    onnx_result = registrar.register(exported.map_points, query, refine=False, **options)
    with torch.no_grad():
        torch_result = register_reference(exported.model, exported.map_points, query,
                                          exported.model.config, refine=False, **options)
    # untrained weights, no structured matching, the whole map: 4000 random-weight matches
    _assert_same_registration(onnx_result, torch_result, need_inliers=False)
    assert "refine" not in onnx_result.timings


def kitti_pair(root: Path, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan 5 cropped to 25 m and turned by a random yaw, against the map of frames 0-4.

    Returns map (N, 3) float32 (frame-0 Velodyne), query (Q, 3) float32, T (4, 4) map ~= T query.
    """
    sequence = KittiSequence(root, "00")
    poses = sequence.velodyne_poses
    map_points, _ = aggregate_scans([sequence.load_scan(f) for f in KITTI_MAP_FRAMES],
                                    [poses[f] for f in KITTI_MAP_FRAMES], KITTI_MAP_VOXEL)
    scan = sequence.load_scan(KITTI_QUERY_FRAME)[:, :3]
    scan = crop_ground_radius(scan, KITTI_CROP_RADIUS)
    yaw = make_transform(rotation_about_z(np.random.default_rng(seed).uniform(0, 2 * np.pi)),
                         np.zeros(3))
    query = transform_points(yaw, scan.astype(np.float64)).astype(np.float32)
    return map_points, query, poses[KITTI_QUERY_FRAME] @ np.linalg.inv(yaw)


def test_onnx_pipeline_matches_reference_on_the_kitti_excerpt(exported: Exported, kitti_excerpt):
    map_points, query, _ = kitti_pair(kitti_excerpt)
    voxel = exported.model.config.geometry.voxel
    assert voxel_subsample(map_points, voxel).shape[0] > voxel_subsample(query, voxel).shape[0] \
        > 1_000
    registrar = Registrar(exported.model_dir, threads=1)
    onnx_result = registrar.register(map_points, query, refine=False)
    with torch.no_grad():
        torch_result = register_reference(exported.model, map_points, query,
                                          exported.model.config, refine=False)
    _assert_same_registration(onnx_result, torch_result)


def test_onnx_backbone_matches_torch_on_the_whole_map(exported: Exported):
    registrar = Registrar(exported.model_dir, threads=1)
    cache = registrar.index_map(exported.map_points, with_normals=False)
    pyramid = cache.cloud.pyramid
    with torch.no_grad():
        point_features, super_features = exported.model.extract(
            *[[torch.from_numpy(a) for a in arrays] for arrays in
              (pyramid.points, pyramid.neighbors, pyramid.pools, pyramid.upsamples)])
    for name, reference in (("point_features", point_features),
                            ("super_features", super_features)):
        reference = reference.numpy()
        difference = float(np.max(np.abs(getattr(cache.cloud.computed, name) - reference)))
        assert difference <= BLOCK_MAX_ABS * max(1.0, float(np.max(np.abs(reference)))), name


def test_map_cache_reproduces_the_uncached_result(exported: Exported, tmp_path: Path):
    registrar = Registrar(exported.model_dir, threads=1)
    map_points = exported.map_points
    query = crop_ground_radius(exported.query_points, ExampleSettings().export_radius)
    options = dict(seed=1, topk=1, refine=False)
    direct = registrar.register(map_points, query, **options)
    saved = registrar.index_map(map_points).save(tmp_path / "map.npz")
    cache = load_map_cache(saved)
    cached = registrar.register(None, query, map_cache=cache, **options)
    np.testing.assert_array_equal(cached.transformation, direct.transformation)
    assert cached.submap_index == direct.submap_index
    assert cached.inlier_count == direct.inlier_count
    assert cache.normals.shape == (cache.cloud.pyramid.points[0].shape[0], 3)

    with pytest.raises(UppnetError, match="built from other map points"):
        registrar.register(map_points[:-1], query, map_cache=cache, **options)
    other = dataclasses.replace(cache, model_fingerprint="0" * 64)
    with pytest.raises(UppnetError, match="computed by another model"):
        registrar.register(None, query, map_cache=other, **options)


def test_export_refuses_an_existing_folder_and_bad_checkpoints(exported: Exported, capsys,
                                                                tmp_path: Path):
    before = sha256_file(exported.model_dir / "manifest.json")
    code = export_cli.main([str(exported.checkpoint), "--out", str(exported.model_dir)])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1
    assert lines[0] == (f"error: {exported.model_dir}: model folder already exists "
                        "(pass --force to replace it)")
    assert sha256_file(exported.model_dir / "manifest.json") == before

    not_a_checkpoint = tmp_path / "bad.pt"
    not_a_checkpoint.write_bytes(b"not a checkpoint")
    code = export_cli.main([str(not_a_checkpoint), "--out", str(tmp_path / "out")])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"error: {not_a_checkpoint}")
    assert not (tmp_path / "out").exists()


def test_failed_parity_writes_nothing(exported: Exported, examples: list, tmp_path: Path):
    examples = [example for example in examples if example.name == "super_head"]
    impossible = ParityCriteria(block_max_abs=-1.0)
    out_dir = tmp_path / "never"
    with pytest.raises(ParityError, match="block 'super_head' differs from torch"):
        export_model(exported.model, out_dir, {"file": "x", "sha256": "0" * 64},
                     criteria=impossible, examples=examples)
    assert list(tmp_path.iterdir()) == []


def test_manifest_parity_is_json_numbers(exported: Exported):
    values = json.loads((exported.model_dir / "manifest.json").read_text())
    for record in values["parity"]["blocks"].values():
        assert isinstance(record["max_abs"], float) and isinstance(record["max_rel"], float)


def test_cached_map_index_creates_reuses_and_refuses(exported: Exported, tmp_path: Path):
    registrar = Registrar(exported.model_dir, threads=1)
    map_file = tmp_path / "map.npy"
    np.save(map_file, exported.map_points[::4])
    cache_file = tmp_path / "map.cache.npz"
    first = registrar.cached_map_index(map_file, cache_file)
    assert first.source_sha256 == sha256_file(map_file) and first.scale == 1.0
    written = cache_file.stat().st_mtime_ns
    again = registrar.cached_map_index(map_file, cache_file)
    assert cache_file.stat().st_mtime_ns == written  # reused, not rewritten
    np.testing.assert_array_equal(again.cloud.computed.super_features,
                                  first.cloud.computed.super_features)
    rescaled = registrar.cached_map_index(map_file, cache_file, scale=0.5)
    assert rescaled.scale == 0.5 and load_map_cache(cache_file).scale == 0.5  # stale: rebuilt
    local = rescaled.frame.to_local(exported.map_points[::4] * np.float32(0.5)).astype(np.float32)
    np.testing.assert_allclose(rescaled.cloud.pyramid.points[0].max(axis=0),
                               voxel_subsample(local, exported.model.config.geometry.voxel).max(axis=0),
                               atol=1e-4)
    foreign = tmp_path / "notes.txt"
    foreign.write_text("keep me")
    with pytest.raises(UppnetError, match="not a usable map cache"):
        registrar.cached_map_index(map_file, foreign)
    assert foreign.read_text() == "keep me"


def test_infer_cli_end_to_end_without_torch(exported: Exported, tmp_path: Path, torch_free_env):
    """`uppnet-infer` with the exported model in a process where torch cannot be imported."""
    import subprocess
    import sys

    from uppnet_runtime.io import read_point_cloud

    env = torch_free_env

    map_file, scan_file = tmp_path / "map.npy", tmp_path / "scan.npy"
    query = crop_ground_radius(exported.query_points, ExampleSettings().export_radius)
    np.save(map_file, exported.map_points)
    np.save(scan_file, query)
    out_json, aligned = tmp_path / "out" / "result.json", tmp_path / "aligned.npy"
    completed = subprocess.run(
        [sys.executable, "-m", "uppnet_runtime.cli", str(map_file), str(scan_file), "--model",
         str(exported.model_dir), "--threads", "1", "--topk", "1", "--json", str(out_json),
         "--save-aligned", str(aligned)],
        env=env, capture_output=True, text=True, timeout=300)
    assert "Traceback" not in completed.stderr
    summary = json.loads(out_json.read_text())
    assert completed.returncode == (0 if summary["registered"] else 1), completed.stderr
    outcome = Registrar(exported.model_dir, threads=1).register_detailed(
        exported.map_points, query, topk=1)
    expected = outcome.result
    np.testing.assert_allclose(np.asarray(summary["transformation"]), expected.transformation,
                               atol=1e-9)
    assert summary["submap_index"] == expected.submap_index
    if outcome.refinement is None:
        assert summary["refinement"] is None
    else:
        assert summary["refinement"]["accepted"] == outcome.refinement.accepted
        assert summary["refinement"]["fitness_after"] == pytest.approx(
            outcome.refinement.fitness_after)
    moved = transform_points(np.asarray(summary["transformation"]), query.astype(np.float64))
    np.testing.assert_allclose(read_point_cloud(aligned), moved, atol=1e-4)
    assert "transform (query -> map):" in completed.stdout


def test_a_model_at_another_voxel_exports_on_the_pair_scaled_to_it(tmp_path: Path):
    """An indoor model (0.05 m voxel) is exported and checked on the street pair shrunk 20 times,
    so the examples hold as many voxels as the shipped model's (in metres they would hold 8000
    times as many, and the attention example alone would need a terabyte)."""
    voxel = 0.05
    config = ModelConfig().replace(voxel=voxel, super_compatibility=0.15, point_compatibility=0.05,
                                   ransac_threshold=0.03)
    torch.manual_seed(MODEL_SEED)
    checkpoint = save_checkpoint(tmp_path / "indoor.pt", {
        "step": 0, "model": UPPNet(config).state_dict(), "model_config": config.to_dict()})
    out_dir = tmp_path / "indoor"
    with contextlib.redirect_stdout(io.StringIO()):
        assert export_cli.main([str(checkpoint), "--out", str(out_dir)]) == 0
    manifest = load_model_dir(out_dir)
    assert manifest.config.geometry.voxel == pytest.approx(voxel)
    (pipeline,) = json.loads((out_dir / "manifest.json").read_text())["parity"]["pipeline"]
    assert pipeline["same_submaps"] and pipeline["translation_m"] < MAX_TRANSLATION_M * voxel
    street, _ = scaled_synthetic_pair(1.0)
    shrunk, _ = scaled_synthetic_pair(voxel)
    assert np.allclose(shrunk, street * voxel)
    shipped_count, indoor_count = len(voxel_subsample(street, 1.0)), len(voxel_subsample(shrunk, voxel))
    assert abs(indoor_count - shipped_count) <= 0.01 * shipped_count
