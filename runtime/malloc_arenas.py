"""One malloc arena for the whole process: what ``uppnet-infer`` sets at start.

glibc gives every thread that allocates its own arena (up to 8 per core), and memory freed into
one arena is reused only by allocations of the threads served by it. A query allocates on the
caller's thread, on the thread that runs its backbone beside the NumPy stages
(``uppnet_runtime.beside``) and on onnxruntime's intra-op threads, so each keeps its own high
water: the cached query of a range-300 grid pair in a long-lived process (a loaded map cache,
2 threads) peaked at 364-418 MiB with the default arenas and 275-326 MiB with one, at the same
speed within the machine's drift (``benchmarks/bench_edge.py`` measures it end to end).

``limit_malloc_arenas()`` calls glibc's ``mallopt(M_ARENA_MAX, 1)`` before any thread is made.
It does nothing where the C library has no ``mallopt`` (not glibc), or when the user's
environment already sets ``MALLOC_ARENA_MAX`` (their choice wins). The library itself
(``Registrar``) never changes the process's allocator: an application that embeds it decides.
``uppnet-index`` is left with the default arenas (its README numbers were measured so).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

M_ARENA_MAX = -8   # glibc's malloc.h
ARENAS = 1


def limit_malloc_arenas(arenas: int = ARENAS) -> bool:
    """Limit glibc's malloc to ``arenas`` arenas (module docstring); True when it was set."""
    if "MALLOC_ARENA_MAX" in os.environ:
        return False
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_ARENA_MAX, int(arenas)))
