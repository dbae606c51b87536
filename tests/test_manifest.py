"""Model folders: the manifest parser, the ONNX session runner, and `uppnet-infer` on bad folders.

Torch-free. The fixture model is a one-node ONNX graph (Gather of points by int64 indices) built
with onnx.helper, so these tests need no exported UPPNet.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import (
    FORMAT_VERSION,
    MANIFEST_NAME,
    GraphSpec,
    Manifest,
    TensorSpec,
    load_model_dir,
    sha256_file,
)
from uppnet_runtime.onnx_blocks import OnnxSessions, session_options

REPO = Path(__file__).resolve().parents[1]
GRAPH_NAME = "gather"


def write_gather_graph(path: Path) -> None:
    """out[i] = points[index[i]]: points (n, 3) float32, index (m,) int64 -> out (m, 3)."""
    node = helper.make_node("Gather", ["points", "index"], ["gathered"], axis=0)
    graph = helper.make_graph(
        [node], "gather",
        [helper.make_tensor_value_info("points", TensorProto.FLOAT, ["n", 3]),
         helper.make_tensor_value_info("index", TensorProto.INT64, ["m"])],
        [helper.make_tensor_value_info("gathered", TensorProto.FLOAT, ["m", 3])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def make_model_dir(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    graph_file = folder / f"{GRAPH_NAME}.onnx"
    write_gather_graph(graph_file)
    spec = GraphSpec(file=graph_file.name, sha256=sha256_file(graph_file),
                     inputs=(TensorSpec("points", "float32", ("n", 3)),
                             TensorSpec("index", "int64", ("m",))),
                     outputs=(TensorSpec("gathered", "float32", ("m", 3)),))
    manifest = Manifest(format_version=FORMAT_VERSION, config=ModelConfig(),
                        graphs={GRAPH_NAME: spec}, constants={"super_slack": 1.25}, opset=17,
                        torch_version="none", parity={}, created="2024-01-01T00:00:00Z",
                        checkpoint={"file": "none", "sha256": "0" * 64})
    manifest.save(folder)
    return folder


def edit_manifest(folder: Path, change) -> None:
    path = folder / MANIFEST_NAME
    values = json.loads(path.read_text())
    change(values)
    path.write_text(json.dumps(values))


@pytest.fixture
def model_dir(tmp_path: Path) -> Path:
    return make_model_dir(tmp_path / "model")


# --- the good folder -------------------------------------------------------------------------
def test_good_folder_round_trips_and_runs(model_dir: Path):
    manifest = load_model_dir(model_dir)
    assert manifest.format_version == FORMAT_VERSION == 2
    assert manifest.config == ModelConfig()
    assert manifest.constant("super_slack") == 1.25
    assert manifest.graphs[GRAPH_NAME].inputs[1] == TensorSpec("index", "int64", ("m",))
    assert manifest.graph_path(GRAPH_NAME) == (model_dir / "gather.onnx").resolve()

    sessions = OnnxSessions(manifest, threads=1)
    points = np.arange(12, dtype=np.float32).reshape(4, 3)
    index = np.array([3, 0, 3], dtype=np.int32)  # int32 indices are converted to int64
    (gathered,) = sessions.run(GRAPH_NAME, {"points": points, "index": index})
    np.testing.assert_array_equal(gathered, points[[3, 0, 3]])


def test_session_options_pin_threads_and_do_not_spin():
    options = session_options(2)
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (2, 1)
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert options.enable_cpu_mem_arena is False
    with pytest.raises(UppnetError, match="threads must be an integer >= 1"):
        session_options(0)


def test_runner_refuses_bad_inputs(model_dir: Path):
    sessions = OnnxSessions(load_model_dir(model_dir), threads=1)
    points = np.zeros((4, 3), dtype=np.float32)
    with pytest.raises(UppnetError, match="takes inputs"):
        sessions.run(GRAPH_NAME, {"points": points})
    with pytest.raises(UppnetError, match=r"expected \['n', 3\]"):
        sessions.run(GRAPH_NAME, {"points": np.zeros((4, 2), np.float32),
                                  "index": np.zeros(2, np.int64)})
    with pytest.raises(UppnetError, match="is float64, expected int64"):
        sessions.run(GRAPH_NAME, {"points": points, "index": np.zeros(2)})
    with pytest.raises(UppnetError, match="has no graph 'other'"):
        sessions.run("other", {})


def test_fingerprint_follows_graph_hashes(model_dir: Path):
    first = load_model_dir(model_dir).fingerprint()
    edit_manifest(model_dir, lambda v: v["constants"].update(super_slack=2.0))
    assert load_model_dir(model_dir).fingerprint() != first


# --- bad folders: each case edits a good folder; the expected message part ----------------------
def _missing_folder(folder: Path) -> None:
    for path in folder.iterdir():
        path.unlink()
    folder.rmdir()


def _missing_manifest(folder: Path) -> None:
    (folder / MANIFEST_NAME).unlink()


def _invalid_json(folder: Path) -> None:
    (folder / MANIFEST_NAME).write_text('{"format_version": 1, "config": ')


def _format_three(folder: Path) -> None:
    edit_manifest(folder, lambda v: v.update(format_version=3))


def _missing_onnx(folder: Path) -> None:
    (folder / "gather.onnx").unlink()


def _hash_mismatch(folder: Path) -> None:
    path = folder / "gather.onnx"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))


def _unknown_config_key(folder: Path) -> None:
    edit_manifest(folder, lambda v: v["config"]["network"].update(kernel_size_typo=3))


def _corrupt_onnx_rehashed(folder: Path) -> None:
    """Garbage bytes whose hash the manifest records: only onnxruntime can tell."""
    path = folder / "gather.onnx"
    path.write_bytes(b"this is not an onnx graph" * 8)
    edit_manifest(folder, lambda v: v["graphs"][GRAPH_NAME].update(sha256=sha256_file(path)))


BAD_FOLDERS = {
    "missing_folder": (_missing_folder, "model folder not found"),
    "missing_manifest": (_missing_manifest, "manifest.json not found"),
    "invalid_json": (_invalid_json, "manifest is not valid JSON"),
    "format_three": (_format_three,
                     "model manifest format 3 is not supported by this runtime (expects 2)"),
    "missing_onnx": (_missing_onnx, "graph 'gather' file is missing"),
    "hash_mismatch": (_hash_mismatch, "sha256 of graph 'gather' does not match the manifest"),
    "unknown_config_key": (_unknown_config_key, "unknown config keys ['network.kernel_size_typo']"),
    "corrupt_onnx": (_corrupt_onnx_rehashed, "onnxruntime cannot load graph 'gather'"),
}


def _load(folder: Path) -> None:
    OnnxSessions(load_model_dir(folder), threads=1)


@pytest.mark.parametrize("case", sorted(BAD_FOLDERS))
def test_bad_folder_is_one_line_error_naming_the_file(model_dir: Path, case: str):
    damage, expected = BAD_FOLDERS[case]
    damage(model_dir)
    with pytest.raises(UppnetError) as info:
        _load(model_dir)
    message = str(info.value)
    assert expected in message
    assert "\n" not in message
    assert str(model_dir) in message  # names the folder or the file in it
    if case in ("missing_onnx", "hash_mismatch", "corrupt_onnx"):
        assert message.startswith(str((model_dir / "gather.onnx").resolve()))


def test_manifest_entries_are_checked(model_dir: Path):
    edit_manifest(model_dir, lambda v: v["graphs"][GRAPH_NAME].update(file="../gather.onnx"))
    with pytest.raises(UppnetError, match="must be a plain file name"):
        load_model_dir(model_dir)
    make_model_dir(model_dir)
    edit_manifest(model_dir, lambda v: v["graphs"][GRAPH_NAME]["inputs"][0].update(dtype="f16"))
    with pytest.raises(UppnetError, match="has dtype 'f16'"):
        load_model_dir(model_dir)
    make_model_dir(model_dir)
    edit_manifest(model_dir, lambda v: v.pop("constants"))
    with pytest.raises(UppnetError, match=r"manifest lacks \['constants'\]"):
        load_model_dir(model_dir)


# --- uppnet-infer on the bad folders: exit 2, one line, no traceback, torch never imported ------
def run_infer(args: list[str], env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", *args], env=env,
                          capture_output=True, text=True, timeout=120, cwd=REPO)


def test_infer_exits_2_with_one_line_for_each_bad_folder(tmp_path: Path, torch_free_env):
    rng = np.random.default_rng(0)
    map_file, scan_file = tmp_path / "map.npy", tmp_path / "scan.npy"
    np.save(map_file, rng.uniform(-20, 20, (500, 3)).astype(np.float32))
    np.save(scan_file, rng.uniform(-5, 5, (100, 3)).astype(np.float32))
    env = torch_free_env
    for case in sorted(BAD_FOLDERS):
        damage, expected = BAD_FOLDERS[case]
        folder = make_model_dir(tmp_path / f"model_{case}")
        damage(folder)
        result = run_infer([str(map_file), str(scan_file), "--model", str(folder),
                            "--threads", "1"], env)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2, (case, result.stderr)
        assert len(lines) == 1 and lines[0].startswith("error: "), (case, result.stderr)
        assert expected in lines[0], (case, lines[0])
        assert "Traceback" not in result.stderr


def test_format_one_flat_config_is_converted(model_dir: Path):
    """A format-1 manifest (one flat config record, training keys included) loads as format 2
    with the same values; an unknown flat key is still refused."""
    changed = ModelConfig().replace(voxel=0.5, super_topk=8, min_inliers=12)
    flat = {key: value for section in changed.to_dict().values() for key, value in section.items()}
    flat.update(train_submaps=3, lambda_g=1.0)
    edit_manifest(model_dir, lambda v: v.update(format_version=1, config=flat))
    manifest = load_model_dir(model_dir)
    assert manifest.format_version == 2 and manifest.config == changed
    edit_manifest(model_dir, lambda v: v["config"].update(voxel_typo=1.0))
    with pytest.raises(UppnetError, match=r"unknown config keys \['voxel_typo'\]"):
        load_model_dir(model_dir)


def test_a_folder_without_the_query_attention_graph_asks_for_a_new_export(model_dir: Path):
    """An export made before the attention was split in two lacks ``query_attention``: the
    runtime names the missing graphs and says to export the checkpoint again."""
    from uppnet_runtime.onnx_blocks import OnnxBlocks

    edit_manifest(model_dir, lambda v: v["constants"].update(point_slack=1.0))
    with pytest.raises(UppnetError, match=r"lacks the graphs \[.*'query_attention'.*\].*"
                                          r"export its checkpoint again"):
        OnnxBlocks(load_model_dir(model_dir), threads=1)
