"""``uppnet-index MAP --out IDX --ray``: a map index's backbone tiles on the workers of a Ray
cluster (the pool: ``ray_pool``).

**An index** (``build_index_on_ray``): the driver computes the voxel levels, groups, places and
tilings as ``index_build.build_index`` does; the backbone tiles go to ``TileWorker`` actors
(each holds the model and the levels, shared through Ray's object store) and their features
are written into the same memory-mapped arrays (the tiles own disjoint rows, so the order of
arrival does not matter): the arrays equal the single-machine build's.
"""

from __future__ import annotations

import os
from pathlib import Path


from uppnet_runtime.errors import UppnetError
from uppnet_runtime.ray_pool import WorkerLost, WorkerPool, connect, worker_count

__all__ = ["TileWorker", "build_index_on_ray", "ray_tiles"]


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
    stats = {} if stats is None else stats
    model_dir = None if model_dir is None else Path(model_dir).absolute()
    cpus = None if workers is None else workers * threads
    with connect(address, cpus) as ray:
        return registrar.build_index(map_file, index_path, config, scale=scale, level=level,
                                     progress=progress,
                                     tile_runner=ray_tiles(ray, registrar, model_dir, workers,
                                                           threads, stats))
