"""Packaging facts that need no build: the lean runtime's dependencies, the model as package data,
the default model location, and a training config without machine paths."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.model_location import MODEL_DIR_VARIABLE, default_model_dir, resolve_model, shipped_models

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def test_runtime_dependencies_are_lean_and_open3d_is_an_extra():
    required = " ".join(PYPROJECT["project"]["dependencies"])
    assert "open3d" not in required and "torch" not in required
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert any("open3d" in dep for dep in extras["sim"])
    assert any("open3d" in dep for dep in extras["bench"])
    assert any("matplotlib" in dep for dep in extras["plot"])
    assert any(dep.startswith("ray") for dep in extras["ray"])
    assert "ray" not in required


def test_runtime_never_imports_open3d_or_torch():
    for path in sorted((REPO / "runtime").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                assert name.split(".")[0] not in ("open3d", "torch"), f"{path.name} imports {name}"


def test_runtime_imports_ray_only_inside_functions():
    """Ray is the optional extra ``uppnet[ray]``: no runtime module imports it at import time."""
    for path in sorted((REPO / "runtime").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in tree.body:
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert "ray" not in [name.split(".")[0] for name in names], f"{path.name} imports ray"


def test_model_folder_is_package_data_without_the_checkpoint():
    setuptools = PYPROJECT["tool"]["setuptools"]
    assert setuptools["package-dir"]["uppnet_models"] == "models"
    patterns = setuptools["package-data"]["uppnet_models"]
    assert "uppnet-default/manifest.json" in patterns and "uppnet-default/*.onnx" in patterns
    assert not [pattern for pattern in patterns if pattern.endswith((".pt", "*"))
                and not pattern.endswith(".onnx")]
    assert setuptools["include-package-data"] is False


def test_default_model_dir_is_the_packaged_model_unless_overridden(monkeypatch, tmp_path):
    monkeypatch.delenv(MODEL_DIR_VARIABLE, raising=False)
    if not (REPO / "models" / "uppnet-default" / "manifest.json").is_file():
        with pytest.raises(UppnetError, match="uppnet-default/manifest.json"):
            default_model_dir()
    else:
        assert default_model_dir().resolve() == (REPO / "models" / "uppnet-default").resolve()
    monkeypatch.setenv(MODEL_DIR_VARIABLE, str(tmp_path))
    assert default_model_dir() == tmp_path


def test_model_by_folder_or_shipped_name(monkeypatch, tmp_path):
    monkeypatch.delenv(MODEL_DIR_VARIABLE, raising=False)
    shipped = shipped_models()
    if (REPO / "models" / "uppnet-default" / "manifest.json").is_file():
        default = (REPO / "models" / "uppnet-default").resolve()
        assert shipped["default"].resolve() == default
        assert resolve_model(Path("default")).resolve() == default
        assert resolve_model("uppnet-default").resolve() == default
        assert resolve_model(None).resolve() == default
    assert all((folder / "manifest.json").is_file() for folder in shipped.values())
    assert resolve_model(tmp_path) == tmp_path                  # a folder is taken as it is
    with pytest.raises(UppnetError, match=r"model folder not found.*shipped: ") as caught:
        resolve_model("no-such-model")
    assert "\n" not in str(caught.value) and "no-such-model" in str(caught.value)
    with pytest.raises(UppnetError, match="model folder not found"):
        resolve_model(tmp_path / "default")                    # a path is never a name


def test_default_training_config_has_no_machine_paths():
    values = tomllib.loads((REPO / "configs" / "train_default.toml").read_text())
    for key in ("train_index", "val_index", "out_dir"):
        assert not Path(values[key]).is_absolute(), key
