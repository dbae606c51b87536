"""The UPPNet model: shapes and masks, gradients, the torch Sinkhorn twin, submap tiling, and an
overfit-then-register run on one simulated pair (the NumPy matching stages are tested torch-free
in tests/test_matching_stages.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uppnet.data import synthetic_pair
from uppnet.kpconv import KPConv
from uppnet.model import UPPNet
from uppnet.pipeline import register_reference
from uppnet.sample import make_sample, select_step_submaps
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet.train_config import SupervisionConfig
from uppnet.sinkhorn import log_sinkhorn as torch_log_sinkhorn
from uppnet_runtime import metrics
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.se3 import invert_transform, make_transform, rotation_about_z, transform_points
from uppnet_runtime.sinkhorn import log_sinkhorn as numpy_log_sinkhorn
from uppnet_runtime.submaps import query_half_size, tile_submaps

# A narrow network so the tests stay fast; the structure is the default one.
SMALL = ModelConfig().replace(encoder_dims=(16, 32, 64), super_dim=64, descriptor_dim=64,
                              point_dim=32, sinkhorn_iters=50)
SUPERVISION = SupervisionConfig(train_point_patches=32)


@pytest.fixture(scope="module")
def pair():
    """A small simulated pair with the query turned by 50 degrees about z and shifted."""
    map_points, query_points, T = synthetic_pair(seed=0, range_=20, hop=10)
    turn = make_transform(rotation_about_z(np.deg2rad(50.0)), np.array([3.0, -2.0, 0.0]))
    query_points = transform_points(turn, query_points).astype(np.float32)
    return map_points, query_points, T @ invert_transform(turn)


def _crop(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    return points[np.linalg.norm(points[:, :2] - centre[:2], axis=1) < radius]


# --- torch Sinkhorn twin --------------------------------------------------------------------

@pytest.mark.parametrize("dtype,scale", [(np.float64, 20.0), (np.float32, 3.0)])
def test_torch_sinkhorn_matches_runtime(dtype, scale):
    rng = np.random.default_rng(3)
    scores = (rng.normal(size=(4, 9, 6)) * scale).astype(dtype)
    row_mask = rng.random((4, 9)) > 0.3
    col_mask = rng.random((4, 6)) > 0.3
    row_mask[3] = False  # a batch element without valid rows
    expected = numpy_log_sinkhorn(scores, 0.7, 100, row_mask, col_mask)
    got = torch_log_sinkhorn(torch.from_numpy(scores), 0.7, 100, torch.from_numpy(row_mask),
                             torch.from_numpy(col_mask)).numpy()
    finite = np.isfinite(expected)
    np.testing.assert_array_equal(np.isfinite(got), finite)
    assert np.abs(got[finite] - expected[finite]).max() < 1e-5
    # truncated backpropagation leaves the values unchanged
    truncated = torch_log_sinkhorn(torch.from_numpy(scores), torch.tensor(0.7, dtype=torch.float64),
                                   100, torch.from_numpy(row_mask), torch.from_numpy(col_mask),
                                   grad_iterations=5).numpy()
    assert np.abs(truncated[finite] - got[finite]).max() < 1e-6
    # without masks, a column of exp(result) sums to one (exact after the last column step)
    plain = torch_log_sinkhorn(torch.from_numpy(scores), 0.7, 100).numpy()
    np.testing.assert_allclose(np.exp(plain[:, :, :-1]).sum(axis=1), 1.0, atol=1e-4)


# --- KPConv ------------------------------------------------------------------------------

def test_kpconv_shadow_neighbours_contribute_nothing():
    torch.manual_seed(0)
    conv = KPConv(4, 8, radius=2.5, sigma=1.0, num_kernel_points=15)
    support = torch.randn(20, 3)
    features = torch.randn(20, 4)
    queries = support[:5]
    neighbors = torch.tensor([[0, 1, 2, 20, 20], [3, 4, 20, 20, 20], [5, 6, 7, 8, 9],
                              [10, 20, 20, 20, 20], [11, 12, 13, 14, 15]])
    out = conv(features, queries, support, neighbors)
    assert out.shape == (5, 8)
    trimmed = conv(features, queries[:2], support, neighbors[:2, :3])
    # the padded slots change neither the sum nor the neighbour count of the first two rows
    torch.testing.assert_close(out[:2], trimmed, rtol=1e-5, atol=1e-6)
    radii = torch.linalg.vector_norm(conv.kernel_points, dim=1)
    assert radii[0] == 0 and abs(float(radii.max()) - 1.5) < 1e-5


# --- shapes and masks on two pair sizes -----------------------------------------------------

@pytest.mark.parametrize("crop_radius", [30.0, None])
def test_sample_and_model_shapes(pair, crop_radius):
    map_points, query_points, T = pair
    if crop_radius is not None:
        query_points = _crop(query_points, np.zeros(3), crop_radius)
    sample = make_sample(map_points, query_points, T, SMALL, SUPERVISION, rng=np.random.default_rng(0))
    num_map = [p.shape[0] for p in sample.map_points]
    num_query = [p.shape[0] for p in sample.query_points]
    M, Q = num_map[-1], num_query[-1]
    S, K = sample.submap_members.shape
    P = SMALL.geometry.patch_size
    # train_submaps = 0: every submap of the query's tiling, the best first
    tiling = _tiling(map_points, query_points, SMALL)
    assert S == tiling.num_submaps <= SUPERVISION.max_train_submaps
    np.testing.assert_array_equal(np.sort(sample.submap_indices), np.arange(tiling.num_submaps))
    np.testing.assert_array_equal(sample.submap_mask, sample.submap_members < M)
    assert sample.submap_mask[:, 0].all() and sample.submap_mask.sum(axis=1).max() == K
    assert sample.map_patches.shape == (M, P) and sample.query_patches.shape == (Q, P)
    assert sample.submap_labels.shape == (S + 1, 2)
    # row 0 is the best submap of the step
    assert sample.submap_labels[0, 0] == sample.submap_labels[:S, 0].max() > 0
    assert sample.super_labels.shape == (K + 1, Q + 1)
    padded_rows = ~sample.submap_mask[0]
    assert np.all(sample.super_labels[:K][padded_rows] == 0)
    B = sample.patch_pairs.shape[0]
    assert 0 < B <= SUPERVISION.train_point_patches
    assert sample.point_labels.shape == (B, P + 1, P + 1)
    # every real row of a point label matrix has a positive or the slack entry
    row_valid = sample.map_patch_mask[sample.patch_pairs[:, 0]]
    row_sums = sample.point_labels[:, :P, :].sum(axis=2)
    assert np.all(row_sums[row_valid] >= 1) and np.all(row_sums[~row_valid] == 0)
    # the pairs are real overlaps: their patches hold at least one positive point pair
    assert sample.point_labels[:, :P, :P].sum() > 0

    torch.manual_seed(0)
    model = UPPNet(SMALL)
    ts = sample.to_torch()
    with torch.no_grad():
        point_features, super_features = model.extract(ts.map_points, ts.map_neighbors,
                                                       ts.map_pools, ts.map_upsamples)
        assert point_features.shape == (num_map[0], SMALL.network.point_dim)
        assert super_features.shape == (M, SMALL.network.super_dim)
        _, query_super = model.extract(ts.query_points, ts.query_neighbors, ts.query_pools,
                                       ts.query_upsamples)
        submap_features = model.submap_features(super_features, ts.submap_members)
        query_tokens, submap_tokens = model.attention(query_super, submap_features, ts.submap_mask)
        assert query_tokens.shape == (S, Q, SMALL.network.super_dim)
        assert submap_tokens.shape == (S, K, SMALL.network.super_dim)
        # the runtime's two halves (query once, then the submaps) are the same computation
        halves = model.attention.attend_submaps(model.attention.attend_query(query_super),
                                                submap_features, ts.submap_mask)
        assert torch.equal(halves[0], query_tokens) and torch.equal(halves[1], submap_tokens)
        # padded submap slots do not reach the real tokens
        scrambled = torch.where(ts.submap_mask[:, :, None], submap_features,
                                torch.randn_like(submap_features) * 10)
        query_again, submap_again = model.attention(query_super, scrambled, ts.submap_mask)
        torch.testing.assert_close(query_again, query_tokens, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(submap_again[ts.submap_mask], submap_tokens[ts.submap_mask],
                                   rtol=1e-4, atol=1e-4)
        # the unpadded per-submap attention of training gives the same real tokens
        query_each, submap_each = model.attention_per_submap(query_super, submap_features,
                                                             ts.submap_mask)
        torch.testing.assert_close(query_each, query_tokens, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(submap_each[ts.submap_mask], submap_tokens[ts.submap_mask],
                                   rtol=1e-4, atol=1e-4)
        distances = model.proposal(query_tokens, submap_tokens, ts.submap_mask)
        assert distances.shape == (S,)
        assert torch.all(distances >= 0) and torch.all(distances <= 2 ** 0.5 + 1e-5)
        losses = model.training_losses(ts, SUPERVISION)
    for value in losses.as_floats().values():
        assert np.isfinite(value) and value > 0


def _tiling(map_points, query_points, config):
    """The submap tiling inference makes for this pair (``tile_for_query``'s arguments)."""
    map_cloud, query_cloud = prepare_cloud(map_points, config), prepare_cloud(query_points, config)
    return tile_submaps(map_cloud.super_points, query_cloud.points,
                        overlap=config.matching.submap_overlap,
                        extent_quantile=config.matching.submap_extent_quantile)


def test_all_submaps_labels_cover_the_tiling_and_the_cap_keeps_the_hardest(pair):
    map_points, query_points, T = pair
    query_points = _crop(query_points, np.zeros(3), 30.0)  # a small query: a fine tiling
    tiling = _tiling(map_points, query_points, SMALL)
    S = tiling.num_submaps
    assert S > 6
    full = make_sample(map_points, query_points, T, SMALL, SUPERVISION, rng=np.random.default_rng(0))
    assert full.submap_labels.shape == (S + 1, 2) and full.submap_members.shape[0] == S
    overlap = np.empty(S)
    overlap[full.submap_indices] = full.submap_labels[:S, 0]
    # capped at 5: the best, round(0.5 * 4) = 2 hardest negatives, 2 random others, all distinct
    capped_config = SupervisionConfig(train_point_patches=32, max_train_submaps=5,
                                      hard_negative_fraction=0.5)
    capped = make_sample(map_points, query_points, T, SMALL, capped_config, rng=np.random.default_rng(0))
    chosen = capped.submap_indices
    assert chosen.shape == (5,) and np.unique(chosen).size == 5
    assert chosen[0] == int(np.argmax(overlap))
    ranked = np.argsort(-overlap, kind="stable")
    np.testing.assert_array_equal(chosen[1:3], ranked[1:3])
    assert not set(chosen[3:].tolist()) & set(ranked[:3].tolist())
    np.testing.assert_allclose(capped.submap_labels[:5, 0], overlap[chosen].astype(np.float32))
    # the slack row is the same whatever the selection
    np.testing.assert_allclose(capped.submap_labels[5], full.submap_labels[S])


def test_select_step_submaps_counts_and_order():
    overlap = np.array([0.1, 0.5, 0.0, 0.3, 0.45, 0.2, 0.05, 0.0])
    rng = np.random.default_rng(0)
    every = select_step_submaps(overlap, SupervisionConfig(), rng)
    np.testing.assert_array_equal(every, [1, 0, 2, 3, 4, 5, 6, 7])
    three = select_step_submaps(overlap, SupervisionConfig(train_submaps=3, hard_negative_fraction=1.0), rng)
    np.testing.assert_array_equal(three, [1, 4, 3])
    random_only = select_step_submaps(overlap, SupervisionConfig(max_train_submaps=4,
                                                                 hard_negative_fraction=0.0), rng)
    assert random_only[0] == 1 and np.unique(random_only).size == 4
    assert SupervisionConfig(train_submaps=0, max_train_submaps=0).step_submap_count(100) == 100
    assert SupervisionConfig(train_submaps=0, max_train_submaps=48).step_submap_count(100) == 48
    assert SupervisionConfig(train_submaps=3, max_train_submaps=48).step_submap_count(2) == 2


def test_gradients_reach_every_parameter(pair):
    map_points, query_points, T = pair
    sample = make_sample(map_points, query_points, T, SMALL, SUPERVISION, rng=np.random.default_rng(1)).to_torch()
    torch.manual_seed(0)
    model = UPPNet(SMALL)
    losses = model.training_losses(sample, SUPERVISION)
    losses.total.backward()
    torch.testing.assert_close(losses.total, losses.submap + losses.super_point + losses.point)
    missing = [name for name, parameter in model.named_parameters()
               if parameter.grad is None or not torch.isfinite(parameter.grad).all()
               or float(parameter.grad.abs().max()) == 0.0]
    assert missing == []


# --- submap tiling -----------------------------------------------------------------------

def test_tile_submaps_grid_and_members():
    xs, ys = np.meshgrid(np.arange(0.0, 101.0), np.arange(0.0, 11.0), indexing="ij")
    map_super = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)   # 101 x 11 grid
    query = np.array([[20.0, 0, 1], [-20, 0, 1], [0, 20, 1], [0, -20, 1], [5, 5, 0]])
    assert query_half_size(query) == pytest.approx(20.0)
    submaps = tile_submaps(map_super, query, overlap=0.5)
    assert submaps.half_size == pytest.approx(20.0)
    # x: (100 - 40) / 20 + 1 = 4 centres at 20, 40, 60, 80; y: one centre at 5
    np.testing.assert_allclose(submaps.centers, [[20, 5], [40, 5], [60, 5], [80, 5]])
    np.testing.assert_array_equal(submaps.counts, [41 * 11] * 4)
    first = submaps.members[0][submaps.mask[0]]
    np.testing.assert_array_equal(np.unique(map_super[first, 0]), np.arange(0.0, 41.0))
    shared = np.intersect1d(first, submaps.members[1][submaps.mask[1]]).size
    assert shared / first.size == pytest.approx(21 / 41)   # about half
    # the padding of a smaller map: empty submaps are dropped, padding = M
    sparse = map_super[map_super[:, 0] < 30]
    tiles = tile_submaps(sparse, query, overlap=0.5)
    assert tiles.num_submaps == 1 and tiles.counts[0] == sparse.shape[0]
    assert np.all(tiles.members[~tiles.mask] == sparse.shape[0])


# --- overfit one pair, then register it with the reference pipeline -------------------------

@pytest.mark.slow
def test_overfit_then_register(pair):
    map_points, query_points, T = pair
    sample = make_sample(map_points, query_points, T, SMALL, SUPERVISION, rng=np.random.default_rng(0)).to_torch()
    torch.manual_seed(0)
    model = UPPNet(SMALL)
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-3)
    first = None
    for _ in range(100):
        losses = model.training_losses(sample, SUPERVISION)
        optimizer.zero_grad()
        losses.total.backward()
        optimizer.step()
        first = float(losses.total.detach()) if first is None else first
    last = float(model.training_losses(sample, SUPERVISION).total.detach())
    assert last < 0.5 * first
    # inference sees only the two clouds
    result = register_reference(model, map_points, query_points, SMALL, seed=0)
    assert result.registered, result.reason
    rotation_error = metrics.rotation_error_deg(result.transformation[:3, :3], T[:3, :3])
    translation_error = metrics.translation_error(result.transformation[:3, 3], T[:3, 3])
    assert rotation_error < 5.0 and translation_error < 2.0
    src, dst = result.correspondences
    assert src.shape == dst.shape == (result.num_correspondences, 3)
    assert metrics.inlier_ratio(src, dst, T) > 0.05
    assert set(result.to_json_dict()) >= {"transformation", "registered", "timings", "inlier_ratio"}
