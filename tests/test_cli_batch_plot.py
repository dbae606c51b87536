"""`uppnet-infer` batch mode (--poses, JSON lines), --plot, and bad input (torch-free subprocess)."""

from __future__ import annotations

import importlib.util
import json
import struct
import zlib

import numpy as np
import pytest
from test_cli_infer import (GROUND_TRUTH_FILE, MAP_FILE, SCAN_FILE, _ground_truth, _infer,
                            _require_shipped_files)

from uppnet_runtime.batch import pose_line
from uppnet_runtime.io import read_kitti_bin, write_kitti_bin
from uppnet_runtime.metrics import rotation_error_deg, translation_error
from uppnet_runtime.se3 import invert_transform, make_transform, rotation_about_z

# A second scan: the example scan turned and shifted; its answer is T @ motion^-1.
MOTION = make_transform(rotation_about_z(np.deg2rad(40.0)), np.array([2.0, -1.0, 0.0]))
# Two registrations of nearly the same scan agree far better than the paper's bounds.
MAX_BATCH_ROTATION_DEG = 0.5
MAX_BATCH_TRANSLATION_M = 0.3
MIN_PLOT_PIXELS = 400  # the check picture is a real figure, not a thumbnail


def _poses(path) -> np.ndarray:
    """(K, 3, 4) from a KITTI poses file (nan rows kept)."""
    rows = np.loadtxt(path, ndmin=2)
    assert rows.shape[1] == 12
    return rows.reshape(-1, 3, 4)


def _png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    assert zlib.crc32(data[12:29]) == struct.unpack(">I", data[29:33])[0]
    return struct.unpack(">II", data[16:24])


def test_pose_line_format():
    transform = np.eye(4)
    transform[:3, 3] = (512345.123456789, -2.5, 1e-9)
    values = [float(v) for v in pose_line(transform).split()]
    np.testing.assert_array_equal(np.reshape(values, (3, 4)), transform[:3])
    assert pose_line(None).split() == ["nan"] * 12


@pytest.mark.slow
def test_single_scan_plot_and_poses_then_a_batch_with_one_bad_scan(tmp_path, torch_free_env):
    _require_shipped_files()
    env = torch_free_env
    # single scan: --poses (one line), --json (one object), --plot (a PNG)
    single_poses, single_json, plot = tmp_path / "one.txt", tmp_path / "one.json", tmp_path / "c.png"
    with_plot = importlib.util.find_spec("matplotlib") is not None  # the `plot` extra
    single = _infer([str(MAP_FILE), str(SCAN_FILE), "--threads", "1", "--poses", str(single_poses),
                     "--json", str(single_json)] + (["--plot", str(plot)] if with_plot else []), env)
    assert single.returncode == 0, single.stderr
    transform = np.asarray(json.loads(single_json.read_text())["transformation"])
    np.testing.assert_array_equal(_poses(single_poses)[0], transform[:3])
    if with_plot:
        width, height = _png_size(plot)
        assert width >= MIN_PLOT_PIXELS and height >= MIN_PLOT_PIXELS
        assert plot.stat().st_size > 20_000

    # batch: the same scan, a moved copy, and a truncated file
    records = read_kitti_bin(SCAN_FILE)
    moved = records.copy()
    moved[:, :3] = records[:, :3] @ MOTION[:3, :3].T + MOTION[:3, 3]
    moved_file = write_kitti_bin(tmp_path / "moved.bin", moved)
    truncated = tmp_path / "truncated.bin"
    truncated.write_bytes(SCAN_FILE.read_bytes()[:1000])  # not a multiple of 16 bytes
    poses, lines = tmp_path / "poses.txt", tmp_path / "batch.jsonl"
    batch = _infer([str(MAP_FILE), str(SCAN_FILE), str(moved_file), str(truncated), "--threads",
                    "1", "--poses", str(poses), "--json", str(lines)], env)
    assert batch.returncode == 2, batch.stderr  # one unreadable scan: bad input
    assert "Traceback" not in batch.stderr
    assert f"error: {truncated}: KITTI .bin size 1000 bytes" in batch.stderr
    assert "2 of 3 scans registered, 0 not registered, 1 unreadable" in batch.stdout
    written = _poses(poses)
    assert written.shape == (3, 3, 4)
    np.testing.assert_allclose(written[0], transform[:3], atol=1e-9)  # equal to the single run
    expected = transform @ invert_transform(MOTION)
    assert rotation_error_deg(written[1][:, :3], expected[:3, :3]) < MAX_BATCH_ROTATION_DEG
    assert translation_error(written[1][:, 3], expected[:3, 3]) < MAX_BATCH_TRANSLATION_M
    assert np.isnan(written[2]).all()
    objects = [json.loads(line) for line in lines.read_text().splitlines()]
    assert [o["index"] for o in objects] == [0, 1, 2]
    assert [o["registered"] for o in objects] == [True, True, False]
    assert objects[2]["transformation"] is None and "KITTI .bin size" in objects[2]["error"]
    np.testing.assert_allclose(objects[0]["transformation"], transform, atol=1e-9)
    truth = _ground_truth()
    assert translation_error(transform[:3, 3], truth[:3, 3]) < MAX_BATCH_TRANSLATION_M
    assert GROUND_TRUTH_FILE.is_file()


def _one_error_line(result, *fragments) -> str:
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def test_bad_input_is_one_line_naming_the_file_and_exit_2(tmp_path, torch_free_env):
    env = torch_free_env
    scan = tmp_path / "scan.npy"
    np.save(scan, np.zeros((10, 3), np.float32))
    missing = tmp_path / "absent.bin"
    _one_error_line(_infer([str(MAP_FILE), str(scan), str(missing)], env),
                    str(missing), "scan file not found")
    _one_error_line(_infer([str(MAP_FILE), str(scan), str(scan), "--plot", str(tmp_path / "a.png")],
                           env), "--plot takes one SCAN, 2 were given")
    _one_error_line(_infer([str(MAP_FILE), str(scan), "--plot", str(tmp_path / "a.jpg")], env),
                    "a.jpg", "--plot must end in .png")
    _one_error_line(_infer([str(MAP_FILE), str(scan), "--poses", str(MAP_FILE)], env),
                    str(MAP_FILE.resolve()), "--poses would overwrite the MAP input")
    bad_ply = tmp_path / "bad.ply"
    bad_ply.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\n"
                        b"property float y\nproperty float z\nend_header\n1 2 3\n")
    _one_error_line(_infer([str(bad_ply), str(scan), "--model", str(tmp_path / "nomodel")], env),
                    "nomodel")
    if (MAP_FILE.parent.parent / "models" / "uppnet-default" / "manifest.json").is_file():
        _one_error_line(_infer([str(bad_ply), str(scan), "--threads", "1"], env),
                        str(bad_ply), "truncated PLY")


def test_plot_without_matplotlib_is_a_one_line_error(tmp_path, blocked_env):
    env = blocked_env("matplotlib")
    scan = tmp_path / "scan.npy"
    np.save(scan, np.zeros((10, 3), np.float32))
    _one_error_line(_infer([str(MAP_FILE), str(scan), "--plot", str(tmp_path / "c.png")], env),
                    "--plot needs matplotlib")
    assert not (tmp_path / "c.png").exists()
