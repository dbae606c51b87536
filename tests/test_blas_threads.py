"""BLAS is held to one thread while a Registrar works (uppnet_runtime.blas_threads), and is left
as the caller had it afterwards, also when the call raises."""

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from uppnet_runtime.blas_threads import SingleThreadedBlas
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud
from uppnet_runtime.pipeline import Registrar

from conftest import REPO


def blas_threads() -> list[int]:
    return sorted(info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas")


class RecordingBlocks:
    """The shipped model's blocks, noting BLAS's thread counts whenever the backbone runs."""

    def __init__(self, blocks):
        self._blocks = blocks
        self.seen: list[list[int]] = []

    def __getattr__(self, name):
        return getattr(self._blocks, name)

    def backbone(self, *args, **kwargs):
        self.seen.append(blas_threads())
        return self._blocks.backbone(*args, **kwargs)


@pytest.fixture
def two_blas_threads():
    with threadpool_limits(limits=2, user_api="blas"):
        if set(blas_threads()) != {2}:
            pytest.skip("this BLAS cannot be set to 2 threads")
        yield


def test_registration_holds_blas_to_one_thread_and_restores_it(two_blas_threads):
    registrar = Registrar(REPO / "models" / "uppnet-default", threads=2)
    recording = RecordingBlocks(registrar.blocks)
    registrar.blocks = recording
    map_points = read_point_cloud(REPO / "examples" / "map.ply")
    scan = read_point_cloud(REPO / "examples" / "scan.bin")
    cache = registrar.index_map(map_points)
    assert blas_threads() == [2] * len(blas_threads())
    result = registrar.register(None, scan, map_cache=cache)
    assert result.registered
    # the map's backbone (index_map) and the query's (register), each with BLAS at one thread
    assert len(recording.seen) == 2
    assert all(set(seen) == {1} for seen in recording.seen)
    assert set(blas_threads()) == {2}


def test_a_failing_registration_restores_blas(two_blas_threads):
    registrar = Registrar(REPO / "models" / "uppnet-default", threads=2)
    with pytest.raises(UppnetError, match="map_points, a map_cache or a map_index"):
        registrar.register(None, np.zeros((100, 3), dtype=np.float32))
    assert set(blas_threads()) == {2}


def test_nested_holds_restore_only_when_the_last_leaves(two_blas_threads):
    with SingleThreadedBlas():
        with SingleThreadedBlas():
            assert set(blas_threads()) == {1}
        assert set(blas_threads()) == {1}
    assert set(blas_threads()) == {2}
