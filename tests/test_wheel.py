"""The wheel, installed without extras into a fresh virtual environment, registers the example pair.

Builds the wheel from a clean copy of the source tree, installs it (pip fetches numpy, scipy,
onnxruntime and the small readers from the index or its cache), checks that neither open3d nor
torch is there and that the wheel holds the shipped model but no checkpoint, and runs the installed
``uppnet-infer`` from another folder with no model option: it must find the packaged model.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from test_cli_infer import (EXAMPLES, MAP_FILE, MAX_ROTATION_ERROR_DEG, MAX_TRANSLATION_ERROR_M,
                            SCAN_FILE, _ground_truth, _require_shipped_files)

from uppnet_runtime.metrics import rotation_error_deg, translation_error

REPO = Path(__file__).resolve().parents[1]
# Not part of a build: VCS data, build outputs and caches (anywhere), the checkpoint, and the
# checkout's local data, runs and results (top level only: uppnet/data is a package).
IGNORED_ANYWHERE = shutil.ignore_patterns(".git", "build", "dist", "*.egg-info", ".venv*",
                                          "__pycache__", ".pytest_cache", "*.pt")
IGNORED_AT_TOP = {"data", "runs", "results"}


def _copy_ignore(folder: str, names: list[str]) -> set[str]:
    ignored = set(IGNORED_ANYWHERE(folder, names))
    if Path(folder) == REPO:
        ignored |= IGNORED_AT_TOP & set(names)
    return ignored
PIP_TIMEOUT_S = 600
INFER_TIMEOUT_S = 300
MIN_BUILD_SETUPTOOLS = (77,)  # pyproject's build-system requirement


def _run(command: list, **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run([str(part) for part in command], capture_output=True, text=True,
                            **kwargs)
    assert result.returncode == 0, f"{command}: {result.stdout[-2000:]} {result.stderr[-4000:]}"
    return result


def _build_isolation_options() -> list[str]:
    """Build with this environment's setuptools when it is new enough (no download), else let
    pip provide one in an isolated build environment."""
    try:
        import setuptools
    except ImportError:
        return []
    version = tuple(int(part) for part in setuptools.__version__.split(".")[:1])
    return ["--no-build-isolation"] if version >= MIN_BUILD_SETUPTOOLS else []


@pytest.mark.slow
def test_wheel_without_extras_runs_the_example_from_another_folder(tmp_path: Path):
    _require_shipped_files()
    source = tmp_path / "source"
    shutil.copytree(REPO, source, ignore=_copy_ignore)
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", *_build_isolation_options(),
          source, "-w", dist], timeout=PIP_TIMEOUT_S)
    wheels = sorted(dist.glob("uppnet-*.whl"))
    assert len(wheels) == 1
    names = zipfile.ZipFile(wheels[0]).namelist()
    assert "uppnet_models/uppnet-default/manifest.json" in names
    # every side file a shipped manifest names (calibration, runtime defaults) is packaged
    for folder in ("uppnet-default", "uppnet-indoor"):
        manifest = json.loads((REPO / "models" / folder / "manifest.json").read_text())
        for key in ("calibration", "runtime"):
            if key in manifest:
                assert f"uppnet_models/{folder}/{manifest[key]['file']}" in names
    assert any(name.startswith("uppnet_models/uppnet-default/") and name.endswith(".onnx")
               for name in names)
    assert not [name for name in names if name.endswith(".pt")]

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", venv], timeout=PIP_TIMEOUT_S)
    python, infer = venv / "bin" / "python", venv / "bin" / "uppnet-infer"
    env = {key: value for key, value in os.environ.items()
           if key not in ("PYTHONPATH", "UPPNET_MODEL_DIR", "VIRTUAL_ENV")}
    env["OMP_NUM_THREADS"] = "1"
    _run([python, "-m", "pip", "install", "-q", wheels[0]], env=env, timeout=PIP_TIMEOUT_S)
    for module in ("open3d", "torch", "ray"):
        probe = subprocess.run([str(python), "-c", f"import {module}"], capture_output=True,
                               env=env, timeout=INFER_TIMEOUT_S)
        assert probe.returncode != 0, f"{module} must not be installed without extras"

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    result = subprocess.run([str(infer), str(MAP_FILE), str(SCAN_FILE), "--json", "out.json",
                             "--threads", "1"], cwd=elsewhere, env=env, capture_output=True,
                            text=True, timeout=INFER_TIMEOUT_S)
    assert result.returncode == 0, result.stderr
    summary = json.loads((elsewhere / "out.json").read_text())
    model_dir = Path(summary["model"])
    assert venv in model_dir.parents and model_dir.name == "uppnet-default"
    transform, truth = np.asarray(summary["transformation"]), _ground_truth()
    assert rotation_error_deg(transform[:3, :3], truth[:3, :3]) < MAX_ROTATION_ERROR_DEG
    assert translation_error(transform[:3, 3], truth[:3, 3]) < MAX_TRANSLATION_ERROR_M
    assert EXAMPLES.is_dir()
