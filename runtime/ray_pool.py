"""Scale out on Ray (the optional extra ``uppnet[ray]``): connecting to a cluster and a pool of
actors fed from a queue, for the batch of scans (``ray_batch``) and the map index's backbone
tiles (``ray_index``).

    uppnet-infer MAP SCAN... --index IDX --ray [ADDRESS] [--workers N] [--worker-threads T]
    uppnet-infer MAP SCAN... --map-cache FILE --ray [ADDRESS] ...
    uppnet-index MAP --out IDX --ray [ADDRESS] [--workers N] [--worker-threads T]

Ray is imported only in these modules (``ray_pool``, ``ray_batch``, ``ray_index``), inside
functions, and only when ``--ray`` is given (``require_ray``); without it the runtime imports
and runs as before, and ``--ray`` is a one-line error (exit 2).

**The pool** (``WorkerPool``): one actor per worker, at most ``QUEUE_DEPTH`` calls in flight
per worker; a worker that dies (killed, out of memory, its machine gone) has its calls in
flight queued again for the others, and a new worker takes its place (as many times as there
are workers); an item on which workers died ``MAX_ATTEMPTS`` times comes back as
``WorkerLost`` and the rest go on.
"""

from __future__ import annotations

from collections import Counter, deque
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator

from uppnet_runtime.errors import UppnetError

__all__ = ["MAX_ATTEMPTS", "QUEUE_DEPTH", "WorkerLost", "WorkerPool", "connect", "require_ray",
           "worker_count"]

RAY_MISSING = "--ray needs Ray, which is not installed (pip install 'uppnet[ray]')"
QUEUE_DEPTH = 2      # calls in flight per worker: one running, one waiting
MAX_ATTEMPTS = 3     # workers that may die on one scan or tile before it is given up


def require_ray():
    """The ``ray`` module; an UppnetError of one line when it is not installed."""
    try:
        import ray
    except ImportError:
        raise UppnetError(RAY_MISSING) from None
    return ray


@contextmanager
def connect(address: str | None, cpus: int | None = None):
    """Ray, connected to the cluster at ``address`` ("" or None: a new local cluster of ``cpus``
    CPUs, even when one runs here, stopped at the end; "auto": the cluster ``ray start`` began
    on this machine; host:port, ray://host:port). A session already connected (``ray.init`` by
    the caller) is used as it is."""
    import logging

    ray = require_ray()
    if ray.is_initialized():
        yield ray
        return
    options = dict(logging_level=logging.WARNING, log_to_driver=False)
    if address and address != "auto":
        _check_reachable(address)
    try:
        if address:
            ray.init(address=address, **options)
        else:
            ray.init(address="local", num_cpus=cpus, include_dashboard=False, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray cluster"
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UppnetError(f"cannot start or reach {where}: {detail}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _check_reachable(address: str, seconds: float = 10.0) -> None:
    """One line when nothing listens at ``address`` ([ray://]host:port): Ray itself retries a
    missing head for minutes."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise UppnetError(f"--ray ADDRESS must be host:port, ray://host:port or auto; got "
                          f"{address!r}")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=seconds).close()
    except OSError as exc:
        raise UppnetError(f"cannot reach the Ray cluster at {address} "
                          f"({exc.strerror or type(exc).__name__})") from None


def worker_count(ray, requested: int | None, threads: int) -> int:
    """``requested`` workers, or as many of ``threads`` CPUs as the cluster has (at least 1)."""
    if requested is not None:
        return requested
    cpus = int(ray.cluster_resources().get("CPU", 1))
    return max(1, cpus // threads)



@dataclass(frozen=True)
class WorkerLost:
    """The result of a work item on which ``attempts`` workers died."""

    attempts: int


class WorkerPool:
    """Actors doing one kind of call on work items from a queue, at most ``depth`` calls in
    flight per actor.

    ``start_actor()`` makes one actor (a Ray actor handle) with an ``open()`` method that returns
    a dict (``"error"``: a one-line message, when the actor cannot work); ``check_open(info)``
    may raise an UppnetError for an actor that opened but disagrees (another model). An actor
    that dies has its calls in flight queued again at the front, is killed for good and replaced
    while ``replacements`` last; the call it was running counts an attempt, and an item on which
    ``max_attempts`` actors died comes back as ``WorkerLost`` (the calls waiting behind it are
    not blamed). Counters: ``lost`` actors, ``retried`` calls, ``started`` actors.
    """

    def __init__(self, ray, start_actor: Callable, size: int, depth: int = QUEUE_DEPTH,
                 replacements: int | None = None, max_attempts: int = MAX_ATTEMPTS,
                 check_open: Callable[[dict], None] | None = None):
        from ray.exceptions import RayActorError

        self._ray, self._start_actor, self.size, self.depth = ray, start_actor, size, depth
        self.replacements = size if replacements is None else replacements
        self.max_attempts, self._check_open = max_attempts, check_open
        self._died = (RayActorError,)
        self.actors: dict[int, object] = {}          # live actors by number
        self._ready: set[int] = set()
        self._opening: dict = {}                      # open() reference -> actor number
        self._in_flight: dict = {}                    # call reference -> (actor, key, args)
        self._busy: Counter = Counter()
        self.lost = self.retried = self.started = 0
        self.first_info: dict | None = None
        self.last_actor: int | None = None

    # actors -----------------------------------------------------------------------------------
    def start(self, first_alone: bool = False) -> dict:
        """Start ``size`` actors; with ``first_alone`` the others only once the first has opened
        (it may write what they read: a map cache). Returns the first actor's ``open()`` info."""
        first = self._start_one()
        if first_alone:
            self._await_open(first)
        for _ in range(self.size - 1):
            self._start_one()
        while self.first_info is None:
            if not self._opening:
                raise UppnetError("no Ray worker could start")
            [ref], _ = self._ray.wait(list(self._opening), num_returns=1)
            self._opened(ref)
        return self.first_info

    def _start_one(self) -> int:
        number = self.started
        self.started += 1
        handle = self._start_actor()
        self.actors[number] = handle
        self._opening[handle.open.remote()] = number
        return number

    def _await_open(self, number: int) -> None:
        while number in self.actors and number not in self._ready:
            ref = next((r for r, n in self._opening.items() if n == number), None)
            if ref is None:
                return
            self._ray.wait([ref], num_returns=1)
            self._opened(ref)

    def _opened(self, ref) -> None:
        number = self._opening.pop(ref)
        try:
            info = self._ray.get(ref)
        except self._died:
            self._lose(number)
            return
        if info.get("error"):
            raise UppnetError(info["error"])
        if self._check_open is not None:
            self._check_open(info)
        if self.first_info is None:
            self.first_info = info
        self._ready.add(number)

    def _lose(self, number: int) -> list:
        """Forget a dead actor; returns its calls in flight as (key, args) in the order they
        were sent (the first is the one it was running: an actor runs its calls in order)."""
        lost = []
        for ref, (actor, key, args) in list(self._in_flight.items()):
            if actor == number:
                del self._in_flight[ref]
                lost.append((key, args))
        handle = self.actors.pop(number, None)
        self._ready.discard(number)
        self._busy.pop(number, None)
        for ref in [r for r, n in self._opening.items() if n == number]:
            del self._opening[ref]
        if handle is not None:
            try:
                self._ray.kill(handle, no_restart=True)
            except Exception:  # noqa: BLE001 - it is already gone
                pass
        self.lost += 1
        if self.replacements > 0:
            self.replacements -= 1
            self._start_one()
        return lost

    def in_flight(self) -> dict[int, list]:
        """Live actor number -> the keys of its calls in flight."""
        keys: dict[int, list] = {number: [] for number in self.actors}
        for number, key, _ in self._in_flight.values():
            keys[number].append(key)
        return keys

    def close(self) -> None:
        """Kill every live actor (their answers are in)."""
        for handle in self.actors.values():
            try:
                self._ray.kill(handle, no_restart=True)
            except Exception:  # noqa: BLE001
                pass
        self.actors.clear()

    # work -------------------------------------------------------------------------------------
    def run(self, items, method: str) -> Iterator[tuple[object, object]]:
        """Yield (key, result) for every (key, args) of ``items`` as the calls
        ``actor.<method>(*args)`` return, in the order they finish; a result is ``WorkerLost``
        for an item given up. Raises UppnetError when no actor is left."""
        queue = deque(items)
        attempts: Counter = Counter()
        while queue or self._in_flight:
            self._fill(queue, method)
            waiting = list(self._in_flight) + list(self._opening)
            if not waiting:
                raise UppnetError(f"every Ray worker died ({self.lost} lost); {len(queue)} "
                                  "items were left")
            [ref], _ = self._ray.wait(waiting, num_returns=1)
            if ref in self._opening:
                self._opened(ref)
                continue
            number, key, _ = self._in_flight[ref]
            try:
                result = self._ray.get(ref)
            except self._died:
                # the call it was running is blamed; those waiting behind it go back as they were
                (running, running_args), *waiting_calls = self._lose(number)
                for item in reversed(waiting_calls):
                    queue.appendleft(item)
                self.retried += len(waiting_calls)
                attempts[running] += 1
                if attempts[running] >= self.max_attempts:
                    yield running, WorkerLost(attempts[running])
                else:
                    self.retried += 1
                    queue.appendleft((running, running_args))
                continue
            del self._in_flight[ref]
            self._busy[number] -= 1
            self.last_actor = number
            yield key, result

    def _fill(self, queue: deque, method: str) -> None:
        while queue:
            free = [n for n in self._ready if self._busy[n] < self.depth]
            if not free:
                return
            number = min(free, key=lambda n: (self._busy[n], n))
            key, args = queue.popleft()
            ref = getattr(self.actors[number], method).remote(*args)
            self._in_flight[ref] = (number, key, args)
            self._busy[number] += 1

