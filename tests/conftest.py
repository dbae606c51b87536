"""Test-wide settings: one thread for every numeric library, so timings and results are stable."""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_name] = "1"

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from uppnet.bench.locations import EXCERPT_VARIABLE  # noqa: E402
from uppnet.bench.locations import kitti_excerpt as _kitti_excerpt_location  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# $UPPNET_KITTI_EXCERPT, else ../shared/data/kitti-odometry-00-excerpt beside the checkout
KITTI_EXCERPT = _kitti_excerpt_location()


@pytest.fixture
def kitti_excerpt() -> Path:
    """The real KITTI excerpt (``$UPPNET_KITTI_EXCERPT``, else beside the checkout); tests that
    need it skip when it is absent."""
    if not (KITTI_EXCERPT / "sequences" / "00" / "velodyne").is_dir():
        pytest.skip(f"real KITTI excerpt not found at {KITTI_EXCERPT} (set ${EXCERPT_VARIABLE})")
    return KITTI_EXCERPT


def blocked_imports_env(folder: Path, modules: tuple[str, ...] = ("torch",)) -> dict:
    """Environment for a child interpreter in which importing any of ``modules`` (or anything
    under them, ``torch.nn``) fails as it would where they are not installed: PYTHONPATH puts
    ``folder`` first, holding for each name a package whose ``__init__`` raises
    ImportError("<name> is blocked in this test"). One thread; no model folder override.

    The one torch blocker of the suite: the ``torch_free_env`` fixture is this for torch, and
    ``test_torch_free.py`` checks that it blocks."""
    for name in modules:
        package = folder / name
        package.mkdir(parents=True, exist_ok=True)
        (package / "__init__.py").write_text(f"raise ImportError('{name} is blocked in this test')\n")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(folder), env.get("PYTHONPATH")]))
    env.pop("UPPNET_MODEL_DIR", None)
    return env


@pytest.fixture
def torch_free_env(tmp_path: Path) -> dict:
    """Environment for a subprocess in which ``import torch`` fails (``blocked_imports_env``)."""
    return blocked_imports_env(tmp_path / "no_torch")


@pytest.fixture
def blocked_env(tmp_path: Path):
    """``blocked_env(*modules)``: the environment of ``blocked_imports_env`` for torch and the
    given modules (``blocked_env("matplotlib")`` also blocks matplotlib)."""
    return lambda *modules: blocked_imports_env(tmp_path / "no_torch", ("torch", *modules))


@pytest.fixture
def shipped_example():
    """(model folder, map (N, 3), scan (Q, 3), ground truth (4, 4)) of the shipped model and
    the example pair, float64; skips when the shipped model is missing."""
    import json

    import numpy as np

    from uppnet_runtime.io import read_point_cloud

    model = REPO / "models" / "uppnet-default"
    if not (model / "manifest.json").is_file():
        pytest.skip("shipped model missing")
    examples = REPO / "examples"
    return (model, read_point_cloud(examples / "map.ply", dtype=np.float64),
            read_point_cloud(examples / "scan.bin", dtype=np.float64),
            np.asarray(json.loads((examples / "scan_gt.json").read_text())["T"]))
