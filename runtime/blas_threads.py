"""BLAS held to one thread while the runtime's own threads work.

The runtime spreads its work over onnxruntime's intra-op pool, SciPy's tree queries
(``workers``) and its own row-block pools (``correspondences``). OpenBLAS's worker threads,
once woken by a matrix product, keep spinning for a while after it, and on a machine with as
many cores as runtime threads they take those cores from the other pools: with BLAS left at 2
threads, a cached range-300 query on 2 threads was 5-20% slower than with BLAS held to one
(every one of five alternations, ``benchmarks/bench_edge.py`` rows; README "The edge build").

``SingleThreadedBlas`` is a process-wide setting (threadpoolctl): the first caller in sets it,
the last one out restores the original, so callers on several threads (Registrars, the
structured filter's pool) never leave it changed and may nest.
"""

from __future__ import annotations

import threading
from functools import lru_cache


@lru_cache(maxsize=1)
def _blas_controller():
    """threadpoolctl's view of the loaded BLAS libraries (inspected once per process)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


class SingleThreadedBlas:
    """Context manager: every loaded BLAS library at one thread while any caller is inside."""

    _lock = threading.Lock()
    _users = 0
    _limiter = None

    def __enter__(self) -> "SingleThreadedBlas":
        with SingleThreadedBlas._lock:
            if SingleThreadedBlas._users == 0:
                SingleThreadedBlas._limiter = _blas_controller().limit(limits=1, user_api="blas")
            SingleThreadedBlas._users += 1
        return self

    def __exit__(self, *exc) -> None:
        with SingleThreadedBlas._lock:
            SingleThreadedBlas._users -= 1
            if SingleThreadedBlas._users == 0:
                SingleThreadedBlas._limiter.restore_original_limits()
                SingleThreadedBlas._limiter = None
