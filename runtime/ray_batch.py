"""``uppnet-infer MAP SCAN... --ray``: a batch of scans spread over the workers of a Ray cluster
(the pool: ``ray_pool``).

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
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from uppnet_runtime.errors import EXIT_BAD_INPUT, UppnetError
from uppnet_runtime.ray_pool import WorkerLost, WorkerPool, connect, require_ray, worker_count

__all__ = ["DistributedBatch", "ScanWorker", "earlier_answers", "journal_path", "run_distributed",
           "run_key"]

JOURNAL_SUFFIX = ".journal"
# uppnet-infer options that do not change an answer (everything else goes into the run key)
NOT_ANSWER_OPTIONS = frozenset({"map", "scans", "scan", "model", "json", "poses", "plot",
                                "save_aligned", "threads", "ray", "workers", "worker_threads",
                                "index", "map_cache"})



class ScanWorker:
    """A Ray actor's state: the Registrar of ``args`` (``uppnet-infer``'s parsed options, paths
    absolute) with ``threads`` threads and the opened map side."""

    def __init__(self, args, threads: int):
        self.args, self.threads = args, threads
        self.registrar = self.map_sides = None

    def open(self) -> dict:
        """Load the model and open the map side; {"error": line} when either is bad."""
        from uppnet_runtime.batch import MapSides
        from uppnet_runtime.cli import runtime_config
        from uppnet_runtime.model_location import registrar_from_args

        args = self.args
        try:
            registrar = registrar_from_args(args, threads=self.threads)
            registrar.settings = runtime_config(args, registrar.settings)
            map_sides = MapSides(registrar, args, scans=2)  # never the one-scan path
            map_side = map_sides.at(map_sides.base)  # opened (and checked) up front
        except UppnetError as exc:
            return {"error": str(exc)}
        self.registrar, self.map_sides = registrar, map_sides
        return {"fingerprint": registrar.fingerprint, "map_side": _map_side_identity(map_side),
                "pid": os.getpid()}

    def register(self, index: int, scan_path: str) -> dict:
        """The JSON summary of scan ``index`` (``batch.result_summary`` plus ``index`` and
        ``scan_sha256``), or its one-line ``error``."""
        from uppnet_runtime.batch import caller_transform, register_scan, result_summary
        from uppnet_runtime.errors import naming_the_file
        from uppnet_runtime.io import read_point_cloud
        from uppnet_runtime.manifest import sha256_file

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
                outcome = register_scan(self.registrar, self.map_sides, scan, self.args)
        except UppnetError as exc:
            return {"index": index, "scan": scan_path, "registered": False,
                    "transformation": None, "error": str(exc), "scan_sha256": sha,
                    "worker": self._worker(started, cpu)}
        summary = result_summary(outcome, caller_transform(outcome), self.map_sides.base,
                                 self.args.map, Path(scan_path), self.registrar,
                                 self.args.map_cache)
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
        require_ray()                       # one line when Ray is not installed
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
