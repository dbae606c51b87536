"""Shared pieces of the point cloud readers (``uppnet_runtime.io`` and its per-format modules):
the coordinate and intensity field names, an exception's first line for messages, the columns of
named per-point arrays, the header of a PLY/PCD file and the check that its body holds what the
header declares."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError

INTENSITY_ATTRIBUTE = "intensity"  # name of the per-point scalar in PLY/PCD files
COORDINATE_NAMES = ("x", "y", "z")
MAX_HEADER_LINES = 10_000  # a PLY/PCD header longer than this is treated as not a header


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type name when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def named_columns(fields: dict[str, np.ndarray], path: Path, kind: str
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """``(N, 3)`` coordinates (float64 unless every coordinate field is float32) and the optional
    ``(N,)`` intensity from named per-point arrays."""
    missing = [name for name in COORDINATE_NAMES if name not in fields]
    if missing:
        raise UppnetError(f"{kind} file has no {', '.join(missing)} coordinate", path)
    columns = [np.asarray(fields[name]) for name in COORDINATE_NAMES]
    dtype = np.float32 if all(c.dtype == np.float32 for c in columns) else np.float64
    points = np.column_stack([c.astype(dtype, copy=False) for c in columns])
    intensity = fields.get(INTENSITY_ATTRIBUTE)
    return points, None if intensity is None else np.asarray(intensity)


def read_header(path: Path, is_last_line) -> tuple[list[str], int]:
    """Header lines of a PLY/PCD file (up to and including the one ``is_last_line`` accepts) and
    the byte offset where the data starts."""
    lines: list[str] = []
    offset = 0
    with open(path, "rb") as handle:
        for raw in handle:
            offset += len(raw)
            line = raw.decode("ascii", errors="replace").strip()
            lines.append(line)
            if is_last_line(line):
                return lines, offset
            if len(lines) >= MAX_HEADER_LINES:
                break
    raise UppnetError(f"not a valid {path.suffix.lower()} file (header has no end)", path)


def _count_data_lines(path: Path, offset: int) -> int:
    with open(path, "rb") as handle:
        handle.seek(offset)
        return sum(1 for line in handle if line.strip())


def check_data_present(path: Path, kind: str, declared: str, data_offset: int,
                       needed_lines: int | None = None, needed_bytes: int | None = None) -> None:
    """Raise "truncated <kind>" when the body after the header (at ``data_offset``) holds fewer
    data lines (ASCII) or bytes (binary) than the header declares."""
    if needed_lines is not None:
        found_lines = _count_data_lines(path, data_offset)
        if found_lines < needed_lines:
            raise UppnetError(f"truncated {kind}: header declares {declared}, the file holds only "
                              f"{found_lines} data lines", path)
    if needed_bytes is not None:
        size = path.stat().st_size
        if size < data_offset + needed_bytes:
            raise UppnetError(f"truncated {kind}: header declares {declared} "
                              f"({data_offset + needed_bytes} bytes), the file has {size} bytes", path)


def read_text(path: str | Path) -> str:
    """The text of a small dataset file; UppnetError naming the file when it is missing or not
    text."""
    path = Path(path)
    if not path.is_file():
        raise UppnetError("file not found", path)
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UppnetError(f"cannot read the file as text ({type(exc).__name__})", path) from None
