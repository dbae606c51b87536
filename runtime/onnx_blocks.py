"""Run the exported learned blocks of a model folder with onnxruntime.

``OnnxSessions`` holds one onnxruntime.InferenceSession per graph of a manifest and runs any of
them by name with checked inputs. ``OnnxBlocks`` adds one method per learned block of UPPNet (the
names of ``uppnet_export.blocks``), each taking and returning plain NumPy arrays. This module never
imports torch.
"""

from __future__ import annotations

import os
import re

import numpy as np
import onnxruntime

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import GraphSpec, Manifest, TensorSpec

_NUMPY_DTYPES = {"float32": np.float32, "int64": np.int64, "bool": np.bool_}


def default_threads() -> int:
    """All cores of the machine (os.cpu_count(), at least 1)."""
    return max(1, os.cpu_count() or 1)


def session_options(threads: int | None = None) -> onnxruntime.SessionOptions:
    """Options of every session: ``threads`` intra-op threads (None = all cores), one inter-op
    thread, all graph optimisations, sequential execution, no spinning of idle threads, and no
    CPU memory arena (the arena keeps its power-of-two growth of the largest attention batch,
    which about doubles the peak memory at no gain in speed)."""
    if threads is None:
        threads = default_threads()
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise UppnetError(f"threads must be an integer >= 1, got {threads!r}")
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_cpu_mem_arena = False
    # the intra-op threads block when a run ends instead of spinning: spinning threads keep a
    # core busy through the NumPy stages between two graphs, which on 2 cores and 2 threads made
    # the cached query about a quarter slower (results/edge, issue 27's note)
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    return options


#: onnxruntime's CPU execution provider: the default and every session's fallback.
CPU_PROVIDER = "CPUExecutionProvider"


def session_providers(provider: str | None) -> list[str]:
    """The providers of every session: ``provider`` (an onnxruntime execution provider name, or
    its short form such as ``openvino`` or ``cuda``) first and the CPU provider as the fallback;
    None: the CPU provider alone. UppnetError when onnxruntime does not have it installed."""
    if provider is None:
        return [CPU_PROVIDER]
    available = onnxruntime.get_available_providers()
    wanted = {name.lower(): name for name in available}
    wanted.update({name.lower().removesuffix("executionprovider"): name for name in available})
    name = wanted.get(provider.lower())
    if name is None:
        raise UppnetError(f"execution provider '{provider}' is not installed in this onnxruntime "
                          f"(available: {', '.join(available)})")
    return [name] if name == CPU_PROVIDER else [name, CPU_PROVIDER]


def _first_line(error: Exception) -> str:
    text = " ".join(str(error).split())
    return re.sub(r"^\[ONNXRuntimeError\] : \d+ : ", "", text)


class OnnxSessions:
    """One onnxruntime session per graph of a manifest.

    Args:
        manifest: a Manifest loaded from a model folder (``load_model_dir``).
        threads: intra-op threads per session; None = all cores.
        precision: which of the folder's graphs run ("float32", or a precision of its manifest:
            its graphs replace the float32 ones they list).
        provider: onnxruntime execution provider (``session_providers``); None: the CPU one.

    Raises:
        UppnetError: a graph file onnxruntime cannot load (naming the file), a graph whose
            inputs/outputs differ from the manifest's, a precision or provider not there.
    """

    def __init__(self, manifest: Manifest, threads: int | None = None,
                 precision: str = "float32", provider: str | None = None):
        self.manifest = manifest
        self.threads = default_threads() if threads is None else threads
        self.precision = precision
        manifest.precision_graphs(precision)  # refuses a precision the folder lacks
        options = session_options(self.threads)
        providers = session_providers(provider)
        self._sessions: dict[str, onnxruntime.InferenceSession] = {}
        for name, spec in manifest.graphs.items():
            path = manifest.graph_path(name, precision)
            try:
                session = onnxruntime.InferenceSession(str(path), sess_options=options,
                                                       providers=providers)
            except Exception as exc:  # onnxruntime raises its own Exception subclasses
                raise UppnetError(f"onnxruntime cannot load graph '{name}': {_first_line(exc)}",
                                  path) from None
            _check_session_matches(session, spec, name, path)
            self._sessions[name] = session

    @property
    def providers(self) -> tuple[str, ...]:
        """The execution providers the sessions run on, first choice first."""
        first = next(iter(self._sessions.values()))
        return tuple(first.get_providers())

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._sessions)

    def run(self, name: str, inputs: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
        """Run graph ``name``.

        Args:
            name: a graph of the manifest.
            inputs: input name -> array. Integer arrays are converted to int64 and floating
                arrays to float32 where the graph asks for those; shapes are checked against the
                graph's fixed dimensions and against each other for shared dimension names.

        Returns:
            The outputs in the graph's order, as NumPy arrays.

        Raises:
            UppnetError: unknown graph, missing/extra inputs, wrong rank, dtype or fixed size.
        """
        if name not in self._sessions:
            raise UppnetError(f"model has no graph '{name}' (has {list(self._sessions)})")
        spec = self.manifest.graphs[name]
        feeds = checked_feeds(spec, inputs, name)
        try:
            outputs = self._sessions[name].run([out.name for out in spec.outputs], feeds)
        except Exception as exc:  # onnxruntime raises its own Exception subclasses
            raise UppnetError(f"graph '{name}' failed: {_first_line(exc)}",
                              self.manifest.graph_path(name)) from None
        return tuple(np.asarray(out) for out in outputs)


def _check_session_matches(session: onnxruntime.InferenceSession, spec: GraphSpec, name: str,
                           path) -> None:
    graph_inputs = [value.name for value in session.get_inputs()]
    graph_outputs = [value.name for value in session.get_outputs()]
    if graph_inputs != [s.name for s in spec.inputs] or \
            graph_outputs != [s.name for s in spec.outputs]:
        raise UppnetError(f"graph '{name}' has inputs {graph_inputs} and outputs {graph_outputs}, "
                          f"the manifest lists {[s.name for s in spec.inputs]} and "
                          f"{[s.name for s in spec.outputs]}", path)


def checked_feeds(spec: GraphSpec, inputs: dict[str, np.ndarray], name: str) -> dict:
    """``inputs`` converted to the dtypes graph ``name`` (``spec``) asks for, after the checks
    of ``OnnxSessions.run``."""
    expected = [s.name for s in spec.inputs]
    if set(inputs) != set(expected):
        raise UppnetError(f"graph '{name}' takes inputs {expected}, got {sorted(inputs)}")
    feeds = {}
    sizes: dict[str, int] = {}
    for tensor in spec.inputs:
        array = _convert(np.asarray(inputs[tensor.name]), tensor, name)
        if array.ndim != len(tensor.shape):
            raise UppnetError(f"graph '{name}' input '{tensor.name}' has shape {array.shape}, "
                              f"expected {list(tensor.shape)}")
        for size, dim in zip(array.shape, tensor.shape):
            if isinstance(dim, int) and size != dim:
                raise UppnetError(f"graph '{name}' input '{tensor.name}' has shape "
                                  f"{array.shape}, expected {list(tensor.shape)}")
            if isinstance(dim, str):
                if sizes.setdefault(dim, size) != size:
                    raise UppnetError(f"graph '{name}': dimension '{dim}' is {sizes[dim]} in one "
                                      f"input and {size} in '{tensor.name}'")
        feeds[tensor.name] = np.ascontiguousarray(array)
    return feeds


def _convert(array: np.ndarray, tensor: TensorSpec, name: str) -> np.ndarray:
    target = _NUMPY_DTYPES[tensor.dtype]
    if array.dtype == target:
        return array
    kind = array.dtype.kind
    if tensor.dtype == "int64" and kind in "iu":
        return array.astype(np.int64)
    if tensor.dtype == "float32" and kind == "f":
        return array.astype(np.float32)
    raise UppnetError(f"graph '{name}' input '{tensor.name}' is {array.dtype}, "
                      f"expected {tensor.dtype}")


# --- the blocks of UPPNet ---------------------------------------------------------------------
def encoder_name(level: int) -> str:
    return f"encoder_{level}"


def decoder_name(level: int) -> str:
    return f"decoder_{level}"


def block_names(num_levels: int) -> tuple[str, ...]:
    """Every exported block of a model with ``num_levels`` pyramid levels, in pipeline order
    (the graphs uppnet_export writes; shapes in uppnet_export.blocks)."""
    return (tuple(encoder_name(level) for level in range(num_levels)) + ("super_head",)
            + tuple(decoder_name(level) for level in range(num_levels - 2, -1, -1))
            + ("query_attention", "attention", "proposal", "super_matching", "point_matching"))


class OnnxBlocks(OnnxSessions):
    """The learned blocks of an exported UPPNet, one method per block (plain NumPy in and out):
    ``uppnet_runtime.learned_blocks.LearnedBlocks`` backed by onnxruntime, with the slack scores
    of the manifest.

    Args:
        manifest: the model folder's Manifest.
        threads: intra-op threads per session; None = all cores.

    Raises:
        UppnetError: as OnnxSessions, or a model folder that lacks one of ``block_names``.
    """

    def __init__(self, manifest: Manifest, threads: int | None = None,
                 precision: str = "float32", provider: str | None = None):
        super().__init__(manifest, threads, precision, provider)
        self.super_slack = float(manifest.constant("super_slack"))
        self.point_slack = float(manifest.constant("point_slack"))
        expected = block_names(manifest.config.geometry.num_levels)
        missing = [name for name in expected if name not in manifest.graphs]
        if missing:
            raise UppnetError(f"model lacks the graphs {missing} of a {len(expected)}-block UPPNet "
                              "(an export by an older uppnet: export its checkpoint again with "
                              "uppnet-export)", manifest.model_dir)

    # backbone ---------------------------------------------------------------------------------
    def encoder(self, level: int, features: np.ndarray, points: np.ndarray,
                neighbors: np.ndarray, support_points: np.ndarray | None = None,
                pools: np.ndarray | None = None) -> np.ndarray:
        """Encoder stage ``level``.

        level 0: features (n0, input_dim) float32, points (n0, 3), neighbors (n0, K_0) int64.
        level l > 0: features (n_{l-1}, C_{l-1}) of the previous stage, points (n_l, 3),
            neighbors (n_l, K_l), support_points (n_{l-1}, 3), pools (n_l, P_{l-1}) int64.
        Returns (n_l, C_l) float32.
        """
        if level == 0:
            inputs = {"features": features, "points": points, "neighbors": neighbors}
        else:
            inputs = {"features": features, "points": points, "support_points": support_points,
                      "pools": pools, "neighbors": neighbors}
        return self.run(encoder_name(level), inputs)[0]

    def super_head(self, features: np.ndarray) -> np.ndarray:
        """(n_{L-1}, C_{L-1}) coarsest encoder features -> (n_{L-1}, super_dim) float32."""
        return self.run("super_head", {"features": features})[0]

    def decoder(self, level: int, coarse_features: np.ndarray, skip_features: np.ndarray,
                upsample: np.ndarray) -> np.ndarray:
        """Decoder stage ``level``: coarse (n_{l+1}, C') and skip (n_l, C_l) features, upsample
        (n_l,) int64 -> (n_l, C_l) float32 ((n0, point_dim) for level 0)."""
        return self.run(decoder_name(level), {"coarse_features": coarse_features,
                                              "skip_features": skip_features,
                                              "upsample": upsample})[0]

    def backbone(self, pyramid) -> tuple[np.ndarray, np.ndarray]:
        """The whole backbone on a Pyramid (uppnet_runtime.pyramid), with the input feature 1
        for every level-0 point -> (point features (n0, point_dim), super point features
        (n_{L-1}, super_dim)), float32."""
        config = self.manifest.config
        points, neighbors = pyramid.points, pyramid.neighbors
        current = np.ones((points[0].shape[0], config.network.input_dim), dtype=np.float32)
        skips = []
        for level in range(pyramid.num_levels):
            if level == 0:
                current = self.encoder(0, current, points[0], neighbors[0])
            else:
                current = self.encoder(level, current, points[level], neighbors[level],
                                       support_points=points[level - 1],
                                       pools=pyramid.pools[level - 1])
            skips.append(current)
        super_features = self.super_head(current)
        for level in range(pyramid.num_levels - 2, -1, -1):
            current = self.decoder(level, current, skips[level], pyramid.upsamples[level])
        return current, super_features

    # attention, proposal, matching --------------------------------------------------------------
    def query_attention(self, query_features: np.ndarray) -> np.ndarray:
        """query_features (q, C) float32 -> attended_query (q, C) float32."""
        return self.run("query_attention", {"query_features": query_features})[0]

    def attention(self, attended_query: np.ndarray, submap_features: np.ndarray,
                  submap_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """attended_query (q, C) from ``query_attention``, submap_features (s, k, C) float32,
        submap_mask (s, k) bool -> (query_tokens (s, q, C), submap_tokens (s, k, C)) float32."""
        query_tokens, submap_tokens = self.run("attention", {
            "attended_query": attended_query, "submap_features": submap_features,
            "submap_mask": submap_mask})
        return query_tokens, submap_tokens

    def proposal(self, query_tokens: np.ndarray, submap_tokens: np.ndarray,
                 submap_mask: np.ndarray) -> np.ndarray:
        """Attention outputs and the submap mask -> descriptor distances (s,) float32."""
        return self.run("proposal", {"query_tokens": query_tokens,
                                     "submap_tokens": submap_tokens,
                                     "submap_mask": submap_mask})[0]

    def super_matching(self, map_tokens: np.ndarray, query_tokens: np.ndarray,
                       map_neighbor_features: np.ndarray,
                       query_neighbor_features: np.ndarray) -> np.ndarray:
        """map_tokens (b, k, C), query_tokens (b, q, C), neighbour features (b, k, c) and
        (b, q, c), float32 -> super point scores (b, k, q) float32."""
        return self.run("super_matching", {
            "map_tokens": map_tokens, "query_tokens": query_tokens,
            "map_neighbor_features": map_neighbor_features,
            "query_neighbor_features": query_neighbor_features})[0]

    def point_matching(self, map_patch_features: np.ndarray,
                       query_patch_features: np.ndarray) -> np.ndarray:
        """Patch point features (b, P, c) and (b, P, c) float32 -> point scores (b, P, P)."""
        return self.run("point_matching", {"map_patch_features": map_patch_features,
                                           "query_patch_features": query_patch_features})[0]
