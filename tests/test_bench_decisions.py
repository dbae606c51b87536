"""uppnet-bench decisions: negatives, false accepts, accepted-and-right, score curves (AUC-PR,
ECE), proposal recall and the tilt of the real queries."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from uppnet.bench.evaluate import (BenchPair, ResultStore, evaluate_pair, pairs_from_index,
                                   run_benchmark, score_curves, summarize_rows)
from uppnet.bench.method_types import AcceptanceParams, MethodResult
from uppnet.bench.proposal import ProposalRanking, proposal_ranks, recall_at, submap_overlaps
from uppnet.bench.scores import average_precision, precision_recall, reliability
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.local_frame import LocalFrame
from uppnet_runtime.se3 import make_transform, rotation_about_z, transform_points
from uppnet_runtime.submaps import Submaps

UP = np.array([0.0, 0.0, 1.0])


def _row(pair, registered, accepted, negative=False, score=None, method="m"):
    return {"method": method, "index": "idx", "pair_id": pair, "range": 300, "hop": 10,
            "negative": negative, "registered": registered, "accepted": accepted, "score": score,
            "re_deg": 1.0 if registered else 20.0, "te_m": 0.5 if registered else 9.0,
            "inlier_ratio": None, "rho_s": 2.0, "rho_p": 3.0, "latency_cold_s": 1.0,
            "latency_cached_s": None, "timings": {}, "peak_rss_mb": 100.0, "error": None,
            "acceptance_rule": "fitness > 0"}


# --------------------------------------------------------------------------------------------
# false accepts, accepted and right
# --------------------------------------------------------------------------------------------

def test_false_accept_rate_and_accepted_and_right():
    rows = [_row("p0", True, True), _row("p1", True, False),    # right; right but declined
            _row("p2", False, True), _row("p3", False, False),  # wrong accepted; wrong declined
            _row("n0", False, True, negative=True), _row("n1", False, False, negative=True),
            _row("n2", False, False, negative=True), _row("n3", False, True, negative=True),
            _row("n4", False, False, negative=True)]
    summary = summarize_rows(rows)
    assert summary["num_positives"] == 4 and summary["num_negatives"] == 5
    assert summary["rr"] == pytest.approx(0.5)          # a right pose counts whatever the decision
    assert summary["ar"] == pytest.approx(0.25)         # only p0: accepted and right
    assert summary["num_false_accepts"] == 2
    assert summary["fa_rate"] == pytest.approx(0.4)     # n0 and n3 of five negatives
    assert summary["re_deg"] == pytest.approx(1.0)      # over right poses of positives only
    assert summary["acceptance_rule"] == "fitness > 0"


def test_rows_without_a_recorded_decision():
    old_onnx = {**_row("p0", True, None), "extra": {"registered_flag": False}}
    old_classical = {**_row("p1", True, None), "extra": {}}
    old_classical.pop("accepted")
    summary = summarize_rows([old_onnx, old_classical])
    assert summary["rr"] == 1.0 and summary["ar"] == 0.5   # the flag declines, no rule accepts


def test_summary_of_only_negatives_or_only_positives():
    negatives = summarize_rows([_row("n0", False, True, negative=True),
                                _row("n1", False, False, negative=True)])
    assert negatives["rr"] is None and negatives["ar"] is None
    assert negatives["fa_rate"] == pytest.approx(0.5)
    positives = summarize_rows([_row("p0", True, True)])
    assert positives["fa_rate"] is None and positives["ar"] == 1.0


def test_acceptance_rule_of_classical_methods():
    rule = AcceptanceParams()
    assert not rule.accepts(0.0) and rule.accepts(0.01) and rule.rule() == "fitness > 0"
    assert not AcceptanceParams(min_fitness=0.5).accepts(0.5)


# --------------------------------------------------------------------------------------------
# precision-recall and calibration
# --------------------------------------------------------------------------------------------

def test_precision_recall_and_average_precision_exact():
    scores = [0.9, 0.8, 0.7, 0.6, 0.5]
    labels = [True, False, True, False, False]
    curve = precision_recall(scores, labels)
    assert curve["thresholds"] == [0.9, 0.8, 0.7, 0.6, 0.5]
    assert curve["precision"] == pytest.approx([1.0, 0.5, 2 / 3, 0.5, 0.4])
    assert curve["recall"] == pytest.approx([0.5, 0.5, 1.0, 1.0, 1.0])
    assert average_precision(scores, labels) == pytest.approx(0.5 * 1.0 + 0.5 * 2 / 3)  # 5/6
    # tied scores are one threshold
    assert average_precision([0.9, 0.9, 0.5], [True, False, True]) == pytest.approx(0.25 + 1 / 3)
    assert average_precision([0.3, 0.2], [False, False]) is None


def test_reliability_bins_and_ece_exact():
    diagram = reliability([0.05, 0.15, 0.95, 0.95, 1.0], [False, True, True, False, True], bins=10)
    counts = [b["count"] for b in diagram["bins"]]
    assert counts == [1, 1, 0, 0, 0, 0, 0, 0, 0, 3]       # 1.0 falls into the last bin
    last = diagram["bins"][9]
    assert last["mean_score"] == pytest.approx((0.95 + 0.95 + 1.0) / 3)
    assert last["right"] == pytest.approx(2 / 3)
    assert diagram["bins"][2]["right"] is None
    # (1 * 0.05 + 1 * 0.85 + 3 * |2/3 - 0.9666...|) / 5
    assert diagram["ece"] == pytest.approx((0.05 + 0.85 + 3 * abs(2 / 3 - 2.9 / 3)) / 5)
    with pytest.raises(UppnetError, match=r"\[0, 1\]"):
        reliability([1.5], [True])


def test_score_curves_label_negatives_as_wrong_and_missing_scores_as_zero():
    rows = [_row("p0", True, True, score=0.9), _row("p1", False, True, score=0.8),
            _row("n0", False, True, negative=True, score=0.7),
            _row("p2", True, False, score=None),             # no score: counts as 0
            _row("x0", True, True, method="no_score")]       # a method without any score
    curves = score_curves(rows)
    assert set(curves) == {"m"}
    curve = curves["m"]
    assert curve["num_samples"] == 4 and curve["num_unscored"] == 1
    assert curve["num_right"] == 2 and curve["num_negatives"] == 1
    assert curve["ap"] == pytest.approx(0.5 * 1.0 + 0.5 * 0.5)   # p2 is found last, at score 0
    # bins: 0.0 -> [p2 right], 0.7 -> [n0 wrong], 0.8 -> [p1 wrong], 0.9 -> [p0 right]
    assert curve["ece"] == pytest.approx((1.0 + 0.7 + 0.8 + 0.1) / 4)
    assert summarize_rows([r for r in rows if r["method"] == "m"])["ap"] == pytest.approx(0.75)


# --------------------------------------------------------------------------------------------
# negative pairs in the index and the runner
# --------------------------------------------------------------------------------------------

def _write_index(folder):
    rng = np.random.default_rng(0)
    for name in ("map_a", "query_a", "clutter_000001", "clutter_000002"):
        np.save(folder / f"{name}.npy", rng.normal(size=(50, 3)).astype(np.float32))
    truth = make_transform(rotation_about_z(0.3), np.array([1.0, 2.0, 0.0]))
    common = {"rho_s": 2.0, "rho_p": 3.0, "map_frames": [0, 1], "range": 300, "hop": 10}
    lines = [{"map": "map_a.npy", "query": "query_a.npy", "T": truth.tolist(), "overlap": 0.5,
              "sequence": "08", "query_frame": 7, **common},
             {"map": "map_a.npy", "query": "clutter_000001.npy", "T": None, "negative": True,
              "kind": "clutter_points", "overlap": 0.0, "sequence": "clutter", "query_frame": -1,
              **common},
             {"map": "map_a.npy", "query": "clutter_000002.npy", "T": None, "negative": True,
              "kind": "clutter_boxes", "overlap": 0.0, "sequence": "clutter", "query_frame": -1,
              **common},
             {"map": "map_a.npy", "query": "clutter_000002.npy", "T": None, "negative": True,
              "kind": "clutter_boxes", "overlap": 0.0, "sequence": "clutter", "query_frame": -1,
              **common}]
    index = folder / "pairs.jsonl"
    index.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return index, truth


def test_negative_pairs_are_parsed(tmp_path):
    index, truth = _write_index(tmp_path)
    pairs = pairs_from_index(index)
    assert [p.negative for p in pairs] == [False, True, True, True]
    np.testing.assert_allclose(pairs[0].T, truth)
    assert all(p.T is None for p in pairs[1:])
    assert [p.labels.get("kind") for p in pairs] == [None, "clutter_points", "clutter_boxes",
                                                      "clutter_boxes"]
    ids = [p.pair_id for p in pairs]
    assert ids == ["08/000007@map_a.npy", "clutter/clutter_000001@map_a.npy",
                   "clutter/clutter_000002@map_a.npy", "clutter/clutter_000002@map_a.npy#4"]
    assert pairs[1].load_query().shape == (50, 3)
    with pytest.raises(UppnetError, match="negative"):
        BenchPair(pair_id="x", index="i", load_map=list, load_query=list, T=None, map_key="m")


class _Fixed:
    """Answers ``transformation`` with a fixed decision and score."""

    def __init__(self, name, transformation, accepted, score):
        self.name, self.params = name, {}
        self.transformation, self.accepted, self.score = transformation, accepted, score
        self.acceptance_rule, self.score_kind = "test rule", "fitness"

    def register(self, map_points, query_points, seed, sensor_origin=None):
        return MethodResult(self.transformation, None, {"solve": 0.0},
                            accepted=self.accepted, score=self.score)


def test_runner_records_decisions_on_negatives_and_positives(tmp_path):
    index, truth = _write_index(tmp_path)
    pairs = pairs_from_index(index)
    store = ResultStore(tmp_path / "out" / "pairs.jsonl")
    methods = [_Fixed("sure", truth, True, 0.9), _Fixed("ruleless", truth, None, None)]
    rows = run_benchmark(methods, pairs, store, progress=False)
    by = {(r["method"], r["pair_id"]): r for r in rows}
    negative = by[("sure", "clutter/clutter_000001@map_a.npy")]
    assert negative["negative"] and negative["accepted"] and not negative["registered"]
    assert negative["kind"] == "clutter_points" and negative["re_deg"] is None
    positive = by[("sure", "08/000007@map_a.npy")]
    assert positive["registered"] and positive["accepted"] and positive["score"] == 0.9
    assert positive["acceptance_rule"] == "test rule"
    assert by[("ruleless", "08/000007@map_a.npy")]["accepted"]   # no rule: accepted
    summary = summarize_rows([r for r in rows if r["method"] == "sure"])
    assert summary["fa_rate"] == 1.0 and summary["ar"] == 1.0 and summary["ap"] == pytest.approx(1 / 4)


def test_run_writes_score_plots_and_numbers(tmp_path, capsys):
    from uppnet.bench.cli import _write_outputs

    rows = [_row("p0", True, True, score=0.9), _row("p1", False, True, score=0.4),
            _row("n0", False, False, negative=True, score=0.1)]
    _write_outputs(tmp_path, rows, {"command": "test", "seed": 0, "threads": 1})
    for name in ("pr_curve.png", "reliability.png", "summary.json", "results.md"):
        assert (tmp_path / name).is_file()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["score_curves"]["m"]["ap"] == pytest.approx(1.0)
    assert summary["results"][0]["fa_rate"] == 0.0
    markdown = (tmp_path / "results.md").read_text()
    assert "## Decisions and scores" in markdown and "fitness > 0" in markdown
    assert "FA (%)" in capsys.readouterr().out


# --------------------------------------------------------------------------------------------
# proposal recall
# --------------------------------------------------------------------------------------------

def test_proposal_ranks_and_recall():
    distances = np.array([0.3, 0.1, 0.2, 0.4])           # ranking: 1, 2, 0, 3
    overlap = np.array([0.2, 0.5, 0.1, 0.8])             # best = submap 3 (rank 4)
    assert proposal_ranks(distances, overlap, 0.5) == (4, 1)   # submap 1 has 0.5 >= 0.4
    assert proposal_ranks(distances, np.zeros(4), 0.5) == (0, 0)
    assert recall_at([1, 4, 2, 0], (1, 3, 5)) == {1: pytest.approx(1 / 3), 3: pytest.approx(2 / 3),
                                                  5: 1.0}
    assert recall_at([0], (1,)) == {1: None}


def test_submap_overlaps_of_a_known_layout():
    # map: two groups of points at x = 0..9 (super point 0) and x = 20..29 (super point 1)
    xs = np.arange(10.0)
    map_points = np.concatenate([np.column_stack([xs, np.zeros(10), np.zeros(10)]),
                                 np.column_stack([xs + 20.0, np.zeros(10), np.zeros(10)])])
    assignment = np.repeat([0, 1], 10)
    members = np.array([[0, 2], [1, 2], [0, 1]])         # padded with M = 2
    submaps = Submaps(centers=np.zeros((3, 2)), half_size=5.0, members=members, mask=members < 2)
    # the query covers x = 5..9 of the first group only; it lies 100 m away in its own frame
    query_true = np.column_stack([np.arange(5.0, 10.0), np.zeros(5), np.zeros(5)])
    T = make_transform(np.eye(3), np.array([100.0, 0.0, 0.0]))
    ranking = ProposalRanking(
        distances=np.array([0.2, 0.1, 0.3]), submaps=submaps, proposed=np.array([1, 0]),
        map_points=map_points.astype(np.float32), map_assignment=assignment, num_super_points=2,
        query_points=(query_true - [100.0, 0.0, 0.0]).astype(np.float32),
        map_frame=LocalFrame(np.array([0.0, 0.0, 0.0]), np.eye(3)),
        query_frame=LocalFrame(np.zeros(3), np.eye(3)), voxel=1.0)
    overlap = submap_overlaps(ranking, T, radius=0.5)
    # submap 0: r_map 5/10, r_query 5/5; submap 1: nothing; submap 2: r_map 5/20, r_query 1
    np.testing.assert_allclose(overlap, [0.5, 0.0, 0.25])
    assert proposal_ranks(ranking.distances, overlap, 0.5) == (2, 2)


# --------------------------------------------------------------------------------------------
# tilt
# --------------------------------------------------------------------------------------------

def _angle_deg(a, b):
    return math.degrees(math.acos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b),
                                          -1.0, 1.0)))


@pytest.mark.parametrize("angle", [0.0, 10.0, 45.0, 90.0])
def test_tilt_rotation_tips_the_up_axis_by_the_angle(angle):
    from uppnet.bench.real import tilt_rotation
    from uppnet_runtime.local_frame import LevellingCriteria, largest_plane, plane_sample

    for heading in (0.0, 1.0, 4.0):
        rotation = tilt_rotation(angle, heading)
        assert _angle_deg(rotation @ UP, UP) == pytest.approx(angle, abs=1e-9)
    # a level ground with poles: its dominant plane's normal ends up that angle from up
    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(-20, 20, (3000, 2)), rng.normal(0.0, 0.01, 3000)])
    poles = np.column_stack([rng.uniform(-20, 20, (200, 2)), rng.uniform(0.5, 5.0, 200)])
    tipped = transform_points(make_transform(tilt_rotation(angle, 2.0) @ rotation_about_z(0.7),
                                             np.zeros(3)), np.vstack([ground, poles]))
    sample, rng = plane_sample(tipped, 1.0, LevellingCriteria())
    normal = largest_plane(sample, rng, 1.0, LevellingCriteria()).normal
    assert _angle_deg(normal, UP) == pytest.approx(angle, abs=0.5)


def test_tilted_real_pairs_have_the_angle_between_up_axes(kitti_excerpt):
    from uppnet.bench.real import tilted_pairs
    from uppnet.data.kitti import KittiSequence

    poses = KittiSequence(kitti_excerpt, "00").velodyne_poses
    pairs = tilted_pairs(kitti_excerpt, (0.0, 30.0, 90.0), seed=3)
    assert len(pairs) == 6 * 3 and len({p.map_key for p in pairs}) == 6
    for pair in pairs:
        # query up (0, 0, 1) in map coordinates vs the scan's own up there (KITTI poses are
        # orthonormal to ~1e-7, hence the 1e-3 deg)
        query_up = pair.T[:3, :3] @ UP
        scan_up = poses[pair.query_frame][:3, :3] @ UP
        assert _angle_deg(query_up, scan_up) == pytest.approx(pair.labels["tilt_deg"], abs=1e-3)


def test_tilt_summary_and_cli_skip(tmp_path, monkeypatch, capsys):
    from uppnet.bench import cli
    from uppnet.bench.tilt import format_tilt, summarize_tilt

    rows = []
    for angle in (0.0, 30.0):
        for number in range(4):
            right = number < (3 if angle == 0.0 else 1)
            for method in ("uppnet_onnx", "uppnet_onnx_no_level"):
                row = _row(f"{angle}-{number}", right, right and number == 0, method=method)
                rows.append({**row, "tilt_deg": angle})
    tilt = summarize_tilt(rows)
    points = tilt["methods"]["uppnet_onnx"]
    assert [p["tilt_deg"] for p in points] == [0.0, 30.0]
    assert [p["rr"] for p in points] == [0.75, 0.25] and [p["ar"] for p in points] == [0.25, 0.25]
    assert tilt["pairs_per_angle"] == 4 and "75 / 25 (4)" in format_tilt(tilt)

    monkeypatch.setattr(cli, "DEFAULT_REAL_EXCERPT", tmp_path / "absent")
    assert cli.main(["tilt", "--out", str(tmp_path / "tilt")]) == 0
    assert "tilt skipped" in capsys.readouterr().err
    assert cli.main(["tilt", "--real", str(tmp_path / "absent")]) == 2
    assert capsys.readouterr().err.strip().startswith("error: ")


def _example_bench_pair():
    """(model folder, BenchPair, map points, query points, truth) of the example pair (skips
    without the shipped model or the example)."""
    from pathlib import Path

    from uppnet_runtime.io import read_point_cloud

    repo = Path(__file__).resolve().parents[1]
    model_dir, examples = repo / "models" / "uppnet-default", repo / "examples"
    if not (model_dir / "manifest.json").is_file() or not (examples / "scan_gt.json").is_file():
        pytest.skip("needs the shipped model and the example pair")
    map_points = read_point_cloud(examples / "map.ply")
    query_points = read_point_cloud(examples / "scan.bin")
    truth = np.asarray(json.loads((examples / "scan_gt.json").read_text())["T"], dtype=np.float64)
    pair = BenchPair(pair_id="example", index="examples", load_map=lambda: map_points,
                     load_query=lambda: query_points, T=truth, map_key="example")
    return model_dir, pair, map_points, query_points, truth


def test_onnx_row_carries_decision_and_proposal_on_the_example_pair():
    from uppnet.bench.methods import OnnxRuntimeMethod

    model_dir, pair, map_points, query_points, truth = _example_bench_pair()
    method = OnnxRuntimeMethod(model_dir)
    row = evaluate_pair(method, pair, map_points, query_points, seed=0, cache={})
    assert row["error"] is None and row["registered"]
    assert row["accepted"] == row["extra"]["registered_flag"]
    assert row["score"] == row["extra"]["confidence"]         # None without a calibration
    proposal = row["proposal"]
    assert proposal["chosen_in_proposed"]                       # the recomputed ranking agrees
    # the submaps the adaptive search may try: its budget, at most every submap (4 here)
    assert len(proposal["proposed"]) == method.registrar.search.round_ends(
        proposal["num_submaps"], method.registrar.config.matching)[-1] \
        == min(9, proposal["num_submaps"])
    assert 1 <= proposal["half_rank"] <= proposal["best_rank"] <= proposal["num_submaps"]
    assert 0.0 < proposal["best_overlap"] <= 1.0


def test_index_row_builds_its_index_and_registers_the_example_pair():
    """``uppnet_onnx_index``: the map side is a map index built in a temporary folder (removed
    with the method), and the example pair registers through it within the README's bounds."""
    import gc

    from uppnet.bench.methods import OnnxRuntimeMethod
    from uppnet_runtime.metrics import rotation_error_deg, translation_error

    model_dir, pair, map_points, query_points, truth = _example_bench_pair()
    method = OnnxRuntimeMethod(model_dir, map_index=True)
    row = evaluate_pair(method, pair, map_points, query_points, seed=0, cache={})
    assert row["error"] is None and row["registered"] and "proposal" not in row
    estimate = np.asarray(row["transformation"])
    assert rotation_error_deg(estimate[:3, :3], truth[:3, :3]) < 1.0
    assert translation_error(estimate[:3, 3], truth[:3, 3]) < 0.5
    root = method._index_root
    assert [p.name for p in root.iterdir()] == ["map0.uppidx"]
    del method
    gc.collect()
    assert not root.exists()
