"""Stage timings of one registration: ``with stopwatch.stage("name"):`` adds the block's seconds.

One ``Stopwatch`` per call; stages may be entered many times (once per proposed submap) and their
seconds add up. ``finish()`` stores ``"total"`` (seconds since the stopwatch was made).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator


class Stopwatch:
    """Seconds per named stage (``timings``), summed over every entry of the stage."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.timings: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the ``with`` block and add its seconds to ``timings[name]``."""
        tick = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - tick)

    def add(self, name: str, seconds: float) -> None:
        self.timings[name] = self.timings.get(name, 0.0) + float(seconds)

    def finish(self) -> dict[str, float]:
        """Store "total" (seconds since the start) and return the timings."""
        self.timings["total"] = time.perf_counter() - self.start
        return self.timings
