"""Stage timings of one registration: ``with stopwatch.stage("name"):`` adds the block's seconds.

One ``Stopwatch`` per call; stages may be entered many times (once per proposed submap) and their
seconds add up. ``finish()`` stores ``"total"`` (seconds since the stopwatch was made).

For benchmarks, ``StagePeaks`` also records each stage's peak resident memory: while one is
active (``with StagePeaks() as peaks:``) every stage resets the kernel's high-water mark
(``/proc/self/clear_refs``) on entry and reads it (``VmHWM``) on exit; a stage's peak is the
largest over its entries and includes the peaks of the stages nested in it.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


class StagePeaks:
    """Peak RSS (MiB) per stage of the registrations run while it is active (module docstring):
    ``peaks_mb`` {stage: MiB}. Where the high-water mark cannot be reset
    (not Linux, no permission) ``available`` is False and nothing is recorded."""

    active: "StagePeaks | None" = None

    def __init__(self) -> None:
        self.peaks_mb: dict[str, float] = {}
        self._open: list[float] = []
        self.available = _high_water_mb() is not None and reset_high_water()

    def __enter__(self) -> "StagePeaks":
        StagePeaks.active = self if self.available else None
        return self

    def __exit__(self, *exc_info) -> None:
        StagePeaks.active = None

    def enter(self) -> None:
        if self._open:  # what the enclosing stage reached so far, before the reset
            self._open[-1] = max(self._open[-1], _high_water_mb() or 0.0)
        reset_high_water()
        self._open.append(0.0)

    def exit(self, name: str) -> None:
        peak = max(self._open.pop(), _high_water_mb() or 0.0)
        self.peaks_mb[name] = max(self.peaks_mb.get(name, 0.0), peak)
        if self._open:
            self._open[-1] = max(self._open[-1], peak)


def proc_status_kb(key: str) -> float | None:
    """A ``kB`` field of /proc/self/status (VmHWM, VmRSS, ...); None where there is none."""
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith(key + ":"):
                return float(line.split()[1])
    except OSError:
        return None
    return None


def reset_high_water() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) to the current RSS; False where it cannot be."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


def _high_water_mb() -> float | None:
    high_water = proc_status_kb("VmHWM")
    return None if high_water is None else high_water / 1024.0


class Stopwatch:
    """Seconds per named stage (``timings``), summed over every entry of the stage."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.timings: dict[str, float] = {}
        self._lock = threading.Lock()   # stages may run on two threads (uppnet_runtime.beside)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the ``with`` block and add its seconds to ``timings[name]``."""
        tick = time.perf_counter()
        peaks = StagePeaks.active
        if peaks is not None:
            peaks.enter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - tick)
            if peaks is not None:
                peaks.exit(name)

    def add(self, name: str, seconds: float) -> None:
        with self._lock:
            self.timings[name] = self.timings.get(name, 0.0) + float(seconds)

    def finish(self) -> dict[str, float]:
        """Store "total" (seconds since the start) and return the timings."""
        self.timings["total"] = time.perf_counter() - self.start
        return self.timings
