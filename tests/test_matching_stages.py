"""The NumPy matching stages without torch: super point matches, point matches, the cap,
RANSAC per candidate, the decision, and ``register_sides`` end to end with stand-in learned blocks
on a known transform."""

from __future__ import annotations

import numpy as np

from uppnet_runtime import metrics
from uppnet_runtime.config import MatchingConfig, ModelConfig
from uppnet_runtime.local_frame import LocalFrame
from uppnet_runtime.map_cache import MapCache
from uppnet_runtime.matches import Matches, MatchingCriteria, cap_matches
from uppnet_runtime.point_matching import _merge_duplicates, point_matches
from uppnet_runtime.pose import choose_candidate, estimate_candidate, registration_decision
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet_runtime.query import PreparedQuery
from uppnet_runtime.registration import register_sides, submap_matcher
from uppnet_runtime.rounds import LearnedRounds, RoundInputs
from uppnet_runtime.search import SearchPolicy, run_search
from uppnet_runtime.se3 import make_transform, rotation_about_z, transform_points
from uppnet_runtime.super_point_matching import super_point_matches
from uppnet_runtime.timing import Stopwatch


def test_super_point_matches_topk_threshold_and_structure():
    rng = np.random.default_rng(0)
    config = ModelConfig().replace(super_topk=2, super_threshold=0.05)
    query_super = rng.uniform(-40, 40, size=(30, 3))
    turn = make_transform(rotation_about_z(0.4), np.array([5.0, 1.0, 0.0]))
    map_super = np.concatenate([transform_points(turn, query_super), rng.uniform(-40, 40, (10, 3))])
    members = np.arange(map_super.shape[0])
    probabilities = np.full((40, 30), 1e-4)
    probabilities[np.arange(30), np.arange(30)] = 0.6          # true partners
    wrong = rng.permutation(30)[:8]
    probabilities[30 + np.arange(8), wrong] = 0.3             # outliers on 8 query points
    log_assignment = np.full((41, 31), -np.inf)
    log_assignment[:40, :30] = np.log(probabilities)
    plain = super_point_matches(log_assignment, members, map_super, query_super, config.matching,
                                use_structured=False)
    assert plain.count == 38
    structured = super_point_matches(log_assignment, members, map_super, query_super, config.matching)
    pairs = set(zip(structured.map_index.tolist(), structured.query_index.tolist()))
    assert {(i, i) for i in range(30)} <= pairs and len(pairs) < 38


def _ranked_partners(seed: int):
    """30 query super points, their map partners under one rigid transform and a log
    assignment in which partner i has probability 0.2 + 0.7 i / 29 (the best last):
    (config with top-1 candidates, log_assignment (31, 31), map_super, query_super)."""
    rng = np.random.default_rng(seed)
    config = ModelConfig().replace(super_topk=1, super_threshold=0.05)
    query_super = rng.uniform(-40, 40, size=(30, 3))
    turn = make_transform(rotation_about_z(0.4), np.array([5.0, 1.0, 0.0]))
    map_super = transform_points(turn, query_super)
    probabilities = np.full((30, 30), 1e-4)
    probabilities[np.arange(30), np.arange(30)] = np.linspace(0.2, 0.9, 30)   # true partners
    log_assignment = np.full((31, 31), -np.inf)
    log_assignment[:30, :30] = np.log(probabilities)
    return config, log_assignment, map_super, query_super


def test_super_point_cap_keeps_the_best_scores_after_structured_matching():
    config, log_assignment, map_super, query_super = _ranked_partners(2)
    members = np.arange(30)
    uncapped = super_point_matches(log_assignment, members, map_super, query_super,
                                   config.matching, criteria=MatchingCriteria(super_cap=0))
    assert uncapped.count == 30
    capped = super_point_matches(log_assignment, members, map_super, query_super,
                                 config.matching, criteria=MatchingCriteria(super_cap=8))
    np.testing.assert_array_equal(capped.query_index, np.arange(22, 30))   # the 8 best
    np.testing.assert_array_equal(capped.map_index, np.arange(22, 30))


def test_candidate_limit_is_the_smaller_of_the_model_limit_and_the_cap():
    assert MatchingCriteria().candidate_limit(4000) == 4000          # the shipped defaults
    assert MatchingCriteria().candidate_limit(4000, "super") == 4000
    assert MatchingCriteria(candidate_cap=2000).candidate_limit(4000) == 2000
    assert MatchingCriteria(candidate_cap=0).candidate_limit(4000) == 4000
    assert MatchingCriteria(candidate_cap=5000).candidate_limit(4000) == 4000
    assert MatchingCriteria(candidate_cap=300).candidate_limit(0) == 300
    assert MatchingCriteria(candidate_cap=0).candidate_limit(0) == 0
    levels = MatchingCriteria(candidate_cap=100, super_candidate_cap=300)
    assert levels.candidate_limit(4000) == 100 and levels.candidate_limit(4000, "super") == 300
    import pytest

    from uppnet_runtime.errors import UppnetError
    with pytest.raises(UppnetError, match="level must be"):
        levels.candidate_limit(4000, "patch")
    with pytest.raises(UppnetError, match="candidate_cap must be >= 0"):
        MatchingCriteria(candidate_cap=-1)
    with pytest.raises(UppnetError, match="super_candidate_cap must be >= 0"):
        MatchingCriteria(super_candidate_cap=-1)


def test_candidate_cap_keeps_the_most_probable_before_structured_matching():
    config, log_assignment, map_super, query_super = _ranked_partners(3)
    kept = super_point_matches(log_assignment, np.arange(30), map_super, query_super,
                               config.matching,
                               criteria=MatchingCriteria(super_candidate_cap=12, super_cap=0))
    # the 12 most probable partners went on, and all of them agree with one transform
    np.testing.assert_array_equal(kept.query_index, np.arange(18, 30))
    np.testing.assert_array_equal(kept.map_index, np.arange(18, 30))


def test_point_matches_merge_cap_and_ransac():
    rng = np.random.default_rng(1)
    config = ModelConfig().replace(point_topk=1, point_threshold=0.1, max_correspondences=50)
    query = rng.uniform(-20, 20, size=(60, 3))
    turn = make_transform(rotation_about_z(1.0), np.array([10.0, -4.0, 1.0]))
    map_points = transform_points(turn, query)
    # two patch pairs that both see points 0..9 (duplicates), padded slots at the end
    map_patches = np.array([np.r_[np.arange(10), [60, 60]], np.r_[np.arange(5, 15), [60, 60]]])
    query_patches = map_patches.copy()
    log_assignments = np.full((2, 13, 13), -np.inf)
    for pair in range(2):
        block = np.full((10, 10), np.log(0.01))
        np.fill_diagonal(block, np.log(0.9))
        log_assignments[pair, :10, :10] = block
    matches = point_matches(log_assignments, map_patches, query_patches, map_points, query, config.matching)
    np.testing.assert_array_equal(matches.map_index, np.arange(15))
    np.testing.assert_array_equal(matches.query_index, np.arange(15))
    capped = cap_matches(Matches(np.arange(5), np.arange(5), np.array([.1, .5, .2, .9, .3])), 2)
    np.testing.assert_array_equal(capped.map_index, [1, 3])
    candidate = estimate_candidate(0, matches, map_points, query, config.pose)
    assert candidate.ransac.inlier_count == 15
    assert metrics.rotation_error_deg(candidate.ransac.transformation[:3, :3], turn[:3, :3]) < 1e-6
    assert choose_candidate([]) == -1
    assert registration_decision(15, 1.0, config.pose)[0]
    registered, reason = registration_decision(5, 1.0, config.pose)
    assert not registered and "min_inliers" in reason




# --- register_sides end to end with stand-in blocks ------------------------------------------

class FrameBlocks:
    """Stand-in learned blocks whose features are point positions in the map frame: the map is
    prepared with ``frame`` = identity and the query with ``frame`` = the true transform, so every
    learned score is exact and only the NumPy stages (tiling, Sinkhorn, top-k, structured
    matching, RANSAC, the choice and the decision) decide the answer."""

    super_slack = 0.0
    point_slack = 0.0

    def __init__(self, score_scale: float):
        self.frame = np.eye(4)
        self.score_scale = score_scale
        self.attention_calls = 0
        self.query_attention_calls = 0

    def backbone(self, pyramid):
        moved = [transform_points(self.frame, level.astype(np.float64)).astype(np.float32)
                 for level in pyramid.points]
        return moved[0], moved[-1]

    def query_attention(self, query_features):
        self.query_attention_calls += 1
        return query_features

    def attention(self, query_features, submap_features, submap_mask):
        self.attention_calls += 1
        count = submap_features.shape[0]
        return np.repeat(query_features[None], count, axis=0), submap_features

    def proposal(self, query_tokens, submap_tokens, submap_mask):
        centres = (submap_tokens * submap_mask[..., None]).sum(1) / submap_mask.sum(1)[:, None]
        return np.linalg.norm(centres - query_tokens.mean(axis=1), axis=1)

    def _scores(self, a, b):
        return -np.square(a[:, :, None, :] - b[:, None, :, :]).sum(-1) / self.score_scale

    def super_matching(self, map_tokens, query_tokens, map_neighbor_features,
                       query_neighbor_features):
        return self._scores(map_tokens, query_tokens)

    def point_matching(self, map_patch_features, query_patch_features):
        return self._scores(map_patch_features, query_patch_features)


def _street_scene(rng: np.random.Generator) -> np.ndarray:
    """(N, 3) points of a 160 x 160 m ground with 60 random walls of 2-6 m height."""
    ground = np.c_[rng.uniform(0, 160, (20000, 2)), rng.normal(0, 0.05, 20000)]
    walls = []
    for _ in range(60):
        start, angle = rng.uniform(0, 160, 2), rng.uniform(0, np.pi)
        length, height = rng.uniform(5, 25), rng.uniform(2, 6)
        s, z = rng.uniform(0, length, 800), rng.uniform(0, height, 800)
        walls.append(np.c_[start[0] + s * np.cos(angle), start[1] + s * np.sin(angle), z])
    return np.concatenate([ground, *walls]).astype(np.float32)


def _known_place(blocks_class):
    """A street scene map and a half-density 22 m query cut from it at a known pose, prepared
    with stand-in blocks of ``blocks_class``: (config (submap_topk 2), blocks, map cloud, query
    cloud, T_true (4, 4) query -> map)."""
    rng = np.random.default_rng(7)
    map_points = _street_scene(rng)
    centre = np.array([70.0, 90.0, 0.0])
    near = np.linalg.norm(map_points[:, :2] - centre[:2], axis=1) < 22.0
    T_true = make_transform(rotation_about_z(2.1), centre + np.array([0.0, 0.0, 1.7]))
    query_points = transform_points(np.linalg.inv(T_true), map_points[near].astype(np.float64))
    query_points = query_points[rng.random(len(query_points)) < 0.5].astype(np.float32)
    config = ModelConfig().replace(submap_topk=2)
    blocks = blocks_class(score_scale=config.geometry.voxel ** 2)
    map_cloud = prepare_cloud(map_points, config, blocks.backbone)
    blocks.frame = T_true
    return config, blocks, map_cloud, prepare_cloud(query_points, config, blocks.backbone), T_true


def test_register_sides_recovers_a_known_transform_with_stand_in_blocks():
    config, blocks, map_cloud, query_cloud, T_true = _known_place(FrameBlocks)
    stopwatch = Stopwatch()
    pair = register_sides(blocks, map_cloud, query_cloud, config, stopwatch=stopwatch)

    assert pair.proposal.submaps.num_submaps > 4
    assert blocks.attention_calls == pair.proposal.submaps.num_submaps
    assert blocks.query_attention_calls == 1          # the query's half once per query
    assert pair.proposed.shape == (2,) and len(pair.candidates) == 2
    assert pair.meets_minimums, pair.minimums_reason
    assert pair.chosen.ransac.inlier_count >= 100
    estimate = pair.chosen.ransac.transformation
    assert metrics.rotation_error_deg(estimate[:3, :3], T_true[:3, :3]) < 0.5
    # voxel centroids of the two clouds differ by up to half a voxel: 0.4 m bounds it
    assert metrics.translation_error(estimate[:3, 3], T_true[:3, 3]) < 0.4
    assert set(stopwatch.timings) == {"submaps", "attention", "proposal", "super_matching",
                                      "point_matching", "ransac"}


def test_register_sides_refuses_topk_zero_before_any_attention():
    rng = np.random.default_rng(8)
    points = _street_scene(rng)[:6000]
    config = ModelConfig()
    blocks = FrameBlocks(score_scale=1.0)
    cloud = prepare_cloud(points, config, blocks.backbone)
    import pytest

    from uppnet_runtime.errors import UppnetError
    with pytest.raises(UppnetError, match="topk must be >= 1"):
        register_sides(blocks, cloud, cloud, config, SearchPolicy(topk=0))
    assert blocks.attention_calls == 0


class ReversedProposalBlocks(FrameBlocks):
    """FrameBlocks whose proposal ranks the submaps worst first: the true place comes last."""

    def proposal(self, query_tokens, submap_tokens, submap_mask):
        return -super().proposal(query_tokens, submap_tokens, submap_mask)


def test_search_rounds_plan():
    three = MatchingConfig(submap_topk=3)
    assert SearchPolicy().round_ends(20, three) == [1, 4, 7, 9]
    assert SearchPolicy(first=None).round_ends(20, three) == [3, 6, 9]
    assert SearchPolicy(first=2, step=4, max_submaps=9).round_ends(20, three) == [2, 6, 9]
    assert SearchPolicy(first=None, max_submaps=12).round_ends(4, three) == [3, 4]
    assert SearchPolicy(first=5).round_ends(2, three) == [2]
    assert SearchPolicy(topk=2).round_ends(20, three) == [2]             # the fixed mode
    assert SearchPolicy(use_submaps=False).round_ends(1, three) == [1]   # the whole map


def _learned_rounds(blocks, map_cloud, query_cloud, config, policy):
    """The runtime's learned rounds (uncalibrated decision, no ICP) over stand-in blocks."""
    map_cache = MapCache(cloud=map_cloud, normals=np.zeros((0, 3), np.float32),
                         model_fingerprint="", points_sha256="", voxel=config.geometry.voxel)
    query = PreparedQuery(frame=LocalFrame(), local=query_cloud.points.astype(np.float64),
                          cloud=query_cloud, rays=None, sensor_xy=np.zeros(2))
    inputs = RoundInputs(blocks=blocks, config=config, criteria=MatchingCriteria(),
                         map_cache=map_cache, query=query, frames=(LocalFrame(), LocalFrame()),
                         refiner=None, calibration=None, min_confidence=None, places=None,
                         policy=policy, stopwatch=Stopwatch())
    matcher, ends = submap_matcher(blocks, map_cloud, query_cloud, config, policy)
    return LearnedRounds(inputs, matcher, ends), ends


def test_adaptive_search_goes_on_until_the_answer_is_registered():
    config, blocks, map_cloud, query_cloud, T_true = _known_place(ReversedProposalBlocks)

    def right(transformation) -> bool:
        """The right place by the KITTI bounds (RE < 5 deg, TE < 2 m): the first registered
        round's winner holds a part of the place only."""
        return metrics.rotation_error_deg(transformation[:3, :3], T_true[:3, :3]) < 5.0 and \
            metrics.translation_error(transformation[:3, 3], T_true[:3, 3]) < 2.0

    fixed = register_sides(blocks, map_cloud, query_cloud, config)
    assert len(fixed.candidates) == 2 and not right(fixed.chosen.ransac.transformation)

    policy = SearchPolicy(step=2, max_submaps=64)
    learned, plan = _learned_rounds(blocks, map_cloud, query_cloud, config, policy)
    rounds, best = run_search(policy, learned, ())
    count = rounds[-1].pair.submaps.num_submaps
    assert [r.tried for r in rounds] == plan[:len(rounds)] and len(rounds) > 2
    assert best == len(rounds) - 1 and rounds[best].registered, rounds[best].reason
    assert right(rounds[best].transformation) and rounds[best].tried < count
    assert not any(r.registered for r in rounds[:-1])
    # exhaustive: every round decided, the whole budget matched, the same winner
    exhaustive = policy.replace(stop_when_registered=False)
    learned, plan = _learned_rounds(blocks, map_cloud, query_cloud, config, exhaustive)
    rounds, best = run_search(exhaustive, learned, ())
    assert [r.tried for r in rounds] == plan and plan[-1] == count
    assert right(rounds[best].transformation)


def test_cap_keeps_the_first_of_a_stable_sort_by_score_ties_included():
    """``cap_matches`` without a sort: the ``limit`` highest scores, the earliest of the ties at
    the cut, in their original order, as the first ``limit`` of a stable descending sort."""
    rng = np.random.default_rng(3)
    scores = rng.choice([0.1, 0.2, 0.25, 0.5, 0.9], size=400)        # many ties at every cut
    matches = Matches(np.arange(400), np.arange(400)[::-1].copy(), scores)
    for limit in (1, 7, 80, 150, 399):
        expected = np.sort(np.argsort(-scores, kind="stable")[:limit])
        capped = cap_matches(matches, limit)
        np.testing.assert_array_equal(capped.map_index, expected)
        np.testing.assert_array_equal(capped.query_index, 399 - expected)
        np.testing.assert_array_equal(capped.scores, scores[expected])
    assert cap_matches(matches, 0).count == 400 and cap_matches(matches, 500).count == 400


def test_merge_duplicates_keeps_the_best_score_per_pair_in_key_order():
    rng = np.random.default_rng(4)
    map_index = rng.integers(0, 30, size=2000)
    query_index = rng.integers(0, 40, size=2000)
    scores = rng.random(2000)
    merged = _merge_duplicates(map_index, query_index, scores)
    best: dict[tuple[int, int], float] = {}
    for m, q, s in zip(map_index, query_index, scores):
        best[(int(m), int(q))] = max(best.get((int(m), int(q)), -1.0), float(s))
    keys = sorted(best)
    np.testing.assert_array_equal(merged.map_index, [m for m, _ in keys])
    np.testing.assert_array_equal(merged.query_index, [q for _, q in keys])
    np.testing.assert_array_equal(merged.scores, [best[k] for k in keys])
