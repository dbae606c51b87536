"""uppnet-bench indoor: the indoor protocol on rows (RMSE, RR, IR, FMR), the table, and the
subcommand end to end on a tiny room written by the test (no data/ folder needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from uppnet.bench.evaluate import BenchPair
from uppnet.bench.indoor import (IndoorPair, IndoorScorer, consecutive_fragments, indoor_table,
                                 markdown_indoor, score_indoor, set_name,
                                 summarize_indoor_rows)
from uppnet.bench.method_types import MethodResult
from uppnet_runtime.se3 import invert_transform, make_transform, transform_points

ROOM = (4.0, 3.0, 2.5)  # metres: floor x, y and ceiling height of the fixture's room


def room_cloud(count: int = 600, seed: int = 0) -> np.ndarray:
    """(count, 3) float32 points on a room's floor, four walls and a 1 x 0.6 x 0.75 m table."""
    rng = np.random.default_rng(seed)
    width, depth, height = ROOM
    share = count // 6
    u = rng.uniform(size=(count, 2))
    floor = np.column_stack([u[:share, 0] * width, u[:share, 1] * depth, np.zeros(share)])
    walls = []
    for k, (fixed_axis, value) in enumerate([(0, 0.0), (0, width), (1, 0.0), (1, depth)]):
        part = u[share * (k + 1):share * (k + 2)]
        free = depth if fixed_axis == 0 else width
        wall = np.zeros((len(part), 3))
        wall[:, fixed_axis] = value
        wall[:, 1 - fixed_axis] = part[:, 0] * free
        wall[:, 2] = part[:, 1] * height
        walls.append(wall)
    rest = u[share * 5:]
    table = np.column_stack([1.5 + rest[:, 0], 1.0 + 0.6 * rest[:, 1], np.full(len(rest), 0.75)])
    return np.vstack([floor, *walls, table]).astype(np.float32)


def _rotation(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    angle = np.deg2rad(angle_deg)
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


# the query's pose in the map: turned about a tilted axis (a handheld camera), moved 1.2 m
TRUTH = make_transform(_rotation([0.3, -0.5, 1.0], 65.0), np.array([1.2, 0.4, 1.1]))


@pytest.fixture(scope="module")
def room_pair():
    """(map (N, 3), query (M, 3) in its own frame, T with map ~= T @ query)."""
    map_points = room_cloud()
    query = transform_points(invert_transform(TRUTH), map_points[::2].astype(np.float64))
    return map_points, query.astype(np.float32), TRUTH


def _pair(T: np.ndarray, information: np.ndarray | None = None) -> IndoorPair:
    return IndoorPair(pair_id="room/000001@room.npy", index="rooms/pairs.jsonl",
                      load_map=room_cloud, load_query=room_cloud, T=T, map_key="room",
                      information=information)


def _scored(result: MethodResult, pair_points, information=None) -> dict:
    map_points, query, truth = pair_points
    row = {"registered": False}
    IndoorScorer()(row, result, _pair(truth, information), map_points, query)
    return row


def test_true_transform_scores_zero_rmse_and_registers(room_pair):
    row = _scored(MethodResult(TRUTH.copy()), room_pair)
    assert row["rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert row["registered"] is True
    assert row["rmse_source"] == "gt correspondences" and row["num_gt_correspondences"] == 300
    assert row["inlier_ratio"] is None  # no correspondences given: no IR


def test_pose_half_a_metre_off_is_not_registered(room_pair):
    off = make_transform(np.eye(3), np.array([0.0, 0.5, 0.0])) @ TRUTH
    row = _scored(MethodResult(off), room_pair)
    assert row["rmse_m"] == pytest.approx(0.5, abs=1e-9)  # a pure shift moves every point 0.5 m
    assert row["registered"] is False
    assert row["registered_re_te"] is False  # the row's earlier flag is kept beside it


def test_gt_info_gives_the_rmse_when_the_pair_has_one(room_pair):
    from uppnet_runtime.metrics_indoor import information_matrix

    map_points, query, truth = room_pair
    off = make_transform(np.eye(3), np.array([0.1, 0.0, 0.0])) @ truth
    row = _scored(MethodResult(off), room_pair, information_matrix(query[:50]))
    assert row["rmse_source"] == "gt.info" and row["num_gt_correspondences"] is None
    assert row["rmse_m"] > 0 and row["registered"] is True


def test_inlier_ratio_counts_given_correspondences(room_pair):
    map_points, query, truth = room_pair
    src = query[:10].astype(np.float64)
    dst = transform_points(truth, src)
    dst[3:] += np.array([0.0, 0.0, 0.5])  # 7 of 10 matches 0.5 m off, 3 exact
    metrics = score_indoor(MethodResult(truth, (src, dst)), truth, gt_points=src)
    assert metrics.inlier_ratio == pytest.approx(3 / 10)
    dst[:3] += np.array([0.09, 0.0, 0.0])  # still within 0.1 m
    dst[:1] += np.array([0.02, 0.0, 0.0])  # 0.11 m: out
    metrics = score_indoor(MethodResult(truth, (src, dst)), truth, gt_points=src)
    assert metrics.inlier_ratio == pytest.approx(2 / 10)


def _row(method, index, registered, ratio, sequence="s", consecutive=None, error=None):
    return {"method": method, "index": index, "pair_id": f"{sequence}/{len(index)}",
            "set": "3DMatch-style" if consecutive is not None else "ScanNet-style",
            "sequence": sequence, "registered": registered, "inlier_ratio": ratio,
            "rmse_m": 0.01 if registered else 1.0, "re_deg": 1.0, "te_m": 0.01,
            "consecutive": consecutive, "accepted": True,
            "error": error, "latency_cold_s": 2.0, "latency_cached_s": None, "peak_rss_mb": 100.0}


def test_ir_and_fmr_are_hand_counts_and_missing_correspondences_count_zero():
    rows = [_row("m", "a", True, 0.30), _row("m", "a", False, 0.04),
            _row("m", "a", False, None, error="RuntimeError: x")]
    summary = summarize_indoor_rows(rows)
    assert summary["rr"] == pytest.approx(1 / 3) and summary["num_registered"] == 1
    assert summary["ir"] == pytest.approx((0.30 + 0.04 + 0.0) / 3)
    assert summary["fmr"] == pytest.approx(1 / 3)  # only 0.30 exceeds 5 %
    assert summary["num_with_correspondences"] == 2 and summary["num_errors"] == 1
    none = summarize_indoor_rows([_row("bev", "a", True, None), _row("bev", "a", False, None)])
    assert none["ir"] is None and none["fmr"] is None and none["rr"] == pytest.approx(0.5)


def test_table_rows_order_and_markdown():
    rows = [_row("fgr", "scan", True, 0.2), _row("uppnet", "scan", False, None),
            _row("fgr", "frag", True, 0.1, consecutive=True),
            _row("fgr", "frag", False, 0.1, sequence="t", consecutive=False)]
    rows[3]["pair_id"] = "t/2"
    table = indoor_table(rows, ["scan", "frag"], ["fgr", "uppnet"])
    assert [(r["index"], r["method"], r["num_pairs"]) for r in table] == [
        ("scan", "fgr", 1), ("scan", "uppnet", 1), ("frag", "fgr", 2)]
    assert table[0]["num_non_consecutive"] is None  # a frame-vs-scene set has no fragments
    assert table[2]["num_non_consecutive"] == 1 and table[2]["rr_non_consecutive"] == 0.0
    lines = markdown_indoor(table).strip().splitlines()
    assert len(lines) == 2 + 3
    assert lines[3].split(" | ")[5:7] == ["-", "-"]  # uppnet gave no correspondences: IR, FMR
    assert "| 3DMatch-style (`frag`) | fgr | 2 | 50.0% | 0.0% (1) | 10.0% | 100.0% |" in lines[4]


def test_set_names_and_consecutive_fragments():
    assert set_name({"kind": "scannet"}, Path("x/pairs.jsonl")) == "ScanNet-style"
    assert set_name({"kind": "3dlomatch"}, Path("x/pairs.jsonl")) == "3DLoMatch-style"
    assert set_name({"benchmark": "3DLoMatch", "dataset": "3dmatch"}, Path("p")) == "3DLoMatch"
    assert set_name({}, Path("rooms/pairs.jsonl")) == "rooms"
    assert consecutive_fragments({"map_fragment": 2, "query_fragment": 3}) is True
    assert consecutive_fragments({"map_fragment": 1, "query_fragment": 3}) is False
    assert consecutive_fragments({"consecutive": False, "map_fragment": 2, "query_fragment": 3}) is False
    assert consecutive_fragments({"kind": "scannet"}) is None


def test_classical_lengths_scale_with_the_indoor_voxel():
    from uppnet.bench.classical import build
    from uppnet.bench.indoor import scale_classical_lengths

    method = build("fgr_icp")
    scale_classical_lengths(method, 0.05)
    assert method.features.voxel == 0.05
    assert method.features.normal_radius == pytest.approx(0.125)
    assert method.features.fpfh_radius == pytest.approx(0.25)
    assert method.ransac.max_correspondence_distance == pytest.approx(0.075)
    assert method.fgr.maximum_correspondence_distance == pytest.approx(0.075)
    assert method.icp_params.distances == pytest.approx((0.15, 0.075, 0.0375))


def _write_index(folder: Path, room_pair) -> Path:
    """A one-pair index in data/indoor-scannet's jsonl format (paths relative to the index)."""
    map_points, query, truth = room_pair
    (folder / "maps").mkdir(parents=True)
    (folder / "queries").mkdir()
    np.save(folder / "maps" / "room_000.npy", map_points)
    np.save(folder / "queries" / "room_000_000010.npy", query)
    line = {"map": "maps/room_000.npy", "query": "queries/room_000_000010.npy",
            "T": truth.tolist(), "rho_s": 2.0, "rho_p": 2.0, "overlap": 1.0,
            "sequence": "room_000", "query_frame": 10, "map_frames": [0, 1], "range": 2, "hop": 1,
            "kind": "scannet", "style": "test", "split": "test"}
    index = folder / "pairs.jsonl"
    index.write_text(json.dumps(line) + "\n")
    return index


def test_subcommand_end_to_end_and_resume(tmp_path, room_pair, capsys):
    from uppnet.bench.cli import main

    index = _write_index(tmp_path / "rooms", room_pair)
    out = tmp_path / "out"
    argv = ["indoor", "--index", str(index), "--methods", "fpfh_ransac", "--voxel", "0.2",
            "--param", "fpfh_ransac.max_iteration=2000", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    document = json.loads((out / "indoor.json").read_text())
    assert [(r["set"], r["method"], r["num_pairs"]) for r in document["table"]] == [
        ("ScanNet-style", "fpfh_ransac", 1)]
    assert document["git_commit"] is None or len(document["git_commit"]) >= 40
    assert document["settings"]["methods"]["fpfh_ransac"]["FeatureParams"]["voxel"] == 0.2
    row = json.loads((out / "pairs.jsonl").read_text().splitlines()[0])
    assert row["rmse_source"] == "gt correspondences" and row["rmse_m"] >= 0
    assert row["inlier_ratio"] is not None and row["peak_rss_mb"] > 0
    assert "fpfh_ransac" in (out / "indoor.md").read_text()
    assert main(argv) == 0  # resumed: nothing new to run, the same table
    assert len((out / "pairs.jsonl").read_text().splitlines()) == 1
    capsys.readouterr()
    assert main([*argv[:6], "0.1", *argv[7:]]) == 2  # another voxel into the same --out
    assert "other parameters" in capsys.readouterr().err


def test_missing_index_is_a_one_line_error(tmp_path, capsys):
    from uppnet.bench.cli import main

    code = main(["indoor", "--index", str(tmp_path / "none.jsonl"), "--methods", "fpfh_ransac",
                 "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].startswith("error: ") and "none.jsonl" in err
    assert "Traceback" not in err


def test_torch_row_without_checkpoint_is_skipped(tmp_path, room_pair, capsys):
    from uppnet.bench.cli import main

    index = _write_index(tmp_path / "rooms", room_pair)
    code = main(["indoor", "--index", str(index), "--methods", "uppnet_torch_learned",
                 "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err
    assert "skipping uppnet_torch_learned" in err and "error: no method can run" in err


def test_the_simulated_sets_are_labelled(tmp_path):
    from uppnet.bench.indoor import DEFAULT_SETS, indoor_pairs
    from uppnet.bench.locations import data_candidates

    found = [next((c for c in data_candidates(s) if c.is_file()), None) for s in DEFAULT_SETS]
    if any(path is None for path in found):
        pytest.skip("the simulated indoor test sets are not on this machine (data/)")
    scannet, match, lomatch = (indoor_pairs(path) for path in found)
    assert {p.labels["set"] for p in scannet} == {"ScanNet-style"}
    assert {p.labels["consecutive"] for p in scannet} == {None}
    assert {p.labels["set"] for p in match} == {"3DMatch-style"}
    assert {p.labels["set"] for p in lomatch} == {"3DLoMatch-style"}
    # every 3DLoMatch-style pair is a fragment pair; a low-overlap pair may still be consecutive
    assert None not in {p.labels["consecutive"] for p in lomatch}
    assert sum(not p.labels["consecutive"] for p in lomatch) > len(lomatch) / 2
    assert all(isinstance(p, BenchPair) and p.information is None for p in match)


REPO = Path(__file__).resolve().parents[1]
INDOOR_CONFIG = REPO / "configs" / "train_indoor.toml"
OUTDOOR_WEIGHTS = REPO / "models" / "uppnet-default.pt"


def test_outdoor_row_is_the_outdoor_weights_at_the_indoor_voxel():
    """uppnet_torch_learned_outdoor: the indoor config's [model] (voxel 0.05 m), every learned
    tensor the shipped outdoor checkpoint's, the KPConv kernel lengths those of the indoor voxel."""
    if not (INDOOR_CONFIG.is_file() and OUTDOOR_WEIGHTS.is_file()):
        pytest.skip("configs/train_indoor.toml or models/uppnet-default.pt not in this checkout")
    torch = pytest.importorskip("torch")
    from uppnet.bench.indoor import DEFAULT_METHODS, INDOOR_METHODS, IndoorSources
    from uppnet.checkpoint import _LENGTH_BUFFERS, checkpoint_model_config, load_checkpoint
    from uppnet.model import UPPNet
    from uppnet.train_config import load_train_config

    assert "uppnet_torch_learned_outdoor" in INDOOR_METHODS
    assert "uppnet_torch_learned_outdoor" not in DEFAULT_METHODS  # the default table is as it was
    build = INDOOR_METHODS["uppnet_torch_learned_outdoor"][0]
    method = build(IndoorSources(checkpoint=None, indoor_config=INDOOR_CONFIG))
    indoor = load_train_config(INDOOR_CONFIG)
    payload = load_checkpoint(OUTDOOR_WEIGHTS)
    outdoor_voxel = checkpoint_model_config(payload, OUTDOOR_WEIGHTS).geometry.voxel
    assert method.name == "uppnet_torch_learned_outdoor"
    assert method.config == indoor.model and method.config.geometry.voxel == 0.05 != outdoor_voxel
    assert not method.model.training

    state, outdoor = method.model.state_dict(), payload["model"]
    fresh = UPPNet(indoor.model).state_dict()  # this voxel's kernel lengths
    assert set(state) == set(outdoor)
    lengths = [n for n in state if n.rsplit(".", 1)[-1] in _LENGTH_BUFFERS]
    assert lengths and len(lengths) < len(state)
    for name in state:
        expected = fresh[name] if name in lengths else outdoor[name]
        assert torch.equal(state[name], expected), name
    kernel = lengths[0]
    assert not torch.allclose(state[kernel], outdoor[kernel])  # outdoors: 20 times as long

    params = method.params
    assert Path(params["weights"]).resolve() == OUTDOOR_WEIGHTS.resolve()
    assert Path(params["train_config"]).resolve() == INDOOR_CONFIG.resolve()
    assert params["voxel"] == 0.05 and params["config"]["geometry"]["voxel"] == 0.05
    assert "checkpoint" not in params  # not the indoor WIP weights


def test_outdoor_row_without_its_config_or_weights_is_unavailable(tmp_path, room_pair, capsys):
    from uppnet.bench.cli import main
    from uppnet.bench.indoor import TorchLearnedProposalMethod
    from uppnet.bench.method_types import MethodUnavailable

    index = _write_index(tmp_path / "rooms", room_pair)
    code = main(["indoor", "--index", str(index), "--methods", "uppnet_torch_learned_outdoor",
                 "--indoor-config", str(tmp_path / "none.toml"), "--out", str(tmp_path / "out")])
    assert code == 2
    err = capsys.readouterr().err
    assert "skipping uppnet_torch_learned_outdoor" in err and "training config not found" in err
    assert "none.toml" in err and "--indoor-config" in err and "error: no method can run" in err
    empty = tmp_path / "empty.toml"
    empty.write_text("steps = 1\n")
    with pytest.raises(MethodUnavailable, match="names no init_weights"):
        TorchLearnedProposalMethod.from_outdoor_at_config(empty)
    missing = tmp_path / "missing.toml"
    missing.write_text('init_weights = "gone.pt"\n')
    with pytest.raises(MethodUnavailable, match="gone.pt"):
        TorchLearnedProposalMethod.from_outdoor_at_config(missing)
