"""Training: the TOML config, query augmentation, the dataset, checkpoint/resume, DDP, the CLI.

The training runs use tiny simulated pairs (``uppnet.data.synthetic_pair`` with a short range),
a small network and 1 thread, written to a pairs.jsonl in tmp_path in the documented format.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from uppnet.augment import augment_query, range_crop_mask
from uppnet.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from uppnet.data import synthetic_pair
from uppnet.dataset import PairDataset
from uppnet.train import main, read_metrics, run_training, spread_selection
from uppnet.train_config import AugmentConfig, TrainConfig, load_train_config
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.metrics import point_imbalance, spatial_imbalance
from uppnet_runtime.se3 import transform_points

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "train_default.toml"

# A network small enough that a training step on a tiny pair takes well under a second.
TINY_MODEL = dict(voxel=2.0, encoder_dims=[16, 32, 64], point_dim=16, super_dim=64,
                  descriptor_dim=64, num_heads=2, sinkhorn_iters=10,
                  neighbor_limits=[16, 16, 16], pool_limits=[16, 16], patch_size=16, norm_groups=4)
TINY_RANGE = 20
TINY_HOP = 10


# tiny data ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_index(tmp_path_factory) -> Path:
    """A pairs.jsonl with 3 tiny simulated pairs (map/query .npy files beside it)."""
    folder = tmp_path_factory.mktemp("tiny_pairs")
    lines = []
    for seed in range(3):
        map_points, query_points, T = synthetic_pair(seed=seed, range_=TINY_RANGE, hop=TINY_HOP)
        np.save(folder / f"map_{seed}.npy", np.asarray(map_points, dtype=np.float32))
        np.save(folder / f"query_{seed}.npy", np.asarray(query_points, dtype=np.float32))
        lines.append(json.dumps({
            "map": f"map_{seed}.npy", "query": f"query_{seed}.npy",
            "T": np.asarray(T, dtype=np.float64).tolist(),
            "rho_s": spatial_imbalance(map_points, query_points),
            "rho_p": point_imbalance(map_points, query_points),
            "overlap": 1.0, "sequence": "syn", "query_frame": TINY_HOP // 2 + seed,
            "map_frames": list(range(0, TINY_RANGE, TINY_HOP)),
            "range": TINY_RANGE, "hop": TINY_HOP,
        }))
    index = folder / "pairs.jsonl"
    index.write_text("\n".join(lines) + "\n")
    return index


def tiny_config(index: Path, out_dir: Path, **changes) -> TrainConfig:
    values = dict(train_index=str(index), val_index="", out_dir=str(out_dir), steps=3, seed=3,
                  checkpoint_every=2, validate_every=0, validate_at_end=False, num_threads=1,
                  model=TINY_MODEL, supervision=dict(train_point_patches=16),
                  augment=dict(crop_probability=0.0, jitter_sigma=0.01, jitter_clip=0.03),
                  log=dict(progress_bar=False, print_every=0, keep_checkpoints=0))
    values.update(changes)
    return TrainConfig.from_dict(values)


# config ------------------------------------------------------------------------------------
def test_default_config_round_trips_through_toml(tmp_path):
    config = load_train_config(DEFAULT_CONFIG)
    assert config.lr == 1e-4
    assert config.model == ModelConfig()
    assert config.augment.random_yaw is True
    written = tmp_path / "again.toml"
    written.write_text(config.to_toml())
    assert load_train_config(written) == config

    changed = config.replace(model=config.model.replace(voxel=0.5, neighbor_limits=(20, 21, 22)),
                             steps=7, augment=AugmentConfig(max_tilt_deg=2.5, crop_radius_min=12.0))
    written.write_text(changed.to_toml())
    again = load_train_config(written)
    assert again == changed
    assert again.model.geometry.neighbor_limits == (20, 21, 22) and again.model.geometry.voxel == 0.5
    assert again.augment.crop_radius_min == 12.0


def test_model_table_overrides_and_relative_paths(tmp_path):
    path = tmp_path / "sub" / "train.toml"
    path.parent.mkdir()
    path.write_text('train_index = "data/pairs.jsonl"\nsteps = 5\n[model]\nvoxel = 2\n'
                    "encoder_dims = [8, 16, 32]\n")
    config = load_train_config(path)
    assert config.model.geometry.voxel == 2.0 and isinstance(config.model.geometry.voxel, float)
    assert config.model.network.encoder_dims == (8, 16, 32)
    assert config.model.geometry.num_levels == ModelConfig().geometry.num_levels
    assert config.train_index == str((tmp_path / "sub" / "data" / "pairs.jsonl").resolve())
    assert config.steps == 5


@pytest.mark.parametrize("text, key", [
    ("stepz = 3\n", "stepz"),
    ("[augment]\nmax_tilt = 3.0\n", "max_tilt"),
    ("[model]\nvoxels = 1.0\n", "voxels"),
    ("[log]\nevery = 3\n", "every"),
    ("[trainer]\nsteps = 3\n", "trainer"),
])
def test_unknown_key_names_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(UppnetError) as raised:
        load_train_config(path)
    assert str(path) in str(raised.value)
    assert key in str(raised.value)


@pytest.mark.parametrize("text, key", [
    ('steps = "ten"\n', "steps"),
    ("lr = true\n", "lr"),
    ("[augment]\nrandom_yaw = 1\n", "augment.random_yaw"),
    ("[model]\nneighbor_limits = 32\n", "model.neighbor_limits"),
])
def test_wrong_type_names_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(UppnetError) as raised:
        load_train_config(path)
    assert str(path) in str(raised.value) and key in str(raised.value)


def test_bad_values_and_missing_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[augment]\ncrop_radius_min = 50.0\ncrop_radius_max = 10.0\n")
    with pytest.raises(UppnetError, match="crop_radius_min"):
        load_train_config(path)
    path.write_text("steps = [\n")
    with pytest.raises(UppnetError, match="not valid TOML"):
        load_train_config(path)
    with pytest.raises(UppnetError, match="not found"):
        load_train_config(tmp_path / "missing.toml")


# augmentation ------------------------------------------------------------------------------
def test_augmented_query_still_lies_on_the_map():
    map_points, query_points, T = synthetic_pair(seed=1, range_=TINY_RANGE, hop=TINY_HOP)
    tree = cKDTree(map_points)
    baseline = np.median(tree.query(transform_points(T, query_points))[0])
    assert baseline < 0.2  # the simulated query lies on its map under the true T

    config = AugmentConfig(random_yaw=True, max_tilt_deg=5.0, jitter_sigma=0.01, jitter_clip=0.03,
                           crop_probability=1.0, crop_radius_min=30.0, crop_radius_max=30.0,
                           crop_min_points=100)
    augmented = augment_query(query_points, T, config, np.random.default_rng(7))
    assert augmented.crop_radius == 30.0
    assert augmented.points.dtype == np.float32
    assert augmented.points.shape[0] == int(range_crop_mask(query_points, 30.0).sum())
    assert augmented.points.shape[0] < query_points.shape[0]
    np.testing.assert_allclose(augmented.T @ augmented.A, T, atol=1e-9)
    rotation = augmented.A[:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    yaw = math.degrees(math.atan2(rotation[1, 0], rotation[0, 0]))
    assert abs(yaw) > 10.0  # this seed turns the query well away from its frame

    moved = tree.query(transform_points(augmented.T, augmented.points))[0]
    assert np.median(moved) < 0.2 and np.mean(moved < 0.3) > 0.8
    # the old T no longer fits the moved query (the flat ground still does, hence the median)
    wrong = tree.query(transform_points(T, augmented.points))[0]
    assert np.median(wrong) > 0.4 and np.mean(wrong < 0.3) < 0.4


def test_short_range_crop_and_runtime_scale_keep_the_query_on_its_map():
    """A short-range draw cuts the query to its radius; scale_like_runtime doubles a small query,
    its map cut around it and the truth's translation, as the runtime's ladder does, and the
    scaled query still lies on the scaled map."""
    from uppnet.augment import scale_like_runtime
    from uppnet_runtime.scales import ScaleLadder

    map_points, query_points, T = synthetic_pair(seed=1, range_=TINY_RANGE, hop=TINY_HOP)
    config = AugmentConfig(max_tilt_deg=0.0, jitter_sigma=0.0, crop_probability=0.0,
                           crop_min_points=50, short_range_probability=1.0,
                           short_range_radius_min=6.0, short_range_radius_max=6.0,
                           scale_like_runtime=True, scaled_map_radius=25.0)
    augmented = augment_query(query_points, T, config, np.random.default_rng(3))
    assert augmented.crop_radius == 6.0
    assert augmented.points.shape[0] == int(range_crop_mask(query_points, 6.0).sum())
    factor = ScaleLadder().choose(augmented.points.astype(np.float64)).factor
    assert factor == 2.0  # a 6 m query is below the ladder's 16-voxel extent at the model's scale

    scaled = scale_like_runtime(map_points, augmented.points, augmented.T, 1.0, config)
    assert scaled.factor == 2.0
    np.testing.assert_allclose(scaled.query_points, augmented.points.astype(np.float64) * 2.0)
    np.testing.assert_allclose(scaled.T[:3, 3], augmented.T[:3, 3] * 2.0)
    np.testing.assert_allclose(scaled.T[:3, :3], augmented.T[:3, :3])
    kept = np.hypot(*(scaled.map_points[:, :2] / 2.0 - augmented.T[:2, 3]).T)
    assert kept.max() <= 25.0 + 1e-9 and scaled.map_points.shape[0] < map_points.shape[0]
    distances = cKDTree(scaled.map_points).query(transform_points(scaled.T, scaled.query_points))[0]
    assert np.median(distances) < 0.4  # twice the unscaled bound: lengths double

    whole = scale_like_runtime(map_points, query_points, T, 1.0, config)
    assert whole.factor == 1.0 and whole.map_points.shape[0] == map_points.shape[0]

    # no short-range draws at probability 0: the old configs' augmentation is unchanged
    plain = AugmentConfig(crop_probability=1.0, crop_radius_min=30.0, crop_radius_max=30.0,
                          crop_min_points=100)
    rng = np.random.default_rng(9)
    augment_query(query_points, T, plain, rng)
    after = rng.uniform()
    again = np.random.default_rng(9)
    augment_query(query_points, T, dataclasses.replace(plain, short_range_radius_max=40.0), again)
    assert again.uniform() == after


def test_augmentation_is_deterministic_and_keeps_small_crops_whole():
    _, query_points, T = synthetic_pair(seed=2, range_=TINY_RANGE, hop=TINY_HOP)
    config = AugmentConfig(crop_probability=1.0, crop_radius_min=1.0, crop_radius_max=1.0,
                           crop_min_points=query_points.shape[0])
    first = augment_query(query_points, T, config, np.random.default_rng([5, 0, 1]))
    second = augment_query(query_points, T, config, np.random.default_rng([5, 0, 1]))
    np.testing.assert_array_equal(first.points, second.points)
    np.testing.assert_array_equal(first.T, second.T)
    assert first.crop_radius is None and first.points.shape == query_points.shape
    no_change = AugmentConfig(random_yaw=False, max_tilt_deg=0.0, jitter_sigma=0.0, crop_probability=0.0)
    same = augment_query(query_points, T, no_change, np.random.default_rng(0))
    np.testing.assert_allclose(same.points, query_points, atol=1e-6)
    np.testing.assert_allclose(same.T, T, atol=1e-12)


# dataset -----------------------------------------------------------------------------------
def test_dataset_shards_cover_each_epoch_once(tiny_index):
    model_config = ModelConfig().replace(**TINY_MODEL)
    shards = [PairDataset(tiny_index, model_config, AugmentConfig(), seed=4, rank=r, world_size=2)
              for r in range(2)]
    assert [len(s) for s in shards] == [1, 1]  # 3 pairs over 2 ranks: the odd one is dropped
    for epoch in range(4):
        picked = [s.pair_index(epoch, 0) for s in shards]
        assert len(set(picked)) == 2 and all(0 <= p < 3 for p in picked)
    single = PairDataset(tiny_index, model_config, None, seed=4, shuffle=True)
    orders = {tuple(single.pair_index(e, i) for i in range(3)) for e in range(6)}
    assert all(sorted(order) == [0, 1, 2] for order in orders) and len(orders) > 1


# training, checkpoints, resume -------------------------------------------------------------
def test_resume_gives_the_same_next_loss(tiny_index, tmp_path):
    straight = run_training(tiny_config(tiny_index, tmp_path / "straight", steps=3))
    assert [row["step"] for row in straight.rows] == [1, 2, 3]
    assert all(math.isfinite(row["total"]) and row["total"] > 0 for row in straight.rows)
    # the total is the weighted sum of the terms (lambda_g = lambda_p = 1 by default)
    for row in straight.rows:
        assert row["total"] == pytest.approx(row["submap"] + row["super_point"] + row["point"], rel=1e-5)

    resumed_dir = tmp_path / "resumed"
    first = run_training(tiny_config(tiny_index, resumed_dir, steps=2))
    assert [step for step, _ in list_checkpoints(resumed_dir)] == [2]
    with pytest.raises(UppnetError, match="--resume"):
        run_training(tiny_config(tiny_index, resumed_dir, steps=3))
    second = run_training(tiny_config(tiny_index, resumed_dir, steps=3), resume=True)
    assert [row["step"] for row in second.rows] == [3]

    for row_a, row_b in zip(straight.rows[:2], first.rows):
        assert row_a["total"] == row_b["total"]
    for name in ("total", "submap", "super_point", "point", "grad_norm"):
        assert second.rows[0][name] == pytest.approx(straight.rows[2][name], abs=1e-6, rel=0)

    logged = read_metrics(resumed_dir / "metrics.csv")
    assert [row["step"] for row in logged] == [1, 2, 3]
    assert logged[2]["total"] == second.rows[0]["total"]

    a = load_checkpoint(latest_checkpoint(tmp_path / "straight"))
    b = load_checkpoint(latest_checkpoint(resumed_dir))
    assert a["step"] == b["step"] == 3
    for name, tensor in a["model"].items():
        torch.testing.assert_close(b["model"][name], tensor, atol=1e-6, rtol=0)


def test_time_limit_stops_with_a_checkpoint_and_resume_continues(tiny_index, tmp_path):
    straight = run_training(tiny_config(tiny_index, tmp_path / "straight", steps=3))
    out_dir = tmp_path / "limited"
    limited = run_training(tiny_config(tiny_index, out_dir, steps=3, checkpoint_every=0,
                                       time_limit_s=1e-9))
    assert limited.stopped_by_time_limit and limited.final_step == 1
    assert [step for step, _ in list_checkpoints(out_dir)] == [1]
    rest = run_training(tiny_config(tiny_index, out_dir, steps=3, checkpoint_every=0), resume=True)
    assert not rest.stopped_by_time_limit and [row["step"] for row in rest.rows] == [2, 3]
    for resumed, uninterrupted in zip(rest.rows, straight.rows[1:]):
        assert resumed["total"] == pytest.approx(uninterrupted["total"], abs=1e-6, rel=0)
    assert [step for step, _ in list_checkpoints(out_dir)] == [1, 3]


def test_spread_selection_picks_evenly_spaced_pairs():
    assert spread_selection(list(range(10)), 4) == [0, 2, 5, 7]
    assert spread_selection(list(range(3)), 8) == [0, 1, 2]
    assert spread_selection(list(range(104)), 8) == [0, 13, 26, 39, 52, 65, 78, 91]


def test_resume_without_checkpoint_is_an_error(tiny_index, tmp_path, capsys):
    config_path = tmp_path / "train.toml"
    config_path.write_text(tiny_config(tiny_index, tmp_path / "empty").to_toml())
    assert main(["--config", str(config_path), "--resume"]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert main(["--config", str(tmp_path / "missing.toml")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(tmp_path / "none.pt"), "--index", str(tiny_index)]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_two_process_ddp_run_writes_a_finite_checkpoint(tiny_index, tmp_path):
    out_dir = tmp_path / "ddp"
    config_path = tmp_path / "ddp.toml"
    config_path.write_text(tiny_config(tiny_index, out_dir, steps=2, checkpoint_every=0,
                                       val_index=str(tiny_index), val_pairs=2,
                                       validate_at_end=True).to_toml())
    env = dict(os.environ, OMP_NUM_THREADS="1")
    completed = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone",
         "-m", "uppnet.train", "--config", str(config_path)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert completed.returncode == 0, completed.stderr[-3000:]
    checkpoints = list_checkpoints(out_dir)
    assert [step for step, _ in checkpoints] == [2]
    payload = load_checkpoint(checkpoints[0][1])
    assert payload["world_size"] == 2 and len(payload["rng"]) == 2
    assert all(torch.isfinite(t).all() for t in payload["model"].values() if t.is_floating_point())
    torch.manual_seed(3)  # the training seed: the initial weights, to see that training moved them
    from uppnet.model import UPPNet

    initial = UPPNet(ModelConfig.from_dict(payload["model_config"])).state_dict()
    moved = max(float((payload["model"][k].float() - v.float()).abs().max())
                for k, v in initial.items() if v.is_floating_point())
    assert moved > 1e-6
    logged = read_metrics(out_dir / "metrics.csv")
    assert [row["step"] for row in logged] == [1, 2]
    assert all(math.isfinite(row["total"]) for row in logged)
    # the validation after the last step: one val pair per rank, gathered on every rank
    assert logged[0]["val_pairs"] is None and logged[1]["val_pairs"] == 2
    # the gathered validation equals a one-process evaluation of the same weights on the same pairs
    from uppnet.checkpoint import load_model_from_checkpoint
    from uppnet.data.pairs import load_pairs
    from uppnet.evaluate import evaluate_records, summarize
    from uppnet.train import spread_selection

    model, model_config, _ = load_model_from_checkpoint(checkpoints[0][1])
    records = spread_selection(load_pairs(tiny_index), 2)
    rows = [row for rank in range(2)
            for row in evaluate_records(model, records[rank::2], model_config, seed=3)]
    expected = summarize(rows)
    assert logged[1]["val_rr"] == pytest.approx(expected.registration_recall, abs=1e-9)
    assert logged[1]["val_ir"] == pytest.approx(expected.inlier_ratio, abs=1e-6, nan_ok=True)


def test_evaluate_command_reports_the_pairs(tiny_index, tmp_path, capsys):
    outcome = run_training(tiny_config(tiny_index, tmp_path / "run", steps=1))
    report = tmp_path / "eval.json"
    assert main(["evaluate", "--checkpoint", str(outcome.last_checkpoint), "--index", str(tiny_index),
                 "--limit", "1", "--json", str(report), "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    assert "RR" in printed and "rho_s" in printed
    document = json.loads(report.read_text())
    assert document["step"] == 1
    summary, pairs = document["summary"], document["pairs"]
    assert summary["num_pairs"] == 1 and len(pairs) == 1
    first = json.loads(tiny_index.read_text().splitlines()[0])
    assert summary["rho_s"] == pytest.approx(first["rho_s"])
    assert summary["rho_p"] == pytest.approx(first["rho_p"])
    pair = pairs[0]
    registered = pair["pipeline_registered"] and pair["rotation_error_deg"] < 5 and pair["translation_error"] < 2
    assert pair["registered"] == registered
    assert summary["registration_recall"] == (1.0 if registered else 0.0)
    assert 0.0 <= pair["inlier_ratio"] <= 1.0
    # proposal recall: ranks of the ground-truth best / a half-overlap submap in the proposal
    assert 1 <= pair["half_overlap_rank"] <= pair["best_submap_rank"] <= pair["num_submaps"]
    assert summary["recall_best_at_5"] == (1.0 if pair["best_submap_rank"] <= 5 else 0.0)
    assert summary["recall_half_at_1"] == (1.0 if pair["half_overlap_rank"] == 1 else 0.0)
    assert "proposal (best/half)" in printed


def test_release_keeps_the_weights_and_drops_the_optimiser(tiny_index, tmp_path, capsys):
    outcome = run_training(tiny_config(tiny_index, tmp_path / "run", steps=1))
    source = outcome.last_checkpoint
    released = tmp_path / "release.pt"
    assert main(["release", str(source), str(released)]) == 0
    full, slim = load_checkpoint(source), load_checkpoint(released)
    assert "optimizer" in full and "optimizer" not in slim and "rng" not in slim
    assert slim["step"] == full["step"] and slim["model_config"] == full["model_config"]
    assert set(slim["model"]) == set(full["model"])
    for name, tensor in full["model"].items():
        assert torch.equal(slim["model"][name], tensor)
    assert released.stat().st_size < source.stat().st_size
    before = released.read_bytes()
    capsys.readouterr()
    assert main(["release", str(source), str(released)]) == 2
    assert "exists already" in capsys.readouterr().err
    assert released.read_bytes() == before


# tilt augmentation, workers, device, warm start, proposal recall ---------------------------
def test_tilt_mixture_bounds_and_shares():
    from uppnet.augment import augmentation_rotation, rotation_tilt_deg

    config = AugmentConfig(max_tilt_deg=30.0, tilt_core_deg=10.0, tilt_core_probability=0.7)
    rng = np.random.default_rng(11)
    tilts = np.array([rotation_tilt_deg(augmentation_rotation(rng, config)) for _ in range(4000)])
    largest = np.abs(tilts).max(axis=1)
    assert np.abs(tilts).max() <= 30.0 + 1e-9
    assert np.abs(tilts).max() > 29.0  # the full interval is reached
    # P(max(|pitch|, |roll|) <= 10) = 0.7 + 0.3 * (1/3)^2 = 0.7333; beyond 20 deg: 0.3 * (1 - (2/3)^2)
    assert np.mean(largest <= 10.0) == pytest.approx(0.7 + 0.3 / 9.0, abs=0.025)
    assert np.mean(largest > 20.0) == pytest.approx(0.3 * (1 - 4.0 / 9.0), abs=0.02)
    # each angle is symmetric about 0
    assert abs(float(np.mean(tilts))) < 0.5
    # tilt_core_probability = 0: one uniform interval (the old rule); core clipped to the max
    single = AugmentConfig(max_tilt_deg=5.0, tilt_core_probability=0.0)
    flat = np.array([rotation_tilt_deg(augmentation_rotation(rng, single)) for _ in range(2000)])
    assert np.abs(flat).max() <= 5.0 + 1e-9 and np.mean(np.abs(flat) <= 2.5) == pytest.approx(0.5, abs=0.04)
    narrow = AugmentConfig(max_tilt_deg=2.5)  # tilt_core_deg 10 > max: clipped to 2.5
    assert np.abs(rotation_tilt_deg(augmentation_rotation(rng, narrow))).max() <= 2.5 + 1e-9
    with pytest.raises(UppnetError):
        AugmentConfig(tilt_core_probability=1.5)
    default = load_train_config(DEFAULT_CONFIG)
    assert (default.augment.max_tilt_deg, default.augment.tilt_core_deg,
            default.augment.tilt_core_probability) == (30.0, 10.0, 0.7)
    assert default.supervision.train_submaps == 0 and default.supervision.max_train_submaps == 48


def test_loader_workers_give_the_samples_of_the_steps(tiny_index):
    from uppnet.dataset import step_loader

    model_config = ModelConfig().replace(**TINY_MODEL)
    dataset = PairDataset(tiny_index, model_config, AugmentConfig(), seed=2)
    direct = [dataset.numpy_sample_at_step(step) for step in range(2, 5)]
    loaded = list(step_loader(dataset, 2, 5, num_workers=2, prefetch_factor=1, seed=2))
    assert len(loaded) == 3
    for one, other in zip(direct, loaded):
        np.testing.assert_array_equal(one.query_points[0], other.query_points[0])
        np.testing.assert_array_equal(one.submap_labels, other.submap_labels)
        np.testing.assert_array_equal(one.patch_pairs, other.patch_pairs)


def test_cpu_device_with_a_worker_matches_the_in_process_run(tiny_index, tmp_path):
    plain = run_training(tiny_config(tiny_index, tmp_path / "plain", steps=2))
    worker = run_training(tiny_config(tiny_index, tmp_path / "worker", steps=2, device="cpu",
                                      num_workers=1))
    for a, b in zip(plain.rows, worker.rows):
        assert a["total"] == pytest.approx(b["total"], rel=1e-6)
    assert all(math.isfinite(row["total"]) for row in worker.rows)
    payload = load_checkpoint(worker.last_checkpoint)
    assert all(tensor.device.type == "cpu" for tensor in payload["model"].values())
    with pytest.raises(UppnetError, match="device"):
        tiny_config(tiny_index, tmp_path / "bad", device="tpu")
    if not torch.cuda.is_available():
        from uppnet.train import resolve_device

        assert resolve_device("auto").type == "cpu"
        with pytest.raises(UppnetError, match="no GPU"):
            resolve_device("cuda")


def test_warm_start_loads_identical_weights_and_a_fresh_optimiser(tiny_index, tmp_path, capsys):
    from uppnet.checkpoint import load_initial_weights
    from uppnet.model import UPPNet

    source = run_training(tiny_config(tiny_index, tmp_path / "source", steps=2)).last_checkpoint
    released = tmp_path / "weights.pt"
    assert main(["release", str(source), str(released)]) == 0
    weights = load_checkpoint(released)["model"]
    model_config = ModelConfig().replace(**TINY_MODEL)
    model = UPPNet(model_config)
    load_initial_weights(model, released, model_config)
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, weights[name]), name
    # a warm-started run of 0 updates would be pointless; after 1 step its first loss is the
    # loss of the released weights, i.e. not the random-init loss of the same seed
    warm = run_training(tiny_config(tiny_index, tmp_path / "warm", steps=1, init_weights=str(released)))
    cold = run_training(tiny_config(tiny_index, tmp_path / "cold", steps=1))
    assert warm.rows[0]["total"] != pytest.approx(cold.rows[0]["total"], rel=1e-4)
    payload = load_checkpoint(warm.last_checkpoint)
    assert payload["step"] == 1
    assert all(state["step"] == 1 for state in payload["optimizer"]["state"].values())  # fresh Adam
    # a different model config is refused with one line
    other = ModelConfig().replace(**{**TINY_MODEL, "super_dim": 32, "descriptor_dim": 32})
    with pytest.raises(UppnetError, match="model config differs"):
        load_initial_weights(UPPNet(other), released, other)
    capsys.readouterr()
    assert main(["--config", str(DEFAULT_CONFIG), "--train-index", str(tiny_index),
                 "--out", str(tmp_path / "mismatch"), "--init-weights", str(released)]) == 2
    assert "model config differs" in capsys.readouterr().err


def test_proposal_recall_on_a_constructed_case():
    from uppnet.evaluate import PairEvaluation, proposal_ranks, recall_at, summarize

    overlap = np.array([0.10, 0.60, 0.35, 0.00, 0.25])
    # proposal order: 3, 2, 0, 1, 4 -> the best (1) is 4th, the first good one (2: 0.35 >= 0.3) 2nd
    distances = np.array([0.3, 0.4, 0.2, 0.1, 0.5])
    assert proposal_ranks(distances, overlap) == (4, 2)
    assert proposal_ranks(np.array([0.9, 0.0, 0.5, 0.5, 0.5]), overlap) == (1, 1)
    # ties in distance go by submap index (as rank_submaps' stable argsort)
    assert proposal_ranks(np.zeros(5), overlap) == (2, 2)
    with pytest.raises(UppnetError):
        proposal_ranks(np.zeros(3), overlap)
    assert recall_at([4, 1, 2, 6], (1, 3, 5)) == (0.25, 0.5, 0.75)

    def row(best_rank, half_rank):
        return PairEvaluation(sequence="s", query_frame=0, registered=True, pipeline_registered=True,
                              rotation_error_deg=1.0, translation_error=0.1, inlier_ratio=0.5,
                              inlier_count=10, correspondences=20, reason="ok", rho_s=0.0,
                              rho_p=0.0, seconds=1.0, num_submaps=9, best_submap_rank=best_rank,
                              half_overlap_rank=half_rank, best_submap_overlap=0.5)

    summary = summarize([row(4, 2), row(1, 1), row(7, 6), row(3, 1)])
    assert summary.recalls() == {"recall_best_at_1": 0.25, "recall_best_at_3": 0.5,
                                 "recall_best_at_5": 0.75, "recall_half_at_1": 0.5,
                                 "recall_half_at_3": 0.75, "recall_half_at_5": 0.75}


def test_validation_logs_proposal_recall_in_the_csv(tiny_index, tmp_path):
    outcome = run_training(tiny_config(tiny_index, tmp_path / "val", steps=1, val_index=str(tiny_index),
                                       val_pairs=1, validate_at_end=True))
    rows = read_metrics(tmp_path / "val" / "metrics.csv")
    assert rows[-1]["val_pairs"] == 1
    for name in ("val_recall_best_at_1", "val_recall_best_at_3", "val_recall_best_at_5",
                 "val_recall_half_at_1", "val_recall_half_at_3", "val_recall_half_at_5"):
        assert rows[-1][name] in (0.0, 1.0) and outcome.rows[-1][name] == rows[-1][name]
    assert rows[-1]["val_recall_best_at_1"] <= rows[-1]["val_recall_best_at_5"]
    assert rows[-1]["val_recall_half_at_1"] >= rows[-1]["val_recall_best_at_1"]


def test_level_like_runtime_turns_a_camera_frame_upright_and_keeps_the_truth():
    """A depth camera looking along its z at a room (floor the largest plane): after the
    runtime's levelling the ground truth has no roll or pitch left, and T' q' = T q."""
    from uppnet.augment import level_like_runtime, rotation_tilt_deg
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    floor = np.column_stack([rng.uniform(-2, 2, 6000), rng.uniform(0.5, 4, 6000), np.zeros(6000)])
    wall = np.column_stack([rng.uniform(-2, 2, 2500), np.full(2500, 4.0), rng.uniform(0, 2.5, 2500)])
    box = np.column_stack([rng.uniform(0.5, 1.0, 800), rng.uniform(1.5, 2.0, 800), rng.uniform(0, 0.7, 800)])
    world = np.concatenate([floor, wall, box])                    # the map frame: z up
    camera_to_world = np.eye(4)
    # the camera's z looks along world y, tipped 30 deg down; its y points down, turned 20 deg
    camera_to_world[:3, :3] = Rotation.from_euler("ZXY", [20, -120, 0], degrees=True).as_matrix()
    camera_to_world[:3, 3] = [0.1, -0.5, 1.4]
    query = (world - camera_to_world[:3, 3]) @ camera_to_world[:3, :3]   # world -> camera
    assert np.abs(rotation_tilt_deg(camera_to_world[:3, :3])).max() > 30
    levelled, T = level_like_runtime(query, camera_to_world, 0.05)
    np.testing.assert_allclose(levelled @ T[:3, :3].T + T[:3, 3], world, atol=1e-4)
    tilt = np.arccos(np.clip(T[2, 2], -1.0, 1.0))                 # angle between the two z axes
    assert np.degrees(tilt) < 2.0
