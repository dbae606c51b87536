"""The range x hop grid builder (``uppnet-data grid``): turned queries, recorded yaws, poses that
still put the query on its map, resuming; and the grid runner's cells."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uppnet.data.check import alignment_medians
from uppnet.data.grid import (GridCell, draw_yaw_deg, paper_cells, parse_cells, rotation_about,
                              yaw_turn)
from uppnet.data.pairs import load_pairs
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.se3 import make_transform, rotation_about_z


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uppnet.data.cli", *args], capture_output=True,
                          text=True)


def _mtimes(folder: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def test_paper_cells_and_parsing():
    cells = paper_cells()
    assert len(cells) == 17 and cells[-1] == GridCell(500, 25)
    assert {c.name for c in cells} >= {"r100_h25", "r400_h1", "r300_h10", "r500_h25"}
    assert parse_cells("300x10, 500x25,300x10") == [GridCell(300, 10), GridCell(500, 25)]
    for bad in ("300", "10x300", "ax10", ","):
        with pytest.raises(UppnetError):
            parse_cells(bad)


def test_yaw_turn_is_a_turn_about_the_map_vertical():
    tilt = rotation_about(np.array([1.0, 0.3, 0.0]), 4.0)  # a pitched and rolled sensor
    T = make_transform(tilt @ rotation_about_z(np.deg2rad(30.0)), np.array([5.0, -2.0, 1.0]))
    A, T_turned = yaw_turn(T, 117.0)
    points = np.random.default_rng(0).normal(size=(50, 3)) * 20.0
    homogeneous = np.c_[points, np.ones(50)]
    # the turned query lands where the original did
    np.testing.assert_allclose((T_turned @ A @ homogeneous.T).T, (T @ homogeneous.T).T, atol=1e-9)
    # the ground truth gained a pure turn about the map's z axis: R' R^T = Rz(-yaw)
    np.testing.assert_allclose(T_turned[:3, :3] @ T[:3, :3].T, rotation_about_z(np.deg2rad(-117.0)),
                               atol=1e-12)
    assert A[:3, 3].tolist() == [0.0, 0.0, 0.0]  # about the sensor origin
    assert draw_yaw_deg(0, "08", 12) == draw_yaw_deg(0, "08", 12)
    draws = [draw_yaw_deg(0, "08", f) for f in range(200)]
    assert 0.0 <= min(draws) and max(draws) < 360.0 and np.std(draws) > 80.0
    assert draw_yaw_deg(1, "08", 12) != draw_yaw_deg(0, "08", 12)


def test_grid_cli_builds_turned_cells_and_resumes(tmp_path):
    root, out = tmp_path / "sim", tmp_path / "grid"
    synth = _cli("synth", "--root", str(root), "--sequences", "08", "--frames", "44",
                 "--blocks", "2", "2")
    assert synth.returncode == 0, synth.stderr
    grid = ("grid", "--root", str(root), "--out", str(out), "--cells", "24x4,40x8",
            "--yaw-seed", "5")
    first = _cli(*grid)
    assert first.returncode == 0, first.stderr
    assert "r24_h4:" in first.stdout and "r40_h8:" in first.stdout
    for cell in (GridCell(24, 4), GridCell(40, 8)):
        upright = load_pairs(cell.upright_index(out))
        turned = load_pairs(cell.yaw_index(out))
        assert len(turned) == len(upright) >= 2
        lines = [json.loads(t) for t in cell.yaw_index(out).read_text().splitlines()]
        for before, after, line in zip(upright, turned, lines):
            yaw = draw_yaw_deg(5, before.sequence, before.query_frame)
            assert line["yaw_deg"] == pytest.approx(yaw, abs=1e-12) and line["yaw_seed"] == 5
            assert line["rho_s_upright"] == pytest.approx(before.rho_s)
            assert line["map"].startswith("../test/maps/") and after.map == before.map
            assert (after.range, after.hop, after.query_frame) == (before.range, before.hop,
                                                                    before.query_frame)
            assert after.rho_p == before.rho_p and after.overlap == before.overlap
            # the recorded yaw is the turn between the two ground truths, about the map's z
            np.testing.assert_allclose(after.T[:3, :3] @ before.T[:3, :3].T,
                                       rotation_about_z(np.deg2rad(-yaw)), atol=1e-6)
            # the turned scan really is turned, and its T puts it back on the map
            moved, original = after.load_query(), before.load_query()
            assert moved.shape == original.shape
            np.testing.assert_allclose(
                (after.T[:3, :3] @ moved.T).T + after.T[:3, 3],
                (before.T[:3, :3] @ original.T).T + before.T[:3, 3], atol=2e-3)
            all_points, structure = alignment_medians(after.load_map(), moved, after.T)
            assert all_points < 0.2 and structure < 0.2
        check = _cli("check", str(cell.yaw_index(out)))
        assert check.returncode == 0, check.stdout + check.stderr
    yaws = [json.loads(t)["yaw_deg"] for t in GridCell(24, 4).yaw_index(out).read_text().splitlines()]
    assert np.ptp(yaws) > 30.0  # turns differ from pair to pair
    before = _mtimes(out)
    assert _cli(*grid).returncode == 0
    assert _mtimes(out) == before  # a finished grid is left as it is
    other_seed = _cli("grid", "--root", str(root), "--out", str(out), "--cells", "24x4",
                      "--yaw-seed", "6")
    assert other_seed.returncode == 2 and other_seed.stderr.startswith("error: ")
    assert "build.json" in other_seed.stderr and "Traceback" not in other_seed.stderr
