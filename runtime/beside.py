"""One stage of a query run on a worker thread beside the caller's independent work.

On two cores the query's NumPy stages (the degeneracy check, the place ranking) run on one
thread, while the backbone's onnxruntime graphs use all the Registrar's threads. Started on a
worker thread first, the backbone takes what the NumPy stages leave of the cores, and the query
waits only for the longer of the two (onnxruntime and NumPy's large kernels release the GIL).

``BesideRunner(enabled)`` hands out ``Future`` objects: with ``enabled`` False, or while a
``StagePeaks`` measures per-stage memory (its high-water mark is process-wide, so stages must
not overlap), the work runs at once on the calling thread and the future is already done; either
way ``result()`` gives the value or raises the work's error. Stage seconds are still recorded
per stage, so stages that ran side by side sum to more than the query's total.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable

from uppnet_runtime.timing import StagePeaks


class BesideRunner:
    """A one-thread pool, made on first use, for work that runs beside the caller's."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = bool(enabled)
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    @property
    def overlaps(self) -> bool:
        """Whether submitted work runs beside the caller's now (module docstring)."""
        return self.enabled and StagePeaks.active is None

    def submit(self, work: Callable[..., Any], *args: Any) -> Future:
        """``work(*args)`` on the worker thread (or now, on this one: module docstring)."""
        if not self.overlaps:
            done: Future = Future()
            try:
                done.set_result(work(*args))
            except Exception as exc:  # re-raised by result(), as a worker's would be
                done.set_exception(exc)
            return done
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="uppnet-beside")
        return self._pool.submit(work, *args)

    def close(self) -> None:
        """Stop the worker thread (a later submit makes a new one)."""
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
