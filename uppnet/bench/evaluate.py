"""Running methods over pairs, resuming an interrupted run, and aggregating the numbers.

Every finished (method, index, pair) is appended as one JSON line to ``pairs.jsonl`` in the output
folder (flushed at once), so an interrupted run resumes where it stopped: pairs already present
are skipped. All methods see the same pairs, loaded once per pair, and the same metrics code
(``uppnet_runtime.metrics``).

Decisions: a row's ``registered`` says the pose is right (RE < 5 deg, TE < 2 m) whatever the
method decided; ``accepted`` is the method's own decision (``MethodResult.accepted``; a method
without a rule accepts every answer; a failed run accepts nothing). Negative pairs (a query of no
place in its map, ``T`` None) are never right; on them only ``accepted`` counts, and the summary
gives the false-accept rate. On positives it gives RR and "accepted and right" (AR).

A method's ``score`` (our calibrated confidence, a classical method's fitness) is kept per row;
``summarize_rows`` and ``score_curves`` turn it into AUC-PR and ECE (``uppnet.bench.scores``). A
method that gives a submap ranking (the ONNX rows) gets a ``proposal`` record per positive pair,
made after the timed call (``uppnet.bench.proposal``), summarised as recall@k.

Latency: the wall time of every call. For a method with a map cache the map stage is measured once
per map; a pair's "cold" latency is map stage + query stages, its "cached" latency the query stages
only. Peak resident memory per pair: the kernel's high-water mark (VmHWM) reset before each call
(Linux ``/proc/self/clear_refs``); elsewhere psutil's RSS sampled by a thread; else
``resource.getrusage`` (process-wide high-water mark, monotone).
"""

from __future__ import annotations

import json
import math
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uppnet.bench.method_types import ALWAYS_ACCEPTED, ORIGIN, MethodResult
from uppnet.bench.methods import Method, supports_map_cache
from uppnet.bench.proposal import ProposalParams, proposal_row, summarize_proposals
from uppnet.bench.scores import ScoreParams, score_summary
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import portable_path
from uppnet_runtime.metrics import evaluate_registration, registration_recall
from uppnet_runtime.timing import proc_status_kb, reset_high_water

RESULTS_FILE = "pairs.jsonl"


# ---------------------------------------------------------------------------------------------
# pairs
# ---------------------------------------------------------------------------------------------

@dataclass
class BenchPair:
    """One map/query pair as the benchmark sees it.

    load_map / load_query: callables returning (N, 3) / (M, 3) float32. T: (4, 4) float64, query ->
    map, or None for a negative pair. map_key: identifies the map (pairs sharing it share a map
    cache entry). negative: the query shows no place of the map (T is None). labels: small
    JSON values copied into the pair's rows (a negative's ``kind``, a tilt angle).
    """

    pair_id: str
    index: str
    load_map: Callable[[], np.ndarray]
    load_query: Callable[[], np.ndarray]
    T: np.ndarray | None
    map_key: str
    rho_s: float = math.nan
    rho_p: float = math.nan
    overlap: float = math.nan
    sequence: str = ""
    query_frame: int = -1
    range: int = -1
    hop: int = -1
    negative: bool = False
    labels: dict = field(default_factory=dict)
    sensor_origin: tuple | None = ORIGIN

    def __post_init__(self) -> None:
        if self.negative != (self.T is None):
            raise UppnetError(f"pair {self.pair_id}: a negative pair has no T and a positive one "
                              "needs one")


_TERMINAL_CODES = re.compile(r"\x1b\[[0-9;]*m")
_ABSOLUTE_PATH = re.compile(r"(?<![\w.])/(?:[\w.+-]+/)+([\w.+-]+)")


def error_line(exc: BaseException) -> str:
    """A failed pair's one-line error for the rows: the exception's first line without terminal
    colour codes, an absolute path (a library's source file) cut to its file name, so a results
    file holds no machine's paths."""
    text = _TERMINAL_CODES.sub("", f"{type(exc).__name__}: {exc}").splitlines()[0]
    return _ABSOLUTE_PATH.sub(r"\1", text)


def pairs_from_index(index_path: str | Path, limit: int | None = None,
                     range_: int | None = None, hop: int | None = None) -> list[BenchPair]:
    """The pairs of a ``pairs.jsonl`` index (``uppnet.data.pairs.load_pairs``), negatives
    included (``negative`` True, T None, their ``kind`` in ``labels``).

    A pair is named ``sequence/query_frame@map`` (negatives: ``sequence/query file@map``, since
    clutter queries share a frame number); a name seen twice gets ``#k`` appended (k:
    the pair's position in the whole index, so a ``limit`` subset keeps the names).

    Args:
        index_path: the index file.
        limit: keep at most this many pairs, evenly spaced over the index (a documented,
            deterministic subset that covers every sequence), or all when None.
        range_ / hop: keep only pairs built with this range / hop.
    """
    from uppnet.data.pairs import load_pairs

    index_path = Path(index_path)
    named = _named_records(load_pairs(index_path))
    if range_ is not None:
        named = [(n, r) for n, r in named if int(r.range) == int(range_)]
    if hop is not None:
        named = [(n, r) for n, r in named if int(r.hop) == int(hop)]
    named = evenly_spaced(named, limit)
    name = portable_path(index_path)  # as recorded: relative, no machine path
    pairs = []
    for pair_id, record in named:
        negative = bool(record.negative)
        labels = {"kind": str(record.extra.get("kind", "negative"))} if negative else {}
        pairs.append(BenchPair(
            pair_id=pair_id, index=name, load_map=record.load_map, load_query=record.load_query,
            T=None if negative else np.asarray(record.T, dtype=np.float64),
            map_key=str(record.map),
            rho_s=float(record.rho_s), rho_p=float(record.rho_p), overlap=float(record.overlap),
            sequence=str(record.sequence), query_frame=int(record.query_frame),
            range=int(record.range), hop=int(record.hop), negative=negative, labels=labels))
    return pairs


def _named_records(records: Sequence) -> list[tuple[str, Any]]:
    """(pair_id, record) of every record of an index, in order (``pairs_from_index``'s names;
    a repeated name gets ``#k`` appended, k the record's 1-based position in the index)."""
    named, seen = [], set()
    for number, record in enumerate(records, start=1):
        query_name = (Path(record.query).stem if record.negative
                      else f"{int(record.query_frame):06d}")
        pair_id = f"{record.sequence}/{query_name}@{Path(record.map).name}"
        if pair_id in seen:
            pair_id = f"{pair_id}#{number}"
        seen.add(pair_id)
        named.append((pair_id, record))
    return named


def evenly_spaced(items: Sequence, limit: int | None) -> list:
    """At most ``limit`` items of ``items`` at evenly spaced positions (all when None)."""
    items = list(items)
    if limit is None or limit >= len(items):
        return items
    if limit <= 0:
        return []
    positions = np.unique(np.round(np.linspace(0, len(items) - 1, limit)).astype(int))
    return [items[i] for i in positions]


# ---------------------------------------------------------------------------------------------
# memory
# ---------------------------------------------------------------------------------------------

def _hwm_resettable() -> bool:
    return reset_high_water() and proc_status_kb("VmHWM") is not None


class PeakMemory:
    """``with PeakMemory() as peak: ...`` then ``peak.peak_mb`` (peak RSS during the block, MiB),
    ``peak.before_mb`` (RSS at entry) and ``peak.source`` (how it was measured)."""

    _mode: str | None = None
    sample_interval_s = 0.002  # psutil sampling period (only without VmHWM)

    def __init__(self) -> None:
        if PeakMemory._mode is None:
            PeakMemory._mode = self._pick_mode()
        self.source = PeakMemory._mode
        self.peak_mb = math.nan
        self.before_mb = math.nan

    @staticmethod
    def _pick_mode() -> str:
        if _hwm_resettable():
            return "vmhwm"
        try:
            import psutil  # noqa: F401
            return "psutil"
        except ImportError:
            return "getrusage"

    def __enter__(self) -> "PeakMemory":
        self.before_mb = current_rss_mb()
        if self.source == "vmhwm":
            reset_high_water()
        elif self.source == "psutil":
            import psutil
            process = psutil.Process()
            self._stop = threading.Event()
            self._samples = [process.memory_info().rss]

            def sample() -> None:
                while not self._stop.wait(self.sample_interval_s):
                    self._samples.append(process.memory_info().rss)
            self._thread = threading.Thread(target=sample, daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        if self.source == "vmhwm":
            self.peak_mb = (proc_status_kb("VmHWM") or math.nan) / 1024.0
        elif self.source == "psutil":
            self._stop.set()
            self._thread.join()
            self.peak_mb = max(self._samples) / 2**20
        else:
            import resource
            self.peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    """Resident memory of this process now (MiB)."""
    value = proc_status_kb("VmRSS")
    if value is not None:
        return value / 1024.0
    try:
        import psutil
        return psutil.Process().memory_info().rss / 2**20
    except ImportError:
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ---------------------------------------------------------------------------------------------
# results store (resume)
# ---------------------------------------------------------------------------------------------

class ResultStore:
    """Append-only JSONL of per-pair rows keyed by (method, index, pair_id)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.rows: list[dict] = []
        self._keys: set[tuple[str, str, str]] = set()
        if self.path.is_file():
            self._drop_partial_last_line()
            for number, line in enumerate(self.path.read_text().splitlines(), start=1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    # a line cut by an interruption: it is re-run
                    continue
                if not isinstance(row, dict) or not {"method", "index", "pair_id"} <= set(row):
                    raise UppnetError(f"line {number} is not a benchmark result row", self.path)
                self._add(row)

    def _drop_partial_last_line(self) -> None:
        """Cut a last line without its newline (a write interrupted midway): that pair re-runs."""
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            with self.path.open("r+b") as handle:
                handle.truncate(data.rfind(b"\n") + 1)

    @staticmethod
    def key(method: str, index: str, pair_id: str) -> tuple[str, str, str]:
        return (str(method), str(index), str(pair_id))

    def _add(self, row: dict) -> None:
        key = self.key(row["method"], row["index"], row["pair_id"])
        if key not in self._keys:
            self._keys.add(key)
            self.rows.append(row)

    def done(self, method: str, index: str, pair_id: str) -> bool:
        return self.key(method, index, pair_id) in self._keys

    def append(self, row: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(jsonable(row), allow_nan=False)
        with self.path.open("a") as handle:
            handle.write(text + "\n")
            handle.flush()
            os.fsync(handle.fileno())
        self._add(json.loads(text))


def jsonable(value: Any) -> Any:
    """JSON-safe copy: arrays -> lists, NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(float(value)) else None
    return value


# ---------------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------------

@dataclass
class _PreparedMap:
    key: str
    prepared: Any
    wall_s: float
    peak_mb: float
    timings: dict = field(default_factory=dict)


# ``score_hook(row, result, pair, map_points, query_points)``: more metrics of a finished call,
# written into its row (e.g. the indoor protocol, ``uppnet.bench.indoor``)
ScoreHook = Callable[[dict, MethodResult, BenchPair, np.ndarray, np.ndarray], None]


def evaluate_pair(method: Method, pair: BenchPair, map_points: np.ndarray, query_points: np.ndarray,
                  seed: int, cache: dict[str, _PreparedMap] | None,
                  proposal: ProposalParams = ProposalParams(),
                  score_hook: ScoreHook | None = None) -> dict:
    """Run ``method`` on one pair and return its result row (see the module docstring).

    ``cache``: this method's map cache (one entry kept), or None to run ``register`` cold.
    ``proposal``: how a positive pair's submap ranking (when the method gives one) is scored.
    ``score_hook``: called on the row of a call that did not fail, after the usual metrics.
    """
    row: dict[str, Any] = {
        "method": method.name, "index": pair.index, "pair_id": pair.pair_id,
        "sequence": pair.sequence, "query_frame": pair.query_frame, "range": pair.range,
        "hop": pair.hop, "rho_s": pair.rho_s, "rho_p": pair.rho_p, "overlap": pair.overlap,
        "negative": bool(pair.negative), **pair.labels,
        "num_map_points": int(map_points.shape[0]), "num_query_points": int(query_points.shape[0]),
        "seed": int(seed), "error": None,
        "acceptance_rule": str(getattr(method, "acceptance_rule", ALWAYS_ACCEPTED)),
        "score_kind": getattr(method, "score_kind", None),
    }
    try:
        if cache is not None and supports_map_cache(method):
            result, memory = _register_cached(method, pair, map_points, query_points, seed, cache,
                                              row)
        else:
            result, memory = _register_cold(method, pair, map_points, query_points, seed, row)
        row["rss_before_mb"] = memory.before_mb
        row["memory_source"] = memory.source
    except (KeyboardInterrupt, MemoryError):
        raise
    except Exception as exc:  # a failing method on one pair is a failed registration, not a crash
        row.update(error=error_line(exc), registered=False,
                   accepted=False, score=None, re_deg=None, te_m=None, inlier_ratio=None,
                   num_correspondences=None)
        return row
    row = _score_result(row, result, pair, proposal)
    if score_hook is not None:
        score_hook(row, result, pair, map_points, query_points)
    return row


def _register_cached(method: Method, pair: BenchPair, map_points: np.ndarray,
                     query_points: np.ndarray, seed: int, cache: dict[str, _PreparedMap],
                     row: dict) -> tuple[MethodResult, PeakMemory]:
    """``register_prepared`` on the cached map (prepared first when the cache holds another);
    records the latencies, stage timings and peak memory in ``row``; (result, the query's
    memory record)."""
    entry = cache.get(pair.map_key)
    row["map_cached"] = entry is not None
    if entry is None:
        cache.clear()
        with PeakMemory() as memory:
            start = time.perf_counter()
            prepared = method.prepare_map(map_points)
            wall = time.perf_counter() - start
        entry = _PreparedMap(pair.map_key, prepared, wall, memory.peak_mb,
                             dict(getattr(prepared, "timings", {}) or {"map_prepare": wall}))
        cache[pair.map_key] = entry
    map_wall = entry.wall_s
    prepare_for_query = getattr(method, "prepare_for_query", None)
    if prepare_for_query is not None:   # map work this query needs first (e.g. its scale's)
        start = time.perf_counter()
        prepare_for_query(entry.prepared, query_points)
        map_wall += time.perf_counter() - start
    with PeakMemory() as memory:
        start = time.perf_counter()
        result = method.register_prepared(entry.prepared, query_points, seed,
                                          sensor_origin=pair.sensor_origin)
        query_wall = time.perf_counter() - start + result.reused_s
    row["latency_cold_s"] = map_wall + query_wall
    row["latency_cached_s"] = query_wall
    row["map_prepare_s"] = map_wall
    row["timings"] = {**entry.timings, **result.timings}
    row["peak_rss_mb"] = max(memory.peak_mb, entry.peak_mb)
    row["peak_rss_cached_mb"] = memory.peak_mb  # the query alone, the prepared map held
    return result, memory


def _register_cold(method: Method, pair: BenchPair, map_points: np.ndarray,
                   query_points: np.ndarray, seed: int,
                   row: dict) -> tuple[MethodResult, PeakMemory]:
    """``register`` from scratch; records its latency, stage timings and peak memory in ``row``."""
    with PeakMemory() as memory:
        start = time.perf_counter()
        result = method.register(map_points, query_points, seed, sensor_origin=pair.sensor_origin)
        wall = time.perf_counter() - start + result.reused_s
    row["map_cached"] = False
    row["latency_cold_s"] = wall
    row["latency_cached_s"] = None
    row["timings"] = dict(result.timings)
    row["peak_rss_mb"] = memory.peak_mb
    return result, memory


def _score_result(row: dict, result: MethodResult, pair: BenchPair,
                  proposal: ProposalParams) -> dict:
    """``row`` completed with the method's answer and, for a positive pair, the paper's metrics
    and the proposal recall of its submap ranking."""
    correspondences = result.correspondences
    src, dst = (correspondences if correspondences is not None else (None, None))
    row.update(accepted=True if result.accepted is None else bool(result.accepted),
               score=None if result.score is None else float(result.score),
               num_correspondences=None if src is None else int(src.shape[0]),
               transformation=np.asarray(result.transformation, dtype=np.float64),
               extra=result.extra)
    if pair.T is None:
        row.update(registered=False, re_deg=None, te_m=None, inlier_ratio=None)
        return row
    metrics = evaluate_registration(result.transformation, pair.T, src, dst)
    row.update(registered=metrics.registered, re_deg=metrics.rotation_error_deg,
               te_m=metrics.translation_error, inlier_ratio=metrics.inlier_ratio)
    if result.proposal is not None:
        try:
            row["proposal"] = proposal_row(result.proposal(), pair.T,
                                           result.extra.get("submap_index"), proposal)
        except (KeyboardInterrupt, MemoryError):
            raise
        except Exception as exc:  # the pose stands; only the proposal recall lacks this pair
            row["proposal_error"] = error_line(exc)
    return row


def run_benchmark(methods: Sequence[Method], pairs: Sequence[BenchPair], store: ResultStore,
                  seed: int = 0, use_map_cache: bool = True, progress: bool = True,
                  proposal: ProposalParams = ProposalParams(),
                  score_hook: ScoreHook | None = None) -> list[dict]:
    """Run every method on every pair not yet in ``store``; returns the new rows.

    Pairs are visited grouped by map (so a map cache is hit); each pair is loaded once for all
    methods. ``proposal`` / ``score_hook``: how submap rankings are scored and what else is
    measured on each row (``evaluate_pair``).
    """
    from tqdm import tqdm

    ordered = sorted(pairs, key=lambda p: (p.index, p.map_key, p.pair_id))
    todo = [(pair, [m for m in methods if not store.done(m.name, pair.index, pair.pair_id)])
            for pair in ordered]
    total = sum(len(ms) for _, ms in todo)
    caches: dict[str, dict] = {m.name: {} for m in methods}
    new_rows = []
    with tqdm(total=total, desc="pairs x methods", unit="run", disable=not progress,
              dynamic_ncols=True) as bar:
        for pair, pending in todo:
            if not pending:
                continue
            map_points = np.ascontiguousarray(pair.load_map(), dtype=np.float32)
            query_points = np.ascontiguousarray(pair.load_query(), dtype=np.float32)
            if not math.isfinite(pair.rho_s) or not math.isfinite(pair.rho_p):
                from uppnet_runtime.metrics import point_imbalance, spatial_imbalance
                pair.rho_s = spatial_imbalance(map_points, query_points)
                pair.rho_p = point_imbalance(map_points, query_points)
            for method in pending:
                bar.set_postfix_str(f"{method.name} {pair.pair_id}", refresh=False)
                cache = caches[method.name] if use_map_cache else None
                start, cpu_start = time.perf_counter(), time.process_time()
                row = evaluate_pair(method, pair, map_points, query_points, seed, cache, proposal,
                                    score_hook)
                # what this row cost the run: the call, the map work when not cached, the
                # proposal ranking (not the pair's loading, shared by the methods); wall seconds
                # and this process's CPU seconds (all its threads), which a busy machine does
                # not inflate
                row["run_s"] = time.perf_counter() - start
                row["run_cpu_s"] = time.process_time() - cpu_start
                store.append(row)
                new_rows.append(row)
                bar.update(1)
    return new_rows


# ---------------------------------------------------------------------------------------------
# aggregation
# ---------------------------------------------------------------------------------------------

def _finite(values: Iterable) -> np.ndarray:
    array = np.asarray([v for v in values if v is not None], dtype=np.float64)
    return array[np.isfinite(array)]


def _mean(values: Iterable) -> float | None:
    array = _finite(values)
    return float(array.mean()) if array.size else None


def _quantile(values: Iterable, q: float) -> float | None:
    array = _finite(values)
    return float(np.quantile(array, q)) if array.size else None


def _share(count: int, total: int) -> float | None:
    return float(count / total) if total else None


def _accepted(row: dict) -> bool:
    """The row's decision; rows written before decisions were recorded fall back on our rows'
    ``extra.registered_flag`` and otherwise count as accepted (those methods had no rule)."""
    if row.get("accepted") is not None:
        return bool(row["accepted"])
    return bool((row.get("extra") or {}).get("registered_flag", not row.get("error")))


def summarize_rows(rows: Sequence[dict], proposal: ProposalParams = ProposalParams(),
                   scores: ScoreParams = ScoreParams()) -> dict:
    """One benchmark row from per-pair rows of one method on one pair set.

    On the positive pairs: RR (pose right, whatever the decision; failed runs count as not
    registered), AR (accepted and right), mean RE and TE over the right poses, IR averaged over the
    pairs that have correspondences, rho_s / rho_p averaged (over all pairs when there are no
    positives); proposal recall where the rows carry one. On the negatives: how many the method
    accepted and the false-accept rate (None without negatives). Over all pairs: the score's
    AUC-PR and ECE (``uppnet.bench.scores``; None for a method without a score), latency median /
    p90 (cold, cached where measured) and per stage, peak RSS, and the acceptance rule.
    """
    if not rows:
        raise UppnetError("cannot summarise zero pairs")
    positives = [r for r in rows if not r.get("negative")]
    negatives = [r for r in rows if r.get("negative")]
    registered = [r for r in positives if r.get("registered")]
    accepted_right = [r for r in registered if _accepted(r)]
    false_accepts = [r for r in negatives if _accepted(r)]
    ratios = [r.get("inlier_ratio") for r in positives if r.get("inlier_ratio") is not None]
    imbalance_rows = positives or rows
    stages: dict[str, list[float]] = {}
    for row in rows:
        for stage, seconds in (row.get("timings") or {}).items():
            stages.setdefault(stage, []).append(seconds)
    cached = [r.get("latency_cached_s") for r in rows if r.get("latency_cached_s") is not None]
    rules = list(dict.fromkeys(str(r.get("acceptance_rule") or ALWAYS_ACCEPTED) for r in rows))
    score = score_summary(rows, scores)
    return {
        "num_pairs": len(rows),
        "num_positives": len(positives),
        "num_negatives": len(negatives),
        "num_errors": sum(1 for r in rows if r.get("error")),
        "num_registered": len(registered),
        "num_accepted_right": len(accepted_right),
        "num_false_accepts": len(false_accepts),
        "rr": (registration_recall(bool(r.get("registered")) for r in positives)
               if positives else None),
        "ar": _share(len(accepted_right), len(positives)),
        "fa_rate": _share(len(false_accepts), len(negatives)),
        "acceptance_rule": "; ".join(rules),
        "score_kind": next((r.get("score_kind") for r in rows if r.get("score_kind")), None),
        "ap": None if score is None else score["ap"],
        "ece": None if score is None else score["ece"],
        "proposal": summarize_proposals(positives, proposal),
        "re_deg": _mean(r["re_deg"] for r in registered),
        "te_m": _mean(r["te_m"] for r in registered),
        "ir": _mean(ratios) if ratios else None,
        "rho_s": _mean(r.get("rho_s") for r in imbalance_rows),
        "rho_p": _mean(r.get("rho_p") for r in imbalance_rows),
        "latency_cold_median_s": _quantile((r.get("latency_cold_s") for r in rows), 0.5),
        "latency_cold_p90_s": _quantile((r.get("latency_cold_s") for r in rows), 0.9),
        "latency_cached_median_s": _quantile(cached, 0.5) if cached else None,
        "latency_cached_p90_s": _quantile(cached, 0.9) if cached else None,
        "stages": {stage: {"median_s": _quantile(values, 0.5), "p90_s": _quantile(values, 0.9)}
                   for stage, values in stages.items()},
        "peak_rss_max_mb": (float(np.max(_finite(r.get("peak_rss_mb") for r in rows)))
                            if _finite(r.get("peak_rss_mb") for r in rows).size else None),
        "peak_rss_median_mb": _quantile((r.get("peak_rss_mb") for r in rows), 0.5),
    }


def score_curves(rows: Sequence[dict], method_order: Sequence[str] = (),
                 params: ScoreParams = ScoreParams()) -> dict[str, dict]:
    """method -> ``score_summary`` over all of that method's rows (every pair set of the run,
    positives and negatives pooled), for the methods that report a score."""
    by_method: dict[str, list[dict]] = {}
    for row in rows:
        by_method.setdefault(row["method"], []).append(row)
    order = {name: i for i, name in enumerate(method_order)}
    out = {}
    for method in sorted(by_method, key=lambda m: (order.get(m, len(order)), m)):
        summary = score_summary(by_method[method], params)
        if summary is not None:
            method_rows = by_method[method]
            summary["score_kind"] = next((r.get("score_kind") for r in method_rows
                                          if r.get("score_kind")), None)
            out[method] = summary
    return out


def aggregate(rows: Sequence[dict], method_order: Sequence[str] = ()) -> list[dict]:
    """Benchmark rows per (index, range, hop, method), methods in ``method_order`` first."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["index"], row.get("range", -1), row.get("hop", -1), row["method"]),
                          []).append(row)
    order = {name: i for i, name in enumerate(method_order)}
    keys = sorted(groups, key=lambda k: (k[0], -1 if k[1] is None else k[1],
                                         -(k[2] if k[2] is not None else -1),
                                         order.get(k[3], len(order)), k[3]))
    table = []
    for index, range_, hop, method in keys:
        table.append({"method": method, "index": index, "range": range_, "hop": hop,
                      **summarize_rows(groups[(index, range_, hop, method)])})
    return table


def runtime_ratios(rows: Sequence[dict], numerator: str = "uppnet_onnx",
                   denominator: str = "uppnet_torch") -> list[dict]:
    """Median latency ratio ``numerator / denominator`` per index over the pairs both ran."""
    by_key: dict[tuple[str, str], dict[str, float]] = {}
    for row in rows:
        if row.get("error") or row.get("latency_cold_s") is None:
            continue
        by_key.setdefault((row["index"], row["pair_id"]), {})[row["method"]] = row["latency_cold_s"]
    per_index: dict[str, list[tuple[float, float]]] = {}
    for (index, _), times in by_key.items():
        if numerator in times and denominator in times:
            per_index.setdefault(index, []).append((times[numerator], times[denominator]))
    out = []
    for index, values in sorted(per_index.items()):
        top = np.median([v[0] for v in values])
        bottom = np.median([v[1] for v in values])
        out.append({"index": index, "numerator": numerator, "denominator": denominator,
                    "num_pairs": len(values), "median_numerator_s": float(top),
                    "median_denominator_s": float(bottom), "ratio": float(top / bottom)})
    return out
