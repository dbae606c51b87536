"""The torch-free inference pipeline: an exported UPPNet run with onnxruntime and NumPy.

``Registrar(model_dir).register(map_points, query_points)`` takes the steps of the torch reference
(``uppnet.pipeline.register_reference``) in the same order with the same NumPy code
(``uppnet_runtime.registration``, ``.submaps``, ``.sinkhorn``); only the learned blocks run in
onnxruntime (``uppnet_runtime.onnx_blocks.OnnxBlocks``) instead of torch:

    pyramid + grouping -> backbone (ONNX) -> submap tiling -> attention (ONNX, all submaps at
    once) -> proposal (ONNX) -> per proposed submap: super point scores (ONNX) -> Sinkhorn ->
    super point matches -> point scores (ONNX) -> Sinkhorn -> point matches -> RANSAC
    -> the winner and the "registered" decision -> optional point-to-plane ICP (open3d)

The map's side (pyramid, grouping, backbone outputs, neighbour features, ICP normals) does not
depend on the query: ``index_map`` computes it once as a ``MapCache`` that many queries reuse
(``register(..., map_cache=cache)``), and that can be saved to a file.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.grouping import group_points
from uppnet_runtime.manifest import Manifest, load_model_dir, sha256_file
from uppnet_runtime.map_cache import MapCache, load_map_cache, points_sha256
from uppnet_runtime.onnx_blocks import OnnxBlocks, default_threads
from uppnet_runtime.pyramid import build_pyramid
from uppnet_runtime.refine import IcpCriteria, IcpReport, map_normals, refine_point_to_plane
from uppnet_runtime.registration import (Candidate, choose_candidate, estimate_candidate,
                                         point_matches, registration_decision,
                                         super_point_matches)
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.sinkhorn import log_sinkhorn
from uppnet_runtime.submaps import Submaps, tile_submaps


def scale_transform(transform: np.ndarray, factor: float) -> np.ndarray:
    """(4, 4) rigid transform of clouds scaled by ``factor``: same rotation, translation x factor."""
    scaled = np.array(transform, dtype=np.float64)
    scaled[:3, 3] *= factor
    return scaled


def whole_map_submap(num_super_points: int) -> Submaps:
    """The ablation without submap proposal: one submap holding every map super point."""
    members = np.arange(num_super_points, dtype=np.int64)[None, :]
    return Submaps(centers=np.zeros((1, 2)), half_size=float("inf"), members=members,
                   mask=np.ones_like(members, dtype=bool))


def gather_padded(values: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (N, C) at ``indices`` (any shape, padded with N) -> indices.shape + (C,);
    the padding index reads a zero row."""
    padded = np.concatenate([values, np.zeros((1,) + values.shape[1:], dtype=values.dtype)])
    return padded[indices]


def neighbor_features(point_features: np.ndarray, patches: np.ndarray,
                      patch_mask: np.ndarray) -> np.ndarray:
    """Max-pooled point features (N, c) over each patch (M, P) (mask (M, P) bool) -> (M, c)
    float32; a patch without points gives zeros (the NumPy twin of uppnet.matching's)."""
    features = gather_padded(point_features, patches)                          # (M, P, c)
    lowest = np.finfo(features.dtype).min
    masked = np.where(patch_mask[:, :, None], features, lowest)
    pooled = masked.max(axis=1) if masked.shape[1] else np.full(
        (masked.shape[0], masked.shape[2]), lowest, dtype=features.dtype)
    return np.where(patch_mask.any(axis=1, keepdims=True), pooled, 0.0).astype(np.float32)


@dataclass(frozen=True, eq=False)
class RegistrationOutcome:
    """``register_detailed``'s answer.

    result: the RegistrationResult (its transformation is the refined one when the ICP ran and
        was accepted). coarse_transformation: (4, 4) float64 before the ICP.
    refinement: the ICP's before/after numbers, None when the ICP did not run (refine off, or
        the pair was not registered).
    """

    result: RegistrationResult
    coarse_transformation: np.ndarray
    refinement: IcpReport | None


class Registrar:
    """Registers queries against maps with the exported model of ``model_dir``.

    Args:
        model_dir: a model folder (uppnet_runtime.manifest): manifest.json + ONNX graphs.
        threads: onnxruntime intra-op threads and tree-query workers; None = all cores.
        icp: settings of the final ICP.

    Raises:
        UppnetError: a bad model folder (one line naming the file).
    """

    def __init__(self, model_dir: str | Path, threads: int | None = None,
                 icp: IcpCriteria = IcpCriteria()):
        self.manifest: Manifest = load_model_dir(model_dir)
        self.threads = default_threads() if threads is None else threads
        self.blocks = OnnxBlocks(self.manifest, threads=self.threads)
        self.icp = icp
        self._fingerprint = self.manifest.fingerprint()

    @property
    def config(self) -> ModelConfig:
        return self.manifest.config

    @property
    def model_dir(self) -> Path:
        return self.manifest.model_dir

    # the map side ----------------------------------------------------------------------------
    def index_map(self, map_points: np.ndarray, with_normals: bool = True) -> MapCache:
        """Pyramid, grouping, backbone outputs and (optionally) ICP normals of a map.

        map_points: (N, 3) float map cloud (model units). Returns the MapCache whose features
        are "point_features" (N_0, point_dim), "super_features" (M, super_dim),
        "neighbor_features" (M, point_dim) float32, "patches" (M, P) int64, "patch_mask" (M, P).
        """
        config = self.config
        pyramid = build_pyramid(map_points, config, workers=self.threads)
        grouping = group_points(pyramid.points[0], pyramid.super_points, config.patch_size,
                                workers=self.threads)
        point_features, super_features = self.blocks.backbone(pyramid)
        normals = map_normals(pyramid.points[0], config, self.icp) if with_normals \
            else np.zeros((0, 3), dtype=np.float32)
        return MapCache(
            pyramid=pyramid,
            features={"point_features": point_features, "super_features": super_features,
                      "neighbor_features": neighbor_features(point_features, grouping.patches,
                                                             grouping.mask),
                      "patches": grouping.patches, "patch_mask": grouping.mask},
            normals=normals, model_fingerprint=self._fingerprint,
            points_sha256=points_sha256(map_points))

    def cached_map_index(self, map_file: str | Path, cache_file: str | Path,
                         scale: float = 1.0) -> MapCache:
        """The MapCache of a map file, reused from ``cache_file`` when it was built from the same
        file bytes, with the same scale, by this model; otherwise built and written there.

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
                    cache.source_sha256 == source_sha256 and cache.scale == float(scale):
                return cache
        map_points = read_point_cloud(map_file) * np.float32(scale)
        cache = self.index_map(map_points).with_source(source_sha256, scale)
        cache.save(cache_file)
        return cache

    def _map_side(self, map_points: np.ndarray | None, map_cache: MapCache | None,
                  need_normals: bool) -> MapCache:
        if map_cache is None:
            if map_points is None:
                raise UppnetError("register: give map_points or a map_cache")
            return self.index_map(map_points, with_normals=need_normals)
        if map_cache.model_fingerprint != self._fingerprint:
            raise UppnetError("register: the map cache was computed by another model")
        if map_points is not None and map_cache.points_sha256 != points_sha256(map_points):
            raise UppnetError("register: the map cache was built from other map points")
        return map_cache

    # registration -------------------------------------------------------------------------------
    def register(self, map_points: np.ndarray | None, query_points: np.ndarray, *,
                 seed: int = 0, topk: int | None = None, use_submaps: bool = True,
                 use_structured: bool = True, refine: bool = True,
                 map_cache: MapCache | None = None) -> RegistrationResult:
        """Register ``query_points`` (Q, 3) against ``map_points`` (N, 3) (or a MapCache).

        Args as ``uppnet.pipeline.register_reference``, plus ``refine`` (the final ICP, applied
        when the pair is registered) and ``map_cache`` (the map's precomputed side; then
        map_points may be None, and when given must be the points the cache was built from).

        Returns:
            RegistrationResult (transformation maps query -> map). Timings (s) per stage:
            "map_index" (the map's pyramid, grouping, backbone and normals; ~0 with a cache),
            then the reference's stages for the query side ("pyramid", "submaps", "backbone",
            "attention", "proposal", "super_matching", "point_matching", "ransac"), "refine"
            when the ICP ran, and "total".
        """
        return self.register_detailed(map_points, query_points, seed=seed, topk=topk,
                                      use_submaps=use_submaps, use_structured=use_structured,
                                      refine=refine, map_cache=map_cache).result

    def register_detailed(self, map_points: np.ndarray | None, query_points: np.ndarray, *,
                          seed: int = 0, topk: int | None = None, use_submaps: bool = True,
                          use_structured: bool = True, refine: bool = True,
                          map_cache: MapCache | None = None) -> RegistrationOutcome:
        """``register`` that also returns the coarse transform and the ICP's numbers."""
        config = self.config
        blocks = self.blocks
        timings: dict[str, float] = {}
        start = clock = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[name] = now - clock
            clock = now

        map_side = self._map_side(map_points, map_cache, need_normals=refine)
        lap("map_index")
        map_pyramid = map_side.pyramid
        query_pyramid = build_pyramid(query_points, config, workers=self.threads)
        map_level0, query_level0 = map_pyramid.points[0], query_pyramid.points[0]
        map_super, query_super = map_pyramid.super_points, query_pyramid.super_points
        map_patches_all = map_side.features["patches"]
        map_patch_mask = map_side.features["patch_mask"]
        query_grouping = group_points(query_level0, query_super, config.patch_size,
                                      workers=self.threads)
        lap("pyramid")

        submaps = tile_submaps(map_super, query_level0, overlap=config.submap_overlap,
                               extent_quantile=config.submap_extent_quantile) \
            if use_submaps else whole_map_submap(map_super.shape[0])
        lap("submaps")

        map_point_features = map_side.features["point_features"]
        map_super_features = map_side.features["super_features"]
        map_neighbor = map_side.features["neighbor_features"]
        query_point_features, query_super_features = blocks.backbone(query_pyramid)
        query_neighbor = neighbor_features(query_point_features, query_grouping.patches,
                                           query_grouping.mask)
        lap("backbone")

        query_tokens, submap_tokens = blocks.attention(
            query_super_features, gather_padded(map_super_features, submaps.members),
            submaps.mask)
        lap("attention")

        distances = blocks.proposal(query_tokens, submap_tokens, submaps.mask)
        count = submaps.num_submaps if not use_submaps else min(
            int(config.submap_topk if topk is None else topk), submaps.num_submaps)
        if count < 1:
            raise UppnetError(f"register: topk must be >= 1, got {topk}")
        proposed = np.argsort(distances, kind="stable")[:count]
        lap("proposal")

        super_slack = self.manifest.constant("super_slack")
        point_slack = self.manifest.constant("point_slack")
        candidates: list[Candidate] = []
        super_seconds = point_seconds = ransac_seconds = 0.0
        for submap in proposed:
            tick = time.perf_counter()
            members = submaps.members[submap]
            scores = blocks.super_matching(submap_tokens[submap][None], query_tokens[submap][None],
                                           gather_padded(map_neighbor, members)[None],
                                           query_neighbor[None])
            log_assignment = log_sinkhorn(scores, super_slack, config.sinkhorn_iters,
                                          row_mask=submaps.mask[submap][None])[0]
            supers = super_point_matches(log_assignment, members, map_super, query_super, config,
                                         use_structured=use_structured)
            tock = time.perf_counter()
            super_seconds += tock - tick

            map_patches = map_patches_all[supers.map_index]
            query_patches = query_grouping.patches[supers.query_index]
            point_scores = self._point_scores(gather_padded(map_point_features, map_patches),
                                              gather_padded(query_point_features, query_patches))
            point_log = log_sinkhorn(point_scores, point_slack, config.sinkhorn_iters,
                                     row_mask=map_patch_mask[supers.map_index],
                                     col_mask=query_grouping.mask[supers.query_index])
            points = point_matches(point_log, map_patches, query_patches, map_level0,
                                   query_level0, config, use_structured=use_structured)
            tick = time.perf_counter()
            point_seconds += tick - tock

            candidates.append(estimate_candidate(int(submap), points, map_level0, query_level0,
                                                 config, seed=seed))
            ransac_seconds += time.perf_counter() - tick
        timings["super_matching"] = super_seconds
        timings["point_matching"] = point_seconds
        timings["ransac"] = ransac_seconds

        chosen = candidates[choose_candidate(candidates)]
        registered, reason = registration_decision(chosen.ransac.inlier_count,
                                                   chosen.ransac.inlier_ratio, config)
        coarse = np.asarray(chosen.ransac.transformation, dtype=np.float64)
        transformation, report = coarse, None
        if refine and registered:
            clock = time.perf_counter()
            normals = map_side.normals if map_side.normals.shape[0] == map_level0.shape[0] \
                else map_normals(map_level0, config, self.icp)
            report = refine_point_to_plane(query_level0, map_level0, normals, coarse, config,
                                           self.icp)
            transformation = report.transformation
            lap("refine")
        timings["total"] = time.perf_counter() - start
        result = RegistrationResult(
            transformation=transformation, registered=registered, reason=reason,
            inlier_count=chosen.ransac.inlier_count, inlier_ratio=chosen.ransac.inlier_ratio,
            submap_index=chosen.submap_index, num_correspondences=int(chosen.src.shape[0]),
            timings=timings, correspondences=(chosen.src, chosen.dst))
        return RegistrationOutcome(result=result, coarse_transformation=coarse,
                                   refinement=report)

    def _point_scores(self, map_patch_features: np.ndarray,
                      query_patch_features: np.ndarray) -> np.ndarray:
        """Point matching scores (b, P, P); an empty batch gives an empty (0, P, P) array."""
        if map_patch_features.shape[0] == 0:
            return np.zeros((0, map_patch_features.shape[1], query_patch_features.shape[1]),
                            dtype=np.float32)
        return self.blocks.point_matching(map_patch_features, query_patch_features)

