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
