"""The inference pipeline: ``Registrar`` runs the method's steps with the learned blocks of an
exported model (onnxruntime, ``uppnet_runtime.onnx_blocks``) or with any other ``LearnedBlocks``
(the torch reference, ``uppnet.pipeline``, passes torch's through ``Registrar.from_blocks``):

    prepare the query (frame, levelling, pyramid, free-space rays, features)  uppnet_runtime.query
    rank the submaps (places, an index's retrieval, or the learned proposal)  uppnet_runtime.ranking
    search the ranked submaps in rounds under one policy                      uppnet_runtime.search
    each round: match -> pose -> verify -> decide                             uppnet_runtime.rounds
    the answer: the round the policy picks, in the caller's frames

The map side does not depend on the query: ``index_map`` prepares it once as a ``MapCache``
(pyramid, groups, backbone outputs, ICP normals, places) that many queries reuse and that can be
saved; ``build_index`` prepares a city as a map index (``uppnet_runtime.map_index``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from uppnet_runtime.beside import BesideRunner
from uppnet_runtime.blas_threads import SingleThreadedBlas
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.learned_blocks import LearnedBlocks
from uppnet_runtime.local_frame import (LocalFrame, between_frames, levelling_key, levelling_report,
                                        to_caller_frames)
from uppnet_runtime.manifest import RUNTIME_NAME, Manifest, load_model_dir, sha256_file
from uppnet_runtime.map_cache import MapCache, load_map_cache, points_sha256, prepare_map_points
from uppnet_runtime.index_build import build_index
from uppnet_runtime.map_index import (IndexConfig, MapIndex, Retrieval,
                                      check_writable, load_index)
from uppnet_runtime.matches import MatchingCriteria
from uppnet_runtime.onnx_blocks import OnnxBlocks, default_threads
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet_runtime.query import PreparedQuery, prepare_query
from uppnet_runtime.ranking import SubmapRanking, query_places
from uppnet_runtime.refine import IcpCriteria, IcpReport, map_normals
from uppnet_runtime.registration import submap_matcher
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.places import PlaceConfig
from uppnet_runtime.rounds import LearnedRounds, Refiner, RoundInputs, SearchRound, place_rounds
from uppnet_runtime.scales import ScaleLadder, scan_extent
from uppnet_runtime.search import SearchPolicy, run_search
from uppnet_runtime.settings import RuntimeConfig, with_model_defaults
from uppnet_runtime.submap_proposal import tile_for_query
from uppnet_runtime.submaps import Submaps
from uppnet_runtime.timing import Stopwatch
from uppnet_runtime.verification import Calibration, translation_constraint

__all__ = ["RegistrationOutcome", "Registrar", "SearchRound"]


@dataclass(frozen=True, eq=False)
class RegistrationOutcome:
    """``register_detailed``'s answer.

    result: the RegistrationResult (its transformation is the refined one when the ICP ran and
        was accepted). coarse_transformation: (4, 4) float64 before the ICP.
    refinement: the ICP's before/after numbers, None when the ICP did not run (refine off, or
        the pair was not registered). rounds: every decided round of the search, in order (one
        in the fixed mode); the last is the answer.
    retrieval: with a map index, the submaps its retrieval kept (``result.submap_index`` is
        then a submap of the index's tiling ``retrieval.tiling``); None without an index.
    source: the answering round's ``SearchRound.source`` ("matching" or "places").
    scale: the ``uppnet_runtime.scales.ScaleChoice`` the clouds were processed at, when the
        caller chose one (``batch.register_scan``); None: the clouds came already scaled.
    """

    result: RegistrationResult
    coarse_transformation: np.ndarray
    refinement: IcpReport | None
    rounds: tuple[SearchRound, ...] = ()
    retrieval: Retrieval | None = None
    source: str = "matching"
    scale: object | None = None

    @property
    def submaps_tried(self) -> int:
        """Submaps matched (0 when registration stopped before matching)."""
        return self.rounds[-1].tried if self.rounds else 0


class Registrar:
    """Registers queries against maps with the exported model of ``model_dir``.

    Args:
        model_dir: a model folder (uppnet_runtime.manifest): manifest.json + ONNX graphs.
        settings: the runtime's settings by section (``uppnet_runtime.settings.RuntimeConfig``:
            geometry, search, places, matching, verification, refinement); None: the defaults
            with the model folder's own (``runtime.json``, ``Registrar.model_settings``).
        threads: onnxruntime intra-op threads, tree-query workers and structured matching's
            threads (``settings.matching.compatibility.workers`` is set to it); None = all cores.
        precision: the graphs to run: "float32" or a precision the model folder holds
            (``uppnet-export --precision``); map caches and indexes record it in the fingerprint.
        provider: onnxruntime execution provider (``onnx_blocks.session_providers``; None: CPU).
        matching: fields of the model config's matching section to change for this Registrar,
            e.g. ``{"super_topk": 4, "point_topk": 4}`` (the candidates per query element, the
            paper's KNN ablation); only values the runtime applies after the learned blocks
            belong here, the graphs are unchanged. None: the manifest's values.

    Raises:
        UppnetError: a bad model folder (one line naming the file), a field ``matching`` does not
            know.
    """

    def __init__(self, model_dir: str | Path, settings: RuntimeConfig | None = None,
                 threads: int | None = None, matching: dict | None = None,
                 precision: str = "float32", provider: str | None = None):
        self.manifest: Manifest | None = load_model_dir(model_dir)
        self.model_settings = self.with_model_defaults(RuntimeConfig())
        settings = self.model_settings if settings is None else settings
        threads = default_threads() if threads is None else threads
        blocks = OnnxBlocks(self.manifest, threads=threads, precision=precision,
                            provider=provider)
        self._configure(self.manifest.config, blocks, self.manifest.calibration,
                        self.manifest.fingerprint(precision), threads, settings, matching)

    @classmethod
    def from_blocks(cls, config: ModelConfig, blocks: LearnedBlocks,
                    settings: RuntimeConfig = RuntimeConfig(), threads: int = 1,
                    calibration: Calibration | None = None, fingerprint: str = "",
                    matching: dict | None = None) -> "Registrar":
        """A Registrar whose learned blocks are ``blocks`` (e.g. torch's) under the model config
        ``config``, with no model folder (``calibration``: None, the uncalibrated decision)."""
        registrar = cls.__new__(cls)
        registrar.manifest = None
        registrar.model_settings = RuntimeConfig()
        registrar._configure(config, blocks, calibration, fingerprint, threads, settings,
                             matching)
        return registrar

    def _configure(self, config: ModelConfig, blocks: LearnedBlocks,
                   calibration: Calibration | None, fingerprint: str, threads: int,
                   settings: RuntimeConfig, matching: dict | None) -> None:
        self.blocks, self.calibration, self.fingerprint = blocks, calibration, fingerprint
        self.threads = threads
        # the backbone beside the NumPy stages that do not need its features (runtime/beside.py)
        self.beside = BesideRunner(enabled=threads > 1)
        self.settings = settings.replace(matching=settings.matching.with_workers(threads))
        self._config = config
        if matching:
            known = set(config.matching.__dataclass_fields__)
            unknown = sorted(set(matching) - known)
            if unknown:
                raise UppnetError(f"Registrar: unknown matching fields {unknown} (known: "
                                  f"{', '.join(sorted(known))})")
            self._config = config.replace(**matching)

    def with_model_defaults(self, settings: RuntimeConfig) -> RuntimeConfig:
        """``settings`` with the model folder's runtime defaults (``runtime.json``: the search,
        place and decision settings the model was measured with) in place of theirs."""
        manifest = self.manifest
        if manifest is None or manifest.runtime_defaults is None:
            return settings
        return with_model_defaults(settings, manifest.runtime_defaults,
                                   manifest.model_dir / RUNTIME_NAME)

    @property
    def search(self) -> SearchPolicy:
        return self.settings.search

    @search.setter
    def search(self, policy: SearchPolicy) -> None:
        self.settings = self.settings.replace(search=policy)

    @property
    def places(self) -> PlaceConfig | None:
        return self.settings.places

    @places.setter
    def places(self, places: PlaceConfig | None) -> None:
        self.settings = self.settings.replace(places=places)

    @property
    def icp(self) -> IcpCriteria:
        return self.settings.refinement.icp

    @property
    def criteria(self) -> MatchingCriteria:
        return self.settings.matching

    @property
    def free_space(self):
        return self.settings.verification.free_space

    @property
    def config(self) -> ModelConfig:
        """The manifest's config with the ``matching`` changes this Registrar was given."""
        return self._config

    @property
    def model_dir(self) -> Path | None:
        """The model folder (None for a Registrar made ``from_blocks``)."""
        return None if self.manifest is None else self.manifest.model_dir

    # the map side ----------------------------------------------------------------------------
    def index_map(self, map_points: np.ndarray, with_normals: bool = True,
                  level: bool = True) -> MapCache:
        """The map's PreparedCloud (with features) and (optionally) ICP normals as a MapCache.

        map_points: (N, 3) float map cloud (model units). level: level the map by its dominant
        plane (False: keep its z axis as up). The map's places (``MapCache.places``) are built
        here too when the Registrar ranks by places or weighs the place score; a cache read from
        a file builds them on its first query.
        """
        with SingleThreadedBlas():
            prepared = prepare_map_points(map_points, self.config, level)
            cloud = prepare_cloud(prepared.local, self.config, self.blocks.backbone,
                                  workers=self.threads)
            normals = map_normals(cloud.points, self.config, self.icp) if with_normals \
                else np.zeros((0, 3), dtype=np.float32)
        cache = MapCache(cloud=cloud, normals=normals, model_fingerprint=self.fingerprint,
                         points_sha256=prepared.points_sha256, frame=prepared.frame,
                         levelled=prepared.levelled, voxel=self.config.geometry.voxel)
        if self._measures_places:
            cache.places(self.places or PlaceConfig())   # query-independent: the map's side
        return cache

    def cached_map_index(self, map_file: str | Path, cache_file: str | Path,
                         scale: float = 1.0, level: bool = True) -> MapCache:
        """The MapCache of a map file, reused from ``cache_file`` when it was built from the same
        file bytes, with the same scale and levelling, by this model; otherwise built and
        written there.

        Raises:
            UppnetError: ``cache_file`` exists but is not a map cache (it is never overwritten).
        """
        from uppnet_runtime.io import read_point_cloud

        map_file, cache_file = Path(map_file), Path(cache_file)
        source_sha256 = sha256_file(map_file)
        if cache_file.exists():
            try:
                cache = load_map_cache(cache_file)
            except UppnetError as exc:
                detail = str(exc).removeprefix(f"{cache_file}: ")
                raise UppnetError(f"exists and is not a usable map cache ({detail}); not "
                                  "overwriting it", cache_file) from None
            if cache.model_fingerprint == self.fingerprint and \
                    cache.source_sha256 == source_sha256 and cache.scale == float(scale) and \
                    cache.levelled == levelling_key(level):
                return cache
        map_points = read_point_cloud(map_file, dtype=np.float64) * float(scale)
        cache = self.index_map(map_points, level=level).with_source(source_sha256, scale)
        cache.save(cache_file)
        return cache

    def build_index(self, map_file: str | Path, index_path: str | Path,
                    config: IndexConfig = IndexConfig(), scale: float = 1.0, level: bool = True,
                    progress: bool = False, tile_runner=None) -> MapIndex:
        """Build the map index (uppnet_runtime.map_index) of a map file at ``index_path``,
        recording the file's sha256 (``tile_runner``: who runs the backbone on the tiles,
        ``uppnet_runtime.index_build.build_index``; None: this process).

        Raises:
            UppnetError: ``index_path`` exists and is not an index (it is never overwritten).
        """
        from uppnet_runtime.io import read_point_cloud

        map_file, index_path = Path(map_file), Path(index_path)
        check_writable(index_path)
        source_sha256 = sha256_file(map_file)
        map_points = read_point_cloud(map_file, dtype=np.float64) * float(scale)
        return build_index(self, map_points, index_path, config, source_sha256=source_sha256,
                           scale=scale, level=level, progress=progress, tile_runner=tile_runner)

    def open_index(self, map_file: str | Path | None, index_path: str | Path,
                   scale: float = 1.0, level: bool = True) -> MapIndex:
        """Open a map index and check it was built by this model (and, when ``map_file`` is
        given, from that file's bytes) with this scale and levelling; one line naming the
        index otherwise."""
        index = load_index(index_path)
        index.check_matches(self.fingerprint,
                            None if map_file is None else sha256_file(Path(map_file)),
                            scale, level)
        return index

    def _map_side(self, map_points: np.ndarray | None, map_cache: MapCache | None,
                  map_index: MapIndex | None, need_normals: bool, level: bool,
                  policy: SearchPolicy) -> tuple[MapCache | None, LocalFrame]:
        """(the map cache, None with an index; the map's local frame), checked against this
        model and, when both are given, against ``map_points``."""
        if map_index is not None:
            if map_index.model_fingerprint != self.fingerprint:
                raise UppnetError("map index was built by another model", map_index.path)
            if not policy.use_submaps:
                raise UppnetError("register: a map index always proposes submaps "
                                  "(use_submaps=False needs the map itself)")
            return None, map_index.frame
        if map_cache is None:
            if map_points is None:
                raise UppnetError("register: give map_points, a map_cache or a map_index")
            map_cache = self.index_map(map_points, with_normals=need_normals, level=level)
        elif map_cache.model_fingerprint != self.fingerprint:
            raise UppnetError("register: the map cache was computed by another model")
        elif map_points is not None and map_cache.points_sha256 != points_sha256(map_points):
            raise UppnetError("register: the map cache was built from other map points")
        return map_cache, map_cache.frame

    # registration -------------------------------------------------------------------------------
    def register(self, map_points: np.ndarray | None, query_points: np.ndarray,
                 **options) -> RegistrationResult:
        """Register ``query_points`` (Q, 3) against ``map_points`` (N, 3), a ``map_cache`` or a
        ``map_index``; the options are ``register_detailed``'s. Returns the RegistrationResult
        (transformation maps query -> map; timings per stage, "map_index" ~0 with a cache)."""
        return self.register_detailed(map_points, query_points, **options).result

    def register_detailed(self, map_points: np.ndarray | None, query_points: np.ndarray, *,
                          map_cache: MapCache | None = None, map_index: MapIndex | None = None,
                          search: SearchPolicy | None = None, refine: bool | None = None,
                          min_confidence: float | None = None, level: bool | None = None,
                          gravity: np.ndarray | None = None, sensor_origin=(0.0, 0.0, 0.0),
                          retrieval_topn: int | None = None, scale_factor: float = 1.0,
                          **search_changes) -> RegistrationOutcome:
        """The method's steps (docs/architecture.md). The map: ``map_points``, a ``map_cache``
        (``index_map``; map_points, when given, its points) or a ``map_index`` (keeping
        ``retrieval_topn`` submaps). ``gravity`` (3,) points down in the query; ``sensor_origin``
        (3,): where the scanner stood (None: unknown). ``scale_factor``: the scale ladder's
        factor the clouds were scaled by (``uppnet_runtime.scales``; the evidence's extent is
        the scan's at its own scale). ``search_changes`` (``seed``, ``topk``, ``use_submaps``,
        ...) change ``search``; a None option takes the settings'. Raises UnusableCloud or
        UppnetError."""
        with SingleThreadedBlas():     # the cores go to the runtime's own threads
            stopwatch = Stopwatch()
            policy, refine, level, min_confidence = self._call_settings(search, search_changes,
                                                                        refine, level, min_confidence)
            with stopwatch.stage("map_index"):
                map_cache, map_frame = self._map_side(map_points, map_cache, map_index, refine,
                                                      level, policy)
            query = prepare_query(query_points, self.config, level=level, gravity=gravity,
                                  sensor_origin=sensor_origin, free_space=self.free_space,
                                  workers=self.threads, stopwatch=stopwatch)
            frames = (map_frame, query.frame)
            ladder = self.settings.geometry.scales or ScaleLadder()
            extent = scan_extent(query.points, 1.0 / scale_factor, ladder,
                                 self.config.geometry.voxel)
            refusal = ladder.too_small(extent)
            if refusal is not None:
                return _unregistered(refusal, frames, stopwatch)
            featured = self.beside.submit(self._with_features, query, stopwatch)
            refusal = self._degenerate(query, stopwatch)
            if refusal is not None:
                featured.result()      # nothing left running on the worker
                return _unregistered(refusal, frames, stopwatch)
            if map_index is not None:  # the retrieval needs the features; the places do not
                query = featured.result()
            ranking = self.rank(map_cache, map_index, query, policy, retrieval_topn, stopwatch,
                                scale_factor)
            query = featured.result()
            inputs = self._round_inputs(ranking, query, frames, policy, refine, min_confidence,
                                        stopwatch, extent)
            matcher, ends = submap_matcher(self.blocks, ranking.map_cache.cloud, query.cloud,
                                           self.config, policy, submaps=ranking.submaps,
                                           ranked=ranking.ranked, criteria=self.criteria,
                                           stopwatch=stopwatch)
            learned = LearnedRounds(inputs, matcher, ends)
            places = place_rounds(inputs, learned, ranking.places) \
                if self._has_place_rounds(ranking, refine) else ()
            rounds, best = run_search(policy, learned, places)
            return _outcome(rounds, best, ranking.retrieval, frames, stopwatch)

    def _call_settings(self, search: SearchPolicy | None, search_changes: dict,
                       refine: bool | None, level: bool | None,
                       min_confidence: float | None) -> tuple:
        """One call's (policy, refine, level, min_confidence): what the call gives, else the
        settings'."""
        settings = self.settings
        policy = (settings.search if search is None else search).replace(**search_changes)
        return (policy, settings.refinement.enabled if refine is None else refine,
                settings.geometry.level if level is None else level,
                settings.verification.min_confidence if min_confidence is None
                else min_confidence)

    def prepare_query(self, query_points: np.ndarray, *, level: bool = True,
                      gravity: np.ndarray | None = None, sensor_origin=(0.0, 0.0, 0.0),
                      stopwatch: Stopwatch | None = None) -> PreparedQuery:
        """The PreparedQuery of (Q, 3) ``query_points`` with its features, as ``register``
        prepares it (``uppnet_runtime.query.prepare_query``)."""
        query = prepare_query(query_points, self.config, level=level, gravity=gravity,
                              sensor_origin=sensor_origin, free_space=self.free_space,
                              workers=self.threads, stopwatch=stopwatch)
        return query.with_features(self.blocks.backbone)

    def _with_features(self, query: PreparedQuery, stopwatch: Stopwatch) -> PreparedQuery:
        with stopwatch.stage("backbone"):
            return query.with_features(self.blocks.backbone)

    def _degenerate(self, query: PreparedQuery, stopwatch: Stopwatch) -> str | None:
        """The refusal when the scan's geometry cannot fix the pose (the translation along its
        weakest direction is unconstrained), else None; checked before any matching."""
        config = self.config
        with stopwatch.stage("verify"):
            constraint, weakest = translation_constraint(
                map_normals(query.points, config, self.icp))
        if constraint >= config.pose.min_constraint:
            return None
        return (f"not registered: the scan's geometry cannot fix the pose (translation along "
                f"{np.round(weakest, 2).tolist()} unconstrained: {constraint:.3f} < "
                f"min_constraint {config.pose.min_constraint})")

    def rank(self, map_cache: MapCache | None, map_index: MapIndex | None,
             query: PreparedQuery, policy: SearchPolicy = SearchPolicy(),
             retrieval_topn: int | None = None,
             stopwatch: Stopwatch | None = None, scale_factor: float = 1.0) -> SubmapRanking:
        """The submaps the query is matched against and their order: with an index, the
        retrieved ones (stage "retrieval") in the retrieval's order; else the map cache's
        tiling at the query's extent, by the place ranking (``places``; stage "places"), or
        left to the learned proposal (``places`` None, or no submaps). ``scale_factor``: the
        scan's scale-ladder factor (``PlaceConfig.for_factor``)."""
        stopwatch = Stopwatch() if stopwatch is None else stopwatch
        retrieval = submaps = ranked = None
        if map_index is not None:
            with stopwatch.stage("retrieval"):
                retrieval = map_index.retrieve(
                    query.cloud.computed.super_features, query.points,
                    self.config.matching.submap_extent_quantile, retrieval_topn,
                    sensor_xy=query.sensor_xy,
                    places=map_index.config.places.for_factor(scale_factor))
                local = map_index.local_map(retrieval)
            map_cache, submaps = local.cache, local.submaps
            if self.places is not None:
                ranked = -np.asarray(retrieval.similarities, dtype=np.float64)
        places = None
        if self._measures_places:
            with stopwatch.stage("places"):
                config = ((self.places or PlaceConfig()) if map_index is None
                          else map_index.config.places).for_factor(scale_factor)
                places = query_places(
                    map_cache.places(config) if map_index is None else map_index.places,
                    query.points, query.sensor_xy, config,
                    None if retrieval is None else retrieval.query_place)
                if map_index is None and self.places is not None and policy.use_submaps:
                    submaps = tile_for_query(map_cache.cloud, query.cloud, self.config.matching)
                    places, ranked = places.rank(submaps, map_cache.cloud.super_points)
        return SubmapRanking(map_cache=map_cache, submaps=submaps, ranked=ranked,
                             retrieval=retrieval, places=places)

    def place_ranking(self, map_cache: MapCache, query: PreparedQuery,
                      submaps: Submaps, scale_factor: float | None = None) -> np.ndarray | None:
        """(S,) float64 ranks of ``submaps`` (smaller first) by their place match with the
        query, as ``rank`` orders them at ``scale_factor`` (None: ``places`` as they are);
        None when the place ranking is off."""
        if self.places is None:
            return None
        config = self.places if scale_factor is None else self.places.for_factor(scale_factor)
        places = query_places(map_cache.places(config), query.points, query.sensor_xy, config)
        return places.rank(submaps, map_cache.cloud.super_points)[1]

    def _round_inputs(self, ranking: SubmapRanking, query: PreparedQuery, frames: tuple,
                      policy: SearchPolicy, refine: bool, min_confidence: float | None,
                      stopwatch: Stopwatch, extent: float | None = None) -> RoundInputs:
        map_cache = ranking.map_cache
        refiner = Refiner(map_cache, query.points, self.config, self.icp) if refine else None
        return RoundInputs(blocks=self.blocks, config=self.config, criteria=self.criteria,
                           map_cache=map_cache, query=query, frames=frames, refiner=refiner,
                           calibration=self.calibration, min_confidence=min_confidence,
                           places=ranking.places, policy=policy, stopwatch=stopwatch,
                           threads=self.threads,
                           twin_margin=self.settings.verification.twin_margin,
                           twin_stride=self.settings.verification.twin_stride, extent=extent,
                           beside=self.beside)

    def _has_place_rounds(self, ranking: SubmapRanking, refine: bool) -> bool:
        """Whether this search may end in place rounds (the policy decides whether they run):
        the place ranking is on, its config asks for pose hypotheses, and the ICP is on."""
        return self.places is not None and ranking.places is not None and refine \
            and ranking.places.config.pose_hypotheses > 0

    @property
    def _measures_places(self) -> bool:
        """Whether a query measures the places: for the ranking, or for the pose's place score
        when the calibration weighs it (the evidence records it whenever the ranking is on)."""
        calibration = self.calibration
        return self.places is not None or (calibration is not None
                                           and calibration.uses_place_score)


def _outcome(rounds: list[SearchRound], best: int, retrieval: Retrieval | None, frames: tuple,
             stopwatch: Stopwatch) -> RegistrationOutcome:
    """The RegistrationOutcome of the decided ``rounds`` answered by round ``best``."""
    answer = rounds[best]
    result = answer.pair.result(stopwatch.finish(), transformation=answer.local_transformation)
    result = replace(result, registered=answer.registered, reason=answer.reason,
                     confidence=answer.confidence, evidence=answer.evidence)
    if retrieval is not None:
        result = replace(result, submap_index=int(retrieval.retrieved[result.submap_index]))
    return RegistrationOutcome(result=to_caller_frames(result, *frames),
                               coarse_transformation=answer.coarse_transformation,
                               refinement=answer.refinement, rounds=tuple(rounds),
                               retrieval=retrieval, source=answer.source)


def _unregistered(reason: str, frames: tuple, stopwatch: Stopwatch) -> RegistrationOutcome:
    identity = np.eye(4)
    result = RegistrationResult(transformation=between_frames(identity, *frames),
                                registered=False, reason=reason, timings=stopwatch.finish(),
                                levelling=levelling_report(*frames))
    return RegistrationOutcome(result=result, coarse_transformation=result.transformation,
                               refinement=None)
