"""The runtime switches behind the ablation rows: structured matching by count
(``MatchingCriteria.structured_mode``) and the candidates per query element (``Registrar(...,
matching={"super_topk": k, "point_topk": k})``), and the bench methods built on them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import uppnet_runtime.matches as matches_module
import uppnet_runtime.point_matching as point_module
import uppnet_runtime.super_point_matching as super_module
from uppnet_runtime.correspondences import structured_filter
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud
from uppnet_runtime.matches import Matches, MatchingCriteria, structured_matches
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.settings import RuntimeConfig

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "uppnet-default"
EXAMPLES = REPO / "examples"


def test_structured_matches_follow_the_mode():
    rng = np.random.default_rng(3)
    points = rng.uniform(0.0, 40.0, size=(60, 3))
    moved = points + np.array([2.0, -1.0, 0.5])
    moved[40:] = rng.uniform(0.0, 40.0, size=(20, 3))  # a third are outliers
    candidates = Matches(np.arange(60), np.arange(60), np.ones(60))
    for mode in ("coherence", "count"):
        kept = structured_matches(candidates, moved, points, 1.0, mode=mode)
        expected = np.flatnonzero(structured_filter(points, moved, 1.0, mode=mode))
        assert kept.map_index.tolist() == expected.tolist()
        assert set(range(40)) <= set(kept.map_index.tolist())
    with pytest.raises(UppnetError, match="structured_mode"):
        MatchingCriteria(structured_mode="votes")


def test_registrar_matching_overrides_change_only_what_they_name():
    plain = Registrar(MODEL, threads=1)
    changed = Registrar(MODEL, threads=1, matching={"super_topk": 4, "point_topk": 4})
    assert (changed.config.matching.super_topk, changed.config.matching.point_topk) == (4, 4)
    assert plain.config.matching.super_topk == 16 and changed.manifest.config == plain.config
    assert changed.config.replace(super_topk=16, point_topk=16) == plain.config
    with pytest.raises(UppnetError, match="unknown matching fields"):
        Registrar(MODEL, threads=1, matching={"voxel": 2.0})


def test_switches_reach_the_matching_stages(monkeypatch):
    modes, ks, workers = [], [], []

    def recording_filter(src, dst, tau, mode="coherence", criteria=None):
        modes.append(mode)
        workers.append(criteria.workers)
        return structured_filter(src, dst, tau, mode=mode, criteria=criteria)

    def recording_topk(original):
        def wrapped(scores, k, threshold):
            ks.append(k)
            return original(scores, k, threshold)
        return wrapped

    monkeypatch.setattr(matches_module, "structured_filter", recording_filter)
    monkeypatch.setattr(super_module, "topk_candidates", recording_topk(super_module.topk_candidates))
    monkeypatch.setattr(point_module, "topk_candidates", recording_topk(point_module.topk_candidates))
    registrar = Registrar(MODEL, RuntimeConfig(matching=MatchingCriteria(structured_mode="count")),
                          threads=2, matching={"super_topk": 4, "point_topk": 4})
    result = registrar.register(read_point_cloud(EXAMPLES / "map.ply"),
                                read_point_cloud(EXAMPLES / "scan.bin"), seed=0)
    assert modes and set(modes) == {"count"}
    assert set(workers) == {2}  # the Registrar's threads
    assert ks and set(ks) == {4}
    assert result.inlier_count > 0


def test_bench_rows_of_the_ablations():
    from uppnet.bench.methods import MethodSources, build_method

    sources = MethodSources(model_dir=MODEL, proposal_recall=False)
    count = build_method("uppnet_onnx_count", sources)
    assert count.params["structured_mode"] == "count" and count.params["super_topk"] == 16
    assert count.registrar.criteria.structured_mode == "count"
    for k in (1, 4, 32):
        method = build_method(f"uppnet_onnx_k{k}", sources)
        assert (method.params["super_topk"], method.params["point_topk"]) == (k, k)
        assert method.registrar.criteria.structured_mode == "coherence"
    assert build_method("uppnet_onnx", sources).params["point_topk"] == 16
