"""`uppnet-infer` end to end with the shipped model, in a subprocess where torch cannot be imported.

Needs the shipped trained model (models/uppnet-default) and the example pair (examples/map.ply,
examples/scan.bin, examples/scan_gt.json); each test skips with the reason when they are absent.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uppnet_runtime.metrics import rotation_error_deg, translation_error

REPO = Path(__file__).resolve().parents[1]
MODEL_DIR = REPO / "models" / "uppnet-default"
EXAMPLES = REPO / "examples"
MAP_FILE = EXAMPLES / "map.ply"
SCAN_FILE = EXAMPLES / "scan.bin"
GROUND_TRUTH_FILE = EXAMPLES / "scan_gt.json"

# The registration criterion of the paper (docs/design.md, metrics).
MAX_ROTATION_ERROR_DEG = 5.0
MAX_TRANSLATION_ERROR_M = 2.0


def _require_shipped_files() -> None:
    if not (MODEL_DIR / "manifest.json").is_file():
        pytest.skip(f"no shipped model yet at {MODEL_DIR} (enabled once a trained model lands)")
    for path in (MAP_FILE, SCAN_FILE, GROUND_TRUTH_FILE):
        if not path.is_file():
            pytest.skip(f"example file missing: {path}")


def _ground_truth() -> np.ndarray:
    """The 4x4 T (map ~= T @ scan) under key "T" of examples/scan_gt.json."""
    return np.asarray(json.loads(GROUND_TRUTH_FILE.read_text())["T"], dtype=np.float64)


def _infer(args: list[str], env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", *args], env=env,
                          capture_output=True, text=True, timeout=300, cwd=REPO)


def test_torch_is_blocked_in_the_subprocess(torch_free_env: dict):
    result = subprocess.run([sys.executable, "-c", "import torch"], env=torch_free_env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode != 0 and "torch is blocked" in result.stderr


def test_infer_registers_the_example_pair_with_the_shipped_model(tmp_path: Path, torch_free_env: dict):
    _require_shipped_files()
    env = torch_free_env
    out_json = tmp_path / "result.json"
    aligned = tmp_path / "aligned.ply"
    cache = tmp_path / "map.cache.npz"
    args = [str(MAP_FILE), str(SCAN_FILE), "--json", str(out_json), "--save-aligned",
            str(aligned), "--threads", "1", "--map-cache", str(cache)]
    first = _infer(args, env)
    assert first.returncode == 0, first.stderr
    assert "Traceback" not in first.stderr
    summary = json.loads(out_json.read_text())
    transform = np.asarray(summary["transformation"])
    truth = _ground_truth()
    assert summary["registered"] is True
    assert rotation_error_deg(transform[:3, :3], truth[:3, :3]) < MAX_ROTATION_ERROR_DEG
    assert translation_error(transform[:3, 3], truth[:3, 3]) < MAX_TRANSLATION_ERROR_M
    assert summary["model"] == str(MODEL_DIR.resolve())
    assert cache.is_file() and aligned.is_file()
    # both example clouds are upright to within 0.3 deg: levelling turns them by no more
    assert set(summary["levelling"]) == {"query_turned_deg", "map_turned_deg"}
    assert max(summary["levelling"].values()) < 1.0
    assert "levelling: scan turned" in first.stdout

    # Second run reuses the map cache and gives the same transform.
    second = _infer(args, env)
    assert second.returncode == 0, second.stderr
    again = np.asarray(json.loads(out_json.read_text())["transformation"])
    np.testing.assert_allclose(again, transform, atol=1e-6)


def test_infer_refuses_to_overwrite_its_inputs(tmp_path: Path, torch_free_env: dict):
    map_file, scan_file = tmp_path / "map.npy", tmp_path / "scan.npy"
    np.save(map_file, np.zeros((10, 3), np.float32))
    np.save(scan_file, np.zeros((10, 3), np.float32))
    before = scan_file.read_bytes()
    env = torch_free_env
    for flag in ("--json", "--save-aligned", "--map-cache"):
        result = _infer([str(map_file), str(scan_file), flag, str(scan_file)], env)
        assert result.returncode == 2
        assert result.stderr.strip() == \
            f"error: {scan_file.resolve()}: {flag} would overwrite the SCAN input"
    assert scan_file.read_bytes() == before


def test_infer_reports_the_free_space_check_and_can_skip_it(tmp_path: Path, torch_free_env: dict):
    """The example scan is a LiDAR scan (sensor at its origin): under the right pose almost no
    map point stands in its free space; `--sensor-origin none` switches the check off, an origin
    outside the scan skips it with a warning, and a malformed one is refused."""
    _require_shipped_files()
    env = torch_free_env
    out_json = tmp_path / "result.json"
    base = [str(MAP_FILE), str(SCAN_FILE), "--json", str(out_json), "--threads", "1"]
    checked = _infer(base, env)
    assert checked.returncode == 0, checked.stderr
    winner = json.loads(out_json.read_text())["evidence"]["winner"]
    assert winner["free_space_checked"] > 1000
    assert winner["free_space_violations"] < 0.01 * winner["free_space_checked"]
    for origin, warned in (("none", False), ("500,0,0", True)):
        skipped = _infer(base + ["--sensor-origin", origin], env)
        assert skipped.returncode == 0, skipped.stderr
        winner = json.loads(out_json.read_text())["evidence"]["winner"]
        assert winner["free_space_violations"] is None and winner["free_space_checked"] is None
        assert ("free-space check is skipped" in skipped.stderr) == warned
    bad = _infer(base + ["--sensor-origin", "1,2"], env)
    assert bad.returncode == 2
    assert "--sensor-origin: must be three numbers x,y,z or 'none'" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_a_commands_warnings_are_one_line_while_it_runs():
    import warnings

    from uppnet_runtime.errors import run_command
    from uppnet_runtime.io import UppnetWarning

    before = warnings.formatwarning
    seen = []

    def handler() -> int:
        seen.append(warnings.formatwarning("sensor origin outside\n  the scan", UppnetWarning,
                                           "/somewhere/pipeline.py", 291, "return self.x()"))
        return 0

    assert run_command(handler) == 0
    assert seen == ["warning: sensor origin outside the scan\n"]
    assert warnings.formatwarning is before          # restored after the command
