"""The batch and the index build on a local Ray cluster (the extra uppnet[ray]): the same
answers in scan order as the single-process batch, nothing lost or doubled under a killed worker
and a resumed run, a bad scan in the middle, and an index equal to the single-machine build.

One cluster of 2 CPUs for the module, 2 workers of 1 thread; the shipped model and the example
pair (the example map's index, the example scan, a moved copy, a truncated file)."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_cli_infer import MAP_FILE, MODEL_DIR, SCAN_FILE, _require_shipped_files

ray = pytest.importorskip("ray")

from uppnet_runtime import cli  # noqa: E402
from uppnet_runtime.batch import run_batch  # noqa: E402
from uppnet_runtime.ray_batch import DistributedBatch, journal_path  # noqa: E402
from uppnet_runtime.io import read_kitti_bin, write_kitti_bin  # noqa: E402
from uppnet_runtime.map_index import INDEX_FILE, IndexConfig  # noqa: E402
from uppnet_runtime.pipeline import Registrar  # noqa: E402
from uppnet_runtime.se3 import make_transform, rotation_about_z  # noqa: E402

BAD_SCAN = 1   # the truncated file's place in the batch


@pytest.fixture(scope="module")
def cluster():
    _require_shipped_files()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """(folder, index, scans): the example map's index (whole-map tiles) and 4 scans, the
    second truncated."""
    _require_shipped_files()
    folder = tmp_path_factory.mktemp("ray")
    records = read_kitti_bin(SCAN_FILE)
    scans = [folder / "s0.bin", folder / "bad.bin", folder / "moved.bin", folder / "turned.bin"]
    scans[0].write_bytes(SCAN_FILE.read_bytes())
    scans[1].write_bytes(SCAN_FILE.read_bytes()[:1000])    # not a multiple of 16 bytes
    for path, degrees, shift in ((scans[2], 40.0, (2.0, -1.0, 0.0)),
                                 (scans[3], -75.0, (-3.0, 1.5, 0.0))):
        motion = make_transform(rotation_about_z(np.deg2rad(degrees)), np.array(shift))
        moved = records.copy()
        moved[:, :3] = records[:, :3] @ motion[:3, :3].T + motion[:3, 3]
        write_kitti_bin(path, moved)
    registrar = Registrar(MODEL_DIR, threads=1)
    index = folder / "map.uppidx"
    registrar.build_index(MAP_FILE, index, IndexConfig())
    return folder, index, scans


def _args(scans, out: Path, *extra: str):
    argv = [str(MAP_FILE), *map(str, scans), "--model", str(MODEL_DIR), "--threads", "1",
            "--poses", str(out / "poses.txt"), "--json", str(out / "lines.jsonl"), *extra]
    args = cli.build_parser().parse_args(argv)
    args.scan = args.scans[0]
    return args


def _single_process(args) -> int:
    registrar = Registrar(MODEL_DIR, cli.runtime_config(args), threads=1)
    return run_batch(args, registrar)


def _poses(path: Path) -> np.ndarray:
    return np.loadtxt(path, ndmin=2).reshape(-1, 3, 4)


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory):
    """The single-process batch against the index: (poses (4, 3, 4), JSON lines, exit)."""
    folder, index, scans = inputs
    out = tmp_path_factory.mktemp("single")
    status = _single_process(_args(scans, out, "--index", str(index)))
    return _poses(out / "poses.txt"), _lines(out / "lines.jsonl"), status


def _same_answers(out: Path, reference) -> list[dict]:
    poses, lines, _ = reference
    np.testing.assert_array_equal(_poses(out / "poses.txt"), poses)   # nan rows included
    written = _lines(out / "lines.jsonl")
    assert [line["index"] for line in written] == [0, 1, 2, 3]
    for mine, theirs in zip(written, lines):
        assert mine["scan"] == theirs["scan"]
        assert mine["registered"] == theirs["registered"]
        assert mine.get("reason") == theirs.get("reason")
        assert mine.get("error") == theirs.get("error")
        assert mine["transformation"] == theirs["transformation"]
    return written


@pytest.fixture(scope="module")
def killed_run(cluster, inputs, reference, tmp_path_factory):
    """The batch on Ray with one worker killed (``ray.kill``) at the first answer."""
    folder, index, scans = inputs
    out = tmp_path_factory.mktemp("killed")
    killed = []

    def kill_a_busy_worker(batch, scan_index, summary):
        # at the first answer: a worker that is registering a readable scan (a second or so)
        busy = [number for number, keys in batch.pool.in_flight().items()
                if set(keys) - {BAD_SCAN}]
        if not killed and busy:
            killed.append(busy[0])
            ray.kill(batch.pool.actors[busy[0]], no_restart=True)

    batch = DistributedBatch(_args(scans, out, "--index", str(index), "--ray", "--workers", "2"),
                             on_answer=kill_a_busy_worker)
    status = batch.run()
    return out, batch, status, killed


def test_ray_batch_equals_the_single_process_batch_with_a_worker_killed(killed_run, reference):
    out, batch, status, killed = killed_run
    assert reference[2] == status == 2           # the truncated scan: bad input, the rest ran
    assert np.isnan(reference[0][BAD_SCAN]).all() and not np.isnan(reference[0][[0, 2, 3]]).any()
    written = _same_answers(out, reference)
    assert "KITTI .bin size 1000 bytes" in written[BAD_SCAN]["error"]
    assert all(line["scan_sha256"] for i, line in enumerate(written) if i != BAD_SCAN)
    # nothing lost or doubled: one worker died, its scans in flight went to another
    assert len(killed) == 1 and batch.pool.lost == 1 and batch.pool.retried >= 1
    assert sorted(batch.answered) == [0, 1, 2, 3] and batch.resumed == []
    assert batch.pool.started == 3               # 2 workers and the one that replaced the dead
    assert not journal_path(batch.args).exists()


def test_rerun_resumes_from_the_output_and_from_an_interrupted_journal(killed_run, inputs,
                                                                       reference, tmp_path):
    out, first, _, _ = killed_run
    folder, index, scans = inputs
    earlier = _lines(out / "lines.jsonl")
    # a finished run again: only the unreadable scan is tried again
    (tmp_path / "lines.jsonl").write_text((out / "lines.jsonl").read_text())
    again = DistributedBatch(_args(scans, tmp_path, "--index", str(index), "--ray",
                                   "--workers", "2"))
    assert again.run() == 2
    assert again.resumed == [0, 2, 3] and again.answered == [BAD_SCAN]
    _same_answers(tmp_path, reference)
    # an interrupted run: no output, a journal of scan 2 (its file changed since: a stale
    # sha256), scan 3 (answered under other options) and scan 0 (good), then a torn line
    (tmp_path / "lines.jsonl").unlink()
    (tmp_path / "poses.txt").unlink()
    stale = {**earlier[2], "scan_sha256": "0" * 64}
    other_options = {**earlier[3], "run_key": "another run"}
    journal = journal_path(again.args)
    journal.write_text("".join(json.dumps(line) + "\n" for line in (stale, other_options,
                                                                   earlier[0]))
                       + '{"index": 1, "regis')
    resumed = DistributedBatch(_args(scans, tmp_path, "--index", str(index), "--ray",
                                     "--workers", "2"))
    assert resumed.run() == 2
    assert resumed.resumed == [0] and sorted(resumed.answered) == [1, 2, 3]
    _same_answers(tmp_path, reference)
    assert not journal.exists()
    # another option that changes answers (the RANSAC seed) reuses nothing
    seeded = DistributedBatch(_args(scans[:1], tmp_path / "seeded", "--index", str(index),
                                    "--seed", "1", "--ray", "--workers", "1"))
    (tmp_path / "seeded").mkdir()
    (tmp_path / "seeded" / "lines.jsonl").write_text(json.dumps(earlier[0]) + "\n")
    assert seeded.run() == 0 and seeded.resumed == [] and seeded.answered == [0]


def test_ray_batch_with_a_map_cache_equals_the_single_process_one(cluster, inputs, tmp_path,
                                                                  capsys):
    folder, index, scans = inputs
    cache = tmp_path / "map.cache"
    good = [scans[0], scans[2]]
    (tmp_path / "ray").mkdir()
    argv = [str(MAP_FILE), *map(str, good), "--model", str(MODEL_DIR), "--map-cache", str(cache),
            "--poses", str(tmp_path / "ray" / "poses.txt"), "--ray", "--workers", "2"]
    assert cli.main(argv) == 0                  # the first worker builds the cache
    assert cache.is_file()
    single = _args(good, tmp_path, "--map-cache", str(cache))
    assert _single_process(single) == 0         # and the single process reuses it
    np.testing.assert_array_equal(_poses(tmp_path / "ray" / "poses.txt"),
                                  _poses(tmp_path / "poses.txt"))
    captured = capsys.readouterr()
    assert "2 of 2 scans registered, 0 not registered, 0 unreadable" in captured.out
    # --ray needs a map side every worker can open: one line, exit 2
    assert cli.main([str(MAP_FILE), str(scans[0]), "--ray"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "--ray needs --index IDX or --map-cache FILE" in error[0]


def test_index_on_ray_equals_the_single_machine_build(cluster, tmp_path):
    _require_shipped_files()
    single, distributed = tmp_path / "single.uppidx", tmp_path / "ray.uppidx"
    common = ["--model", str(MODEL_DIR), "--tile-size", "64", "--half-sizes", "50,100",
              "--no-progress"]
    built = subprocess.run([sys.executable, "-m", "uppnet_runtime.index_cli", str(MAP_FILE),
                            "--out", str(single), "--threads", "1", *common],
                           capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    on_ray = subprocess.run([sys.executable, "-m", "uppnet_runtime.index_cli", str(MAP_FILE),
                             "--out", str(distributed), *common, "--ray", cluster,
                             "--workers", "2"], capture_output=True, text=True, timeout=300)
    assert on_ray.returncode == 0, on_ray.stderr
    assert "ray: 2 workers, 0 workers lost" in on_ray.stderr
    arrays = sorted(path.name for path in single.glob("*.npy"))
    assert len(arrays) >= 20 and arrays == sorted(p.name for p in distributed.glob("*.npy"))
    for name in arrays:
        assert np.array_equal(np.load(single / name), np.load(distributed / name)), name
    meta = [json.loads((folder / INDEX_FILE).read_text()) for folder in (single, distributed)]
    for record in meta:
        record.pop("build_seconds"), record.pop("build_peak_rss_mb")    # measurements of the run
    assert meta[0] == meta[1] and meta[0]["tiles"] > 4


def test_an_unreachable_cluster_is_one_line_and_exit_2(inputs):
    folder, index, scans = inputs
    run = subprocess.run([sys.executable, "-m", "uppnet_runtime.cli", str(MAP_FILE),
                          str(scans[0]), "--index", str(index), "--ray", "127.0.0.1:1"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot reach the Ray cluster at 127.0.0.1:1" in lines[0]


def test_pool_gives_up_an_item_that_kills_its_workers_and_loses_nothing_else(cluster):
    from uppnet_runtime.ray_pool import MAX_ATTEMPTS, WorkerLost, WorkerPool

    class Fragile:                 # defined here, so Ray ships it by value
        def open(self):
            return {}

        def work(self, item):
            if item == 3:
                import os
                os._exit(1)        # the worker process dies mid-call
            return item * 10

    remote = ray.remote(Fragile).options(num_cpus=0)
    # spare replacements: on a loaded machine an actor may also fail to start; the rule under
    # test is the blame (3 deaths give the item up) and the bookkeeping (each item once)
    pool = WorkerPool(ray, lambda: remote.remote(), size=2, replacements=MAX_ATTEMPTS + 2)
    pool.start()
    try:
        results = list(pool.run([(item, (item,)) for item in range(8)], "work"))
    finally:
        pool.close()
    keys = [key for key, _ in results]
    assert sorted(keys) == list(range(8))                      # each item once
    assert dict(results)[3] == WorkerLost(MAX_ATTEMPTS)
    assert {key: value for key, value in results if key != 3} == \
        {item: item * 10 for item in range(8) if item != 3}
    assert pool.lost >= MAX_ATTEMPTS and pool.started == 2 + pool.lost   # each death replaced
