"""The backbone beside the NumPy stages (uppnet_runtime.beside): the same answer as one after the
other, the work really on the worker thread, errors re-raised, and nothing overlapped while
per-stage memory is measured."""

import threading

import numpy as np
import pytest

from uppnet_runtime.beside import BesideRunner
from uppnet_runtime.io import read_point_cloud
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.timing import StagePeaks

from conftest import REPO


class ThreadNotingBlocks:
    """The shipped model's blocks, noting the thread each backbone run is on."""

    def __init__(self, blocks):
        self._blocks = blocks
        self.threads: list[str] = []

    def __getattr__(self, name):
        return getattr(self._blocks, name)

    def backbone(self, *args, **kwargs):
        self.threads.append(threading.current_thread().name)
        return self._blocks.backbone(*args, **kwargs)


@pytest.fixture(scope="module")
def example():
    registrar = Registrar(REPO / "models" / "uppnet-default", threads=2)
    cache = registrar.index_map(read_point_cloud(REPO / "examples" / "map.ply"))
    return registrar, cache, read_point_cloud(REPO / "examples" / "scan.bin")


def test_beside_gives_the_answer_of_the_serial_query(example):
    registrar, cache, scan = example
    assert registrar.beside.enabled            # threads=2
    noting = ThreadNotingBlocks(registrar.blocks)
    registrar.blocks = noting
    try:
        registrar.beside.enabled = False
        serial = registrar.register_detailed(None, scan, map_cache=cache)
        registrar.beside.enabled = True
        beside = registrar.register_detailed(None, scan, map_cache=cache)
    finally:
        registrar.blocks = noting._blocks
    assert serial.result.registered and beside.result.registered
    np.testing.assert_array_equal(beside.result.transformation, serial.result.transformation)
    assert beside.result.confidence == serial.result.confidence
    assert beside.result.evidence == serial.result.evidence   # the twin's fitness included
    assert noting.threads[0] == threading.current_thread().name
    assert noting.threads[1].startswith("uppnet-beside")
    for stage in ("backbone", "places", "verify", "refine"):
        assert beside.result.timings[stage] > 0.0


def test_one_thread_runs_everything_on_the_caller():
    registrar = Registrar(REPO / "models" / "uppnet-default", threads=1)
    assert not registrar.beside.enabled
    assert registrar.beside.submit(threading.current_thread).result() is threading.current_thread()


@pytest.mark.parametrize("enabled", [True, False])
def test_errors_come_back_from_result(enabled):
    runner = BesideRunner(enabled)

    def fail():
        raise ValueError("broken stage")

    future = runner.submit(fail)
    with pytest.raises(ValueError, match="broken stage"):
        future.result()
    assert runner.submit(lambda x: 2 * x, 21).result() == 42
    runner.close()


def test_nothing_overlaps_while_stage_memory_is_measured():
    runner = BesideRunner(True)
    assert runner.submit(threading.current_thread).result() is not threading.current_thread()
    with StagePeaks() as peaks:
        if not peaks.available:
            pytest.skip("the peak RSS cannot be reset here")
        assert not runner.overlaps
        assert runner.submit(threading.current_thread).result() is threading.current_thread()
    assert runner.overlaps
    runner.close()
