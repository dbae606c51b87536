"""Submap proposal with NumPy stand-ins for the learned blocks: per-submap attention calls,
padding, and the whole-map ablation tiling."""

from __future__ import annotations

import numpy as np

from uppnet_runtime.prepared_cloud import gather_padded
import pytest

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.submap_proposal import SubmapAttention, attention_per_submap, ranked_proposal
from uppnet_runtime.submaps import tile_submaps, whole_map_submap


class RecordingSteps:
    """Attention stand-in: query tokens = query features + the submap's mean feature, submap
    tokens = features x 2, the query's first half adds 1; records the shapes and masks it was
    called with."""

    super_slack = 1.0
    point_slack = 1.0

    def __init__(self) -> None:
        self.calls: list[tuple[tuple[int, ...], bool]] = []
        self.query_calls = 0

    def query_attention(self, query_features):
        self.query_calls += 1
        return query_features + 1.0

    def attention(self, query_features, submap_features, submap_mask):
        self.calls.append((submap_features.shape, bool(submap_mask.all())))
        mean = submap_features.sum(axis=1, keepdims=True) / submap_mask.sum(axis=1)[:, None, None]
        return query_features[None] + mean, 2.0 * submap_features


def test_attention_per_submap_sees_only_real_members_and_pads_with_zeros():
    rng = np.random.default_rng(0)
    xs, ys = np.meshgrid(np.arange(0.0, 60.0, 2.0), np.arange(0.0, 14.0, 2.0), indexing="ij")
    map_super = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    map_super = map_super[rng.random(len(map_super)) > 0.3]            # uneven submap sizes
    query = np.array([[10.0, 0, 0], [-10, 0, 0], [0, 10, 0], [0, -10, 0]])
    submaps = tile_submaps(map_super, query, overlap=0.5)
    assert submaps.num_submaps > 1 and len(set(submaps.counts.tolist())) > 1
    features = rng.normal(size=(len(map_super), 4)).astype(np.float32)
    query_features = rng.normal(size=(3, 4)).astype(np.float32)

    steps = RecordingSteps()
    query_tokens, submap_tokens = attention_per_submap(steps, query_features, features, submaps)
    assert [shape for shape, _ in steps.calls] == [(1, int(c), 4) for c in submaps.counts]
    assert all(unpadded for _, unpadded in steps.calls)
    assert steps.query_calls == 1
    assert query_tokens.shape == (submaps.num_submaps, 3, 4)
    assert submap_tokens.shape == (submaps.num_submaps, submaps.max_members, 4)
    gathered = gather_padded(features, submaps.members)
    np.testing.assert_array_equal(submap_tokens, 2.0 * gathered)       # zeros at the padding
    for submap, count in enumerate(submaps.counts):
        expected = query_features + 1.0 + gathered[submap, :count].mean(axis=0)
        np.testing.assert_allclose(query_tokens[submap], expected, rtol=1e-6)


def test_attention_on_demand_computes_each_submap_once_with_the_full_values():
    rng = np.random.default_rng(1)
    xs, ys = np.meshgrid(np.arange(0.0, 60.0, 2.0), np.arange(0.0, 14.0, 2.0), indexing="ij")
    map_super = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    query = np.array([[10.0, 0, 0], [-10, 0, 0], [0, 10, 0], [0, -10, 0]])
    submaps = tile_submaps(map_super, query, overlap=0.5)
    features = rng.normal(size=(len(map_super), 4)).astype(np.float32)
    query_features = rng.normal(size=(3, 4)).astype(np.float32)
    full_query, full_submap = attention_per_submap(RecordingSteps(), query_features, features,
                                                   submaps)
    steps = RecordingSteps()
    lazy = SubmapAttention(steps, query_features, features, submaps)
    lazy.attend([2, 0])
    lazy.attend([0, 1])                                     # 0 is not attended again
    assert len(steps.calls) == 3 and steps.query_calls == 1
    np.testing.assert_array_equal(lazy.done, np.arange(submaps.num_submaps) < 3)
    np.testing.assert_array_equal(lazy.query_tokens[:3], full_query[:3])
    np.testing.assert_array_equal(lazy.submap_tokens[:3], full_submap[:3])
    assert not lazy.query_tokens[3:].any() and not lazy.submap_tokens[3:].any()


def test_ranked_proposal_orders_by_rank_with_ties_by_index():
    submaps = tile_submaps(np.array([[float(x), 0.0, 0.0] for x in range(0, 60, 2)]),
                           np.array([[5.0, 0, 0], [-5, 0, 0]]), overlap=0.5)
    ranks = np.arange(submaps.num_submaps, dtype=np.float64)[::-1].copy()
    ranks[0] = ranks[1]                                     # a tie: submap 0 before 1
    proposal = ranked_proposal(submaps, ranks, 3)
    expected = np.argsort(ranks, kind="stable")[:3]
    np.testing.assert_array_equal(proposal.proposed, expected)
    assert proposal.proposed[0] == submaps.num_submaps - 1
    with pytest.raises(UppnetError, match="ranks for"):
        ranked_proposal(submaps, ranks[:-1], 3)


def test_whole_map_submap_holds_every_super_point():
    submaps = whole_map_submap(5)
    np.testing.assert_array_equal(submaps.members, [[0, 1, 2, 3, 4]])
    assert submaps.mask.all() and submaps.num_submaps == 1 and submaps.half_size == float("inf")


def _tiling_by_the_full_test(super_points, half_size, overlap):
    """The tiling by the (S, M) test of every super point against every centre."""
    from uppnet_runtime.submaps import _grid_centres, _grid_lines

    xy = super_points[:, :2].astype(np.float64)
    centers = _grid_centres(_grid_lines(xy, half_size, overlap))
    inside = np.max(np.abs(xy[None] - centers[:, None]), axis=2) <= half_size
    keep = inside.any(axis=1)
    members = [np.flatnonzero(row) for row in inside[keep]]
    return centers[keep], members


@pytest.mark.parametrize("overlap", [0.0, 0.3, 0.5, 0.75])
def test_tiling_equals_the_full_point_by_centre_test(overlap):
    """``tile_submaps`` finds each super point's submaps along the two axes' grid lines: the
    same centres and members as testing every point against every centre, also for points on
    the grid lines and squares' edges (integer coordinates, whole half-sizes)."""
    rng = np.random.default_rng(int(overlap * 100))
    for trial in range(25):
        scale = rng.uniform(2.0, 300.0)
        super_points = rng.uniform(-scale, scale, (int(rng.integers(1, 2500)), 3))
        query = rng.uniform(-1.0, 1.0, (40, 3)) * rng.uniform(scale / 10.0, scale)  # S <= ~2000
        if trial % 3 == 0:
            super_points[:, :2] = np.round(super_points[:, :2])
            half = float(np.ceil(scale / 8.0))
            query = np.array([[-half, 0.0, 0.0], [half, 0.0, 0.0]])      # a whole v
        tiling = tile_submaps(super_points, query, overlap=overlap)
        centers, members = _tiling_by_the_full_test(super_points, tiling.half_size, overlap)
        np.testing.assert_array_equal(tiling.centers, centers)
        assert tiling.num_submaps == len(members)
        for row, expected in enumerate(members):
            np.testing.assert_array_equal(tiling.members[row][tiling.mask[row]], expected)
            assert np.all(tiling.members[row][~tiling.mask[row]] == super_points.shape[0])
