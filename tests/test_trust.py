"""An answer a user can trust: the local frame (survey coordinates), clutter and scans of other
places not registered, unusable and degenerate scans, and the calibration's fit and storage."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uppnet_runtime import metrics
from uppnet_runtime.config import PoseConfig
from uppnet_runtime.errors import UnusableCloud, UppnetError
from uppnet_runtime.io import read_point_cloud
from uppnet_runtime.manifest import load_model_dir
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.search import SearchPolicy
from uppnet_runtime.settings import RuntimeConfig
from uppnet_runtime.verification import (Calibration, Evidence, acceptance_threshold, decide,
                                         evidence_features, fit_logistic, translation_constraint)

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
MODEL = REPO / "models" / "uppnet-default"
UTM_SHIFT = np.array([412345.0, 5612345.0, 210.0])


@pytest.fixture(scope="module")
def registrar() -> Registrar:
    return Registrar(MODEL, threads=1)


@pytest.fixture(scope="module")
def example():
    map_points = read_point_cloud(EXAMPLES / "map.ply", dtype=np.float64)
    scan = read_point_cloud(EXAMPLES / "scan.bin", dtype=np.float64)
    truth = np.asarray(json.loads((EXAMPLES / "scan_gt.json").read_text())["T"])
    return map_points, scan, truth


@pytest.fixture(scope="module")
def example_result(registrar, example):
    map_points, scan, _ = example
    return registrar.register(map_points, scan)


def test_example_registered_with_its_evidence(example_result, example, registrar_wide):
    truth = example[2]
    assert example_result.registered, example_result.reason
    assert metrics.rotation_error_deg(example_result.transformation[:3, :3], truth[:3, :3]) < 0.5
    assert metrics.translation_error(example_result.transformation[:3, 3], truth[:3, 3]) < 0.2
    winner = example_result.evidence["winner"]
    assert winner["fitness"] > 0.9 and winner["occupancy"] > 0.9
    # the runner-up is the best other submap tried: none when the first round's one submap
    # answered
    assert example_result.evidence["runner_up"] is None
    both = registrar_wide.register(example[0], example[1])
    assert both.registered and both.evidence["runner_up"] is not None


@pytest.fixture(scope="module")
def registrar_wide() -> Registrar:
    """A Registrar whose first round matches 3 submaps."""
    return Registrar(MODEL, RuntimeConfig(search=SearchPolicy(first=3)), threads=1)


def test_survey_coordinates_give_the_unshifted_answer(registrar, example, example_result):
    map_points, scan, _ = example
    shifted = registrar.register(map_points + UTM_SHIFT, scan)
    expected = example_result.transformation.copy()
    expected[:3, 3] += UTM_SHIFT
    assert shifted.registered == example_result.registered
    assert metrics.rotation_error_deg(shifted.transformation[:3, :3], expected[:3, :3]) < 1e-3
    assert metrics.translation_error(shifted.transformation[:3, 3], expected[:3, 3]) < 1e-3


def test_clutter_and_another_place_are_not_registered(registrar, example):
    rng = np.random.default_rng(0)
    clutter = np.c_[rng.uniform(-30, 30, (30000, 2)), rng.uniform(-2, 5, 30000)]
    result = registrar.register(example[0], clutter)
    assert not result.registered and result.reason.startswith("not registered")
    assert result.evidence["winner"]["fitness"] < 0.3

    from uppnet.data import synthetic_pair

    _, elsewhere, _ = synthetic_pair(seed=11, range_=100, hop=10, sensor="hdl64")
    other = registrar.register(example[0], elsewhere)
    assert not other.registered, other.reason


def test_unusable_and_degenerate_scans(registrar, example):
    map_points = example[0]
    with pytest.raises(UnusableCloud, match="3 points after the 1 voxel grid"):
        registrar.register(map_points, np.array([[0.0, 0, 0], [5, 0, 0], [0, 5, 0]]))
    with pytest.raises(UnusableCloud, match="1 points after"):
        registrar.register(map_points, np.ones((400, 3)))
    rng = np.random.default_rng(2)
    car_park = np.c_[rng.uniform(-30, 30, (20000, 2)), rng.normal(0, 0.02, 20000)]
    result = registrar.register(map_points, car_park)
    assert not result.registered and "cannot fix the pose" in result.reason
    corridor = np.concatenate([np.c_[rng.uniform(-40, 40, 8000), rng.uniform(-2, 2, 8000),
                                     np.zeros(8000)],
                               np.c_[rng.uniform(-40, 40, 8000), np.full(8000, 2.0),
                                     rng.uniform(0, 3, 8000)],
                               np.c_[rng.uniform(-40, 40, 8000), np.full(8000, -2.0),
                                     rng.uniform(0, 3, 8000)]])
    value, weakest = translation_constraint(np.repeat([[0, 0, 1.0], [0, 1.0, 0]], 50, axis=0))
    assert value == pytest.approx(0.0, abs=1e-12) and abs(weakest[0]) == pytest.approx(1.0)
    result = registrar.register(map_points, corridor)
    assert not result.registered and "cannot fix the pose" in result.reason


@pytest.mark.parametrize("scan, message", [
    ("three.npy", "unusable query: 3 points after the 1 voxel grid (at least 50 needed)"),
    ("same.npy", "unusable query: 1 points after the 1 voxel grid (at least 50 needed)"),
])
def test_cli_unusable_scan_is_exit_2_naming_the_file(tmp_path, torch_free_env, scan, message):
    np.save(tmp_path / "three.npy", np.array([[0, 0, 0], [5, 0, 0], [0, 5, 0]], np.float32))
    np.save(tmp_path / "same.npy", np.ones((500, 3), np.float32))
    completed = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli",
                                str(EXAMPLES / "map.ply"), str(tmp_path / scan), "--threads", "1"],
                               env=torch_free_env, capture_output=True, text=True, timeout=300)
    assert completed.returncode == 2 and "Traceback" not in completed.stderr
    assert completed.stderr.strip() == f"error: {tmp_path / scan}: {message}"


def _evidence(count, ratio, fitness, occupancy, margin=1.0, rmse=0.4):
    return Evidence(count, ratio, fitness, rmse, occupancy, margin)


def test_logistic_calibration_separates_and_keeps_false_accepts_low():
    rng = np.random.default_rng(4)
    positives = [_evidence(int(rng.integers(60, 300)), rng.uniform(0.05, 0.2),
                           rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0)) for _ in range(80)]
    negatives = [_evidence(int(rng.integers(5, 40)), rng.uniform(0.02, 0.2),
                           rng.uniform(0.0, 0.4), rng.uniform(0.0, 0.45), rng.uniform(0, 0.5))
                 for _ in range(120)]
    features = np.array([evidence_features(e) for e in positives + negatives])
    labels = np.r_[np.ones(80), np.zeros(120)]
    weights, bias = fit_logistic(features, labels)
    draft = Calibration(tuple(weights), bias, 0.5)
    negative_scores = np.array([draft.confidence(e) for e in negatives])
    threshold = acceptance_threshold(negative_scores, max_false_accept=0.01)
    assert np.mean(negative_scores >= threshold) <= 0.01 and threshold >= 0.5
    calibration = Calibration(tuple(weights), bias, threshold)
    accepted = [decide(e, calibration, PoseConfig())[0] for e in positives]
    assert np.mean(accepted) >= 0.95
    registered, confidence, reason = decide(negatives[0], calibration, PoseConfig())
    assert not registered and 0.0 <= confidence < threshold and "confidence" in reason
    assert decide(negatives[0], calibration, PoseConfig(), min_confidence=0.0)[0]


def test_calibration_clips_unseen_evidence_and_keeps_the_inlier_minimum():
    # a calibration that trusts the inlier ratio: fitted on ratios up to 0.25
    weights = (0.0, 40.0, 0.0, 0.0, 0.0, 0.0)
    ranges = ((0.0, 6.0), (0.0, 0.25), (0.0, 1.0), (0.3, 1.0), (0.0, 1.0), (0.0, 1.0))
    clipped = Calibration(weights, -8.0, 0.5, feature_ranges=ranges)
    unclipped = Calibration(weights, -8.0, 0.5)
    clutter = _evidence(6, 0.55, 0.04, 0.06, 1.0)     # 6 of 11 correspondences, fits nothing
    assert unclipped.confidence(clutter) > 0.999                       # sigmoid(14)
    assert clipped.confidence(clutter) == pytest.approx(1 / (1 + np.exp(-2.0)))  # ratio 0.25
    registered, _, reason = decide(clutter, clipped, PoseConfig(), min_confidence=0.0)
    assert not registered and "6 RANSAC inliers < min_inliers 10" in reason
    enough = _evidence(12, 0.55, 0.04, 0.06, 1.0)
    assert decide(enough, clipped, PoseConfig(), min_confidence=0.0)[0]
    restored = Calibration.from_dict(clipped.to_dict())
    assert restored.feature_ranges == ranges
    with pytest.raises(UppnetError, match="feature_ranges"):
        Calibration(weights, 0.0, 0.5, feature_ranges=ranges[:3])


def test_calibration_is_stored_and_hash_checked(tmp_path):
    import shutil

    folder = tmp_path / "model"
    shutil.copytree(MODEL, folder)
    manifest = load_model_dir(folder)
    calibration = Calibration(weights=(1.0, 0.0, 2.0, -1.0, 2.0, 0.5), bias=-4.0, threshold=0.7,
                              fitted_on={"positives": 3, "negatives": 4})
    manifest.with_calibration(calibration).save(folder)
    loaded = load_model_dir(folder)
    assert loaded.calibration == calibration
    path = folder / "calibration.json"
    path.write_text(path.read_text().replace('"threshold": 0.7', '"threshold": 0.1'))
    with pytest.raises(UppnetError, match="sha256 of the calibration does not match"):
        load_model_dir(folder)


@pytest.mark.parametrize("stop_confidence, tried, confidence", [
    (0.95, 3, 0.9),    # 0.7 and 0.9 are accepted but below the stop: all three rounds, best kept
    (0.85, 2, 0.9),    # the second round reaches the stop
    (None, 1, 0.7),    # no stop confidence: the first accepted round ends the search
])
def test_search_goes_on_below_the_stop_confidence_and_answers_with_the_best_round(
        registrar, example, monkeypatch, stop_confidence, tried, confidence):
    from dataclasses import replace

    from uppnet_runtime.search import SearchPolicy

    from uppnet_runtime import rounds

    scripted = iter([0.7, 0.9, 0.3])
    decide_round = rounds.decide_round

    def decided(*args, **kwargs):
        real = decide_round(*args, **kwargs)
        value = next(scripted)
        return replace(real, registered=value >= 0.5, confidence=value)

    monkeypatch.setattr(rounds, "decide_round", decided)
    search = SearchPolicy(first=1, step=1, max_submaps=3, stop_confidence=stop_confidence)
    outcome = registrar.register_detailed(example[0], example[1], search=search)
    assert outcome.submaps_tried == tried == len(outcome.rounds)
    best = max(range(len(outcome.rounds)), key=lambda i: outcome.rounds[i].confidence)
    assert outcome.result.registered and outcome.result.confidence == confidence
    np.testing.assert_array_equal(outcome.result.transformation, outcome.rounds[best].transformation)
    assert outcome.result.submap_index == int(outcome.result.submap_index)


def test_search_rule_stops_and_answers():
    from uppnet_runtime.search import SearchPolicy

    from collections import namedtuple

    from uppnet_runtime.search import run_search

    Round = namedtuple("Round", "registered confidence source", defaults=("matching",))
    search = SearchPolicy(stop_confidence=0.95)
    assert search.stops(Round(True, 0.95)) and search.stops(Round(True, None))
    assert not search.stops(Round(True, 0.94)) and not search.stops(Round(False, 0.99))
    assert SearchPolicy(stop_confidence=None).stops(Round(True, 0.51))
    assert not search.replace(stop_when_registered=False).stops(Round(True, 1.0))
    answer = SearchPolicy.answer
    assert answer([Round(False, 0.1), Round(True, 0.8), Round(True, 0.8), Round(False, 0.99)]) == 1
    assert answer([Round(True, 0.6), Round(True, 0.9), Round(True, 0.7)]) == 1
    assert answer([Round(False, 0.2), Round(False, 0.3)]) == 1
    # a refused place round never answers: the last learned round does
    assert answer([Round(False, 0.2), Round(False, 0.3), Round(False, 0.4, "places")]) == 1
    # the place rounds run only when no learned round registered, and stop at a stopping one
    places = [Round(True, 0.99, "places"), Round(True, 1.0, "places")]
    decided, best = run_search(search, [Round(False, 0.3), Round(True, 0.6)], places)
    assert len(decided) == 2 and best == 1
    decided, best = run_search(search, [Round(False, 0.3), Round(False, 0.4)], places)
    assert len(decided) == 3 and best == 2
    assert not SearchPolicy(topk=3).tries_places([Round(False, 0.1)])
    with pytest.raises(UppnetError):
        SearchPolicy(stop_confidence=1.5)


def test_margin_of_a_lone_candidate_is_zero():
    from uppnet_runtime.verification import VerificationCriteria, margin_to_far_alternative
    criteria, eye = VerificationCriteria(), np.eye(4)
    far = np.eye(4)
    far[:3, 3] = [50.0, 0.0, 0.0]
    assert margin_to_far_alternative(0, [eye], [80], criteria, 1.0) == 0.0
    assert margin_to_far_alternative(0, [eye, eye.copy()], [80, 60], criteria, 1.0) == 1.0
    assert margin_to_far_alternative(0, [eye, far], [80, 60], criteria, 1.0) == pytest.approx(0.25)
    assert margin_to_far_alternative(1, [eye, far], [80, 60], criteria, 1.0) == 0.0
