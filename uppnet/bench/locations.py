"""Where the bench and the tests look for what is not in the checkout: the data root and the real
KITTI excerpt. An environment variable names each; unset, the default is the folder beside the
checkout (``../data``, ``../shared/data/kitti-odometry-00-excerpt``), the layout the README's
commands assume. Nothing here checks that the folder holds anything: callers skip or fail with
their own message when it does not.

    UPPNET_DATA            the data root (``DATA`` in the README's commands)
    UPPNET_KITTI_EXCERPT   the 6-frame KITTI odometry excerpt (``sequences/``, ``poses/``)
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DATA_VARIABLE = "UPPNET_DATA"
EXCERPT_VARIABLE = "UPPNET_KITTI_EXCERPT"
SIBLING_DATA = REPO.parent / "data"
SIBLING_EXCERPT = REPO.parent / "shared" / "data" / "kitti-odometry-00-excerpt"


def _from_environment(variable: str) -> Path | None:
    value = os.environ.get(variable, "").strip()
    return Path(value).expanduser() if value else None


def test_split_candidates() -> tuple[Path, ...]:
    """Where ``uppnet-bench run`` / ``scaling`` look for the test split (range 300 / hop 10) when
    no ``--index`` is given, first match wins: under ``$UPPNET_DATA`` when it is set, then the
    checkout's own ``data/``, then ``../data`` beside the checkout."""
    return data_candidates(Path("kitti-upp") / "test" / "pairs.jsonl")


def data_candidates(relative: str | Path) -> tuple[Path, ...]:
    """Where a file ``relative`` to the data root is looked for, first match wins: under
    ``$UPPNET_DATA`` when it is set, then the checkout's own ``data/``, then ``../data``."""
    named = _from_environment(DATA_VARIABLE)
    relative = Path(relative)
    return ((named / relative,) if named is not None else ()) + (REPO / "data" / relative,
                                                                 SIBLING_DATA / relative)


def kitti_excerpt() -> Path:
    """``$UPPNET_KITTI_EXCERPT``; unset, the excerpt's folder beside the checkout (which may be
    absent: ``uppnet.bench.real.excerpt_available`` tells)."""
    named = _from_environment(EXCERPT_VARIABLE)
    return named if named is not None else SIBLING_EXCERPT
