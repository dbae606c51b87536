"""The torch-free inference pipeline: an exported UPPNet run with onnxruntime and NumPy.

``Registrar(model_dir).register(map_points, query_points)`` runs the orchestration the torch
reference (``uppnet.pipeline.register_reference``) runs too, ``uppnet_runtime.registration.
register_sides``, with ``OnnxSteps``: the learned blocks evaluated by onnxruntime
(``uppnet_runtime.onnx_blocks.OnnxBlocks``) instead of torch:

    pyramid + grouping -> backbone (ONNX) -> submap tiling -> attention (ONNX, every submap,
    one call each) -> proposal (ONNX) -> per proposed submap: super point scores (ONNX) -> Sinkhorn ->
    super point matches -> point scores (ONNX) -> Sinkhorn -> point matches -> RANSAC
    -> the winner and the "registered" decision -> optional point-to-plane ICP (open3d)

The map's PreparedCloud (pyramid, groups, backbone outputs) and its ICP normals do not depend on
the query: ``index_map`` computes them once as a ``MapCache`` that many queries reuse
(``register(..., map_cache=cache)``), and that can be saved to a file.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UnusableCloud, UppnetError
from uppnet_runtime.free_space import FreeSpaceCriteria, ScanRays
from uppnet_runtime.io import UppnetWarning
from uppnet_runtime.manifest import Manifest, load_model_dir, sha256_file
from uppnet_runtime.local_frame import between_frames, make_frame, to_caller_frames
from uppnet_runtime.map_cache import MapCache, load_map_cache, points_sha256
from uppnet_runtime.map_index import (IndexConfig, MapIndex, Retrieval, build_index,
                                      check_writable, load_index)
from uppnet_runtime.matches import MatchingCriteria
from uppnet_runtime.onnx_blocks import OnnxBlocks, default_threads
from uppnet_runtime.refine import IcpCriteria, IcpReport, map_normals, refine_point_to_plane
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet_runtime.registration import PairRegistration, register_sides
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.place_pose import (place_pose, place_submap_ranks, supported_candidate,
                                       turned_candidate)
from uppnet_runtime.place_ranking import AlignedPlaces, place_ranks, pose_place_score
from uppnet_runtime.places import PlaceConfig, query_place_descriptor
from uppnet_runtime.se3 import make_transform, rotation_about_z
from uppnet_runtime.submap_proposal import SearchCriteria, tile_for_query
from uppnet_runtime.subsample import count_voxels
from uppnet_runtime.timing import Stopwatch
from uppnet_runtime.verification import translation_constraint, verify_pair

__all__ = ["RegistrationOutcome", "Registrar", "SearchRound", "scale_transform"]


def scale_transform(transform: np.ndarray, factor: float) -> np.ndarray:
    """(4, 4) rigid transform of clouds scaled by ``factor``: same rotation, translation x factor."""
    scaled = np.array(transform, dtype=np.float64)
    scaled[:3, 3] *= factor
    return scaled


@dataclass(frozen=True, eq=False)
class SearchRound:
    """One round of the adaptive search, decided: the winner among the first ``tried`` ranked
    submaps after its ICP, and the verification's decision on it.

    tried: submaps matched so far. transformation: (4, 4) float64 query -> map in the caller's
    frames (refined when the ICP ran). registered / confidence / reason / evidence: as in
    RegistrationResult. refinement: the ICP's numbers (None: not run). source: where the
    pose came from: "matching" (RANSAC on the learned correspondences) or "places" (an aligned
    place's pose, ``uppnet_runtime.place_pose``, tried when no learned round registered).
    """

    tried: int
    transformation: np.ndarray
    registered: bool
    confidence: float | None
    reason: str
    evidence: dict
    refinement: IcpReport | None = None
    coarse_transformation: np.ndarray | None = None
    local_transformation: np.ndarray | None = None
    source: str = "matching"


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
    """

    result: RegistrationResult
    coarse_transformation: np.ndarray
    refinement: IcpReport | None
    rounds: tuple[SearchRound, ...] = ()
    retrieval: Retrieval | None = None
    source: str = "matching"

    @property
    def submaps_tried(self) -> int:
        """Submaps matched (0 when registration stopped before matching)."""
        return self.rounds[-1].tried if self.rounds else 0


class Registrar:
    """Registers queries against maps with the exported model of ``model_dir``.

    Args:
        model_dir: a model folder (uppnet_runtime.manifest): manifest.json + ONNX graphs.
        threads: onnxruntime intra-op threads, tree-query workers and structured matching's
            threads (``criteria.compatibility.workers`` is set to it); None = all cores.
        icp: settings of the final ICP. search: the adaptive search over the ranked submaps
            (used unless a call gives ``topk``, the fixed mode).
        criteria: the matching stages' runtime settings (Sinkhorn tolerance, super point cap,
            structured matching score).
        free_space: the free-space check of the verification (uppnet_runtime.free_space); None
            switches it off (no free-space evidence, whatever the sensor).
        places: rank a map's submaps by their top-down place match with the query
            (``uppnet_runtime.retrieval.MapPlaces.submap_scores``) instead of the paper's learned
            cross-attention proposal, and attend only the submaps the search tries; None: the
            learned proposal over every submap. With a map index the retrieved submaps keep the
            retrieval's order.
        matching: fields of the model config's matching section to change for this Registrar,
            e.g. ``{"super_topk": 4, "point_topk": 4}`` (the candidates per query element, the
            paper's KNN ablation); only values the runtime applies after the learned blocks
            belong here, the graphs are unchanged. None: the manifest's values.

    Raises:
        UppnetError: a bad model folder (one line naming the file), a field ``matching`` does not
            know.
    """

    def __init__(self, model_dir: str | Path, threads: int | None = None,
                 icp: IcpCriteria = IcpCriteria(), search: SearchCriteria = SearchCriteria(),
                 criteria: MatchingCriteria = MatchingCriteria(),
                 matching: dict | None = None,
                 free_space: FreeSpaceCriteria | None = FreeSpaceCriteria(),
                 places: PlaceConfig | None = PlaceConfig()):
        self.manifest: Manifest = load_model_dir(model_dir)
        self.threads = default_threads() if threads is None else threads
        self.blocks = OnnxBlocks(self.manifest, threads=self.threads)
        self.icp = icp
        self.search = search
        self.criteria = criteria.with_workers(self.threads)
        self.free_space = free_space
        self.places = places
        self._config = self.manifest.config
        if matching:
            known = set(self._config.matching.__dataclass_fields__)
            unknown = sorted(set(matching) - known)
            if unknown:
                raise UppnetError(f"Registrar: unknown matching fields {unknown} (known: "
                                  f"{', '.join(sorted(known))})")
            self._config = self._config.replace(**matching)
        self._fingerprint = self.manifest.fingerprint()

    @property
    def config(self) -> ModelConfig:
        """The manifest's config with the ``matching`` changes this Registrar was given."""
        return self._config

    @property
    def model_dir(self) -> Path:
        return self.manifest.model_dir

    # the map side ----------------------------------------------------------------------------
    def index_map(self, map_points: np.ndarray, with_normals: bool = True,
                  level: bool = True) -> MapCache:
        """The map's PreparedCloud (with features) and (optionally) ICP normals as a MapCache.

        map_points: (N, 3) float map cloud (model units). level: level the map by its dominant
        plane (False: keep its z axis as up). The map's places (``MapCache.places``) are built
        here too when the Registrar ranks by places or weighs the place score; a cache read from
        a file builds them on its first query.
        """
        map_points = np.asarray(map_points, dtype=np.float64)
        self._usable(map_points, "map")
        frame = make_frame(map_points, self.config.geometry.voxel, level)
        local = frame.to_local(map_points).astype(np.float32)
        cloud = prepare_cloud(local, self.config, self.blocks.backbone, workers=self.threads)
        normals = map_normals(cloud.points, self.config, self.icp) if with_normals \
            else np.zeros((0, 3), dtype=np.float32)
        cache = MapCache(cloud=cloud, normals=normals, model_fingerprint=self._fingerprint,
                         points_sha256=points_sha256(map_points), frame=frame, levelled=level,
                         voxel=self.config.geometry.voxel)
        if self._measures_places:
            cache.places(self.places or PlaceConfig())   # query-independent: the map's side
        return cache

    def _usable(self, points: np.ndarray, which: str) -> None:
        """UnusableCloud when the voxel grid leaves fewer than ``pose.min_points`` of (N, 3)."""
        geometry, least = self.config.geometry, self.config.pose.min_points
        occupied = count_voxels(points, geometry.voxel)
        if occupied < least:
            raise UnusableCloud(f"{which}: {occupied} points after the {geometry.voxel:g} voxel "
                                f"grid (at least {least} needed)", which)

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
            if cache.model_fingerprint == self._fingerprint and \
                    cache.source_sha256 == source_sha256 and cache.scale == float(scale) and \
                    cache.levelled == bool(level):
                return cache
        map_points = read_point_cloud(map_file, dtype=np.float64) * float(scale)
        cache = self.index_map(map_points, level=level).with_source(source_sha256, scale)
        cache.save(cache_file)
        return cache

    def build_index(self, map_file: str | Path, index_path: str | Path,
                    config: IndexConfig = IndexConfig(), scale: float = 1.0, level: bool = True,
                    progress: bool = False) -> MapIndex:
        """Build the map index (uppnet_runtime.map_index) of a map file at ``index_path``,
        recording the file's sha256.

        Raises:
            UppnetError: ``index_path`` exists and is not an index (it is never overwritten).
        """
        from uppnet_runtime.io import read_point_cloud

        map_file, index_path = Path(map_file), Path(index_path)
        check_writable(index_path)
        source_sha256 = sha256_file(map_file)
        map_points = read_point_cloud(map_file, dtype=np.float64) * float(scale)
        return build_index(self, map_points, index_path, config, source_sha256=source_sha256,
                           scale=scale, level=level, progress=progress)

    def open_index(self, map_file: str | Path | None, index_path: str | Path,
                   scale: float = 1.0, level: bool = True) -> MapIndex:
        """Open a map index and check it was built by this model (and, when ``map_file`` is
        given, from that file's bytes) with this scale and levelling; one line naming the
        index otherwise."""
        index = load_index(index_path)
        index.check_matches(self._fingerprint,
                            None if map_file is None else sha256_file(Path(map_file)),
                            scale, level)
        return index

    def _map_side(self, map_points: np.ndarray | None, map_cache: MapCache | None,
                  need_normals: bool, level: bool) -> MapCache:
        if map_cache is None:
            if map_points is None:
                raise UppnetError("register: give map_points or a map_cache")
            return self.index_map(map_points, with_normals=need_normals, level=level)
        if map_cache.model_fingerprint != self._fingerprint:
            raise UppnetError("register: the map cache was computed by another model")
        if map_points is not None and map_cache.points_sha256 != points_sha256(map_points):
            raise UppnetError("register: the map cache was built from other map points")
        return map_cache

    # registration -------------------------------------------------------------------------------
    def register(self, map_points: np.ndarray | None, query_points: np.ndarray, *,
                 seed: int = 0, topk: int | None = None, use_submaps: bool = True,
                 use_structured: bool = True, refine: bool = True,
                 map_cache: MapCache | None = None, min_confidence: float | None = None,
                 level: bool = True, gravity: np.ndarray | None = None,
                 search: SearchCriteria | None = None, map_index: MapIndex | None = None,
                 retrieval_topn: int | None = None,
                 sensor_origin=(0.0, 0.0, 0.0)) -> RegistrationResult:
        """Register ``query_points`` (Q, 3) against ``map_points`` (N, 3) (or a MapCache).

        Args as ``uppnet.pipeline.register_reference``, plus ``refine`` (the final ICP, applied
        when the pair is registered) and ``map_cache`` (the map's precomputed side; then
        map_points may be None, and when given must be the points the cache was built from);
        ``map_index`` / ``retrieval_topn`` / ``sensor_origin`` as ``register_detailed``.

        Returns:
            RegistrationResult (transformation maps query -> map). Timings (s) per stage:
            "map_index" (the map's pyramid, grouping, backbone and normals; ~0 with a cache),
            then the reference's stages for the query side ("pyramid", "backbone", "submaps",
            "attention", "proposal", "super_matching", "point_matching", "ransac"), "refine"
            when the ICP ran, and "total".
        """
        return self.register_detailed(map_points, query_points, seed=seed, topk=topk,
                                      use_submaps=use_submaps, use_structured=use_structured,
                                      refine=refine, map_cache=map_cache,
                                      min_confidence=min_confidence, level=level,
                                      gravity=gravity, search=search, map_index=map_index,
                                      retrieval_topn=retrieval_topn,
                                      sensor_origin=sensor_origin).result

    def register_detailed(self, map_points: np.ndarray | None, query_points: np.ndarray, *,
                          seed: int = 0, topk: int | None = None, use_submaps: bool = True,
                          use_structured: bool = True, refine: bool = True,
                          map_cache: MapCache | None = None,
                          min_confidence: float | None = None, level: bool = True,
                          gravity: np.ndarray | None = None,
                          search: SearchCriteria | None = None, map_index: MapIndex | None = None,
                          retrieval_topn: int | None = None,
                          sensor_origin=(0.0, 0.0, 0.0)) -> RegistrationOutcome:
        """``register`` that also returns the coarse transform and the ICP's numbers.

        Both clouds run in float32 local frames (``uppnet_runtime.local_frame``) around float64
        origins, levelled by their dominant plane (``level``; the query by ``gravity``, a (3,)
        vector pointing down in query coordinates, when given); the answer is in the caller's
        frames. ``sensor_origin``: where the scanner stood, (3,) in query coordinates (a LiDAR
        scan's origin; None: unknown, e.g. a cloud merged from several scans), for the
        verification's free-space evidence. ``min_confidence`` overrides the calibration's threshold. Without ``topk`` the
        ranked submaps are searched adaptively (``search``, None: the Registrar's): each round's
        winner is refined and verified, and the search stops at the first registered answer whose
        confidence reaches ``search.stop_confidence``; the answer is the registered round of
        highest confidence (``SearchCriteria.answer``). When no round registers, the place
        ranking's best aligned places (``PlaceConfig.pose_hypotheses``) are tried as poses
        (``_place_round``: rounds of source "places").

        ``map_index`` (uppnet_runtime.map_index; then map_points and map_cache stay None): the
        query's descriptor retrieves ``retrieval_topn`` submaps of the index (None: the index's
        setting), the map is cut to them, and the proposal and everything after run on the cut
        (stage "retrieval" in the timings).

        Raises:
            UnusableCloud: a cloud with fewer than ``pose.min_points`` points after the voxel grid.
            UppnetError: an index of another model, or an index with ``use_submaps=False``.
        """
        config, stopwatch = self.config, Stopwatch()
        with stopwatch.stage("map_index"):
            if map_index is None:
                map_cache = self._map_side(map_points, map_cache, need_normals=refine,
                                           level=level)
                map_frame = map_cache.frame
            else:
                if map_index.model_fingerprint != self._fingerprint:
                    raise UppnetError("map index was built by another model", map_index.path)
                if not use_submaps:
                    raise UppnetError("register: a map index always proposes submaps "
                                      "(use_submaps=False needs the map itself)")
                map_frame = map_index.frame
        query64 = np.asarray(query_points, dtype=np.float64)
        self._usable(query64, "query")
        with stopwatch.stage("level"):
            query_frame = make_frame(query64, config.geometry.voxel, level, gravity)
        with stopwatch.stage("pyramid"):
            query_local = query_frame.to_local(query64)
            query_cloud = prepare_cloud(query_local.astype(np.float32), config,
                                        workers=self.threads)
        rays = None
        if sensor_origin is not None and self.free_space is not None:
            with stopwatch.stage("verify"):
                rays = ScanRays.build(query_local, query_frame.to_local(
                    np.asarray(sensor_origin, np.float64).reshape(1, 3))[0],
                    config.geometry.voxel, self.free_space)
            if rays is None:
                warnings.warn(f"sensor origin {np.round(sensor_origin, 3).tolist()} lies outside "
                              "the scan's x-y extent: the free-space check is skipped "
                              "(--sensor-origin)", UppnetWarning, stacklevel=2)
        frames = (map_frame, query_frame)
        with stopwatch.stage("verify"):          # the geometry check before any matching
            constraint, weakest = translation_constraint(
                map_normals(query_cloud.points, config, self.icp))
        if constraint < config.pose.min_constraint:
            reason = (f"not registered: the scan's geometry cannot fix the pose (translation along "
                      f"{np.round(weakest, 2).tolist()} unconstrained: {constraint:.3f} < "
                      f"min_constraint {config.pose.min_constraint})")
            return _unregistered(reason, frames, stopwatch)
        with stopwatch.stage("backbone"):
            query_cloud = query_cloud.with_features(self.blocks.backbone)
        retrieval, submaps, ranked = None, None, None
        if map_index is not None:
            with stopwatch.stage("retrieval"):
                retrieval = map_index.retrieve(query_cloud.computed.super_features,
                                               query_cloud.points,
                                               config.matching.submap_extent_quantile,
                                               retrieval_topn, sensor_xy=_sensor_xy(
                                                   query_frame, query_cloud.points))
                local = map_index.local_map(retrieval)
            map_cache, submaps = local.cache, local.submaps
            if self.places is not None:
                ranked = -np.asarray(retrieval.similarities, dtype=np.float64)
        place_score, aligned = None, None
        if self._measures_places:
            with stopwatch.stage("places"):
                place_config = (self.places or PlaceConfig()) if map_index is None \
                    else map_index.config.places
                map_places = map_cache.places(place_config) if map_index is None \
                    else map_index.places
                query_place = retrieval.query_place if retrieval is not None else None
                if query_place is None:              # no index, or retrieval by features
                    query_place = query_place_descriptor(
                        query_cloud.points, _sensor_xy(query_frame, query_cloud.points),
                        place_config)
                if map_index is None and self.places is not None and use_submaps:
                    submaps = tile_for_query(map_cache.cloud, query_cloud, config.matching)
                    aligned = map_places.best_aligned(query_place, place_config)
                    ranked = place_ranks(map_places, query_place, submaps,
                                         map_cache.cloud.super_points, place_config, aligned)

            def place_score(transformation: np.ndarray) -> float:
                return pose_place_score(map_places, query_place, transformation, place_config)
        search = self.search if search is None else search
        rounds: list[SearchRound] = []
        decided: list[PairRegistration] = []
        refined: dict[int, IcpReport] = {}

        def settle(pair: PairRegistration) -> bool:
            rounds.append(self._decide_round(map_cache, query_cloud, pair, frames, refine,
                                             refined, min_confidence, stopwatch, rays,
                                             place_score))
            decided.append(pair)
            return search.stops(rounds[-1].registered, rounds[-1].confidence)

        pair = register_sides(self.blocks, map_cache.cloud, query_cloud, config, seed=seed,
                              topk=topk, use_submaps=use_submaps, use_structured=use_structured,
                              stopwatch=stopwatch, caller="register", criteria=self.criteria,
                              search=search, settled=settle, submaps=submaps, ranked=ranked)
        if not rounds or rounds[-1].tried != len(pair.candidates):
            settle(pair)
        # the place poses when no learned round registered; always when the search reports
        # every round (calibration: the replay decides which rounds the runtime would reach)
        if self.places is not None and place_config.pose_hypotheses and topk is None \
                and use_submaps and refine and (not any(r.registered for r in rounds)
                                                or not search.stop_when_registered):
            with stopwatch.stage("places"):
                if aligned is None:
                    aligned = map_places.best_aligned(query_place, place_config)
            for rank in range(min(place_config.pose_hypotheses, aligned.scores.size)):
                place_round, place_pair = self._place_round(
                    map_cache, query_cloud, query_local, pair, aligned, rank, query_place,
                    place_config, frames, min_confidence, stopwatch, rays, place_score, seed)
                rounds.append(place_round)
                decided.append(place_pair)
                if search.stops(place_round.registered, place_round.confidence):
                    break
        # a refused place pose never answers: the user sees the learned search's last word
        answerable = [i for i, r in enumerate(rounds) if r.registered or r.source == "matching"]
        best = answerable[search.answer([(rounds[i].registered, rounds[i].confidence)
                                         for i in answerable])]
        answer, pair = rounds[best], decided[best]
        result = pair.result(stopwatch.finish(), transformation=answer.local_transformation)
        result = replace(result, registered=answer.registered, reason=answer.reason,
                         confidence=answer.confidence, evidence=answer.evidence)
        if retrieval is not None:
            result = replace(result, submap_index=int(retrieval.retrieved[result.submap_index]))
        return RegistrationOutcome(result=to_caller_frames(result, *frames),
                                   coarse_transformation=answer.coarse_transformation,
                                   refinement=answer.refinement, rounds=tuple(rounds),
                                   retrieval=retrieval, source=answer.source)

    def place_ranking(self, map_cache: MapCache, query_points: np.ndarray, query_frame,
                      submaps) -> np.ndarray | None:
        """(S,) float64 ranks of the submaps (smaller first) by their place match with the
        query (level-0 points (Q, 3) of its levelled ``query_frame``), or None when the place
        ranking is off or finds no place in any submap (no open ground in the map: the learned
        proposal ranks them instead)."""
        if self.places is None:
            return None
        query = query_place_descriptor(query_points, _sensor_xy(query_frame, query_points),
                                       self.places)
        return place_ranks(map_cache.places(self.places), query, submaps,
                           map_cache.cloud.super_points, self.places)

    @property
    def _measures_places(self) -> bool:
        """Whether a query measures the places: for the ranking, or for the pose's place score
        when the calibration weighs it (the evidence records it whenever the ranking is on)."""
        calibration = self.manifest.calibration
        return self.places is not None or (calibration is not None
                                           and calibration.uses_place_score)

    def _decide_round(self, map_cache: MapCache, query_cloud, pair: PairRegistration,
                      frames: tuple, refine: bool, refined: dict, min_confidence: float | None,
                      stopwatch: Stopwatch, rays: ScanRays | None = None,
                      place_score=None) -> SearchRound:
        """The winner of ``pair`` refined (once per winning submap, kept in ``refined``) and
        verified: one SearchRound."""
        chosen = pair.chosen
        coarse = np.asarray(chosen.ransac.transformation, dtype=np.float64)
        transformation, report = coarse, None
        if refine and chosen.ransac.inlier_count >= 3:
            if chosen.submap_index not in refined:
                with stopwatch.stage("refine"):
                    refined[chosen.submap_index] = self._refine(map_cache, query_cloud, coarse)
            report = refined[chosen.submap_index]
            transformation = report.transformation
        with stopwatch.stage("verify"):
            registered, confidence, reason, evidence = verify_pair(
                map_cache.verifier, query_cloud.points, pair, transformation,
                self.manifest.calibration, self.config.pose, min_confidence, rays, place_score)
        return SearchRound(tried=len(pair.candidates),
                           transformation=between_frames(transformation, *frames),
                           registered=registered, confidence=confidence, reason=reason,
                           evidence=evidence, refinement=report,
                           coarse_transformation=between_frames(coarse, *frames),
                           local_transformation=transformation)

    def _place_round(self, map_cache: MapCache, query_cloud, query_local: np.ndarray,
                     pair: PairRegistration, aligned: AlignedPlaces, rank: int, query_place,
                     place_config: PlaceConfig, frames: tuple, min_confidence: float | None,
                     stopwatch: Stopwatch, rays: ScanRays | None, place_score, seed: int
                     ) -> tuple[SearchRound, PairRegistration]:
        """The aligned place ``rank`` as one more round (``uppnet_runtime.place_pose``).

        The ``pose_submaps`` submaps under the place's pose are matched again with the query
        (its local points (Q, 3), ``query_local``) turned to the place's yaw. Two kinds of
        hypotheses are refined: the place's own pose (a wide ICP, then the final one) and each
        turned match's RANSAC pose (the final ICP); each counts the learned correspondences, of
        every submap tried either way, that it explains, and the best supported is verified like
        a learned round. Returns the round and its PairRegistration (chosen: that hypothesis).
        """
        config, threshold = self.config, self.config.pose.ransac_threshold
        candidates = list(pair.candidates)
        if place_config.pose_submaps:
            turn = make_transform(rotation_about_z(float(aligned.yaws[rank])), np.zeros(3))
            with stopwatch.stage("backbone"):
                turned = prepare_cloud((query_local @ turn[:3, :3].T).astype(np.float32), config,
                                       self.blocks.backbone, workers=self.threads)
            ranks = place_submap_ranks(aligned, rank, query_place, pair.submaps,
                                       map_cache.cloud.super_points, place_config)
            rematched = register_sides(self.blocks, map_cache.cloud, turned, config, seed=seed,
                                       topk=min(place_config.pose_submaps,
                                                pair.submaps.num_submaps),
                                       stopwatch=stopwatch, criteria=self.criteria,
                                       submaps=pair.submaps, ranked=ranks)
            candidates += [turned_candidate(c, turn) for c in rematched.candidates]
        with stopwatch.stage("refine"):
            coarse = place_pose(aligned, rank, query_place, map_cache.cloud.points,
                                query_cloud.points, place_config.pose_height_radius)
            wide = self._refine(map_cache, query_cloud, coarse,
                                replace(self.icp, distance_voxels=place_config.pose_reach_voxels))
            hypotheses = [(coarse, self._refine(map_cache, query_cloud, wide.transformation))]
            for candidate in candidates[len(pair.candidates):]:
                if candidate.ransac.inlier_count >= 3:
                    start = np.asarray(candidate.ransac.transformation, dtype=np.float64)
                    hypotheses.append((start, self._refine(map_cache, query_cloud, start)))
        supported = [supported_candidate(candidates, report.transformation, threshold)
                     for _, report in hypotheses]
        best = max(range(len(hypotheses)), key=lambda i: (supported[i].ransac.inlier_count, -i))
        (coarse, report), candidate = hypotheses[best], supported[best]
        transformation = report.transformation
        place_pair = replace(pair, chosen=candidate, candidates=tuple(candidates) + (candidate,))
        with stopwatch.stage("verify"):
            registered, confidence, reason, evidence = verify_pair(
                map_cache.verifier, query_cloud.points, place_pair, transformation,
                self.manifest.calibration, config.pose, min_confidence, rays, place_score)
        reason = f"{reason}; pose from the top-down place match (rank {rank + 1})"
        place_pair = replace(place_pair, registered=registered, reason=reason)
        return SearchRound(tried=len(pair.candidates),
                           transformation=between_frames(transformation, *frames),
                           registered=registered, confidence=confidence, reason=reason,
                           evidence=evidence, refinement=report,
                           coarse_transformation=between_frames(coarse, *frames),
                           local_transformation=transformation, source="places"), place_pair

    def _refine(self, map_cache: MapCache, query_cloud, coarse: np.ndarray,
                icp: IcpCriteria | None = None) -> IcpReport:
        icp = self.icp if icp is None else icp
        map_cloud = map_cache.cloud
        normals = map_cache.normals if map_cache.normals.shape[0] == map_cloud.points.shape[0] \
            else map_normals(map_cloud.points, self.config, self.icp)
        return refine_point_to_plane(query_cloud.points, map_cloud.points, normals, coarse,
                                     self.config, icp, map_cache.verifier.tree)


def _sensor_xy(frame, local_points: np.ndarray) -> np.ndarray:
    """Where the scanner stood, in the query's local frame: the caller's origin (a LiDAR scan's
    sensor) when it lies inside the points' x-y bounding box, else that box's centre (2,)."""
    origin = frame.to_local(np.zeros((1, 3)))[0, :2]
    xy = np.asarray(local_points[:, :2], dtype=np.float64)
    low, high = xy.min(axis=0), xy.max(axis=0)
    if np.all(origin >= low) and np.all(origin <= high):
        return origin
    return 0.5 * (low + high)


def _unregistered(reason: str, frames: tuple, stopwatch: Stopwatch) -> RegistrationOutcome:
    identity = np.eye(4)
    result = RegistrationResult(transformation=between_frames(identity, *frames),
                                registered=False, reason=reason, timings=stopwatch.finish())
    return RegistrationOutcome(result=result, coarse_transformation=result.transformation,
                               refinement=None)
