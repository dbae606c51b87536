"""The registry of registration methods the benchmark runs side by side.

A method is any object with a ``name``, a ``params`` dict (written verbatim to the output) and
``register(map_points, query_points, seed) -> MethodResult``. A method that can reuse work done on
the map alone (features, grids, the backbone's map output) also provides ``prepare_map`` and
``register_prepared``; the evaluator then measures the map stage once per map and reports the
latency both "cold" (map stage + query stages) and "with a map cache" (query stages only).

Methods are built by name through :func:`build_method`. The classical baselines (open3d) and the
BEV correlative search are always available; our own rows (the ONNX runtime, the torch reference and
its ablations) are imported lazily and raise :class:`MethodUnavailable` with a one-line reason when
their modules, checkpoint or model folder are missing, so a run skips them cleanly.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from uppnet_runtime.errors import UppnetError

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
    """

    transformation: np.ndarray
    correspondences: tuple[np.ndarray, np.ndarray] | None = None
    timings: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Method(Protocol):
    name: str
    params: dict

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int) -> MethodResult:
        """Register (M, 3) float32 ``query_points`` against (N, 3) float32 ``map_points``."""


@runtime_checkable
class MapCachingMethod(Method, Protocol):
    def prepare_map(self, map_points: np.ndarray) -> Any:
        """Work that depends on the (N, 3) map only; the returned object is reusable."""

    def register_prepared(self, prepared_map: Any, query_points: np.ndarray, seed: int) -> MethodResult:
        """Register (M, 3) ``query_points`` against a map returned by :meth:`prepare_map`."""


class PreparedMapRegistration:
    """Mixin: ``register`` = ``prepare_map(map, timer)`` then ``register_prepared``, with the
    timings of both halves, for methods whose map work can be done once and reused."""

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int) -> MethodResult:
        timer = StageTimer()
        prepared = self.prepare_map(map_points, timer)
        result = self.register_prepared(prepared, query_points, seed)
        result.timings = {**timer.timings, **result.timings}
        return result


class MethodUnavailable(Exception):
    """A method cannot run here (missing module, checkpoint or model folder); the message says why."""


class StageTimer:
    """Collects wall-clock seconds per named stage: ``with timer("fpfh"): ...``."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    def __call__(self, stage: str) -> "_Stage":
        return _Stage(self, stage)


class _Stage:
    def __init__(self, timer: StageTimer, stage: str) -> None:
        self.timer, self.stage = timer, stage

    def __enter__(self) -> None:
        self.start = time.perf_counter()

    def __exit__(self, *exc_info) -> None:
        elapsed = time.perf_counter() - self.start
        self.timer.timings[self.stage] = self.timer.timings.get(self.stage, 0.0) + elapsed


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
        elif current is None:
            value = float(text)
        else:
            value = type(current)(text)
    except ValueError:
        raise UppnetError(f"bad value {text!r} for parameter {name} of {type(params).__name__}") from None
    return dataclasses.replace(params, **{name: value})


# --------------------------------------------------------------------------------------------
# Our own method: the torch reference pipeline (and its ablations) and the ONNX runtime.
# --------------------------------------------------------------------------------------------

def _from_registration_result(result: Any, timings: dict[str, float]) -> MethodResult:
    """Convert a ``uppnet_runtime.result.RegistrationResult`` into a MethodResult."""
    correspondences = getattr(result, "correspondences", None)
    if correspondences is not None:
        src, dst = correspondences
        correspondences = (np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64))
        if correspondences[0].shape[0] == 0:
            correspondences = None
    stage_timings = {str(k): float(v) for k, v in dict(getattr(result, "timings", {}) or {}).items()}
    stage_timings.update(timings)
    extra = {"registered_flag": bool(getattr(result, "registered", False)),
             "inlier_count": int(getattr(result, "inlier_count", 0) or 0),
             "inlier_ratio_method": float(getattr(result, "inlier_ratio", 0.0) or 0.0)}
    submap = getattr(result, "submap_index", None)
    if submap is not None:
        extra["submap_index"] = int(submap)
    return MethodResult(np.asarray(result.transformation, dtype=np.float64), correspondences,
                        stage_timings, extra)


class TorchReferenceMethod:
    """UPPNet's torch reference pipeline (``uppnet.pipeline.register_reference``) from a checkpoint.

    ``use_submaps`` / ``use_structured`` switch off the submap proposal and the structured matching
    (the paper's ablation rows).
    """

    def __init__(self, checkpoint: str | Path | None, use_submaps: bool = True,
                 use_structured: bool = True, name: str = "uppnet_torch") -> None:
        if checkpoint is None:
            raise MethodUnavailable(f"{name}: no checkpoint given (--checkpoint PATH)")
        checkpoint = Path(checkpoint)
        if not checkpoint.is_file():
            raise MethodUnavailable(f"{name}: checkpoint not found: {checkpoint}")
        try:
            import torch  # noqa: F401  (the reference pipeline needs it)
            from uppnet import pipeline
        except ImportError as exc:
            raise MethodUnavailable(f"{name}: torch reference pipeline not importable ({exc})") from None
        if not hasattr(pipeline, "register_reference"):
            raise MethodUnavailable(f"{name}: uppnet.pipeline has no register_reference")
        self._register = pipeline.register_reference
        self.model, self.config = _load_torch_model(checkpoint, name)
        self.name = name
        self.use_submaps, self.use_structured = use_submaps, use_structured
        self.params = {"checkpoint": str(checkpoint), "use_submaps": use_submaps,
                       "use_structured": use_structured, "config": self.config.to_dict()}

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int) -> MethodResult:
        import torch

        start = time.perf_counter()
        with torch.no_grad():
            result = self._register(self.model, map_points, query_points, self.config, seed=seed,
                                    use_submaps=self.use_submaps, use_structured=self.use_structured)
        return _from_registration_result(result, {"total_call": time.perf_counter() - start})


def _load_torch_model(checkpoint: Path, name: str):
    """(model in eval mode, ModelConfig) from a training checkpoint, read by the training code's
    own loader ``uppnet.checkpoint.load_model_from_checkpoint``."""
    try:
        from uppnet.checkpoint import load_model_from_checkpoint
    except ImportError as exc:
        raise MethodUnavailable(f"{name}: uppnet.checkpoint not importable ({exc})") from None
    try:
        model, config, _ = load_model_from_checkpoint(checkpoint)
    except UppnetError as exc:
        raise MethodUnavailable(f"{name}: {exc}") from None
    model.eval()
    return model, config


class OnnxRuntimeMethod:
    """UPPNet's torch-free runtime: ``uppnet_runtime.pipeline.Registrar(model_dir)``.

    The map side (pyramid, backbone, normals) is prepared once with ``Registrar.index_map`` and
    reused (the map's backbone output does not depend on the query), so the benchmark reports
    cold and cached latency. ``use_submaps`` / ``use_structured`` give the ablation rows.
    """

    supports_map_cache = True

    def __init__(self, model_dir: str | Path | None, use_submaps: bool = True,
                 use_structured: bool = True, name: str = "uppnet_onnx") -> None:
        if model_dir is None:
            raise MethodUnavailable(f"{name}: no model folder given (--model-dir PATH)")
        model_dir = Path(model_dir)
        if not (model_dir / "manifest.json").is_file():
            raise MethodUnavailable(f"{name}: no manifest.json in model folder {model_dir}")
        try:
            from uppnet_runtime.pipeline import Registrar
        except ImportError as exc:
            raise MethodUnavailable(f"{name}: uppnet_runtime.pipeline not importable ({exc})") from None
        try:
            self.registrar = Registrar(model_dir)
        except UppnetError as exc:
            raise MethodUnavailable(f"{name}: {exc}") from None
        self.name = name
        self.use_submaps, self.use_structured = use_submaps, use_structured
        self.params = {"model_dir": str(model_dir), "use_submaps": use_submaps,
                       "use_structured": use_structured, "refine": True}

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int) -> MethodResult:
        start = time.perf_counter()
        result = self.registrar.register(map_points, query_points, seed=seed,
                                         use_submaps=self.use_submaps,
                                         use_structured=self.use_structured)
        return _from_registration_result(result, {"total_call": time.perf_counter() - start})

    def prepare_map(self, map_points: np.ndarray) -> Any:
        return self.registrar.index_map(map_points)

    def register_prepared(self, prepared_map: Any, query_points: np.ndarray, seed: int) -> MethodResult:
        start = time.perf_counter()
        result = self.registrar.register(None, query_points, seed=seed, map_cache=prepared_map,
                                         use_submaps=self.use_submaps,
                                         use_structured=self.use_structured)
        return _from_registration_result(result, {"total_call": time.perf_counter() - start})


# --------------------------------------------------------------------------------------------
# The registry.
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MethodSources:
    """Where our own method's rows get their model: a training checkpoint and an exported folder."""

    checkpoint: Path | None = None
    model_dir: Path | None = None


def _classical(kind: str) -> Callable[[MethodSources], Method]:
    def build(sources: MethodSources) -> Method:
        from uppnet.bench import classical
        return classical.build(kind)
    return build


def _bev(sources: MethodSources) -> Method:
    from uppnet.bench.bev import BevCorrelativeSearch
    return BevCorrelativeSearch()


def _torch(use_submaps: bool, use_structured: bool, name: str) -> Callable[[MethodSources], Method]:
    def build(sources: MethodSources) -> Method:
        return TorchReferenceMethod(sources.checkpoint, use_submaps, use_structured, name)
    return build


def _onnx(use_submaps: bool, use_structured: bool, name: str) -> Callable[[MethodSources], Method]:
    def build(sources: MethodSources) -> Method:
        return OnnxRuntimeMethod(sources.model_dir, use_submaps, use_structured, name)
    return build


# name -> (builder, one-line description). The order is the order of the rows in the tables.
METHODS: dict[str, tuple[Callable[[MethodSources], Method], str]] = {
    "fpfh_ransac": (_classical("fpfh_ransac"), "FPFH + RANSAC (open3d)"),
    "fpfh_ransac_icp": (_classical("fpfh_ransac_icp"), "FPFH + RANSAC + point-to-plane ICP"),
    "fgr": (_classical("fgr"), "FPFH + FGR (open3d)"),
    "fgr_icp": (_classical("fgr_icp"), "FPFH + FGR + point-to-plane ICP"),
    "bev": (_bev, "BEV occupancy correlative search (FFT over yaw) + ICP"),
    "uppnet_onnx": (_onnx(True, True, "uppnet_onnx"),
                    "UPPNet, ONNX runtime (uppnet_runtime.pipeline.Registrar)"),
    "uppnet_onnx_no_submap": (_onnx(False, True, "uppnet_onnx_no_submap"),
                              "UPPNet ONNX runtime, without submap proposal"),
    "uppnet_onnx_no_structured": (_onnx(True, False, "uppnet_onnx_no_structured"),
                                  "UPPNet ONNX runtime, without structured matching"),
    "uppnet_torch": (_torch(True, True, "uppnet_torch"), "UPPNet, torch reference pipeline"),
    "uppnet_torch_no_submap": (_torch(False, True, "uppnet_torch_no_submap"),
                               "UPPNet torch, without submap proposal"),
    "uppnet_torch_no_structured": (_torch(True, False, "uppnet_torch_no_structured"),
                                   "UPPNet torch, without structured matching"),
}

CLASSICAL_METHODS = ("fpfh_ransac", "fpfh_ransac_icp", "fgr", "fgr_icp", "bev")


def build_method(name: str, sources: MethodSources = MethodSources()) -> Method:
    """Build the method registered as ``name``.

    Raises:
        UppnetError: unknown name.
        MethodUnavailable: the method cannot run here (the message says why).
    """
    if name not in METHODS:
        raise UppnetError(f"unknown method {name!r} (known: {', '.join(METHODS)})")
    return METHODS[name][0](sources)


def supports_map_cache(method: Method) -> bool:
    """True when ``method`` can prepare a map once and register several queries against it."""
    flag = getattr(method, "supports_map_cache", None)
    if flag is not None:
        return bool(flag)
    return callable(getattr(method, "prepare_map", None)) and \
        callable(getattr(method, "register_prepared", None))
