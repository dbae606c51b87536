"""The grid report (``uppnet-bench report --grid``): exact table values from a small rows file,
the overlap groups, the runtime stages, the cost extrapolation, the targets and the README
section; the runner's nested pair order."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from uppnet.bench.grid import (README_END, README_START, GridParams, ablation_table, cost_estimate,
                               grid_report, load_grid_rows, spread_order, summarize_grid,
                               targets_check)
from uppnet.data.grid import GridCell
from uppnet.bench.cli import main as bench_main
from uppnet_runtime.errors import UppnetError


def _row(method: str, cell: str, number: int, registered: bool, re_deg: float, te_m: float,
         ir: float, rho_s: float, rho_p: float, run_s: float, overlap: float = 0.95,
         **extra) -> dict:
    return {"method": method, "index": f"{cell}/test-yaw", "pair_id": f"08/{number:06d}@m.npy",
            "negative": False, "registered": registered, "accepted": registered, "score": None,
            "re_deg": re_deg, "te_m": te_m, "inlier_ratio": ir, "rho_s": rho_s, "rho_p": rho_p,
            "overlap": overlap, "latency_cold_s": run_s, "latency_cached_s": None,
            "peak_rss_mb": 100.0, "run_s": run_s, "run_cpu_s": run_s / 2.0, "range": int(cell[1:].split("_")[0]),
            "hop": int(cell.split("_h")[1]), "error": None, "timings": {}, **extra}


def _write(out: Path, cell: str, method: str, rows: list[dict]) -> None:
    path = out / cell / f"{method}.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


@pytest.fixture
def grid_out(tmp_path: Path) -> Path:
    out = tmp_path / "results" / "grid"
    onnx = [(True, 1.0, 0.1, 0.1, 4.0, 10.0, 2.0), (True, 2.0, 0.2, 0.2, 6.0, 20.0, 4.0),
            (True, 3.0, 0.3, 0.3, 4.0, 10.0, 2.0), (False, 40.0, 9.0, 0.0, 6.0, 20.0, 4.0)]
    _write(out, "r300_h10", "uppnet_onnx",
           [_row("uppnet_onnx", "r300_h10", i, *values) for i, values in enumerate(onnx)])
    _write(out, "r300_h10", "fpfh_ransac",
           [_row("fpfh_ransac", "r300_h10", i, i == 0, 1.5 if i == 0 else 30.0,
                 0.5 if i == 0 else 8.0, 0.05, 4.0, 10.0, 1.0) for i in range(4)])
    overlaps = [(0.5, False), (0.7, True), (0.8, True), (0.9, True), (0.95, False)]
    _write(out, "r100_h25", "uppnet_onnx",
           [_row("uppnet_onnx", "r100_h25", i, ok, 1.0 if ok else 50.0, 0.4 if ok else 20.0,
                 0.2, 2.0, 2.5, 2.0, overlap=o) for i, (o, ok) in enumerate(overlaps)])
    stage_rows = [
        _row("uppnet_onnx", "r500_h25", 0, True, 1.0, 0.5, 0.1, 11.0, 12.0, 6.0,
             timings={"map_index": 5.0, "backbone": 0.1, "point_matching": 1.0, "refine": 0.2},
             map_prepare_s=5.0, latency_cached_s=1.5),
        _row("uppnet_onnx", "r500_h25", 1, True, 3.0, 1.5, 0.3, 11.0, 12.0, 6.0,
             timings={"backbone": 0.3, "point_matching": 2.0}, map_prepare_s=5.0,
             latency_cached_s=2.5)]
    _write(out, "r500_h25", "uppnet_onnx", stage_rows)
    _write(out, "r500_h25", "uppnet_onnx_k4",
           [_row("uppnet_onnx_k4", "r500_h25", i, i == 0, 2.0, 1.0, 0.4, 11.0, 12.0, 3.0)
            for i in range(2)])
    (out / "cells.json").write_text(json.dumps({
        "r300_h10": {"range": 300, "hop": 10, "planned_pairs": 151, "built_pairs": 151},
        "r100_h25": {"range": 100, "hop": 25, "planned_pairs": 84},
        "r500_h25": {"range": 500, "hop": 25, "planned_pairs": 40}}))
    (out / "runs.jsonl").write_text(json.dumps({"limit": 4, "threads": 1,
                                                "git_commit": "0123456789abcdef"}) + "\n")
    return out


def test_report_tables_have_the_exact_values(grid_out: Path):
    readme = grid_out.parent.parent / "README.md"
    readme.write_text(f"# x\n\nbefore\n{README_START}\nold text\n{README_END}\nafter\n")
    document = grid_report(grid_out, readme)
    markdown = (grid_out / "grid.md").read_text()
    lines = markdown.splitlines()
    assert "| r300_h10 | uppnet_onnx | 4 | 151 | 5.0 | 15.0 | 75.0 | 0.200 | 2.000 | 15.0 | 3.00 | 1.50 |" in lines
    assert "| r300_h10 | fpfh_ransac | 4 | 151 | 4.0 | 10.0 | 25.0 | 0.500 | 1.500 | 5.0 | 1.00 | 0.50 |" in lines
    assert "| r100_h25 | uppnet_onnx | 5 | 84 | 2.0 | 2.5 | 60.0 | 0.400 | 1.000 | 20.0 | 2.00 | 1.00 |" in lines
    # cells by range, then hop descending
    order = [line.split(" | ")[0][2:] for line in lines if line.startswith("| r")]
    assert order[:4] == ["r100_h25", "r300_h10", "r300_h10", "r500_h25"]
    assert "**Partial run**: 3 of 17 cells, 2-5 pairs per cell and method" in markdown
    # overlap groups at range 100 / hop 25
    assert "| uppnet_onnx | low (< 70%) | 1 | 0.0 | - | - | 20.0 |" in lines
    assert "| uppnet_onnx | mid (70%-85%) | 2 | 100.0 | 0.400 | 1.000 | 20.0 |" in lines
    assert "| uppnet_onnx | high (> 85%) | 2 | 50.0 | 0.400 | 1.000 | 20.0 |" in lines
    # ablation and runtime at range 500 / hop 25
    assert "| uppnet_onnx_k4 | k = 4 | 2 | 50.0 | 1.000 | 2.000 | 40.0 | 3.00 | 1.50 | 78.5 |" in lines
    assert "On the 2 pairs every row below has run" in markdown
    assert "| map_index | 5.000 | - |" in lines
    assert "| backbone | 0.200 | - |" in lines
    assert "| point_matching | 1.500 | - |" in lines
    assert "| refine | 0.100 | - |" in lines  # a pair without ICP counts 0 s there
    assert "| query total (cached map) | 2.00 | - |" in lines
    # targets
    assert "| uppnet_onnx RR at r300_h10 >= 95% | 4 | 75.0 | - | no |" in lines
    assert "| uppnet_onnx RR at r500_h25 >= 90% | 2 | 100.0 | - | yes |" in lines
    assert "| uppnet_onnx RR at r300_h10 >= best classical (fpfh_ransac) | 4 | 75.0 | 25.0 | yes |" in lines
    # cost: rows and seconds per method, and the full grid from them
    assert "| uppnet_onnx | 11 | 34 | 3.09 | 17 | 1.55 |" in lines
    assert "| fpfh_ransac | 4 | 4 | 1.00 | 2 | 0.50 |" in lines
    # uppnet_onnx: own means in its 3 cells (50 x 3, 50 x 2, 40 x 6), 34/11 s in 14 others x 50;
    # fpfh_ransac: 1 s x (16 x 50 + 40); the other classical rows were not measured
    expected = 150.0 + 100.0 + 240.0 + 14 * 50 * 34.0 / 11.0 + 840.0
    assert document["cost"]["full_seconds"] == pytest.approx(expected)
    assert document["cost"]["full_cpu_seconds"] == pytest.approx(expected / 2.0)
    assert document["cost"]["methods_without_measurement"] == ["fpfh_ransac_icp", "fgr", "fgr_icp", "bev"]
    assert f"about {expected / 3600.0:.1f} h at the wall-clock seconds" in markdown
    assert f"and {expected / 7200.0:.1f} h of CPU time" in markdown
    # figures exist and the README got the section between its markers, nothing else changed
    assert (grid_out / "rr_vs_rho_p.png").stat().st_size > 1000
    assert (grid_out / "rr_vs_rho_s.png").stat().st_size > 1000
    text = readme.read_text()
    assert text.startswith(f"# x\n\nbefore\n{README_START}\n### Results on the range x hop grid")
    assert text.endswith(f"{README_END}\nafter\n") and "old text" not in text
    assert "![rr_vs_rho_p](results/grid/rr_vs_rho_p.png)" in text
    summary = json.loads((grid_out / "grid.json").read_text())
    assert [e["rr"] for e in summary["table"] if e["cell"] == "r300_h10"] == [0.75, 0.25]


def test_report_cli_and_bad_input(grid_out: Path, tmp_path: Path, capsys):
    assert bench_main(["report", "--grid", str(grid_out)]) == 0
    assert "| r300_h10 | uppnet_onnx | 4 |" in capsys.readouterr().out
    readme = tmp_path / "README.md"
    readme.write_text("no markers\n")
    assert bench_main(["report", "--grid", str(grid_out), "--readme", str(readme)]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and str(readme) in error and len(error.splitlines()) == 1
    assert bench_main(["report", "--grid", str(tmp_path / "empty")]) == 2
    assert "no grid rows here" in capsys.readouterr().err
    with pytest.raises(UppnetError):
        load_grid_rows(tmp_path / "empty")


def test_ablation_rows_compare_on_common_pairs(grid_out: Path):
    extra = _row("uppnet_onnx", "r500_h25", 7, False, 40.0, 9.0, 0.0, 11.0, 12.0, 6.0)
    with (grid_out / "r500_h25" / "uppnet_onnx.jsonl").open("a") as handle:
        handle.write(json.dumps(extra) + "\n")
    table = ablation_table(load_grid_rows(grid_out), GridCell(500, 25))
    assert [(e["method"], e["num_pairs"], e["rr"]) for e in table] == [
        ("uppnet_onnx", 2, 1.0), ("uppnet_onnx_k4", 2, 0.5)]
    main = [e for e in summarize_grid(load_grid_rows(grid_out))
            if e["cell"] == "r500_h25" and e["method"] == "uppnet_onnx"]
    assert main[0]["num_pairs"] == 3 and main[0]["rr"] == pytest.approx(2 / 3)


def test_cost_without_sizes_assumes_the_full_limit(grid_out: Path):
    table = summarize_grid(load_grid_rows(grid_out))
    cost = cost_estimate(table, {}, GridParams(full_methods=("fpfh_ransac",)))
    assert cost["full_seconds"] == pytest.approx(17 * 50 * 1.0)
    assert cost["full_cpu_seconds"] == pytest.approx(17 * 50 * 0.5)
    assert len(cost["cells_without_size"]) == 17


def test_spread_order_is_nested_and_complete():
    assert spread_order(5) == [0, 4, 2, 1, 3]
    assert spread_order(0) == [] and spread_order(1) == [0] and spread_order(2) == [0, 1]
    for count in range(3, 40):
        order = spread_order(count)
        assert sorted(order) == list(range(count))
    prefix = sorted(spread_order(151)[:10])
    gaps = [b - a for a, b in zip(prefix, prefix[1:])]
    assert prefix[0] == 0 and prefix[-1] == 150 and max(gaps) <= 2 * min(gaps) + 1


def test_main_row_meets_a_classical_row_on_the_pairs_both_have_run(grid_out: Path):
    # bev ran 3 of the 4 pairs, all right; uppnet_onnx is right on those 3 and wrong on the 4th:
    # 100% against 100% on the shared pairs, though 75% against 100% on each row's own pairs
    _write(grid_out, "r300_h10", "bev",
           [_row("bev", "r300_h10", i, True, 0.5, 0.1, 0.0, 4.0, 10.0, 1.0) for i in range(3)])
    rows = load_grid_rows(grid_out)
    table = summarize_grid(rows)
    check = next(c for c in targets_check(table, GridParams(), rows)
                 if c["cell"] == "r300_h10" and "classical" in c["what"])
    assert (check["what"], check["pairs"], check["value"], check["reference"], check["met"]) == (
        "uppnet_onnx RR at r300_h10 >= best classical (bev)", 3, 1.0, 1.0, True)
    own = {e["method"]: e["rr"] for e in table if e["cell"] == "r300_h10"}
    assert (own["uppnet_onnx"], own["bev"]) == (0.75, 1.0)   # on each row's own pairs: below
