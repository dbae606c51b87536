"""Write a file all at once or not at all: the one atomic-write helper of the project.

The bytes go to a hidden partial file beside the destination (same folder, so same file system),
which is renamed over the destination only when the writer finished without an exception. A reader
never sees half a file, and a failed write leaves an existing destination untouched.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator


def partial_path(path: Path) -> Path:
    """The hidden temporary name used while ``path`` is being written (unique per process)."""
    return path.with_name(f".{path.name}.partial-{os.getpid()}")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield the partial path for a writer that opens files itself; when the block ends cleanly
    the partial file replaces ``path``, on an exception it is removed. Missing parent folders are
    created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = partial_path(path)
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO]:
    """Open a partial file for writing (``"wb"`` binary or ``"w"`` UTF-8 text); rename it to
    ``path`` when the block ends cleanly, else remove it and leave ``path`` as it was."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write: mode must be 'wb' or 'w', got {mode!r}")
    with atomic_path(path) as temporary:
        with open(temporary, mode, **({} if mode == "wb" else {"encoding": "utf-8"})) as handle:
            yield handle


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    with atomic_write(path, "w") as handle:
        handle.write(text)
    return Path(path)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_write(path, "wb") as handle:
        handle.write(data)
    return Path(path)
