"""Whitespace-separated text tables: the ``.xyz`` reader and the body of an ASCII PCD."""

from __future__ import annotations

import io as _io
import warnings
from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io_common import COORDINATE_NAMES, first_line


def parse_text_table(path: Path, offset: int, kind: str) -> np.ndarray:
    """The whitespace-separated numbers after byte ``offset`` as a ``(rows, columns) float64``
    table ('nan' and 'inf' allowed; '#' starts a comment)."""
    with open(path, "rb") as handle:
        handle.seek(offset)
        text = handle.read().decode("ascii", errors="replace")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            table = np.loadtxt(_io.StringIO(text), dtype=np.float64, ndmin=2, comments="#")
    except ValueError as exc:
        raise UppnetError(f"could not read {kind} text rows ({first_line(exc)})", path) from None
    return table


def load_xyz(path: Path) -> tuple[np.ndarray, None]:
    """Rows of at least three numbers; the first three are x, y, z (more columns are ignored)."""
    try:
        table = parse_text_table(path, 0, ".xyz")
    except UppnetError as exc:
        detail = str(exc).removeprefix(f"{path}: ").removeprefix("could not read .xyz text rows ")
        raise UppnetError(f"could not read .xyz point cloud {detail}", path) from None
    if table.shape[0] and table.shape[1] < len(COORDINATE_NAMES):
        raise UppnetError(f"could not read .xyz point cloud (rows have {table.shape[1]} values, "
                          "need x y z)", path)
    return table[:, :3], None
