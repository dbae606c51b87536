"""Export one torch module to an inline ONNX graph and measure its parity with torch.

``export_block`` traces a module with ``torch.onnx.export(..., dynamo=True)`` and named dynamic
dimensions, saves the graph with its weights inline (one self-contained ``.onnx`` file), checks
that the graph's input dimensions are symbolic exactly where they were declared dynamic, and runs
onnxruntime against torch on a second set of inputs of different sizes.

Parity numbers, per output, over all elements:
    max_abs = max |onnx - torch|
    max_rel = max_abs / max(max |torch|, REL_FLOOR)   (relative to the output's scale; an
              element-wise ratio is meaningless where torch's value is near zero)
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch
from torch.export import Dim

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import GraphSpec, TensorSpec, sha256_file
from uppnet_runtime.onnx_blocks import session_options

#: Denominator floor of the relative parity number (outputs whose scale is below it are compared
#: in absolute terms).
REL_FLOOR = 1e-6

_ONNX_DTYPES = {onnx.TensorProto.FLOAT: "float32", onnx.TensorProto.INT64: "int64",
                onnx.TensorProto.BOOL: "bool"}
_TORCH_DTYPES = {torch.float32: "float32", torch.int64: "int64", torch.bool: "bool"}


@dataclass(frozen=True)
class BlockExample:
    """Everything needed to export one learned block.

    Attributes:
        name: the block's name (graph file ``<name>.onnx``, OnnxBlocks method).
        module: the nn.Module; its forward takes the inputs positionally, in ``input_names``
            order, and returns one tensor or a tuple of tensors in ``output_names`` order.
        input_names: graph input names.
        output_names: graph output names.
        shapes: per input, per dimension an int (fixed) or a str (name of a dynamic size;
            inputs sharing a name share the size).
        export_inputs: tensors to trace with (every dynamic size >= 2).
        check_inputs: tensors of other dynamic sizes for the parity run.
    """

    name: str
    module: torch.nn.Module
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    shapes: tuple[tuple[int | str, ...], ...]
    export_inputs: tuple[torch.Tensor, ...]
    check_inputs: tuple[torch.Tensor, ...]


@dataclass(frozen=True)
class ExportedGraph:
    """Result of ``export_block``: the graph's manifest entry and its measured parity.

    Attributes:
        spec: GraphSpec (file name, sha256, inputs, outputs).
        parity: ``measure_parity``'s record (both example sizes).
    """

    spec: GraphSpec
    parity: dict


def export_block(block: BlockExample, folder: str | Path, opset: int | None = None,
                 quiet: bool = True) -> ExportedGraph:
    """Export ``block`` to ``folder/<name>.onnx`` and compare onnxruntime with torch.

    Args:
        block: the BlockExample.
        folder: an existing folder.
        opset: ONNX opset; None = the exporter's default (20 with torch 2.13).
        quiet: silence the exporter's progress printing and warnings.

    Returns:
        The ExportedGraph.

    Raises:
        UppnetError: example sizes that would be specialised (< 2, or equal between the export
            and the check inputs), a graph whose input dims are not as declared.
    """
    _check_examples(block)
    path = Path(folder) / f"{block.name}.onnx"
    module = block.module.eval()
    dims: dict[str, Dim] = {}
    dynamic_shapes = tuple(
        {axis: dims.setdefault(dim, Dim(dim)) for axis, dim in enumerate(shape)
         if isinstance(dim, str)} or None
        for shape in block.shapes)
    sink = io.StringIO()
    redirect = contextlib.redirect_stdout(sink) if quiet else contextlib.nullcontext()
    with torch.no_grad(), redirect, warnings.catch_warnings():
        if quiet:
            warnings.simplefilter("ignore")
            logging.getLogger("torch.onnx").setLevel(logging.ERROR)
        program = torch.onnx.export(module, tuple(block.export_inputs), dynamo=True,
                                    input_names=list(block.input_names),
                                    output_names=list(block.output_names),
                                    dynamic_shapes=dynamic_shapes, opset_version=opset,
                                    external_data=False, verbose=False)
        program.save(str(path), external_data=False)

    model = onnx.load(str(path))
    inputs = _check_graph_inputs(model, block, path)
    outputs = tuple(_tensor_spec(value) for value in model.graph.output)
    if [spec.name for spec in outputs] != list(block.output_names):
        raise UppnetError(f"exported outputs {[s.name for s in outputs]} differ from "
                          f"{list(block.output_names)}", path)
    spec = GraphSpec(file=path.name, sha256=sha256_file(path), inputs=inputs, outputs=outputs)
    parity = measure_parity(block, path)
    return ExportedGraph(spec=spec, parity=parity)


def graph_opset(path: str | Path) -> int:
    """The default-domain opset of an ONNX file."""
    model = onnx.load(str(path), load_external_data=False)
    return next(int(entry.version) for entry in model.opset_import if entry.domain in ("", "ai.onnx"))


def measure_parity(block: BlockExample, path: str | Path) -> dict:
    """Run the graph at ``path`` (onnxruntime, 1 thread) and the module on both example sets.

    Returns:
        {"max_abs", "max_rel" (worst over both sizes and all outputs),
         "sizes": [{"dims": {dim name: size}, "outputs": {name: {"max_abs", "max_rel"}}}, ...]}
        for the export inputs and the check inputs.
    """
    session = onnxruntime.InferenceSession(str(path), sess_options=session_options(1),
                                           providers=["CPUExecutionProvider"])
    records = []
    for inputs in (block.export_inputs, block.check_inputs):
        with torch.no_grad():
            expected = block.module.eval()(*inputs)
        if isinstance(expected, torch.Tensor):
            expected = (expected,)
        feeds = {name: tensor.detach().cpu().numpy()
                 for name, tensor in zip(block.input_names, inputs)}
        got = session.run(list(block.output_names), feeds)
        outputs = {name: compare_arrays(value, reference.detach().cpu().numpy(), name)
                   for name, reference, value in zip(block.output_names, expected, got)}
        records.append({"dims": _dynamic_sizes(block, inputs), "outputs": outputs})
    every = [numbers for record in records for numbers in record["outputs"].values()]
    return {"max_abs": max(n["max_abs"] for n in every),
            "max_rel": max(n["max_rel"] for n in every), "sizes": records}


def _dynamic_sizes(block: BlockExample, inputs) -> dict:
    sizes = {}
    for shape, tensor in zip(block.shapes, inputs):
        for dim, size in zip(shape, tensor.shape):
            if isinstance(dim, str):
                sizes[dim] = int(size)
    return sizes


def compare_arrays(value: np.ndarray, reference: np.ndarray, what: str = "output") -> dict:
    """{"max_abs", "max_rel"} of ``value`` against ``reference`` (see the module docstring).

    Integer and bool outputs count the mismatching elements as max_abs (0 = identical).
    """
    value = np.asarray(value)
    reference = np.asarray(reference)
    if value.shape != reference.shape:
        raise UppnetError(f"parity: {what} has shape {value.shape}, torch gives {reference.shape}")
    if value.size == 0:
        return {"max_abs": 0.0, "max_rel": 0.0}
    if reference.dtype.kind in "biu":
        mismatches = float(np.count_nonzero(value != reference))
        return {"max_abs": mismatches, "max_rel": mismatches / value.size}
    value64 = value.astype(np.float64)
    reference64 = reference.astype(np.float64)
    both_inf = np.isinf(value64) & np.isinf(reference64) & (np.sign(value64) == np.sign(reference64))
    difference = np.where(both_inf, 0.0, np.abs(value64 - reference64))
    if not np.all(np.isfinite(difference)):
        return {"max_abs": float("inf"), "max_rel": float("inf")}
    finite = np.isfinite(reference64)
    scale = float(np.max(np.abs(reference64[finite]))) if finite.any() else 0.0
    max_abs = float(difference.max())
    return {"max_abs": max_abs, "max_rel": max_abs / max(scale, REL_FLOOR)}


def _check_examples(block: BlockExample) -> None:
    counts = {len(block.input_names), len(block.shapes), len(block.export_inputs),
              len(block.check_inputs)}
    if len(counts) != 1:
        raise UppnetError(f"block '{block.name}': inputs, shapes and examples differ in number")
    export_sizes: dict[str, int] = {}
    check_sizes: dict[str, int] = {}
    for name, shape, example, check in zip(block.input_names, block.shapes,
                                           block.export_inputs, block.check_inputs):
        for tensor, sizes in ((example, export_sizes), (check, check_sizes)):
            if tensor.dim() != len(shape):
                raise UppnetError(f"block '{block.name}' input '{name}' has shape "
                                  f"{tuple(tensor.shape)}, declared {list(shape)}")
            for dim, size in zip(shape, tensor.shape):
                if isinstance(dim, int) and size != dim:
                    raise UppnetError(f"block '{block.name}' input '{name}' has shape "
                                      f"{tuple(tensor.shape)}, declared {list(shape)}")
                if isinstance(dim, str) and sizes.setdefault(dim, int(size)) != size:
                    raise UppnetError(f"block '{block.name}': dimension '{dim}' has two sizes")
    for dim, size in export_sizes.items():
        if size < 2:
            raise UppnetError(f"block '{block.name}': export size of '{dim}' is {size}; dynamic "
                              "sizes must be >= 2 or the exporter fixes them")
        if check_sizes[dim] == size:
            raise UppnetError(f"block '{block.name}': check size of '{dim}' equals the export "
                              f"size {size}; use another size to test the dynamic axis")
    values = list(export_sizes.values())
    if len(set(values)) != len(values):
        raise UppnetError(f"block '{block.name}': export sizes {export_sizes} must differ per "
                          "dynamic dimension (equal sizes can be merged by the exporter)")


def _check_graph_inputs(model: onnx.ModelProto, block: BlockExample,
                        path: Path) -> tuple[TensorSpec, ...]:
    graph_inputs = list(model.graph.input)
    if [value.name for value in graph_inputs] != list(block.input_names):
        raise UppnetError(f"exported inputs {[v.name for v in graph_inputs]} differ from "
                          f"{list(block.input_names)}", path)
    specs = []
    for value, shape, example in zip(graph_inputs, block.shapes, block.export_inputs):
        dtype = _ONNX_DTYPES.get(value.type.tensor_type.elem_type)
        if dtype != _TORCH_DTYPES.get(example.dtype):
            raise UppnetError(f"exported input '{value.name}' has ONNX type "
                              f"{value.type.tensor_type.elem_type}, the example is {example.dtype}",
                              path)
        dims = list(value.type.tensor_type.shape.dim)
        if len(dims) != len(shape):
            raise UppnetError(f"exported input '{value.name}' has rank {len(dims)}, declared "
                              f"{list(shape)}", path)
        for axis, (graph_dim, declared) in enumerate(zip(dims, shape)):
            symbolic = graph_dim.HasField("dim_param")
            if isinstance(declared, str) and not symbolic:
                raise UppnetError(f"exported input '{value.name}' axis {axis} was fixed to "
                                  f"{graph_dim.dim_value}, declared dynamic '{declared}'", path)
            if isinstance(declared, int) and (symbolic or graph_dim.dim_value != declared):
                raise UppnetError(f"exported input '{value.name}' axis {axis} is "
                                  f"{graph_dim.dim_param or graph_dim.dim_value}, declared "
                                  f"{declared}", path)
        specs.append(TensorSpec(name=value.name, dtype=dtype, shape=tuple(shape)))
    return tuple(specs)


def _tensor_spec(value: onnx.ValueInfoProto) -> TensorSpec:
    elem_type = value.type.tensor_type.elem_type
    if elem_type not in _ONNX_DTYPES:
        raise UppnetError(f"graph output '{value.name}' has unsupported ONNX type {elem_type}")
    shape = tuple(dim.dim_param if dim.HasField("dim_param")
                  else int(dim.dim_value) if dim.HasField("dim_value") else f"{value.name}_{axis}"
                  for axis, dim in enumerate(value.type.tensor_type.shape.dim))
    return TensorSpec(name=value.name, dtype=_ONNX_DTYPES[elem_type], shape=shape)
