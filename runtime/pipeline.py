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

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import Manifest, load_model_dir, sha256_file
from uppnet_runtime.map_cache import MapCache, load_map_cache, points_sha256
from uppnet_runtime.onnx_blocks import OnnxBlocks, default_threads
from uppnet_runtime.refine import IcpCriteria, IcpReport, map_normals, refine_point_to_plane
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet_runtime.registration import register_sides
from uppnet_runtime.result import RegistrationResult
from uppnet_runtime.timing import Stopwatch

__all__ = ["RegistrationOutcome", "Registrar", "scale_transform"]


def scale_transform(transform: np.ndarray, factor: float) -> np.ndarray:
    """(4, 4) rigid transform of clouds scaled by ``factor``: same rotation, translation x factor."""
    scaled = np.array(transform, dtype=np.float64)
    scaled[:3, 3] *= factor
    return scaled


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
        """The map's PreparedCloud (with features) and (optionally) ICP normals as a MapCache.

        map_points: (N, 3) float map cloud (model units).
        """
        cloud = prepare_cloud(map_points, self.config, self.blocks.backbone, workers=self.threads)
        normals = map_normals(cloud.points, self.config, self.icp) if with_normals \
            else np.zeros((0, 3), dtype=np.float32)
        return MapCache(cloud=cloud, normals=normals, model_fingerprint=self._fingerprint,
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
            then the reference's stages for the query side ("pyramid", "backbone", "submaps",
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
        stopwatch = Stopwatch()
        with stopwatch.stage("map_index"):
            map_cache = self._map_side(map_points, map_cache, need_normals=refine)
        with stopwatch.stage("pyramid"):
            query_cloud = prepare_cloud(query_points, config, workers=self.threads)
        with stopwatch.stage("backbone"):
            query_cloud = query_cloud.with_features(self.blocks.backbone)
        map_cloud = map_cache.cloud
        pair = register_sides(self.blocks, map_cloud, query_cloud, config, seed=seed, topk=topk,
                              use_submaps=use_submaps, use_structured=use_structured,
                              stopwatch=stopwatch, caller="register")
        coarse = np.asarray(pair.chosen.ransac.transformation, dtype=np.float64)
        transformation, report = coarse, None
        if refine and pair.registered:
            with stopwatch.stage("refine"):
                normals = map_cache.normals if map_cache.normals.shape[0] == map_cloud.points.shape[0] \
                    else map_normals(map_cloud.points, config, self.icp)
                report = refine_point_to_plane(query_cloud.points, map_cloud.points, normals, coarse,
                                               config, self.icp)
            transformation = report.transformation
        result = pair.result(stopwatch.finish(), transformation=transformation)
        return RegistrationOutcome(result=result, coarse_transformation=coarse,
                                   refinement=report)
