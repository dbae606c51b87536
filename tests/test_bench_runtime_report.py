"""benchmarks/bench_runtime.py's README section: totals, the speed targets judged from the numbers,
and the splice between its markers (no pipeline run: a made-up result)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _bench_runtime():
    spec = importlib.util.spec_from_file_location("bench_runtime",
                                                  REPO / "benchmarks" / "bench_runtime.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _report(bench) -> dict:
    medians = {"onnx_cold": {"total": 1.8, "map_index": 0.7, "level": 0.04},
               "onnx_cached": {"total": 0.9, "level": 0.05, "backbone": 0.2},
               "torch": {"total": 4.0}, "bev_cold": {"total": 2.0}, "bev_cached": {"total": 1.5}}
    return {"medians": medians, "ratios": bench.speed_ratios(medians),
            "machine": {"cpu_model": "test CPU", "usable_cores": 2}, "git_commit": "abc123",
            "settings": {"map": "m.npy", "scan": "s.bin", "model": "x.pt", "threads": 2,
                         "repeats": 3},
            "onnx": {"peak_rss_mib": 512.0,
                     "profile": {"medians": {"attention": 0.5, "super_matching": 0.2,
                                             "super_matching.sinkhorn": 0.1}}}}


def test_readme_section_judges_each_target_from_the_numbers():
    bench = _bench_runtime()
    text = bench.readme_section(_report(bench))
    assert "| total (s) | 1.80 | 0.90 | 4.00 | 2.00 | 1.50 |" in text
    assert "onnx_cached 0.90 s (target <= 1.0 s: met)" in text
    assert "onnx_cold 1.80 s (target <= 2.0 s: met)" in text
    # 0.9 / 1.5 = 0.60 > 0.5; 1.8 / 2.0 = 0.90 <= 1.0; 1.8 / 4.0 = 0.45 <= 0.5
    assert "onnx_cached_over_bev_cached 0.60 (target <= 0.5: not met)" in text
    assert "onnx_cold_over_bev_cold 0.90 (target <= 1.0: met)" in text
    assert "onnx_over_torch 0.45 (target <= 0.5: met)" in text
    assert "| &nbsp;&nbsp;sinkhorn | 0.100 |" in text and "| map_index (onnx_cold) | 0.700 |" in text


def test_from_json_rewrites_only_the_marked_block(tmp_path):
    bench = _bench_runtime()
    result = tmp_path / "result.json"
    result.write_text(json.dumps(_report(bench)))
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n{bench.README_START}\nstale table\n{bench.README_END}\nafter\n")
    assert bench.main(["--from-json", str(result), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("# x\n\nbefore\n") and text.endswith(f"{bench.README_END}\nafter\n")
    assert "stale table" not in text and "| total (s) | 1.80 |" in text


def test_index_pairs_are_evenly_spaced_positives_with_paths_next_to_the_index(tmp_path):
    bench = _bench_runtime()
    identity = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    lines = [json.dumps({"map": f"maps/m{i}.npy", "query": f"queries/q{i}.bin",
                         "T": None if i == 3 else identity, "negative": i == 3,
                         "rho_s": 1.0, "rho_p": 1.0, "overlap": 0.5, "sequence": "00",
                         "query_frame": i, "map_frames": [0], "range": 300, "hop": 10})
             for i in range(11)]
    index = tmp_path / "pairs.jsonl"
    index.write_text("\n".join(lines) + "\n")
    pairs = bench.index_pairs(index, 4)
    # 10 positives (pair 3 is a negative): positions 0, 3, 6, 9 of them
    assert [Path(p["scan"]).name for p in pairs] == ["q0.bin", "q4.bin", "q7.bin", "q10.bin"]
    assert all(Path(p["map"]).parent == tmp_path / "maps" for p in pairs)
    assert len(bench.index_pairs(index, 50)) == 10


def test_readme_section_names_the_pairs_of_an_index_run():
    bench = _bench_runtime()
    report = _report(bench)
    report["settings"].update(map=None, scan=None, index="grid/pairs.jsonl",
                              pairs=[{"map": "a", "scan": "b"}] * 12)
    text = bench.readme_section(report)
    assert text.startswith("12 pairs of `grid/pairs.jsonl` (evenly spaced)")
    assert "| total (s) | 1.80 | 0.90 | 4.00 | 2.00 | 1.50 |" in text


def test_write_measurement_adds_the_machine_and_commit(tmp_path):
    import json

    from uppnet_runtime.provenance import write_measurement

    path = write_measurement(tmp_path / "deep" / "m.json", {"rows": {"a": 1}, "threshold": 0.6})
    written = json.loads(path.read_text())
    assert written["rows"] == {"a": 1} and written["threshold"] == 0.6
    assert written["machine"]["usable_cores"] >= 1
    assert set(written) == {"rows", "threshold", "machine", "commit"}
