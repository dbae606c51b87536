"""Ray is optional: the runtime imports without it and never imports it by itself, and ``--ray``
without it is one error line with exit 2 (these tests run whether or not Ray is installed)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from test_cli_infer import MAP_FILE, SCAN_FILE, _require_shipped_files

IMPORT_ALL_THEN_LIST_RAY = textwrap.dedent(
    """
    import importlib, pkgutil, sys
    import uppnet_runtime
    for info in pkgutil.iter_modules(uppnet_runtime.__path__):
        importlib.import_module(f"uppnet_runtime.{info.name}")
    from uppnet_runtime import cli, index_cli
    cli.build_parser().parse_args(["m.ply", "s.bin", "--index", "i", "--ray"])
    index_cli.build_parser().parse_args(["m.ply", "--out", "i", "--ray", "host:6379"])
    print("RAY_LOADED" if any(n.split(".")[0] == "ray" for n in sys.modules) else "NO_RAY")
    """
)


def _one_error_line(result) -> str:
    assert result.returncode == 2, (result.returncode, result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def test_every_runtime_module_imports_without_ray_and_none_imports_it(blocked_env,
                                                                      torch_free_env):
    blocked = subprocess.run([sys.executable, "-c", IMPORT_ALL_THEN_LIST_RAY],
                             env=blocked_env("ray"), capture_output=True, text=True, timeout=300)
    assert blocked.returncode == 0 and blocked.stdout.strip() == "NO_RAY", blocked.stderr
    # with Ray installed (CI installs it) importing the runtime still leaves it unloaded
    plain = subprocess.run([sys.executable, "-c", IMPORT_ALL_THEN_LIST_RAY], env=torch_free_env,
                           capture_output=True, text=True, timeout=300)
    assert plain.returncode == 0 and plain.stdout.strip() == "NO_RAY", plain.stderr


def test_ray_option_without_ray_is_one_line_and_exit_2(blocked_env, tmp_path):
    _require_shipped_files()
    env = blocked_env("ray")
    infer = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(MAP_FILE),
                            str(SCAN_FILE), "--index", str(tmp_path / "map.uppidx"),
                            "--poses", str(tmp_path / "poses.txt"), "--ray"],
                           env=env, capture_output=True, text=True, timeout=300)
    assert "--ray needs Ray" in _one_error_line(infer) and "uppnet[ray]" in infer.stderr
    assert not (tmp_path / "poses.txt").exists()
    index = subprocess.run([sys.executable, "-m", "uppnet_runtime.index_cli", str(MAP_FILE),
                            "--out", str(tmp_path / "map.uppidx"), "--ray", "--workers", "2"],
                           env=env, capture_output=True, text=True, timeout=300)
    assert "--ray needs Ray" in _one_error_line(index)
    assert not (tmp_path / "map.uppidx").exists()
    # --workers without --ray is refused before anything runs
    alone = subprocess.run([sys.executable, "-m", "uppnet_runtime.index_cli", str(MAP_FILE),
                            "--out", str(tmp_path / "map.uppidx"), "--workers", "2"],
                           env=env, capture_output=True, text=True, timeout=300)
    assert "--workers and --worker-threads need --ray" in _one_error_line(alone)
