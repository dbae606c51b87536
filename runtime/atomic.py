"""Write-to-a-temporary-then-rename, the one way this project writes a file it may be re-run on:
a reader never sees a half-written file, and a failed write leaves the old file (if any) alone."""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a hidden temporary path beside ``path`` (same folder, same suffix); when the block
    succeeds the temporary file replaces ``path``, when it raises the temporary is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
