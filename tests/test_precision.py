"""Other precisions (issue 27): int8 graphs made from the shipped float32 ones, their manifest
entry and hashes, their parity with float32, the pipeline that runs them, and the errors.

One int8 build (calibrated on one simulated pair, checked on another, about half a minute on two
cores) is shared by the module. Blocks are judged on accuracy alone here (``min_speedup`` 0), so
which blocks are replaced does not depend on how busy the machine is.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import load_model_dir, sha256_file
from uppnet_runtime.metrics import rotation_error_deg
from uppnet_runtime.onnx_blocks import OnnxSessions
from uppnet_runtime.pipeline import Registrar

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "uppnet-default"
MAX_REL = 0.05
PIPELINE_TRANSLATION_M = 0.05
PIPELINE_ROTATION_DEG = 0.2


@pytest.fixture(scope="module")
def int8_model(tmp_path_factory):
    """(model folder with int8 graphs, its record, the check pair)."""
    from uppnet.data import synthetic_pair
    from uppnet_export.precision import CloudPair, PrecisionCriteria, add_precision

    if not (SHIPPED / "manifest.json").is_file():
        pytest.skip("shipped model missing")
    folder = tmp_path_factory.mktemp("precision") / "model"
    shutil.copytree(SHIPPED, folder)
    pairs = []
    for seed in (1, 2):
        map_points, scan_points, truth = synthetic_pair(seed=seed)
        pairs.append((CloudPair(f"synthetic_pair(seed={seed})", map_points, scan_points), truth))
    criteria = PrecisionCriteria(max_rel=MAX_REL, min_speedup=0.0, repeats=1, threads=2)
    record = add_precision(folder, "int8", [pairs[0][0]], [pairs[1][0]], criteria, force=True)
    return folder, record, pairs[1]


def test_int8_blocks_are_listed_hashed_and_within_the_parity_bound(int8_model):
    folder, record, _ = int8_model
    manifest = load_model_dir(folder)
    graphs = manifest.precision_graphs("int8")
    kept = sorted(name for name, block in record["blocks"].items() if block["kept"])
    assert sorted(graphs) == kept
    # the attention's MatMuls quantise well (measured 0.3-0.6% off); the KPConv encoders do not
    # (28-120% off): they keep float32
    assert {"attention", "query_attention"} <= set(kept)
    assert not {"encoder_0", "encoder_1", "encoder_2"} & set(kept)
    for name in kept:
        block = record["blocks"][name]
        measured = block["variants"][block["variant"]]
        assert 0.0 < measured["max_rel"] <= MAX_REL
        assert graphs[name]["sha256"] == sha256_file(folder / graphs[name]["file"])
        assert manifest.graph_path(name, "int8") == folder.resolve() / f"{name}.int8.onnx"
        assert manifest.graph_path(name) == folder.resolve() / f"{name}.onnx"
    for name in set(manifest.graphs) - set(kept):
        assert manifest.graph_path(name, "int8") == manifest.graph_path(name)
    assert manifest.fingerprint("int8") != manifest.fingerprint()
    # the float32 graphs and the calibration are untouched
    original = load_model_dir(SHIPPED)
    assert {n: g.sha256 for n, g in manifest.graphs.items()} == \
        {n: g.sha256 for n, g in original.graphs.items()}
    assert manifest.calibration_file == original.calibration_file


def test_int8_pipeline_registers_the_check_pair_like_float32(int8_model):
    folder, record, (pair, truth) = int8_model
    answers = {}
    for precision in ("float32", "int8"):
        registrar = Registrar(folder, threads=2, precision=precision)
        assert registrar.blocks.precision == precision
        answers[precision] = registrar.register(pair.map_points, pair.scan_points)
    base, quantised = answers["float32"], answers["int8"]
    assert base.registered and quantised.registered
    delta = np.linalg.inv(base.transformation) @ quantised.transformation
    assert np.linalg.norm(delta[:3, 3]) < PIPELINE_TRANSLATION_M
    assert rotation_error_deg(base.transformation[:3, :3],
                              quantised.transformation[:3, :3]) < PIPELINE_ROTATION_DEG
    # and both are right: the simulated truth within 0.5 m / 1 degree
    for answer in (base, quantised):
        assert np.linalg.norm(answer.transformation[:3, 3] - truth[:3, 3]) < 0.5
        assert rotation_error_deg(answer.transformation[:3, :3], truth[:3, :3]) < 1.0
    (row,) = record["pipeline"]
    assert row["float32_registered"] and row["int8_registered"]
    assert row["translation_m"] < PIPELINE_TRANSLATION_M


def test_a_changed_int8_graph_is_refused_by_its_hash(int8_model, tmp_path):
    folder, _, _ = int8_model
    copy = tmp_path / "model"
    shutil.copytree(folder, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    name, entry = next(iter(manifest["precisions"]["int8"]["graphs"].items()))
    with open(copy / entry["file"], "ab") as handle:
        handle.write(b"\0")
    with pytest.raises(UppnetError, match=f"sha256 of int8 graph '{name}' does not match"):
        load_model_dir(copy)


def test_missing_precision_unknown_provider_and_existing_precision_are_one_line_errors(
        int8_model, tmp_path):
    folder, _, _ = int8_model
    with pytest.raises(UppnetError, match="model has no fp16 graphs"):
        OnnxSessions(load_model_dir(folder), threads=1, precision="fp16")
    with pytest.raises(UppnetError, match="execution provider 'no-such' is not installed"):
        OnnxSessions(load_model_dir(folder), threads=1, provider="no-such")
    sessions = OnnxSessions(load_model_dir(folder), threads=1, provider="cpu")
    assert sessions.providers == ("CPUExecutionProvider",)
    before = (folder / "manifest.json").read_bytes()
    export = subprocess.run([sys.executable, "-m", "uppnet_export.cli", str(folder),
                             "--precision", "int8"], capture_output=True, text=True)
    assert export.returncode == 2
    assert "model already has int8 graphs (pass --force to replace them)" in export.stderr
    assert "Traceback" not in export.stderr and (folder / "manifest.json").read_bytes() == before
    infer = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(REPO / "examples" /
                            "map.ply"), str(REPO / "examples" / "scan.bin"), "--model",
                            str(SHIPPED), "--precision", "fp16"], capture_output=True, text=True)
    assert infer.returncode == 2 and "Traceback" not in infer.stderr
    assert infer.stderr.strip().endswith("model has no fp16 graphs (make them with uppnet-export "
                                         "--precision fp16 MODEL_DIR)")
