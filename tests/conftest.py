"""Test-wide settings: one thread for every numeric library, so timings and results are stable."""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_name] = "1"

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
KITTI_EXCERPT = REPO.parent / "shared" / "data" / "kitti-odometry-00-excerpt"


@pytest.fixture
def kitti_excerpt() -> Path:
    """The real KITTI excerpt beside the checkout; tests that need it skip when it is absent."""
    if not (KITTI_EXCERPT / "sequences" / "00" / "velodyne").is_dir():
        pytest.skip(f"real KITTI excerpt not found at {KITTI_EXCERPT}")
    return KITTI_EXCERPT


@pytest.fixture
def torch_free_env(tmp_path: Path) -> dict:
    """Environment for a subprocess in which ``import torch`` fails: PYTHONPATH puts first a
    ``torch`` package that raises ImportError; one thread; no model folder override."""
    blocker = tmp_path / "no_torch" / "torch"
    blocker.mkdir(parents=True, exist_ok=True)
    (blocker / "__init__.py").write_text("raise ImportError('torch is blocked in this test')\n")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(blocker.parent), env.get("PYTHONPATH")]))
    env.pop("UPPNET_MODEL_DIR", None)
    return env
