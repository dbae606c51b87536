"""Edge build measurements (issue 27): per-stage peak memory and the bench_edge report."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from uppnet_runtime.timing import StagePeaks, Stopwatch

REPO = Path(__file__).resolve().parents[1]


def test_stage_peaks_see_a_stage_s_allocation_and_pass_it_to_the_enclosing_stage():
    watch = Stopwatch()
    with StagePeaks() as peaks:
        if not peaks.available:
            pytest.skip("the high-water mark cannot be reset on this machine")
        with watch.stage("outer"):
            with watch.stage("inner"):
                block = np.ones(200 * 2**20 // 8)  # 200 MiB, touched
                block[::512] = 2.0
                del block
            with watch.stage("small"):
                small = np.ones(2**20 // 8)
                del small
    assert peaks.peaks_mb["inner"] - peaks.peaks_mb["small"] > 150.0
    assert peaks.peaks_mb["outer"] >= peaks.peaks_mb["inner"]
    assert set(watch.timings) == {"outer", "inner", "small"}
    # outside a StagePeaks nothing is recorded
    with watch.stage("later"):
        pass
    assert "later" not in peaks.peaks_mb and StagePeaks.active is None


def _bench_edge():
    spec = importlib.util.spec_from_file_location("bench_edge", REPO / "benchmarks" / "bench_edge.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_edge_report_tables_and_readme_section(tmp_path):
    bench = _bench_edge()
    report = {
        "machine": {"cpu_model": "test cpu", "usable_cores": 2}, "git_commit": "0123456789abcdef",
        "model": "models/uppnet-default",
        "runs": [{"provider": "openvino", "precision": "int8", "threads": 2,
                  "providers": ["OpenVINOExecutionProvider", "CPUExecutionProvider"],
                  "replaced_blocks": ["attention"],
                  "pairs": {"grid": {"pairs": 4, "rr": 1.0, "accepted_right": 4,
                                     "wrong_accepted": 0, "cached_median_s": 0.512,
                                     "cold_median_s": 1.5, "peak_cached_mb": 350.4,
                                     "peak_cold_mb": 600.6}},
                  "stage_peaks": {"available": True, "pair": "p", "cold_mb": {"backbone": 390.0},
                                  "cached_mb": {"backbone": 380.0}},
                  "processes": [{"map": "examples/map.ply", "scan": "examples/scan.bin",
                                 "cached_median_s": 1.25, "cached_peak_mb": 233.0,
                                 "cold_median_s": 2.5, "cold_peak_mb": 330.0,
                                 "registered": True}]}],
        "skipped_providers": [{"provider": "cuda", "reason": "execution provider 'cuda' is not "
                                                           "installed in this onnxruntime"}]}
    text = bench.markdown(report)
    assert "| OpenVINO | int8 | 2 | grid (4) | 4 / 0 | 0.51 | 1.50 | 350 | 601 |" in text
    assert "| OpenVINO | int8 | 2 | attention | examples/map.ply + scan.bin | 1.25 | 233 | 2.50 | " \
        "330 | yes |" in text
    assert "| backbone | 390 | 380 |" in text
    assert "Provider cuda skipped: execution provider 'cuda' is not installed" in text
    # a report written before the provider column reads as CPU
    del report["runs"][0]["providers"]
    assert "| CPU | int8 | 2 | grid (4) |" in bench.markdown(report)
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{bench.README_START}\nSTALE SECTION\n{bench.README_END}\ntail\n")
    bench.write_readme(readme, text)
    written = readme.read_text()
    assert written.startswith("intro\n") and written.endswith("tail\n") and "STALE SECTION" not in written
    assert text in written


def test_a_timed_child_keeps_its_bytecode_outside_the_tree(tmp_path, monkeypatch):
    bench = _bench_edge()
    monkeypatch.setenv("PYTHONDONTWRITEBYTECODE", "1")
    monkeypatch.setenv("UPPNET_EDGE_TEST", "kept")
    env = bench.child_environment(tmp_path / "pycache")
    assert "PYTHONDONTWRITEBYTECODE" not in env
    assert env["PYTHONPYCACHEPREFIX"] == str(tmp_path / "pycache")
    assert env["UPPNET_EDGE_TEST"] == "kept"


def test_a_provider_this_onnxruntime_lacks_is_reported_as_skipped(tmp_path):
    bench = _bench_edge()
    args = bench.parse_args(["--providers", "nosuchprovider", "--threads", "1",
                             "--out", str(tmp_path / "edge")])
    report = bench.measure(args)
    assert report["runs"] == []
    assert [entry["provider"] for entry in report["skipped_providers"]] == ["nosuchprovider"]
    assert "is not installed in this onnxruntime" in report["skipped_providers"][0]["reason"]
    assert report["onnxruntime"].count(".") >= 1
