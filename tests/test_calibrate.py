"""`uppnet-train calibrate` end to end on a tiny index: evidence collected once (resumable), a
calibration written beside the manifest, hash-checked, and used by the runtime's decision."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from uppnet.calibrate import calibrate_command, replay_search, roc_auc, search_threshold
from uppnet.data.pairs import PairRecord
from uppnet_runtime.io import read_point_cloud
from uppnet_runtime.manifest import load_model_dir
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.se3 import make_transform, rotation_about_z

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"


def _record(map_file: Path, query_file: Path, T, negative: bool) -> PairRecord:
    return PairRecord(map=map_file, query=query_file, T=None if T is None else np.asarray(T),
                      rho_s=1.0, rho_p=1.0, overlap=0.0 if negative else 1.0, sequence="ex",
                      query_frame=0, map_frames=(0,), range=100, hop=10, negative=negative)


def _write_index(path: Path, records: list) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r.to_json(path.parent)) + "\n" for r in records))
    return path


def test_roc_auc_counts_ties_half():
    assert roc_auc([3, 2, 1, 0], [1, 1, 0, 0]) == 1.0
    assert roc_auc([1, 1], [1, 0]) == 0.5
    assert roc_auc([0, 1, 2, 3], [1, 1, 0, 0]) == 0.0


def test_replayed_search_stops_at_the_first_round_that_clears_the_threshold():
    rounds = [(0.4, False), (0.7, False), (0.9, True)]
    assert replay_search(rounds, 0.5) == (True, False)       # stopped at round 2: wrong
    assert replay_search(rounds, 0.8) == (True, True)        # went on to round 3: right
    assert replay_search(rounds, 0.95) == (False, False)


def test_search_threshold_is_the_least_that_keeps_wrong_answers_out():
    records = [[(0.4, False), (0.7, False), (0.9, True)],    # can end wrong (round 2)
               [(0.6, False)],                               # negative pair
               [(0.95, True)]]
    threshold, false_accepts, can_end_wrong = search_threshold(records, max_false_accept=0.0,
                                                               stop_confidence=None)
    assert can_end_wrong == 2 and false_accepts == 0
    assert threshold == float(np.nextafter(0.7, 2.0))
    # a 50% allowance lets one of the two through: just above the negative pair's 0.6
    assert search_threshold(records, max_false_accept=0.5, stop_confidence=None)[:2] == (
        float(np.nextafter(0.6, 2.0)), 1)
    # a search that goes on below 0.95 answers the first pair with its right 0.9 round, so only
    # the negative pair's 0.6 has to be kept out
    assert search_threshold(records, max_false_accept=0.0, stop_confidence=0.95)[:2] == (
        float(np.nextafter(0.6, 2.0)), 0)


def test_replayed_search_goes_on_below_the_stop_confidence():
    rounds = [(0.7, False), (0.9, True), (0.8, False)]
    assert replay_search(rounds, 0.5, stop_confidence=0.95) == (True, True)   # best of the three
    assert replay_search(rounds, 0.5, stop_confidence=0.85) == (True, True)   # stopped at round 2
    assert replay_search(rounds, 0.5, stop_confidence=None) == (True, False)  # stopped at round 1
    assert replay_search([(0.7, False), (0.6, True)], 0.5, stop_confidence=0.95) == (True, False)
    assert replay_search([(0.4, True)], 0.5, stop_confidence=0.95) == (False, False)


def test_calibrate_writes_a_checked_calibration_that_the_runtime_uses(tmp_path):
    model = tmp_path / "model"
    shutil.copytree(REPO / "models" / "uppnet-default", model)
    scan = read_point_cloud(EXAMPLES / "scan.bin")
    truth = np.asarray(json.loads((EXAMPLES / "scan_gt.json").read_text())["T"])
    turn = make_transform(rotation_about_z(1.3), np.array([2.0, -1.0, 0.0]))
    np.save(tmp_path / "turned.npy", (scan @ turn[:3, :3].T + turn[:3, 3]).astype(np.float32))
    rng = np.random.default_rng(5)
    np.save(tmp_path / "clutter.npy",
            np.c_[rng.uniform(-30, 30, (20000, 2)), rng.uniform(-2, 5, 20000)].astype(np.float32))
    np.save(tmp_path / "boxes.npy", np.concatenate(
        [rng.uniform([x, y, 0], [x + 3, y + 3, 3], (400, 3))
         for x, y in rng.uniform(-40, 40, (40, 2))]).astype(np.float32))
    map_file = EXAMPLES / "map.ply"
    positives = _write_index(tmp_path / "val" / "pairs.jsonl", [
        _record(map_file, EXAMPLES / "scan.bin", truth, False),
        _record(map_file, tmp_path / "turned.npy", truth @ np.linalg.inv(turn), False)])
    negatives = _write_index(tmp_path / "neg" / "pairs.jsonl", [
        _record(map_file, tmp_path / "clutter.npy", None, True),
        _record(map_file, tmp_path / "boxes.npy", None, True)])
    evidence = tmp_path / "evidence.jsonl"
    argv = ["--model", str(model), "--positives", str(positives), "--negatives", str(negatives),
            "--threads", "1", "--evidence", str(evidence)]
    assert calibrate_command(argv) == 0
    rows = [json.loads(line) for line in evidence.read_text().splitlines()]
    assert len(rows) == 4 and [row["right"] for row in rows] == [True, True, False, False]

    manifest = load_model_dir(model)
    calibration = manifest.calibration
    assert calibration is not None and 0.5 <= calibration.threshold <= 1.0
    fitted = calibration.fitted_on
    assert fitted["positive_pairs"] == 2 and fitted["negative_pairs"] == 2
    # the example map tiles into 4 submaps at the scan's extent: rounds after 1 and 4 submaps;
    # the clutter scans are wider (more submaps): 1, then 3 more up to the budget of 9; then
    # the aligned place's pose (source "places", the same submaps tried), which calibration
    # always records (the replay reaches it only when no earlier round registered)
    sources = [[r["source"] for r in row["rounds"]] for row in rows]
    assert sources[:2] == [["matching", "matching", "places"]] * 2
    assert all(s[-1] == "places" and set(s[:-1]) == {"matching"} for s in sources[2:])
    tried = [[r["tried"] for r in row["rounds"] if r["source"] == "matching"] for row in rows]
    assert tried[:2] == [[1, 4], [1, 4]]
    assert all(t[0] == 1 and t[-1] <= 9 and all(0 < b - a <= 3 for a, b in zip(t, t[1:]))
               for t in tried)
    assert all(row["rounds"][-1]["tried"] == t[-1] for row, t in zip(rows, tried))
    right_rounds = sum(r["right"] for row in rows for r in row["rounds"])
    assert fitted["rounds"] == sum(map(len, sources)) and fitted["positives"] == right_rounds
    assert right_rounds >= 4 and all(r["right"] for row in rows[:2] for r in row["rounds"][:2])
    assert fitted["negatives"] == fitted["rounds"] - right_rounds
    assert fitted["false_accepts"] == 0 and fitted["accepted_positives"] == 2
    assert calibration.fitted_on["roc_auc"]["fitness"] == 1.0
    # the place ranking is on: every round's evidence has the pose's place score, and the fit
    # weighs it (the right poses score far above the clutter's)
    assert fitted["submap_ranking"] == "places"
    assert calibration.feature_names[-2:] == ("place_score", "log_extent") and calibration.uses_place_score
    scores = [[r["evidence"]["place_score"] for r in row["rounds"]] for row in rows]
    assert min(s[-1] for s in scores[:2]) > 0.5 > max(max(s) for s in scores[2:])

    assert calibrate_command(argv) == 0                  # resumed: nothing registered again
    assert len(evidence.read_text().splitlines()) == 4

    registrar = Registrar(model, threads=1)
    right = registrar.register(read_point_cloud(map_file), scan)
    assert right.registered and right.confidence >= calibration.threshold
    clutter = registrar.register(read_point_cloud(map_file), np.load(tmp_path / "clutter.npy"))
    assert not clutter.registered and clutter.confidence < calibration.threshold
    assert "confidence" in clutter.reason


def test_evidence_keys_are_relative_and_old_absolute_keys_resume(tmp_path, monkeypatch):
    from uppnet.calibrate import _portable_key, evidence_key

    monkeypatch.chdir(tmp_path)
    key = evidence_key(tmp_path / "data" / "maps" / "m.npy", tmp_path / "data" / "q.bin", True)
    assert key == "data/maps/m.npy|data/q.bin|1"
    absolute = f"{tmp_path}/data/maps/m.npy|{tmp_path}/data/q.bin|1"
    assert _portable_key(absolute) == key and _portable_key(key) == key


def test_the_shipped_calibration_refits_from_its_recorded_evidence():
    """The replay (``run_search`` under the runtime's SearchPolicy) on the evidence the shipped
    calibration was fitted on gives back the same weights, threshold and replayed counts."""
    import json
    from pathlib import Path

    from uppnet.calibrate import fit_calibration
    from uppnet_runtime.config import PoseConfig

    repo = Path(__file__).resolve().parents[1]
    evidence = repo / "results" / "calibration" / "uppnet-default.evidence.jsonl"
    shipped = json.loads((repo / "models" / "uppnet-default" / "calibration.json").read_text())
    rows = [json.loads(line) for line in evidence.read_text().splitlines() if line.strip()]
    fitted_on = shipped["fitted_on"]
    refit = fit_calibration(rows, fitted_on["max_false_accept"], {}, l2=fitted_on["l2"],
                            min_inliers=PoseConfig().min_inliers,
                            stop_confidence=fitted_on["stop_confidence"]).to_dict()
    # the same numbers up to the last bits a BLAS build may order its sums by (the optimiser's
    # sums differ in the 15th digit between machines)
    assert refit["weights"] == pytest.approx(shipped["weights"], rel=1e-9, abs=1e-12)
    assert refit["bias"] == pytest.approx(shipped["bias"], rel=1e-9)
    assert refit["threshold"] == pytest.approx(shipped["threshold"], rel=1e-9)
    for name in ("false_accepts", "pairs_that_can_end_wrong", "accepted_positives",
                 "positive_pairs_with_a_right_round", "median_submaps_at_acceptance"):
        assert refit["fitted_on"][name] == fitted_on[name], name


def test_a_right_pose_is_bounded_in_the_model_s_voxels():
    from uppnet.calibrate import pose_is_right
    from uppnet_runtime.se3 import make_transform, rotation_about_z

    truth = make_transform(rotation_about_z(0.3), np.array([4.0, -1.0, 0.5]))
    off = truth @ make_transform(rotation_about_z(np.radians(2.0)), np.array([0.15, 0.0, 0.0]))
    assert pose_is_right(off, truth)                          # outdoors: 15 cm is nothing
    assert not pose_is_right(off, truth, model_voxel=0.05)    # indoors the bound is 10 cm
    near = truth @ make_transform(rotation_about_z(np.radians(2.0)), np.array([0.05, 0.0, 0.0]))
    assert pose_is_right(near, truth, model_voxel=0.05)
    turned = truth @ make_transform(rotation_about_z(np.radians(6.0)), np.zeros(3))
    assert not pose_is_right(turned, truth) and not pose_is_right(turned, truth, model_voxel=0.05)
