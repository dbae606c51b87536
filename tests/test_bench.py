"""uppnet-bench: baselines recover known transforms, aggregation math, resume, scaling fits."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from uppnet.bench.evaluate import (BenchPair, ResultStore, aggregate, evenly_spaced, run_benchmark,
                                   runtime_ratios, summarize_rows)
from uppnet.bench.methods import MethodResult
from uppnet.bench.scaling import fit_growth, occupied_area, tiled_map
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.metrics import rotation_error_deg, translation_error
from uppnet_runtime.se3 import invert_transform, make_transform, rotation_about_z, transform_points


@pytest.fixture(scope="module")
def outdoor_pair():
    """A simulated KITTI-UPP style pair whose query is turned by 137 deg and moved by (12, -7, 1) m."""
    from uppnet.data import synthetic_pair

    map_points, query_points, truth = synthetic_pair(seed=0)
    motion = make_transform(rotation_about_z(np.deg2rad(137.0)), np.array([12.0, -7.0, 1.0]))
    moved = transform_points(motion, query_points).astype(np.float32)
    return map_points, moved, truth @ invert_transform(motion)


def test_bev_search_recovers_known_transform(outdoor_pair):
    from uppnet.bench.bev import BevCorrelativeSearch

    map_points, query_points, truth = outdoor_pair
    result = BevCorrelativeSearch().register(map_points, query_points, seed=0)
    assert rotation_error_deg(result.transformation, truth) < 1.0
    assert translation_error(result.transformation, truth) < 0.3
    assert result.correspondences is None
    assert result.extra["fitness"] > 0.8
    assert result.accepted and result.score == result.extra["fitness"]  # fitness > 0 accepts


def test_bev_map_cache_gives_the_same_pose(outdoor_pair):
    from uppnet.bench.bev import BevCorrelativeSearch

    map_points, query_points, truth = outdoor_pair
    method = BevCorrelativeSearch()
    prepared = method.prepare_map(map_points)
    first = method.register_prepared(prepared, query_points, seed=0)
    assert len(prepared.spectra) == 1  # the map's FFT is cached for this padded size
    assert not any(stage.startswith("map_") and stage != "map_fft" for stage in first.timings)
    cold = method.register(map_points, query_points, seed=0)
    np.testing.assert_allclose(first.transformation, cold.transformation, atol=1e-9)


def test_fpfh_ransac_recovers_known_transform(outdoor_pair):
    from uppnet.bench.classical import build

    map_points, query_points, truth = outdoor_pair
    coarse = build("fpfh_ransac").register(map_points, query_points, seed=0)
    assert rotation_error_deg(coarse.transformation, truth) < 5.0
    assert translation_error(coarse.transformation, truth) < 2.0
    src, dst = coarse.correspondences
    assert src.shape == dst.shape and src.shape[0] == coarse.extra["query_points_down"]
    assert coarse.accepted and coarse.score == coarse.extra["global_fitness"]
    refined = build("fpfh_ransac_icp").register(map_points, query_points, seed=0)
    assert rotation_error_deg(refined.transformation, truth) < 1.0
    assert translation_error(refined.transformation, truth) < 0.5
    assert refined.score == refined.extra["icp_fitness"]  # the final stage's fitness


def test_icp_row_refines_the_global_stage_of_its_row_without_icp(outdoor_pair):
    from uppnet.bench.classical import GlobalStageStore, build

    map_points, query_points, truth = outdoor_pair
    store = GlobalStageStore(capacity=1)
    coarse_method, refined_method = build("fpfh_ransac"), build("fpfh_ransac_icp")
    coarse_method.global_stages = refined_method.global_stages = store
    coarse = coarse_method.register(map_points, query_points, seed=0)
    refined = refined_method.register(map_points, query_points, seed=0)
    assert len(store) == 1 and not coarse.extra["global_stage_reused"] and coarse.reused_s == 0.0
    assert refined.extra["global_stage_reused"]
    assert refined.reused_s == pytest.approx(sum(
        seconds for stage, seconds in coarse.timings.items() if not stage.startswith("map_")),
        rel=0.2)
    assert refined.extra["global_fitness"] == coarse.extra["global_fitness"]
    assert set(coarse.timings) < set(refined.timings)  # the global stages, then "icp"
    assert rotation_error_deg(refined.transformation, truth) < 1.0
    # another seed is another global stage; the store keeps the newest only
    build_again = build("fpfh_ransac_icp")
    build_again.global_stages = store
    other = build_again.register(map_points, query_points, seed=1)
    assert not other.extra["global_stage_reused"] and len(store) == 1
    # a method without a store solves every call
    alone = build("fpfh_ransac_icp")
    alone.global_stages = None
    assert not alone.register(map_points, query_points, seed=0).extra["global_stage_reused"]


def test_reused_seconds_count_in_the_latency(tmp_path):
    pairs, truths = _toy_pairs(1)

    class Reusing(_CountingMethod):
        def register(self, map_points, query_points, seed, sensor_origin=None):
            result = super().register(map_points, query_points, seed, sensor_origin)
            result.reused_s = 7.5
            return result

    rows = run_benchmark([Reusing("reusing", 0.0, truths)], pairs,
                         ResultStore(tmp_path / "r.jsonl"), progress=False)
    assert 7.5 <= rows[0]["latency_cold_s"] < 7.5 + rows[0]["run_s"]
    assert rows[0]["run_s"] < 7.5


def test_bev_levelling_undoes_a_tilt():
    from uppnet.bench.bev import BevParams, levelling_rotation

    rng = np.random.default_rng(3)
    ground = np.column_stack([rng.uniform(-30, 30, (4000, 2)), rng.normal(0.0, 0.02, 4000)])
    poles = np.column_stack([rng.uniform(-30, 30, (300, 2)), rng.uniform(0.5, 6.0, 300)])
    cloud = np.vstack([ground, poles])
    tilt = make_transform(np.array([[1, 0, 0], [0, np.cos(2.8), -np.sin(2.8)],
                                    [0, np.sin(2.8), np.cos(2.8)]]), np.zeros(3))  # upside down-ish
    tilted = transform_points(tilt, cloud)
    levelling = levelling_rotation(tilted, BevParams(), seed=0)
    up = levelling @ tilt[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert up[2] > math.cos(np.deg2rad(1.0))


# --------------------------------------------------------------------------------------------
# aggregation
# --------------------------------------------------------------------------------------------

def _row(method, pair, registered, re, te, ir=None, cold=1.0, cached=None, rho=(2.0, 3.0), error=None):
    return {"method": method, "index": "idx", "pair_id": pair, "range": 300, "hop": 10,
            "registered": registered, "re_deg": re, "te_m": te, "inlier_ratio": ir,
            "rho_s": rho[0], "rho_p": rho[1], "latency_cold_s": cold, "latency_cached_s": cached,
            "timings": {} if cold is None else {"a": cold / 2},
            "peak_rss_mb": None if cold is None else 100.0 + cold, "error": error}


def test_summary_means_over_registered_pairs_only():
    rows = [_row("m", "p0", True, 1.0, 0.2, ir=0.5, cold=1.0, rho=(2.0, 4.0)),
            _row("m", "p1", True, 3.0, 0.6, ir=0.1, cold=2.0, rho=(4.0, 8.0)),
            _row("m", "p2", False, 40.0, 9.0, ir=0.0, cold=3.0, rho=(6.0, 12.0)),
            _row("m", "p3", False, None, None, cold=None, error="RuntimeError: x")]
    summary = summarize_rows(rows)
    assert summary["num_pairs"] == 4 and summary["num_registered"] == 2
    assert summary["num_errors"] == 1
    assert summary["rr"] == pytest.approx(0.5)
    assert summary["re_deg"] == pytest.approx(2.0)
    assert summary["te_m"] == pytest.approx(0.4)
    assert summary["ir"] == pytest.approx(0.2)
    assert summary["rho_s"] == pytest.approx(3.5)  # over all pairs, the failed one included
    assert summary["latency_cold_median_s"] == pytest.approx(2.0)
    assert summary["latency_cold_p90_s"] == pytest.approx(2.8)
    assert summary["latency_cached_median_s"] is None
    assert summary["stages"]["a"]["median_s"] == pytest.approx(1.0)
    assert summary["peak_rss_max_mb"] == pytest.approx(103.0)


def test_summary_without_registered_pairs_or_correspondences():
    summary = summarize_rows([_row("m", "p0", False, 30.0, 5.0), _row("m", "p1", False, 20.0, 3.0)])
    assert summary["rr"] == 0.0
    assert summary["re_deg"] is None and summary["te_m"] is None and summary["ir"] is None


def test_aggregate_groups_per_method_and_ratio():
    rows = [_row("uppnet_torch", "p0", True, 1.0, 0.1, cold=4.0),
            _row("uppnet_torch", "p1", True, 1.0, 0.1, cold=6.0),
            _row("uppnet_onnx", "p0", True, 1.0, 0.1, cold=1.0),
            _row("uppnet_onnx", "p1", False, 9.0, 9.0, cold=2.0),
            _row("bev", "p0", True, 1.0, 0.1)]
    table = aggregate(rows, ["bev", "uppnet_onnx", "uppnet_torch"])
    assert [r["method"] for r in table] == ["bev", "uppnet_onnx", "uppnet_torch"]
    assert table[1]["rr"] == pytest.approx(0.5)
    (ratio,) = runtime_ratios(rows)
    assert ratio["num_pairs"] == 2
    assert ratio["ratio"] == pytest.approx(1.5 / 5.0)


def test_evenly_spaced_subset():
    assert evenly_spaced(list(range(10)), 3) == [0, 4, 9]
    assert evenly_spaced(list(range(4)), None) == [0, 1, 2, 3]
    assert evenly_spaced(list(range(4)), 10) == [0, 1, 2, 3]


def test_pairs_name_their_index_relative_to_the_current_folder(tmp_path, monkeypatch):
    """The index a row records (and resumes by) is no machine path: relative to the folder the
    bench runs in, ``../`` for an index beside it, whatever form the argument had."""
    from uppnet.bench.evaluate import pairs_from_index

    index = tmp_path / "data" / "set" / "pairs.jsonl"
    index.parent.mkdir(parents=True)
    line = {"map": "maps/m.npy", "query": "queries/q.bin", "T": np.eye(4).tolist(), "rho_s": 1.0,
            "rho_p": 2.0, "overlap": 0.9, "sequence": "08", "query_frame": 5, "map_frames": [0, 1],
            "range": 300, "hop": 10}
    index.write_text(json.dumps(line) + "\n")
    (tmp_path / "repo").mkdir()
    monkeypatch.chdir(tmp_path / "repo")
    for given in (index, "../data/set/pairs.jsonl", tmp_path / "repo" / ".." / "data" / "set" / "pairs.jsonl"):
        (pair,) = pairs_from_index(given)
        assert pair.index == "../data/set/pairs.jsonl"
    monkeypatch.chdir(tmp_path)
    assert pairs_from_index(index)[0].index == "data/set/pairs.jsonl"


# --------------------------------------------------------------------------------------------
# resume
# --------------------------------------------------------------------------------------------

class _CountingMethod:
    """Returns the ground truth shifted by ``offset`` metres; counts its calls."""

    def __init__(self, name: str, offset: float, truths: dict) -> None:
        self.name, self.params, self.offset, self.truths, self.calls = name, {}, offset, truths, 0

    def register(self, map_points, query_points, seed, sensor_origin=None):
        self.calls += 1
        transformation = self.truths[float(query_points[0, 0])].copy()
        transformation[0, 3] += self.offset
        correspondences = (query_points[:4].astype(np.float64),
                           transform_points(transformation, query_points[:4]))
        return MethodResult(transformation, correspondences, {"solve": 0.01})


def _toy_pairs(count: int):
    truths, pairs = {}, []
    for i in range(count):
        query = np.random.default_rng(i).normal(size=(20, 3)).astype(np.float32)
        query[0, 0] = 100.0 + i  # identifies the pair inside the fake method
        truth = make_transform(rotation_about_z(0.1 * i), np.array([i, 0.0, 0.0]))
        truths[float(query[0, 0])] = truth
        map_points = transform_points(truth, query).astype(np.float32)
        pairs.append(BenchPair(pair_id=f"p{i}", index="toy", load_map=lambda m=map_points: m,
                               load_query=lambda q=query: q, T=truth, map_key=f"m{i}"))
    return pairs, truths


def test_resume_skips_finished_pairs(tmp_path):
    pairs, truths = _toy_pairs(3)
    good = _CountingMethod("good", 0.0, truths)
    off = _CountingMethod("off", 3.0, truths)
    store = ResultStore(tmp_path / "pairs.jsonl")
    rows = run_benchmark([good, off], pairs[:2], store, progress=False)
    assert len(rows) == 4 and good.calls == 2 and off.calls == 2

    # a new process: reads the file, runs only the missing pair
    store = ResultStore(tmp_path / "pairs.jsonl")
    rows = run_benchmark([good, off], pairs, store, progress=False)
    assert [(r["method"], r["pair_id"]) for r in rows] == [("good", "p2"), ("off", "p2")]
    assert good.calls == 3 and off.calls == 3

    # an interrupted write (a cut last line) is re-run, nothing else
    lines = (tmp_path / "pairs.jsonl").read_text().splitlines()
    (tmp_path / "pairs.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:25])
    store = ResultStore(tmp_path / "pairs.jsonl")
    rows = run_benchmark([good, off], pairs, store, progress=False)
    assert [(r["method"], r["pair_id"]) for r in rows] == [("off", "p2")]

    table = {r["method"]: r for r in aggregate(ResultStore(tmp_path / "pairs.jsonl").rows)}
    assert table["good"]["rr"] == 1.0 and table["good"]["ir"] == pytest.approx(1.0)
    assert table["off"]["rr"] == 0.0 and table["off"]["ir"] == 0.0  # 3 m off: no inlier at 0.6 m
    saved = [json.loads(line) for line in (tmp_path / "pairs.jsonl").read_text().splitlines()
             if line.strip().endswith("}")]
    assert all(row["rho_p"] == pytest.approx(1.0) for row in saved)  # computed from the clouds


def test_a_failing_method_counts_as_not_registered(tmp_path):
    class Broken:
        name, params = "broken", {}

        def register(self, map_points, query_points, seed, sensor_origin=None):
            raise RuntimeError("no features")

    pairs, _ = _toy_pairs(2)
    rows = run_benchmark([Broken()], pairs, ResultStore(tmp_path / "r.jsonl"), progress=False)
    assert [r["error"] for r in rows] == ["RuntimeError: no features"] * 2
    assert summarize_rows(rows)["rr"] == 0.0


# --------------------------------------------------------------------------------------------
# scaling, real data, CLI
# --------------------------------------------------------------------------------------------

def test_growth_fit_and_tiling():
    area = np.array([1e3, 2e3, 4e3, 8e3])
    fit = fit_growth(area, 0.5 + 2e-4 * area)
    assert fit["linear_slope_per_m2"] == pytest.approx(2e-4)
    assert fit["linear_r2"] == pytest.approx(1.0)
    assert fit_growth(area, 3e-3 * area ** 2)["loglog_slope"] == pytest.approx(2.0)
    assert fit_growth([5.0, 5.0], [1.0, 2.0]) is None

    grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2)
    tile = np.column_stack([grid + 0.5, np.zeros(100)]).astype(np.float32)
    tiled = tiled_map(tile, [tile, tile], gap=50.0)
    np.testing.assert_array_equal(tiled[:100], tile)  # the base tile keeps its coordinates
    assert occupied_area(tile) == 100.0 and occupied_area(tiled) == 300.0


def test_real_pairs_have_consistent_ground_truth(kitti_excerpt):
    from scipy.spatial import cKDTree

    from uppnet.bench.real import RealPairParams, real_pairs

    pairs = real_pairs(kitti_excerpt, RealPairParams(crop_radius=20.0), seed=1)
    assert len(pairs) == 6
    pair = pairs[2]
    query = pair.load_query()
    assert np.linalg.norm(query[:, :2], axis=1).max() > 20.0  # moved and rotated, not at the sensor
    distances, _ = cKDTree(pair.load_map()).query(transform_points(pair.T, query[::20]))
    assert np.median(distances) < 0.1
    assert pair.rho_p > 1.0
    # the scanner moved with the scan: T maps its recorded position onto the frame's sensor pose
    from uppnet.data.kitti import KittiSequence

    sensor_in_map = transform_points(pair.T, np.asarray(pair.sensor_origin)[None])[0]
    sensor_pose = KittiSequence(kitti_excerpt, "00").velodyne_poses[pair.query_frame]
    np.testing.assert_allclose(sensor_in_map, sensor_pose[:3, 3], atol=1e-6)


def test_data_locations_read_the_environment_first(tmp_path, monkeypatch):
    from uppnet.bench import locations

    split = Path("kitti-upp") / "test" / "pairs.jsonl"
    monkeypatch.delenv("UPPNET_DATA", raising=False)
    monkeypatch.delenv("UPPNET_KITTI_EXCERPT", raising=False)
    # unset: the checkout's data/, then the folders beside the checkout (the layout before)
    assert locations.test_split_candidates() == (locations.REPO / "data" / split,
                                                 locations.REPO.parent / "data" / split)
    assert locations.kitti_excerpt() == locations.REPO.parent / "shared" / "data" / \
        "kitti-odometry-00-excerpt"
    monkeypatch.setenv("UPPNET_DATA", str(tmp_path / "data"))
    monkeypatch.setenv("UPPNET_KITTI_EXCERPT", str(tmp_path / "excerpt"))
    assert locations.test_split_candidates() == (tmp_path / "data" / split,
                                                 locations.REPO / "data" / split,
                                                 locations.REPO.parent / "data" / split)
    assert locations.kitti_excerpt() == tmp_path / "excerpt"
    monkeypatch.setenv("UPPNET_KITTI_EXCERPT", "  ")  # blank counts as unset
    assert locations.kitti_excerpt() == locations.SIBLING_EXCERPT


def test_run_takes_the_first_existing_default_index(tmp_path, monkeypatch):
    from uppnet.bench import cli

    first, second = tmp_path / "a" / "pairs.jsonl", tmp_path / "b" / "pairs.jsonl"
    second.parent.mkdir()
    second.write_text("")
    monkeypatch.setattr(cli, "DEFAULT_INDEX_CANDIDATES", (first, second))
    assert cli._index_paths(None) == [second]
    second.unlink()
    assert cli._index_paths(None) == []


def test_cli_missing_index_is_a_one_line_error(tmp_path, capsys):
    from uppnet.bench.cli import main

    code = main(["run", "--index", str(tmp_path / "none.jsonl"), "--no-real",
                 "--methods", "bev", "--out", str(tmp_path)])
    assert code == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert error[-1].startswith("error: ") and "none.jsonl" in error[-1]


def test_every_subcommand_has_a_handler(capsys):
    import argparse

    from uppnet.bench.cli import _parser, command_handlers, main

    actions = [a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction)]
    assert sorted(actions[0].choices) == sorted(command_handlers())
    assert main(["city", "--blocks", "three"]) == 2
    assert "--blocks must be integers" in capsys.readouterr().err


def test_readme_splice_replaces_only_the_marked_block(tmp_path):
    from uppnet.bench.report import README_END, README_START, splice_into_readme

    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n{README_START}\nold table\n{README_END}\nafter\n")
    splice_into_readme(readme, "| a | b |\n|---|---|\n| 1 | 2 |\n")
    text = readme.read_text()
    assert "old table" not in text and "| 1 | 2 |" in text
    assert text.startswith("# title\n\nbefore\n") and text.endswith(f"{README_END}\nafter\n")
    splice_into_readme(readme, "| a | b |\n|---|---|\n| 3 | 4 |\n")
    assert readme.read_text().count(README_START) == 1 and "| 1 | 2 |" not in readme.read_text()
    bare = tmp_path / "BARE.md"
    bare.write_text("no markers\n")
    with pytest.raises(UppnetError, match="markers"):
        splice_into_readme(bare, "x")
    assert bare.read_text() == "no markers\n"
