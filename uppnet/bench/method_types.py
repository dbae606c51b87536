"""The types every benchmark method shares: the result, the method protocols, the prepared map,
the "unavailable" signal and the parameter helpers. The method modules (``classical``, ``bev``,
``methods``) import from here, never from each other's registry, so ``methods`` can import them
at module level without a cycle. Stage timings use the runtime's ``Stopwatch``
(``with timer.stage("fpfh"): ...``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.timing import Stopwatch

# a scan's sensor stands at the origin of its own coordinates
ORIGIN = (0.0, 0.0, 0.0)

__all__ = ["ALWAYS_ACCEPTED", "AcceptanceParams", "MAP_STAGE_PREFIX", "Method", "MapCachingMethod",
           "MethodResult", "MethodUnavailable", "PreparedMapRegistration", "Stopwatch", "params_of",
           "replace_param"]

# Stage names with this prefix depend on the map only; a map cache removes them from the latency.
MAP_STAGE_PREFIX = "map_"


@dataclass
class MethodResult:
    """What a method returns for one pair.

    Attributes:
        transformation: (4, 4) float64, takes query coordinates into map coordinates.
        correspondences: ``(query_points (K, 3), map_points (K, 3))`` float arrays, the final
            correspondences of the method (used for the inlier ratio), or None when the method
            yields none (e.g. the BEV search).
        timings: stage name -> seconds. Stages whose name starts with ``map_`` depend on the map
            only (a map cache skips them).
        extra: small JSON-serialisable diagnostics (fitness, candidate counts, flags).
        accepted: the method's own decision that its pose is an answer (our rows: the runtime's
            ``registered``; classical rows: their fitness rule); None = the method has no rule, so
            every answer counts as accepted.
        score: how sure the method is, in [0, 1] (our rows: the calibrated confidence, None for a
            model without calibration; classical rows: their fitness), or None without one.
        proposal: a zero-argument callable returning the pair's submap ranking
            (``uppnet.bench.proposal.ProposalRanking``), called by the evaluator after the timed
            call, for the proposal recall; None for methods without a submap proposal.
        reused_s: seconds of this answer's work that an earlier call already did and this call
            took from it instead of repeating (a +ICP row refining the global stage of its
            non-ICP row); the evaluator adds them to the latency, so a row's latency is the whole
            method's while its ``run_s`` stays what the call cost.
    """

    transformation: np.ndarray
    correspondences: tuple[np.ndarray, np.ndarray] | None = None
    timings: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    accepted: bool | None = None
    score: float | None = None
    proposal: Any = None
    reused_s: float = 0.0


# What a row says about a method that has no acceptance rule of its own.
ALWAYS_ACCEPTED = "none (every answer accepted)"


@dataclass(frozen=True)
class AcceptanceParams:
    """The acceptance rule of a classical method: its answer is accepted when its fitness (the
    share of the downsampled query within the solver's inlier distance of the map under the
    pose) exceeds ``min_fitness``. The default 0 accepts every pose the solver found inliers for
    and refuses only "no solution" (open3d's identity answer with fitness 0); the score curves
    (precision-recall over the fitness) show what any other threshold would give."""

    min_fitness: float = 0.0

    def rule(self) -> str:
        """The rule in one line, for the tables."""
        return f"fitness > {self.min_fitness:g}"

    def accepts(self, fitness: float) -> bool:
        return bool(fitness > self.min_fitness)


@runtime_checkable
class Method(Protocol):
    """A benchmark method. Optional attributes: ``acceptance_rule`` (one line: how the method
    decides to accept its answer; ``ALWAYS_ACCEPTED`` when absent) and ``score_kind`` (what its
    ``MethodResult.score`` is, e.g. "confidence" or "fitness"; None when it has no score)."""

    name: str
    params: dict

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int,
                 sensor_origin: tuple | None = ORIGIN) -> MethodResult:
        """Register (M, 3) float32 ``query_points`` against (N, 3) float32 ``map_points``;
        ``sensor_origin``: where the query's scanner stood (query coordinates; None: unknown),
        for methods that check free space (the others ignore it)."""


@runtime_checkable
class MapCachingMethod(Method, Protocol):
    def prepare_map(self, map_points: np.ndarray) -> Any:
        """Work that depends on the (N, 3) map only; the returned object is reusable."""

    def register_prepared(self, prepared_map: Any, query_points: np.ndarray, seed: int,
                          sensor_origin: tuple | None = ORIGIN) -> MethodResult:
        """Register (M, 3) ``query_points`` against a map returned by :meth:`prepare_map`."""


class PreparedMapRegistration:
    """Mixin: ``register`` = ``prepare_map(map, timer)`` then ``register_prepared``, with the
    timings of both halves, for methods whose map work can be done once and reused."""

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int,
                 sensor_origin: tuple | None = ORIGIN) -> MethodResult:
        timer = Stopwatch()
        prepared = self.prepare_map(map_points, timer)
        result = self.register_prepared(prepared, query_points, seed, sensor_origin)
        result.timings = {**timer.timings, **result.timings}
        return result


class MethodUnavailable(Exception):
    """A method cannot run here (missing module, checkpoint or model folder); the message says why."""


def params_of(*parts: object) -> dict:
    """Merge frozen parameter dataclasses into one JSON-serialisable dict, keyed by class name."""
    merged: dict[str, Any] = {}
    for part in parts:
        values = dataclasses.asdict(part)
        merged[type(part).__name__] = {k: (list(v) if isinstance(v, tuple) else v)
                                       for k, v in values.items()}
    return merged


def replace_param(params: object, name: str, text: str) -> object:
    """Return the frozen dataclass ``params`` with field ``name`` set from the string ``text``.

    The value is converted to the type of the field's current value (bool, int, float, str, or a
    tuple of numbers written "a,b,c"). Raises UppnetError for an unknown field or a bad value.
    """
    fields = {f.name for f in dataclasses.fields(params)}
    if name not in fields:
        raise UppnetError(f"unknown parameter {name!r} of {type(params).__name__} "
                          f"(known: {', '.join(sorted(fields))})")
    current = getattr(params, name)
    try:
        if isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(text)
            value: object = text.lower() in ("true", "1")
        elif isinstance(current, tuple):
            item_type = type(current[0]) if current else float
            value = tuple(item_type(x) for x in text.split(",") if x.strip())
        elif current is None:            # an optional number: an int when written as one
            value = int(text) if text.strip().lstrip("+-").isdigit() else float(text)
        else:
            value = type(current)(text)
    except ValueError:
        raise UppnetError(f"bad value {text!r} for parameter {name} of {type(params).__name__}") from None
    return dataclasses.replace(params, **{name: value})


# --------------------------------------------------------------------------------------------
# Our own method: the torch reference pipeline (and its ablations) and the ONNX runtime.
# --------------------------------------------------------------------------------------------
