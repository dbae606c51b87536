"""Export a whole UPPNet into a model folder: every learned block, the parity checks, the manifest.

``export_model`` writes into a temporary folder beside the destination and renames it into place
only when every block and the end-to-end pipeline match torch within ``ParityCriteria``; a failed
check leaves nothing behind. A model folder is then:

    <out>/manifest.json        (uppnet_runtime.manifest)
    <out>/<block>.onnx         one self-contained graph per learned block (weights inline)
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import torch

from uppnet_export.blocks import ExampleSettings, block_examples, learned_constants
from uppnet_export.onnx_export import BlockExample, export_block, graph_opset
from uppnet_export.pipeline_parity import PipelineParityCase, pipeline_parity
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import FORMAT_VERSION, Manifest


@dataclass(frozen=True)
class ParityCriteria:
    """Largest accepted differences between onnxruntime and torch.

    block_max_abs / block_max_rel: per block output (see uppnet_export.onnx_export).
    translation_m / rotation_deg: between the ONNX pipeline's and the torch reference's
        transforms on the check pairs (with the final ICP off).
    """

    block_max_abs: float = 1e-4
    block_max_rel: float = 1e-4
    translation_m: float = 1e-3
    rotation_deg: float = 1e-2


class ParityError(UppnetError):
    """An exported graph or the exported pipeline differs from torch beyond ParityCriteria."""


def export_model(model: torch.nn.Module, out_dir: str | Path, checkpoint: dict,
                 criteria: ParityCriteria = ParityCriteria(), force: bool = False,
                 pipeline_cases: tuple[PipelineParityCase, ...] | None = None,
                 seed: int = 0, examples: list[BlockExample] | None = None) -> Manifest:
    """Export ``model`` (an UPPNet in eval mode) into the model folder ``out_dir``.

    Args:
        model: the UPPNet; ``model.config`` is its ModelConfig.
        out_dir: destination folder; must not exist unless ``force``.
        checkpoint: {"file": name, "sha256": hex} of the source checkpoint (recorded as is).
        criteria: the parity limits; a block or pipeline beyond them raises ParityError.
        force: replace an existing ``out_dir``.
        pipeline_cases: pairs for the end-to-end check; None = the default simulated pair.
        seed: seed of the example pair (``ExampleSettings.pair_seed``) and of the pipeline runs.
        examples: the BlockExamples to export; None = ``block_examples(model)`` on the pair.

    Returns:
        The Manifest as written (model_dir = out_dir).

    Raises:
        UppnetError: ``out_dir`` exists without ``force``; ParityError: a parity check failed.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not force:
        raise UppnetError("model folder already exists (pass --force to replace it)", out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UppnetError("exists and is not a folder", out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = out_dir.parent / f".{out_dir.name}.export-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        if examples is None:
            examples = block_examples(model, settings=ExampleSettings(pair_seed=seed))
        manifest = _export_into(model, staging, checkpoint, criteria, pipeline_cases, seed,
                                examples)
        _replace_folder(staging, out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return dataclasses.replace(manifest, model_dir=out_dir.resolve())


def _export_into(model, folder: Path, checkpoint: dict, criteria: ParityCriteria,
                 pipeline_cases, seed: int, examples: list[BlockExample]) -> Manifest:
    model.eval()
    config = model.config
    graphs, parity = {}, {}
    for block in examples:
        exported = export_block(block, folder)
        graphs[block.name] = exported.spec
        parity[block.name] = exported.parity
        if exported.parity["max_abs"] > criteria.block_max_abs or \
                exported.parity["max_rel"] > criteria.block_max_rel:
            raise ParityError(f"block '{block.name}' differs from torch: max abs "
                              f"{exported.parity['max_abs']:.3g} (limit {criteria.block_max_abs:g}),"
                              f" max rel {exported.parity['max_rel']:.3g} "
                              f"(limit {criteria.block_max_rel:g})")
    opsets = {graph_opset(folder / spec.file) for spec in graphs.values()}
    if len(opsets) != 1:
        raise UppnetError(f"exported graphs use several opsets {sorted(opsets)}")
    manifest = Manifest(format_version=FORMAT_VERSION, config=config, graphs=graphs,
                        constants=learned_constants(model), opset=opsets.pop(),
                        torch_version=torch.__version__, parity={"blocks": parity},
                        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                        checkpoint=dict(checkpoint), model_dir=folder.resolve())
    manifest.save(folder)

    pipeline = pipeline_parity(model, folder, cases=pipeline_cases, seed=seed)
    for case in pipeline:
        if not case["same_submaps"] or case["translation_m"] > criteria.translation_m or \
                case["rotation_deg"] > criteria.rotation_deg:
            raise ParityError(
                f"pipeline on '{case['pair']}' differs from torch: submaps {case['onnx_submaps']} "
                f"vs {case['torch_submaps']}, translation {case['translation_m']:.3g} m "
                f"(limit {criteria.translation_m:g}), rotation {case['rotation_deg']:.3g} deg "
                f"(limit {criteria.rotation_deg:g})")
    manifest = dataclasses.replace(manifest, parity={
        "blocks": parity, "pipeline": pipeline, "criteria": dataclasses.asdict(criteria)})
    manifest.save(folder)
    return manifest


def _replace_folder(staging: Path, out_dir: Path) -> None:
    """Rename ``staging`` to ``out_dir``; an existing ``out_dir`` is moved aside first and deleted
    only once the new folder is in place."""
    previous = out_dir.parent / f".{out_dir.name}.previous-{os.getpid()}"
    if out_dir.exists():
        os.replace(out_dir, previous)
    try:
        os.replace(staging, out_dir)
    except OSError:
        if previous.exists():
            os.replace(previous, out_dir)
        raise
    shutil.rmtree(previous, ignore_errors=True)
