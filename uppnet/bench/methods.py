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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import portable_path
from uppnet_runtime.local_frame import LevellingCriteria, levelling_key

from uppnet.bench import classical
from uppnet.bench.bev import BevCorrelativeSearch
from uppnet.bench.method_types import ORIGIN
from uppnet.bench.method_types import (MAP_STAGE_PREFIX, MapCachingMethod, Method, MethodResult,
                                       MethodUnavailable, PreparedMapRegistration, params_of,
                                       replace_param)

__all__ = ["CLASSICAL_METHODS", "MAP_STAGE_PREFIX", "METHODS", "MapCachingMethod", "Method",
           "MethodResult", "MethodSources", "MethodUnavailable", "PreparedMapRegistration",
           "build_method", "params_of", "replace_param", "supports_map_cache"]


def _from_registration_result(result: Any, timings: dict[str, float]) -> MethodResult:
    """Convert a ``uppnet_runtime.result.RegistrationResult`` into a MethodResult: accepted = its
    ``registered`` decision, score = its calibrated ``confidence`` (None without calibration);
    the winner's evidence goes into ``extra``."""
    correspondences = getattr(result, "correspondences", None)
    if correspondences is not None:
        src, dst = correspondences
        correspondences = (np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64))
        if correspondences[0].shape[0] == 0:
            correspondences = None
    stage_timings = {str(k): float(v) for k, v in dict(getattr(result, "timings", {}) or {}).items()}
    stage_timings.update(timings)
    registered = bool(getattr(result, "registered", False))
    confidence = getattr(result, "confidence", None)
    extra = {"registered_flag": registered,
             "inlier_count": int(getattr(result, "inlier_count", 0) or 0),
             "inlier_ratio_method": float(getattr(result, "inlier_ratio", 0.0) or 0.0),
             "reason": str(getattr(result, "reason", "")),
             "confidence": None if confidence is None else float(confidence)}
    evidence = dict(getattr(result, "evidence", {}) or {})
    if evidence.get("winner"):
        extra["evidence"] = evidence["winner"]
    submap = getattr(result, "submap_index", None)
    if submap is not None:
        extra["submap_index"] = int(submap)
    return MethodResult(np.asarray(result.transformation, dtype=np.float64), correspondences,
                        stage_timings, extra, accepted=registered,
                        score=None if confidence is None else float(confidence))


class TorchReferenceMethod:
    """UPPNet's torch reference pipeline (``uppnet.pipeline.register_reference``) from a checkpoint.

    ``use_submaps`` / ``use_structured`` switch off the submap proposal and the structured matching
    (the paper's ablation rows).
    """

    acceptance_rule = "the reference pipeline's registered decision"
    score_kind = "confidence"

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
        self.params = {"checkpoint": portable_path(checkpoint), "use_submaps": use_submaps,
                       "use_structured": use_structured, "config": self.config.to_dict()}

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int,
                 sensor_origin: tuple | None = ORIGIN) -> MethodResult:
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
    cold and cached latency. ``use_submaps`` / ``use_structured`` give the ablation rows,
    ``level`` False the row without levelling (both clouds keep their z axis as up).

    Accepted = the runtime's ``registered``; score = its calibrated confidence (None for a
    model without calibration). With ``proposal_recall`` (and submaps on) every answer also
    carries a callable that computes the proposal's full ranking
    (``uppnet.bench.proposal.rank_proposal``); the evaluator calls it after the timed call.

    ``map_index`` True: the map side is a map index (``uppnet_runtime.index_build``, in a
    temporary folder) at each scale a query asks for, built as ``uppnet-index --scales``
    builds it (``IndexConfig.at_factor``), and queried as ``uppnet-infer --index`` queries it
    (retrieval, the cut, the search on the cut); no proposal recall.
    """

    supports_map_cache = True
    acceptance_rule = "the runtime's registered decision"
    score_kind = "confidence"

    def __init__(self, model_dir: str | Path | None, use_submaps: bool = True,
                 use_structured: bool = True, name: str = "uppnet_onnx", level: bool = True,
                 proposal_recall: bool = True, topk: int | None = None,
                 structured_mode: str = "coherence", candidates_k: int | None = None,
                 place_ranking: bool = True, precision: str = "float32",
                 threads: int | None = None, map_index: bool = False,
                 provider: str | None = None) -> None:
        if model_dir is None:
            raise MethodUnavailable(f"{name}: no model folder given (--model-dir PATH)")
        model_dir = Path(model_dir)
        if not (model_dir / "manifest.json").is_file():
            raise MethodUnavailable(f"{name}: no manifest.json in model folder {model_dir}")
        try:
            from uppnet_runtime.pipeline import Registrar
        except ImportError as exc:
            raise MethodUnavailable(f"{name}: uppnet_runtime.pipeline not importable ({exc})") from None
        matching = (None if candidates_k is None
                    else {"super_topk": int(candidates_k), "point_topk": int(candidates_k)})
        try:
            registrar = Registrar(model_dir, matching=matching, precision=precision,
                                  threads=threads, provider=provider)
        except UppnetError as exc:
            raise MethodUnavailable(f"{name}: {exc}") from None
        # the model's runtime defaults (runtime.json) with this row's structured mode and ranking
        base = registrar.settings
        registrar.settings = base.with_place_ranking(place_ranking).replace(
            matching=dataclasses.replace(base.matching, structured_mode=structured_mode))
        self.registrar = registrar
        self.name = name
        self.use_submaps, self.use_structured, self.level = use_submaps, use_structured, level
        self.topk = topk
        self.map_index = map_index
        self.proposal_recall = proposal_recall and use_submaps and not map_index
        config = self.registrar.config.matching
        self.params = {"model_dir": portable_path(model_dir), "use_submaps": use_submaps,
                       "use_structured": use_structured,
                       "level": level if isinstance(level, bool) else levelling_key(level), "refine": True,
                       "topk": topk, "max_submaps": self.registrar.search.max_submaps,
                       "structured_mode": structured_mode, "super_topk": config.super_topk,
                       "point_topk": config.point_topk,
                       "calibrated": self.registrar.calibration is not None,
                       "place_ranking": place_ranking, "precision": precision,
                       "threads": self.registrar.threads, "map_index": map_index,
                       "providers": list(self.registrar.blocks.providers),
                       "search": dataclasses.asdict(self.registrar.search)}

    @property
    def search(self):
        """The Registrar's adaptive search (``SearchPolicy``): ``--param uppnet_onnx.first=1``
        and the like set its fields."""
        return self.registrar.search

    @search.setter
    def search(self, value) -> None:
        self.registrar.search = value
        self.params["max_submaps"] = value.max_submaps
        self.params["search"] = dataclasses.asdict(value)

    @property
    def verification(self):
        """The Registrar's decision settings (``VerificationSettings``):
        ``--param uppnet_onnx.twin_stride=1`` and the like set its fields."""
        return self.registrar.settings.verification

    @verification.setter
    def verification(self, value) -> None:
        self.registrar.settings = self.registrar.settings.replace(verification=value)
        self.params["verification"] = dataclasses.asdict(value)

    @property
    def places(self):
        """The Registrar's place ranking and place rounds (``PlaceConfig``, None with the
        learned proposal): ``--param uppnet_onnx.pose_hypotheses=0`` and the like."""
        return self.registrar.places

    @places.setter
    def places(self, value) -> None:
        self.registrar.places = value
        self.params["places"] = None if value is None else dataclasses.asdict(value)

    def parameter_sets(self) -> dict[str, str]:
        return {"SearchPolicy": "search", "VerificationSettings": "verification",
                "PlaceConfig": "places"}

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int,
                 sensor_origin: tuple | None = ORIGIN) -> MethodResult:
        """Cold: the map's index and the query, timed together (what ``register`` does inside)."""
        start = time.perf_counter()
        prepared = self.prepare_map(map_points)
        map_seconds = time.perf_counter() - start
        result = self.register_prepared(prepared, query_points, seed, sensor_origin)
        result.timings["map_index"] = map_seconds
        result.timings["total_call"] += map_seconds
        return result

    def prepare_map(self, map_points: np.ndarray) -> Any:
        """The map side at each scale a query asks for (``uppnet_runtime.scales.MapScales``:
        the map cache of a scale is built on that scale's first query, outside the timed
        query when ``register`` is not cold)."""
        from uppnet_runtime.scales import MapScales

        points = np.asarray(map_points, dtype=np.float64)
        if self.map_index:
            return MapScales(lambda scale: self._build_index(points, scale))
        return MapScales(lambda scale: self.registrar.index_map(points * scale, level=self.level))

    def _build_index(self, points: np.ndarray, scale: float) -> Any:
        """The map index of ``points`` at ``scale`` (a ladder factor: the bench's clouds are in
        the model's units), in a temporary folder removed with this method."""
        import shutil
        import tempfile
        import weakref

        from uppnet_runtime.index_build import build_index
        from uppnet_runtime.map_index import IndexConfig

        if not hasattr(self, "_index_root"):
            self._index_root = Path(tempfile.mkdtemp(prefix="uppnet-bench-index-"))
            weakref.finalize(self, shutil.rmtree, self._index_root, True)
        path = self._index_root / f"map{len(list(self._index_root.iterdir()))}.uppidx"
        return build_index(self.registrar, points * scale, path,
                           IndexConfig().at_factor(scale), scale=scale, level=self.level)

    def scale_of(self, query_points: np.ndarray):
        """The ScaleChoice of a query (``uppnet_runtime.scales``)."""
        from uppnet_runtime.scales import fixed_scale

        ladder, voxel = self.registrar.settings.geometry.scales, self.registrar.config.geometry.voxel
        return (fixed_scale(query_points, 1.0, "fixed", model_voxel=voxel) if ladder is None
                else ladder.choose(query_points, model_voxel=voxel))

    def prepare_for_query(self, prepared_map: Any, query_points: np.ndarray) -> None:
        """Build the map side at the query's scale (map work, outside the timed query)."""
        prepared_map.at(self.scale_of(query_points).scale)

    def register_prepared(self, prepared_map: Any, query_points: np.ndarray, seed: int,
                          sensor_origin: tuple | None = ORIGIN) -> MethodResult:
        from uppnet_runtime.se3 import scale_transform

        choice = self.scale_of(query_points)
        built = choice.scale in prepared_map.scales
        map_start = time.perf_counter()
        cache = prepared_map.at(choice.scale)
        map_seconds = 0.0 if built else time.perf_counter() - map_start
        query = np.asarray(query_points, dtype=np.float64) * choice.scale
        origin = None if sensor_origin is None else np.asarray(sensor_origin) * choice.scale
        start = time.perf_counter()
        sides = {"map_index": cache} if self.map_index else {"map_cache": cache}
        outcome = self.registrar.register_detailed(
            None, query, seed=seed, **sides, topk=self.topk,
            use_submaps=self.use_submaps, use_structured=self.use_structured, level=self.level,
            sensor_origin=origin, scale_factor=choice.factor)
        converted = _from_registration_result(outcome.result,
                                              {"total_call": time.perf_counter() - start})
        converted.transformation = scale_transform(converted.transformation, 1.0 / choice.scale)
        if converted.correspondences is not None:
            converted.correspondences = tuple(side / choice.scale
                                              for side in converted.correspondences)
        converted.timings["map_scale"] = map_seconds
        converted.extra.update(submaps_tried=outcome.submaps_tried, pose_source=outcome.source,
                               scale=choice.scale, scan_extent=choice.extent)
        if self.proposal_recall:
            from uppnet.bench.proposal import rank_proposal

            def ranking(cache=cache, query=query, scale=choice.scale, factor=choice.factor):
                return rank_proposal(self.registrar, cache, query, level=self.level, scale=scale,
                                     factor=factor)
            converted.proposal = ranking
        return converted


# --------------------------------------------------------------------------------------------
# The registry.
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MethodSources:
    """Where our own method's rows get their model: a training checkpoint and an exported folder;
    ``proposal_recall``: the ONNX rows also rank every submap for the proposal recall."""

    checkpoint: Path | None = None
    model_dir: Path | None = None
    proposal_recall: bool = True


def _classical(kind: str) -> Callable[[MethodSources], Method]:
    def build(sources: MethodSources) -> Method:
        return classical.build(kind)
    return build


def _bev(sources: MethodSources) -> Method:
    return BevCorrelativeSearch()


def _torch(use_submaps: bool, use_structured: bool, name: str) -> Callable[[MethodSources], Method]:
    def build(sources: MethodSources) -> Method:
        return TorchReferenceMethod(sources.checkpoint, use_submaps, use_structured, name)
    return build


def _onnx(use_submaps: bool, use_structured: bool, name: str, level: bool | LevellingCriteria = True,
          topk: int | None = None, structured_mode: str = "coherence",
          candidates_k: int | None = None, place_ranking: bool = True,
          map_index: bool = False) -> Callable[[MethodSources], Method]:
    def build(sources: MethodSources) -> Method:
        return OnnxRuntimeMethod(sources.model_dir, use_submaps, use_structured, name, level=level,
                                 proposal_recall=sources.proposal_recall, topk=topk,
                                 structured_mode=structured_mode, candidates_k=candidates_k,
                                 place_ranking=place_ranking, map_index=map_index)
    return build


# The paper's KNN ablation (its Table "k-nearest-neighbors", range 500 / hop 25): candidates per
# query element at both matching levels; the shipped model's value (16) is the uppnet_onnx row.
KNN_ABLATION_K = (1, 4, 32)


# name -> (builder, one-line description). The order is the order of the rows in the tables.
METHODS: dict[str, tuple[Callable[[MethodSources], Method], str]] = {
    "fpfh_ransac": (_classical("fpfh_ransac"), "FPFH + RANSAC (open3d)"),
    "fpfh_ransac_icp": (_classical("fpfh_ransac_icp"), "FPFH + RANSAC + point-to-plane ICP"),
    "fgr": (_classical("fgr"), "FPFH + FGR (open3d)"),
    "fgr_icp": (_classical("fgr_icp"), "FPFH + FGR + point-to-plane ICP"),
    "bev": (_bev, "BEV occupancy correlative search (FFT over yaw) + ICP"),
    "uppnet_onnx": (_onnx(True, True, "uppnet_onnx"),
                    "UPPNet, ONNX runtime (uppnet_runtime.pipeline.Registrar)"),
    "uppnet_onnx_learned": (_onnx(True, True, "uppnet_onnx_learned", place_ranking=False),
                            "UPPNet ONNX runtime, the paper's learned proposal over every "
                            "submap instead of the place ranking"),
    "uppnet_onnx_index": (_onnx(True, True, "uppnet_onnx_index", map_index=True),
                          "UPPNet ONNX runtime through a map index at each scale a scan asks "
                          "for (uppnet-index --scales 1,2, uppnet-infer --index)"),
    "uppnet_onnx_top3": (_onnx(True, True, "uppnet_onnx_top3", topk=3),
                         "UPPNet ONNX runtime, fixed mode: the 3 best-ranked submaps only"),
    "uppnet_onnx_no_submap": (_onnx(False, True, "uppnet_onnx_no_submap"),
                              "UPPNet ONNX runtime, without submap proposal"),
    "uppnet_onnx_no_structured": (_onnx(True, False, "uppnet_onnx_no_structured"),
                                  "UPPNet ONNX runtime, without structured matching"),
    "uppnet_onnx_no_level": (_onnx(True, True, "uppnet_onnx_no_level", level=False),
                             "UPPNet ONNX runtime, without levelling (level=False)"),
    "uppnet_onnx_max_tilt40": (_onnx(True, True, "uppnet_onnx_max_tilt40",
                                     level=LevellingCriteria(max_tilt_deg=40.0)),
                               "UPPNet ONNX runtime, levelled by the largest plane within 40 deg of z "
                               "(uppnet-infer --max-tilt 40)"),
    "uppnet_onnx_count": (_onnx(True, True, "uppnet_onnx_count", structured_mode="count"),
                          "UPPNet ONNX runtime, structured matching by compatibility count"),
    **{f"uppnet_onnx_k{k}": (_onnx(True, True, f"uppnet_onnx_k{k}", candidates_k=k),
                             f"UPPNet ONNX runtime, top-{k} candidates per query element")
       for k in KNN_ABLATION_K},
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
