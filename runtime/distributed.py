"""Scale out on Ray (the optional extra ``uppnet[ray]``): a batch of scans, or a map index's
backbone tiles, spread over the workers of a Ray cluster.

    uppnet-infer MAP SCAN... --index IDX --ray [ADDRESS] [--workers N] [--worker-threads T]
    uppnet-infer MAP SCAN... --map-cache FILE --ray [ADDRESS] ...
    uppnet-index MAP --out IDX --ray [ADDRESS] [--workers N] [--worker-threads T]

Ray is imported only here and only when ``--ray`` is given (``require_ray``); without it the
runtime imports and runs as before, and ``--ray`` is a one-line error (exit 2).

**A batch** (``DistributedBatch``): one actor per worker (``ScanWorker``, ``T`` CPUs) loads the
model and opens the map side once: the memory-mapped index, or the map cache (the first worker
builds a missing or stale cache and writes it; the others start when it is there and load it).
The scans go out through a bounded queue (at most ``QUEUE_DEPTH`` calls in flight per worker,
``WorkerPool``); each worker reads its scan from the shared path, registers it with the same
code as the single-process batch (``batch.register_scan``) and returns the JSON summary with
the scan file's sha256. The answers are the single-process batch's answers; each JSON line also has ``worker`` (host, pid,
seconds and CPU seconds of the call there).

Nothing lost or doubled:

* a worker that dies (killed, out of memory, its machine gone) has its scans in flight queued
  again for the others, and a new worker takes its place (as many times as there are workers);
  a scan on which workers died ``MAX_ATTEMPTS`` times is reported as an error and the rest go on;
* every answer is appended, as it arrives, to a journal beside the output (``.NAME.journal``,
  flushed and synced line by line); the outputs (``--json`` JSON lines, ``--poses``) are written
  in scan order, all at once, when the batch ends, and the journal is removed;
* a rerun with the same outputs skips the scans already answered, in the ``--json`` file of a
  finished run or the journal of an interrupted one: line i is reused when its ``scan_sha256``
  is the sha256 of scan i's file now and its ``run_key`` (the model, the map file's hash, the map
  side, every option that changes an answer) is this run's; unreadable scans are tried again;
* an unreadable scan is reported (stderr, a ``nan`` pose, ``error`` in its JSON line) and the
  others go on, as in the single-process batch; the exit status is the batch's (0, 1, 2).

**An index** (``build_index_on_ray``): the driver computes the voxel levels, groups, places and
tilings as ``index_build.build_index`` does; the backbone tiles go to ``TileWorker`` actors
(each holds the model and the levels, shared through Ray's object store) and their features
are written into the same memory-mapped arrays (the tiles own disjoint rows, so the order of
arrival does not matter): the arrays equal the single-machine build's.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections import Counter, deque
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from uppnet_runtime.errors import EXIT_BAD_INPUT, UppnetError

__all__ = ["DistributedBatch", "ScanWorker", "TileWorker", "WorkerLost", "WorkerPool",
           "build_index_on_ray", "connect", "require_ray", "run_distributed"]

RAY_MISSING = "--ray needs Ray, which is not installed (pip install 'uppnet[ray]')"
QUEUE_DEPTH = 2      # calls in flight per worker: one running, one waiting
MAX_ATTEMPTS = 3     # workers that may die on one scan or tile before it is given up
JOURNAL_SUFFIX = ".journal"
# uppnet-infer options that do not change an answer (everything else goes into the run key)
NOT_ANSWER_OPTIONS = frozenset({"map", "scans", "scan", "model", "json", "poses", "plot",
                                "save_aligned", "threads", "ray", "workers", "worker_threads",
                                "index", "map_cache"})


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


# --- a pool of actors fed from a queue ----------------------------------------------------------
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


# --- the batch ----------------------------------------------------------------------------------
class ScanWorker:
    """A Ray actor's state: the Registrar of ``args`` (``uppnet-infer``'s parsed options, paths
    absolute) with ``threads`` threads and the opened map side."""

    def __init__(self, args, threads: int):
        self.args, self.threads = args, threads
        self.registrar = self.map_side = None
        self.scale = 1.0

    def open(self) -> dict:
        """Load the model and open the map side; {"error": line} when either is bad."""
        from uppnet_runtime.batch import open_map_side
        from uppnet_runtime.cli import runtime_config
        from uppnet_runtime.model_location import default_model_dir
        from uppnet_runtime.pipeline import Registrar

        args = self.args
        try:
            registrar = Registrar(args.model if args.model is not None else default_model_dir(),
                                  runtime_config(args), threads=self.threads)
            scale = 1.0 if args.voxel is None else registrar.config.geometry.voxel / args.voxel
            map_side = open_map_side(registrar, args, scale, scans=2)  # never the one-scan path
        except UppnetError as exc:
            return {"error": str(exc)}
        self.registrar, self.map_side, self.scale = registrar, map_side, scale
        return {"fingerprint": registrar.fingerprint, "map_side": _map_side_identity(map_side),
                "pid": os.getpid()}

    def register(self, index: int, scan_path: str) -> dict:
        """The JSON summary of scan ``index`` (``batch.result_summary`` plus ``index`` and
        ``scan_sha256``), or its one-line ``error``."""
        from uppnet_runtime.batch import register_scan, result_summary
        from uppnet_runtime.errors import naming_the_file
        from uppnet_runtime.io import read_point_cloud
        from uppnet_runtime.manifest import sha256_file
        from uppnet_runtime.se3 import scale_transform

        sha, started, cpu = None, time.perf_counter(), time.process_time()
        try:
            try:
                sha = sha256_file(scan_path)
                hashed = time.perf_counter() - started
            except OSError as exc:
                raise UppnetError(f"cannot read the scan ({exc.strerror or exc})",
                                  scan_path) from None
            scan = read_point_cloud(scan_path, dtype=np.float64)
            with naming_the_file({"query": scan_path}):
                outcome = register_scan(self.registrar, self.map_side, scan, self.args,
                                        self.scale)
        except UppnetError as exc:
            return {"index": index, "scan": scan_path, "registered": False,
                    "transformation": None, "error": str(exc), "scan_sha256": sha,
                    "worker": self._worker(started, cpu)}
        transform = scale_transform(outcome.result.transformation, 1.0 / self.scale)
        summary = result_summary(outcome, transform, self.scale, self.args.map, Path(scan_path),
                                 self.registrar.model_dir, self.args.map_cache)
        summary.update(index=index, scan_sha256=sha, worker=self._worker(started, cpu, hashed))
        return summary

    @staticmethod
    def _worker(started: float, cpu: float, hashed: float | None = None) -> dict:
        """Who answered, how long the call took there (s, wall and the process's CPU; the
        scan's sha256 part apart)."""
        import socket

        return {"host": socket.gethostname(), "pid": os.getpid(),
                "seconds": time.perf_counter() - started,
                "cpu_seconds": time.process_time() - cpu, "sha256_seconds": hashed}


def _map_side_identity(map_side) -> dict:
    """What identifies the answers' map side: the index's record (less its build time) or the
    map cache's source."""
    if map_side.index is not None:
        meta = {k: v for k, v in map_side.index.meta.items() if k != "build_seconds"}
        return {"kind": "index", "map_sha256": meta.get("source_sha256", ""),
                "index_sha256": hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
                .hexdigest()}
    cache = map_side.cache
    return {"kind": "cache", "map_sha256": cache.source_sha256, "scale": cache.scale,
            "levelled": bool(cache.levelled), "points_sha256": cache.points_sha256}


def _plain(value):
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    return value


def run_key(args, fingerprint: str, map_side: dict) -> str:
    """The hash of what decides an answer besides the scan: the model, the map side and every
    option of ``args`` not in NOT_ANSWER_OPTIONS."""
    options = {name: _plain(value) for name, value in sorted(vars(args).items())
               if name not in NOT_ANSWER_OPTIONS}
    document = {"model": fingerprint, "map_side": map_side, "options": options}
    text = json.dumps(document, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def journal_path(args) -> Path | None:
    """The journal beside ``--json`` (else ``--poses``); None without either."""
    output = args.json if args.json is not None else args.poses
    return None if output is None else output.with_name(f".{output.name}{JOURNAL_SUFFIX}")


def _read_lines(path: Path | None) -> list[dict]:
    """The JSON objects of a JSON lines file (a torn last line, or junk, is skipped)."""
    if path is None or not path.is_file():
        return []
    objects = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            value = json.loads(line)
        except ValueError:
            continue
        if isinstance(value, dict):
            objects.append(value)
    return objects


def earlier_answers(args, key: str, paths: list[Path]) -> dict[int, dict]:
    """Scan index -> an earlier run's JSON line that still holds (same run key, the scan
    file's sha256 unchanged, not an error), from the ``--json`` file and the journal."""
    from uppnet_runtime.manifest import sha256_file

    candidates: dict[int, dict] = {}
    for source in (args.json, journal_path(args)):
        for line in _read_lines(source):
            index = line.get("index")
            if isinstance(index, int) and 0 <= index < len(paths) and \
                    line.get("run_key") == key and line.get("scan_sha256") and \
                    not line.get("error"):
                candidates[index] = line
    kept = {}
    for index, line in candidates.items():
        try:
            if sha256_file(paths[index]) == line["scan_sha256"]:
                kept[index] = line
        except OSError:
            continue
    return kept


def _scan_line(summary: dict) -> str:
    """The batch's one line about a scan (as ``batch._write_answer``)."""
    transform = np.asarray(summary["transformation"], dtype=np.float64)
    state = "registered" if summary["registered"] else "NOT registered"
    return (f"{summary['scan']}: {state} ({summary['reason']}); inliers "
            f"{summary['inlier_count']}, t = {np.array2string(transform[:3, 3], precision=3)}")


class DistributedBatch:
    """``uppnet-infer MAP SCAN... --ray``: the batch on a Ray cluster (module docstring).

    ``args``: the parsed ``uppnet-infer`` options. ``on_answer(batch, index, summary)``: called
    after each new answer is journaled (tests kill a worker there). After ``run``: ``pool`` (its
    ``lost`` and ``retried``), ``resumed`` (scan indices taken from an earlier run) and
    ``answered`` (indices registered by this run, in the order they came).
    """

    def __init__(self, args, on_answer: Callable | None = None):
        self.args, self.on_answer = args, on_answer
        self.pool: WorkerPool | None = None
        self.resumed: list[int] = []
        self.answered: list[int] = []

    def run(self) -> int:
        args = self.args
        ray = require_ray()
        if args.index is None and args.map_cache is None:
            raise UppnetError("--ray needs --index IDX or --map-cache FILE (the map prepared "
                              "once, on a path every worker can read)")
        shared = _absolute_args(args)
        paths = list(shared.scans)
        threads = args.worker_threads
        local_cpus = None if args.workers is None else args.workers * threads
        with connect(args.ray, local_cpus) as ray:
            workers = worker_count(ray, args.workers, threads)
            remote = ray.remote(ScanWorker).options(num_cpus=threads, max_restarts=0)
            pool = self.pool = WorkerPool(ray, lambda: remote.remote(shared, threads), workers,
                                          check_open=_same_model_check())
            try:
                info = pool.start(first_alone=args.map_cache is not None)
                key = run_key(args, info["fingerprint"], info["map_side"])
                return self._answer_all(key, paths)
            finally:
                pool.close()

    def _answer_all(self, key: str, paths: list[Path]) -> int:
        args = self.args
        answers = earlier_answers(args, key, paths)
        self.resumed = sorted(answers)
        journal = journal_path(args)
        if journal is not None:
            _rewrite(journal, [answers[i] for i in self.resumed])
        pending = [(i, (i, str(paths[i]))) for i in range(len(paths)) if i not in answers]
        progress = _progress(len(paths), len(answers))
        if answers:
            progress.write(f"resuming: {len(answers)} of {len(paths)} scans already answered",
                           file=sys.stderr)
        with open(journal, "a", encoding="utf-8") if journal is not None else _nowhere() as out:
            for index, result in self.pool.run(pending, "register"):
                summary = self._summary(index, result, key)
                answers[index] = summary
                self.answered.append(index)
                if out is not None:
                    out.write(json.dumps(summary) + "\n")
                    out.flush()
                    os.fsync(out.fileno())
                if summary.get("error"):
                    progress.write(f"error: {summary['error']}", file=sys.stderr)
                else:
                    progress.write(_scan_line(summary))
                progress.update(1)
                if self.on_answer is not None:
                    self.on_answer(self, index, summary)
        progress.close()
        ordered = [answers[i] for i in range(len(paths))]
        _write_outputs(args, ordered)
        if journal is not None:
            journal.unlink(missing_ok=True)
        return _report(ordered, self.pool, len(self.resumed))

    def _summary(self, index: int, result, key: str) -> dict:
        scan = str(self.args.scans[index])
        if isinstance(result, WorkerLost):
            result = {"index": index, "registered": False, "transformation": None,
                      "error": f"{scan}: Ray workers died {result.attempts} times while "
                               "registering this scan", "scan_sha256": None}
        elif result.get("error"):   # the worker named the absolute path; name it as given
            result = {**result, "error": result["error"].replace(result["scan"], scan, 1)}
        return {**result, "index": index, "scan": scan, "run_key": key}


def _same_model_check() -> Callable[[dict], None]:
    """check_open for ScanWorkers: every worker has the first one's model and map side."""
    first: dict = {}

    def check(info: dict) -> None:
        mine = (info["fingerprint"], json.dumps(info["map_side"], sort_keys=True))
        if not first:
            first["value"] = mine
        elif first["value"] != mine:
            raise UppnetError("Ray workers disagree on the model or the map side (install the "
                              "same uppnet and model on every machine)")
    return check


def _absolute_args(args):
    """A copy of ``args`` whose paths are absolute (the workers' working folders differ)."""
    import argparse

    values = dict(vars(args))
    for name in ("map", "model", "index", "map_cache", "json", "poses"):
        if values.get(name) is not None:
            values[name] = Path(values[name]).absolute()
    values["scans"] = [Path(scan).absolute() for scan in args.scans]
    values["scan"] = values["scans"][0]
    return argparse.Namespace(**values)


def _progress(total: int, initial: int):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="uppnet-infer --ray", unit="scan",
                file=sys.stderr, disable=None, dynamic_ncols=True)


@contextmanager
def _nowhere():
    yield None


def _rewrite(path: Path, lines: list[dict]) -> None:
    from uppnet_runtime.atomic import write_text_atomic

    write_text_atomic(path, "".join(json.dumps(line) + "\n" for line in lines))


def _write_outputs(args, ordered: list[dict]) -> None:
    """``--json`` (one line per scan, in scan order) and ``--poses``, each all at once."""
    from uppnet_runtime.atomic import write_text_atomic
    from uppnet_runtime.batch import pose_line

    if args.json is not None:
        write_text_atomic(args.json, "".join(json.dumps(line) + "\n" for line in ordered))
    if args.poses is not None:
        write_text_atomic(args.poses, "".join(
            pose_line(np.asarray(line["transformation"], dtype=np.float64)
                      if line["registered"] else None) for line in ordered))


def _report(ordered: list[dict], pool: WorkerPool, resumed: int) -> int:
    from uppnet_runtime.batch import EXIT_NOT_REGISTERED, EXIT_REGISTERED

    bad = sum(bool(line.get("error")) for line in ordered)
    not_registered = sum(not line["registered"] and not line.get("error") for line in ordered)
    total = len(ordered)
    print(f"{total - bad - not_registered} of {total} scans registered, {not_registered} not "
          f"registered, {bad} unreadable")
    print(f"ray: {pool.size} workers, {resumed} scans resumed, {pool.lost} workers lost, "
          f"{pool.retried} scans retried", file=sys.stderr)
    if bad:
        return EXIT_BAD_INPUT
    return EXIT_NOT_REGISTERED if not_registered else EXIT_REGISTERED


def run_distributed(args) -> int:
    """``uppnet-infer ... --ray``: the exit status of the batch on Ray."""
    return DistributedBatch(args).run()


# --- the index ----------------------------------------------------------------------------------
class TileWorker:
    """A Ray actor's state for an index build: the model (``model_dir``; None: the worker's
    shipped model) with ``threads`` threads and the map's voxel levels."""

    def __init__(self, model_dir, threads: int, levels: list):
        self.model_dir, self.threads, self.levels = model_dir, threads, levels
        self.registrar = None

    def open(self) -> dict:
        from uppnet_runtime.model_location import default_model_dir
        from uppnet_runtime.pipeline import Registrar

        try:
            self.registrar = Registrar(self.model_dir if self.model_dir is not None
                                       else default_model_dir(), threads=self.threads)
        except UppnetError as exc:
            return {"error": str(exc)}
        return {"fingerprint": self.registrar.fingerprint, "pid": os.getpid()}

    def features(self, tile):
        """``index_build.tile_features`` of one tile."""
        from uppnet_runtime.index_build import tile_features

        return tile_features(self.levels, tile, self.registrar)


def ray_tiles(ray, registrar, model_dir, workers: int | None, threads: int, stats: dict):
    """A tile runner for ``index_build.build_index``: the tiles on TileWorker actors, their
    features in the order they finish. ``stats`` receives the pool's counters."""
    def run(levels: list, tiles: list):
        levels_ref = ray.put(list(levels))
        remote = ray.remote(TileWorker).options(num_cpus=threads, max_restarts=0)

        def check(info: dict) -> None:
            if info["fingerprint"] != registrar.fingerprint:
                raise UppnetError("a Ray worker's model differs from this one's (install the "
                                  "same uppnet and model on every machine, or pass --model on "
                                  "a shared path)")

        pool = WorkerPool(ray, lambda: remote.remote(model_dir, threads, levels_ref),
                          worker_count(ray, workers, threads), check_open=check)
        try:
            pool.start()
            for number, result in pool.run([(n, (tile,)) for n, tile in enumerate(tiles)],
                                           "features"):
                if isinstance(result, WorkerLost):
                    raise UppnetError(f"Ray workers died {result.attempts} times on tile "
                                      f"{number}; the index was not written")
                yield result
        finally:
            stats.update(workers=pool.size, lost=pool.lost, retried=pool.retried)
            pool.close()
    return run


def build_index_on_ray(registrar, map_file: Path, index_path: Path, config, scale: float,
                       level: bool, progress: bool, address: str | None, workers: int | None,
                       threads: int, model_dir: Path | None, stats: dict | None = None):
    """``Registrar.build_index`` with the backbone tiles on a Ray cluster (module docstring);
    returns the MapIndex. ``model_dir``: the model the workers load (None: their shipped one;
    either way it must be the driver's)."""
    from uppnet_runtime.index_build import build_index
    from uppnet_runtime.io import read_point_cloud
    from uppnet_runtime.manifest import sha256_file
    from uppnet_runtime.map_index import check_writable

    stats = {} if stats is None else stats
    map_file, index_path = Path(map_file), Path(index_path)
    check_writable(index_path)
    source_sha256 = sha256_file(map_file)
    map_points = read_point_cloud(map_file, dtype=np.float64) * float(scale)
    model_dir = None if model_dir is None else Path(model_dir).absolute()
    cpus = None if workers is None else workers * threads
    with connect(address, cpus) as ray:
        return build_index(registrar, map_points, index_path, config,
                           source_sha256=source_sha256, scale=scale, level=level,
                           progress=progress,
                           tile_runner=ray_tiles(ray, registrar, model_dir, workers, threads,
                                                 stats))
