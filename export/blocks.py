"""The learned blocks of UPPNet that are exported, one ONNX graph each, with real example inputs.

Blocks (L = config.geometry.num_levels; n_l: points of level l, q: query super points, s: submaps,
k: largest submap, b: batch of matched pairs, P = patch_size):

    encoder_0        features (n0, input_dim), points (n0, 3), neighbors (n0, K_0)
                     -> features (n0, C_0)
    encoder_l, l>0   features (n{l-1}, C_{l-1}), points (n_l, 3), support_points (n{l-1}, 3),
                     pools (n_l, P_{l-1}), neighbors (n_l, K_l) -> features (n_l, C_l)
    super_head       features (n{L-1}, C_{L-1}) -> super_features (n{L-1}, super_dim)
    decoder_l        coarse_features (n{l+1}, C'), skip_features (n_l, C_l), upsample (n_l,)
                     -> features (n_l, C_l, or point_dim for l = 0)
    query_attention  query_features (q, C) -> attended_query (q, C): the query's first
                     self-attention, once per query
    attention        attended_query (q, C), submap_features (s, k, C), submap_mask (s, k) bool
                     -> query_tokens (s, q, C), submap_tokens (s, k, C)
    proposal         query_tokens, submap_tokens, submap_mask -> distances (s,)
    super_matching   map_tokens (b, k, C), query_tokens (b, q, C), map_neighbor_features
                     (b, k, c), query_neighbor_features (b, q, c) -> scores (b, k, q)
    point_matching   map_patch_features (b, P, c), query_patch_features (b, P, c)
                     -> scores (b, P, P)

The example inputs come from a real pair (``uppnet.data.synthetic_pair``): the export examples
from the query cropped to ``ExampleSettings.export_radius`` and the check examples (parity at a
second size) from the query cropped to ``check_radius``; backbone outputs, submap tilings and
attention outputs are those of the model itself on these pyramids, so every block sees the value
ranges it sees in the pipeline. The learned scalars the NumPy stages need are
``learned_constants``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from uppnet.kpconv import gather_rows, pad_shadow_row
from uppnet.patches import neighbor_features, patch_features
from uppnet_export.onnx_export import BlockExample
from uppnet_runtime.config import GeometryConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.onnx_blocks import block_names, decoder_name, encoder_name
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet_runtime.pyramid import Pyramid
from uppnet_runtime.submaps import tile_submaps

#: Names of the learned scalars in the manifest's ``constants``.
CONSTANT_NAMES = ("submap_slack", "submap_score_scale", "super_slack", "point_slack")


@dataclass(frozen=True)
class ExampleSettings:
    """The pair and crops the example inputs are made of.

    pair_seed: seed of ``uppnet.data.synthetic_pair``.
    export_radius / check_radius: ground-plane crop radius (m) of the query about its sensor
        origin for the export and the check examples (different, so every dynamic size differs).
    export_pairs / check_pairs: matched pairs b of the matching-head examples.
    """

    pair_seed: int = 0
    export_radius: float = 20.0
    check_radius: float = 30.0
    export_pairs: int = 6
    check_pairs: int = 9


class FirstEncoder(nn.Module):
    """Encoder stage 0 with its own points as supports:
    forward(features (n0, C_in), points (n0, 3), neighbors (n0, K_0)) -> (n0, C_0)."""

    def __init__(self, stage: nn.Module):
        super().__init__()
        self.stage = stage

    def forward(self, features: torch.Tensor, points: torch.Tensor,
                neighbors: torch.Tensor) -> torch.Tensor:
        return self.stage(features, points, points, neighbors, neighbors)


class QueryAttention(nn.Module):
    """The query's half of ``ContextAttention``: forward(query_features (q, C)) -> (q, C)."""

    def __init__(self, attention: nn.Module):
        super().__init__()
        self.attention = attention

    def forward(self, query_features: torch.Tensor) -> torch.Tensor:
        return self.attention.attend_query(query_features)


class SubmapAttention(nn.Module):
    """The rest of ``ContextAttention``: forward(attended_query (q, C), submap_features
    (s, k, C), submap_mask (s, k)) -> (query_tokens (s, q, C), submap_tokens (s, k, C))."""

    def __init__(self, attention: nn.Module):
        super().__init__()
        self.attention = attention

    def forward(self, attended_query: torch.Tensor, submap_features: torch.Tensor,
                submap_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.attention.attend_submaps(attended_query, submap_features, submap_mask)


def learned_constants(model: nn.Module) -> dict[str, float]:
    """The learned scalars used outside the graphs: Sinkhorn slack scores of the three matching
    levels and the submap score factor beta (scores = -beta * distance)."""
    with torch.no_grad():
        return {"submap_slack": float(model.proposal.slack),
                "submap_score_scale": float(model.proposal.score_scale()),
                "super_slack": float(model.super_matching.slack),
                "point_slack": float(model.point_matching.slack)}


def crop_ground_radius(points: np.ndarray, radius: float) -> np.ndarray:
    """Points (N, 3) within ``radius`` of the origin in x-y."""
    return points[np.linalg.norm(points[:, :2], axis=1) < radius]


@dataclass(frozen=True, eq=False)
class _Scene:
    """Torch tensors of one example scene (query pyramid, map submaps, attention outputs)."""

    pyramid: Pyramid
    encoder_inputs: list
    decoder_inputs: dict
    query_attention_inputs: tuple
    attention_inputs: tuple
    attention_outputs: tuple
    matching_inputs: tuple
    point_inputs: tuple


def _tensors(pyramid: Pyramid) -> dict:
    return {"points": [torch.from_numpy(p) for p in pyramid.points],
            "neighbors": [torch.from_numpy(n) for n in pyramid.neighbors],
            "pools": [torch.from_numpy(p) for p in pyramid.pools],
            "upsamples": [torch.from_numpy(u) for u in pyramid.upsamples]}


def _backbone_trace(model: nn.Module, tensors: dict) -> tuple[list, dict, torch.Tensor, torch.Tensor]:
    """Run the backbone stage by stage; returns (encoder inputs per level, decoder inputs per
    level, point features, super features)."""
    backbone = model.backbone
    points, neighbors, pools, upsamples = (tensors["points"], tensors["neighbors"],
                                           tensors["pools"], tensors["upsamples"])
    encoder_inputs, skips = [], []
    current = model.input_features(points[0])
    for level, encoder in enumerate(backbone.encoders):
        if level == 0:
            inputs = (current, points[0], neighbors[0])
            current = FirstEncoder(encoder)(*inputs)
        else:
            inputs = (current, points[level], points[level - 1], pools[level - 1], neighbors[level])
            current = encoder(*inputs)
        encoder_inputs.append(inputs)
        skips.append(current)
    super_features = backbone.super_head(current)
    decoder_inputs = {}
    for level in range(len(backbone.decoders) - 1, -1, -1):
        decoder_inputs[level] = (current, skips[level], upsamples[level])
        current = backbone.decoders[level](*decoder_inputs[level])
    return encoder_inputs, decoder_inputs, current, super_features


def _scene(model: nn.Module, map_points: np.ndarray, query_points: np.ndarray, num_pairs: int,
           drop_submaps: int) -> _Scene:
    config = model.config
    query_cloud, map_cloud = prepare_cloud(query_points, config), prepare_cloud(map_points, config)
    query_pyramid, map_pyramid = query_cloud.pyramid, map_cloud.pyramid
    with torch.no_grad():
        query_tensors = _tensors(query_pyramid)
        encoder_inputs, decoder_inputs, query_point_features, query_super = \
            _backbone_trace(model, query_tensors)
        map_point_features, map_super = model.extract(**_tensors(map_pyramid))

        submaps = tile_submaps(map_pyramid.super_points, query_pyramid.points[0],
                               overlap=config.matching.submap_overlap,
                               extent_quantile=config.matching.submap_extent_quantile)
        keep = max(submaps.num_submaps - drop_submaps, 2)
        if submaps.num_submaps < 2:
            raise UppnetError("export examples: the map yields fewer than 2 submaps")
        order = np.argsort(-submaps.counts, kind="stable")[:keep]
        counts = submaps.counts[order]
        members = torch.from_numpy(submaps.members[order, :int(counts.max())])
        mask = torch.from_numpy(submaps.mask[order, :int(counts.max())])
        submap_features = model.submap_features(map_super, members)
        attended_query = model.attention.attend_query(query_super)
        attention_inputs = (attended_query, submap_features, mask)
        query_tokens, submap_tokens = model.attention.attend_submaps(*attention_inputs)

        map_neighbor = neighbor_features(map_point_features, torch.from_numpy(map_cloud.patches),
                                         torch.from_numpy(map_cloud.patch_mask))
        query_neighbor = neighbor_features(query_point_features,
                                           torch.from_numpy(query_cloud.patches),
                                           torch.from_numpy(query_cloud.patch_mask))
        member_neighbor = gather_rows(pad_shadow_row(map_neighbor), members)   # (s, k, c)
        batch = submap_tokens.shape[0]
        matching_inputs = (submap_tokens, query_tokens, member_neighbor,
                           query_neighbor.unsqueeze(0).expand(batch, -1, -1).contiguous())

        rng = np.random.default_rng(num_pairs)
        map_rows = rng.choice(map_cloud.patches.shape[0], size=num_pairs, replace=False)
        query_rows = rng.choice(query_cloud.patches.shape[0], size=num_pairs, replace=False)
        point_inputs = (
            patch_features(map_point_features, torch.from_numpy(map_cloud.patches[map_rows])),
            patch_features(query_point_features, torch.from_numpy(query_cloud.patches[query_rows])))
    return _Scene(pyramid=query_pyramid, encoder_inputs=encoder_inputs,
                  decoder_inputs=decoder_inputs,
                  query_attention_inputs=(query_super.contiguous(),),
                  attention_inputs=tuple(t.contiguous() for t in attention_inputs),
                  attention_outputs=(query_tokens.contiguous(), submap_tokens.contiguous(), mask),
                  matching_inputs=matching_inputs, point_inputs=point_inputs)


def _sizes_clash(scene: _Scene) -> bool:
    """True when two dynamic sizes of one attention/matching example are equal."""
    query, submaps = scene.attention_inputs[0], scene.attention_inputs[1]
    sizes = [query.shape[0], submaps.shape[0], submaps.shape[1]]
    return len(set(sizes)) != len(sizes)


def _scene_with_distinct_sizes(model, map_points, query_points, num_pairs: int) -> _Scene:
    """A scene whose q, s and k differ (the exporter may merge equal example sizes); drops the
    smallest submaps one at a time until they do."""
    for drop in range(0, 64):
        scene = _scene(model, map_points, query_points, num_pairs, drop)
        if not _sizes_clash(scene):
            return scene
    raise UppnetError("export examples: could not make the query, submap and member counts differ")


def voxel_scale(voxel: float) -> float:
    """How much smaller than in metres a street pair must be for a model at ``voxel`` to see it as
    the shipped model (default 1 m voxel) does: voxel / 1 m."""
    return voxel / GeometryConfig().voxel


def scaled_synthetic_pair(voxel: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``uppnet.data.synthetic_pair(seed)``'s map (N, 3) and query (Q, 3) float32, multiplied by
    ``voxel_scale(voxel)``: the examples and checks of a model at another voxel (an indoor one)."""
    from uppnet.data import synthetic_pair

    map_points, query_points, _ = synthetic_pair(seed=seed)
    scale = np.float32(voxel_scale(voxel))
    return map_points * scale, query_points * scale


def block_examples(model: nn.Module, map_points: np.ndarray | None = None,
                   query_points: np.ndarray | None = None,
                   settings: ExampleSettings = ExampleSettings()) -> list[BlockExample]:
    """The BlockExample of every exported block (``block_names`` order).

    Args:
        model: the UPPNet (eval mode is set here).
        map_points, query_points: (N, 3) / (Q, 3) float32 pair in the model's units (query in
            its sensor frame, origin at the sensor); None = ``uppnet.data.synthetic_pair
            (settings.pair_seed)``, a street pair in metres, scaled by the model's voxel over the
            default 1 m so that it spans as many voxels as it does for the shipped model (an
            indoor model at 0.05 m sees it 20 times smaller).
        settings: the crops and batch sizes; the crop radii are for the default voxel and scale
            with the model's the same way.
    """
    model.eval()
    config = model.config
    scale = voxel_scale(config.geometry.voxel)
    if map_points is None or query_points is None:
        map_points, query_points = scaled_synthetic_pair(config.geometry.voxel, settings.pair_seed)
    export = _scene_with_distinct_sizes(
        model, map_points, crop_ground_radius(query_points, settings.export_radius * scale),
        settings.export_pairs)
    check = _scene_with_distinct_sizes(
        model, map_points, crop_ground_radius(query_points, settings.check_radius * scale),
        settings.check_pairs)
    levels = config.geometry.num_levels
    examples = []

    def add(name, module, input_names, output_names, shapes, export_inputs, check_inputs):
        examples.append(BlockExample(name=name, module=module, input_names=tuple(input_names),
                                     output_names=tuple(output_names),
                                     shapes=tuple(tuple(s) for s in shapes),
                                     export_inputs=tuple(export_inputs),
                                     check_inputs=tuple(check_inputs)))

    _backbone_examples(model, export, check, add)
    width, point_dim, patch = config.network.super_dim, config.network.point_dim, config.geometry.patch_size
    add("query_attention", QueryAttention(model.attention), ("query_features",),
        ("attended_query",), (("q", width),),
        export.query_attention_inputs, check.query_attention_inputs)
    add("attention", SubmapAttention(model.attention),
        ("attended_query", "submap_features", "submap_mask"), ("query_tokens", "submap_tokens"),
        (("q", width), ("s", "k", width), ("s", "k")),
        export.attention_inputs, check.attention_inputs)
    add("proposal", model.proposal, ("query_tokens", "submap_tokens", "submap_mask"),
        ("distances",), (("s", "q", width), ("s", "k", width), ("s", "k")),
        export.attention_outputs, check.attention_outputs)
    add("super_matching", model.super_matching,
        ("map_tokens", "query_tokens", "map_neighbor_features", "query_neighbor_features"),
        ("scores",), (("b", "k", width), ("b", "q", width), ("b", "k", point_dim),
                      ("b", "q", point_dim)),
        export.matching_inputs, check.matching_inputs)
    add("point_matching", model.point_matching, ("map_patch_features", "query_patch_features"),
        ("scores",), (("b", patch, point_dim), ("b", patch, point_dim)),
        export.point_inputs, check.point_inputs)
    names = [example.name for example in examples]
    if names != list(block_names(levels)):
        raise UppnetError(f"export blocks {names} differ from {list(block_names(levels))}")
    return examples


def _backbone_examples(model: nn.Module, export: _Scene, check: _Scene, add) -> None:
    """``add`` the BlockExample of every encoder stage, the super point head and every decoder
    stage, in ``block_names`` order."""
    config, backbone = model.config, model.backbone
    levels = config.geometry.num_levels
    dims = tuple(int(d) for d in config.network.encoder_dims)
    for level in range(levels):
        n, k = f"n{level}", config.geometry.neighbor_limits[level]
        if level == 0:
            add(encoder_name(0), FirstEncoder(backbone.encoders[0]),
                ("features", "points", "neighbors"), ("features_out",),
                ((n, config.network.input_dim), (n, 3), (n, k)),
                export.encoder_inputs[0], check.encoder_inputs[0])
        else:
            previous = f"n{level - 1}"
            add(encoder_name(level), backbone.encoders[level],
                ("features", "points", "support_points", "pools", "neighbors"), ("features_out",),
                ((previous, dims[level - 1]), (n, 3), (previous, 3),
                 (n, config.geometry.pool_limits[level - 1]), (n, k)),
                export.encoder_inputs[level], check.encoder_inputs[level])
    last = f"n{levels - 1}"
    super_export = _encoder_output(backbone, export)
    super_check = _encoder_output(backbone, check)
    add("super_head", backbone.super_head, ("features",), ("super_features",),
        ((last, dims[-1]),), (super_export,), (super_check,))
    for level in range(levels - 2, -1, -1):
        coarse_width = dims[level + 1]
        add(decoder_name(level), backbone.decoders[level],
            ("coarse_features", "skip_features", "upsample"), ("features_out",),
            ((f"n{level + 1}", coarse_width), (f"n{level}", dims[level]), (f"n{level}",)),
            export.decoder_inputs[level], check.decoder_inputs[level])


def _encoder_output(backbone: nn.Module, scene: _Scene) -> torch.Tensor:
    """The coarsest encoder output of a scene (the super head's input)."""
    with torch.no_grad():
        inputs = scene.encoder_inputs[-1]
        return backbone.encoders[-1](*inputs)
