"""Graphs of another precision (int8, fp16), derived from a model folder's float32 graphs.

``add_precision(model_dir, "int8", pairs)`` runs the float32 pipeline on calibration pairs and
records every block's inputs, converts each block, and keeps a converted graph only where it is
both close to the float32 one and measured faster on this CPU (``PrecisionCriteria``); every other
block keeps its float32 graph. The kept graphs are written beside the float32 ones
(``<block>.int8.onnx``) and listed, with what was measured for every block, under the manifest's
``precisions`` entry (``uppnet_runtime.manifest``); ``Registrar(..., precision="int8")`` runs them.

* int8: static quantisation in QDQ form (onnxruntime.quantization): weights int8 per output
  channel, activations uint8 from the min / max over the calibration feeds; only MatMul / Gemm
  with a constant weight are quantised, so the softmax, the normalisations and the geometry
  (kernel point distances in metres) stay float32.
* fp16: every float tensor and weight converted to float16, the graph's inputs and outputs kept
  float32 (onnxruntime.transformers.float16).

The parity of a block is its largest output difference over the check feeds (recorded from check
pairs that were not used for the int8 ranges), relative to the float32 output's largest
magnitude. This module imports no torch.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
from onnxruntime.quantization import (CalibrationDataReader, QuantFormat, QuantType,
                                      quantize_dynamic, quantize_static)
from onnxruntime.quantization.shape_inference import quant_pre_process

from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.manifest import MANIFEST_NAME, PRECISIONS, load_model_dir, sha256_file
from uppnet_runtime.metrics import rotation_error_deg
from uppnet_runtime.onnx_blocks import OnnxBlocks, checked_feeds, session_options
from uppnet_runtime.pipeline import Registrar


@dataclass(frozen=True)
class PrecisionCriteria:
    """When a converted block replaces its float32 graph.

    max_rel: the largest relative output difference on the check feeds.
    min_speedup: float32 time / converted time over all recorded feeds must reach this.
    repeats: timing runs per graph, float32 and converted in turn (the fastest counts). threads: onnxruntime threads of the
        timing and of the recording pipeline.
    """

    max_rel: float = 0.05
    min_speedup: float = 1.05
    repeats: int = 5
    threads: int = 2


@dataclass(frozen=True, eq=False)
class CloudPair:
    """A map (N, 3) and a scan (M, 3) float32 in model units, named for the record."""

    name: str
    map_points: np.ndarray
    scan_points: np.ndarray


class _RecordingBlocks(OnnxBlocks):
    """OnnxBlocks that keep a copy of every input they are given, per graph."""

    def __init__(self, manifest, threads: int):
        super().__init__(manifest, threads=threads)
        self.feeds: dict[str, list[dict]] = {}

    def run(self, name: str, inputs: dict):
        feeds = checked_feeds(self.manifest.graphs[name], inputs, name)
        self.feeds.setdefault(name, []).append({k: np.array(v) for k, v in feeds.items()})
        return super().run(name, inputs)


def record_feeds(model_dir: Path, pairs: list[CloudPair], threads: int) -> dict[str, list[dict]]:
    """graph -> the input dicts the float32 pipeline gave it on ``pairs`` (map side and query,
    converted to the graphs' dtypes)."""
    manifest = load_model_dir(model_dir)
    blocks = _RecordingBlocks(manifest, threads)
    registrar = Registrar.from_blocks(manifest.config, blocks, threads=threads,
                                      calibration=manifest.calibration)
    for pair in pairs:
        registrar.register(None, pair.scan_points, map_cache=registrar.index_map(pair.map_points))
    return blocks.feeds


class _FeedReader(CalibrationDataReader):
    """onnxruntime.quantization's calibration reader over recorded feeds (read once)."""

    def __init__(self, feeds: list[dict]):
        self._feeds = iter(feeds)

    def get_next(self):
        return next(self._feeds, None)


def _constant_weight_matmuls(model: onnx.ModelProto) -> list[str]:
    weights = {init.name for init in model.graph.initializer}
    return [node.name for node in model.graph.node
            if node.op_type in ("MatMul", "Gemm") and len(node.input) > 1 and
            node.input[1] in weights]


def convert_int8(source: Path, target: Path, calibration: list[dict]) -> bool:
    """Static QDQ int8 of ``source`` into ``target``; False when it has no constant-weight
    MatMul / Gemm to quantise."""
    nodes = _constant_weight_matmuls(onnx.load(str(source)))
    if not nodes:
        return False
    reader = _FeedReader(calibration)
    with tempfile.TemporaryDirectory() as scratch:
        prepared = Path(scratch) / "prepared.onnx"
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=True)
        quantize_static(str(prepared), str(target), reader, quant_format=QuantFormat.QDQ,
                        per_channel=True, weight_type=QuantType.QInt8,
                        activation_type=QuantType.QUInt8, nodes_to_quantize=nodes,
                        op_types_to_quantize=["MatMul", "Gemm"])
    return True


def convert_int8_dynamic(source: Path, target: Path, calibration: list[dict]) -> bool:
    """Dynamic int8 of ``source``: the same constant-weight MatMul / Gemm with int8 per-channel
    weights, the activations' ranges taken from each input as it runs (no calibration)."""
    nodes = _constant_weight_matmuls(onnx.load(str(source)))
    if not nodes:
        return False
    quantize_dynamic(str(source), str(target), per_channel=True, weight_type=QuantType.QInt8,
                     nodes_to_quantize=nodes, op_types_to_quantize=["MatMul", "Gemm"])
    return True


def convert_fp16(source: Path, target: Path, calibration: list[dict]) -> bool:
    """float16 weights and tensors with float32 inputs and outputs."""
    from onnxruntime.transformers.float16 import convert_float_to_float16

    onnx.save(convert_float_to_float16(onnx.load(str(source)), keep_io_types=True), str(target))
    return True


#: precision -> its conversions, tried in turn; a block takes the fastest one within the limits.
CONVERTERS = {"int8": {"static": convert_int8, "dynamic": convert_int8_dynamic},
              "fp16": {"fp16": convert_fp16}}


def _session(path: Path, threads: int) -> onnxruntime.InferenceSession:
    return onnxruntime.InferenceSession(str(path), sess_options=session_options(threads),
                                        providers=["CPUExecutionProvider"])


def _run_all(session, feeds: list[dict]) -> list[list[np.ndarray]]:
    return [session.run(None, feed) for feed in feeds]


def fastest_alternating(first, second, feeds: list[dict], repeats: int) -> tuple[float, float]:
    """The fastest of ``repeats`` runs over ``feeds`` of two sessions, timed in turn (first,
    second, first, ...) so that a slower or busier moment of the machine hits both alike."""
    times = ([], [])
    for _ in range(repeats):
        for slot, session in enumerate((first, second)):
            start = time.perf_counter()
            _run_all(session, feeds)
            times[slot].append(time.perf_counter() - start)
    return min(times[0]), min(times[1])


def relative_difference(reference: list[list[np.ndarray]], converted: list[list[np.ndarray]]) -> float:
    """max over feeds and outputs of max |converted - reference| / max |reference|."""
    worst = 0.0
    for ref_outputs, outputs in zip(reference, converted):
        for ref, out in zip(ref_outputs, outputs):
            ref, out = np.asarray(ref, dtype=np.float64), np.asarray(out, dtype=np.float64)
            scale = float(np.max(np.abs(ref))) if ref.size else 0.0
            worst = max(worst, float(np.max(np.abs(out - ref))) / max(scale, 1e-12)
                        if ref.size else 0.0)
    return worst


def judge_block(source: Path, target: Path, precision: str, calibration: list[dict],
                check: list[dict], criteria: PrecisionCriteria) -> dict:
    """Convert one block every way ``precision`` has and measure each (``measure_variant``);
    the fastest variant within the limits is left at ``target``. Returns {"kept", "variant",
    "reason", "variants": {name: measurement}}."""
    if not calibration or not check:
        return {"kept": False, "reason": "not run on the calibration and check pairs"}
    variants = {}
    with tempfile.TemporaryDirectory() as scratch:
        for variant, convert in CONVERTERS[precision].items():
            path = Path(scratch) / f"{variant}.onnx"
            if convert(source, path, calibration):
                variants[variant] = measure_variant(source, path, calibration, check, criteria)
                variants[variant]["path"] = path
        passing = [name for name, row in variants.items() if row["kept"]]
        best = min(passing, key=lambda name: variants[name]["ms_converted"]) if passing else None
        if best is not None:
            shutil.copyfile(variants[best]["path"], target)
    for row in variants.values():
        row.pop("path")
    if not variants:
        return {"kept": False, "reason": "nothing to convert", "variants": {}}
    reason = f"{best}: within the limits" if best else \
        "; ".join(f"{name}: {row['reason']}" for name, row in variants.items())
    return {"kept": best is not None, "variant": best, "reason": reason, "variants": variants}


def measure_variant(source: Path, converted: Path, calibration: list[dict], check: list[dict],
                    criteria: PrecisionCriteria) -> dict:
    """{"kept", "max_rel", "ms_float32", "ms_converted", "speedup", "reason"} of one converted
    graph against its float32 source (times over all recorded feeds, calibration and check)."""
    reference_session = _session(source, criteria.threads)
    converted_session = _session(converted, criteria.threads)
    max_rel = relative_difference(_run_all(reference_session, check),
                                  _run_all(converted_session, check))
    feeds = calibration + check
    base, fast = fastest_alternating(reference_session, converted_session, feeds,
                                     criteria.repeats)
    speedup = base / max(fast, 1e-12)
    reasons = []
    if max_rel == 0.0:
        reasons.append("the conversion changed no output")
    if max_rel > criteria.max_rel:
        reasons.append(f"relative difference {max_rel:.3g} > {criteria.max_rel:g}")
    if speedup < criteria.min_speedup:
        reasons.append(f"speed-up {speedup:.2f} < {criteria.min_speedup:g}")
    return {"kept": not reasons, "max_rel": max_rel, "ms_float32": 1e3 * base,
            "ms_converted": 1e3 * fast, "speedup": speedup,
            "reason": "; ".join(reasons) or "within the limits"}


def pipeline_agreement(model_dir: Path, precision: str, pairs: list[CloudPair],
                       threads: int) -> list[dict]:
    """The float32 and the ``precision`` pipelines on ``pairs`` (final ICP on): registered flags
    and the difference of the transforms."""
    answers = {}
    for name in ("float32", precision):
        registrar = Registrar(model_dir, threads=threads, precision=name)
        answers[name] = [registrar.register(pair.map_points, pair.scan_points) for pair in pairs]
    rows = []
    for pair, base, other in zip(pairs, answers["float32"], answers[precision]):
        delta = np.linalg.inv(base.transformation) @ other.transformation
        rows.append({"pair": pair.name, "float32_registered": bool(base.registered),
                     f"{precision}_registered": bool(other.registered),
                     "translation_m": float(np.linalg.norm(delta[:3, 3])),
                     "rotation_deg": float(rotation_error_deg(base.transformation[:3, :3],
                                                              other.transformation[:3, :3]))})
    return rows


def check_can_add(model_dir: Path, precision: str, force: bool):
    """The folder's Manifest, once ``precision`` may be added to it (UppnetError otherwise)."""
    manifest = load_model_dir(model_dir)
    if precision not in CONVERTERS:
        raise UppnetError(f"--precision must be one of {', '.join(CONVERTERS)} (float32 is the "
                          "exported graphs), got " + repr(precision))
    if precision in manifest.precisions and not force:
        raise UppnetError(f"model already has {precision} graphs (pass --force to replace "
                          "them)", Path(model_dir) / MANIFEST_NAME)
    return manifest


def add_precision(model_dir: str | Path, precision: str, calibration_pairs: list[CloudPair],
                  check_pairs: list[CloudPair], criteria: PrecisionCriteria = PrecisionCriteria(),
                  force: bool = False, progress=None) -> dict:
    """Add ``precision``'s graphs to the model folder (module docstring); returns its record.

    UppnetError: an unknown precision, one the folder has already (without ``force``), no pair.
    ``progress``: None, or a callable given one line per block as it is judged.
    """
    folder = Path(model_dir).resolve()
    manifest = check_can_add(folder, precision, force)
    if not calibration_pairs or not check_pairs:
        raise UppnetError("need at least one calibration pair and one check pair")
    calibration = record_feeds(folder, calibration_pairs, criteria.threads)
    check = record_feeds(folder, check_pairs, criteria.threads)
    blocks, graphs = {}, {}
    with tempfile.TemporaryDirectory(dir=folder.parent) as scratch:
        for name in manifest.graphs:
            target = Path(scratch) / f"{name}.{precision}.onnx"
            blocks[name] = judge_block(manifest.graph_path(name), target, precision,
                                       calibration.get(name, []), check.get(name, []), criteria)
            if progress is not None:
                progress(f"{name}: {_describe(blocks[name])}")
            if blocks[name]["kept"]:
                graphs[name] = {"file": target.name, "sha256": sha256_file(target)}
        _replace_precision_files(folder, manifest, precision, Path(scratch), graphs)
    record = {"created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "onnxruntime": onnxruntime.__version__, "criteria": asdict(criteria),
              "calibration_pairs": [p.name for p in calibration_pairs],
              "check_pairs": [p.name for p in check_pairs], "blocks": blocks}
    _save_precision(folder, manifest, precision, graphs, record)
    record["pipeline"] = pipeline_agreement(folder, precision, check_pairs, criteria.threads)
    _save_precision(folder, load_model_dir(folder), precision, graphs, record)
    return record


def _describe(block: dict) -> str:
    measured = ", ".join(f"{name} {row['max_rel']:.2g} rel, {row['ms_float32']:.1f} -> "
                         f"{row['ms_converted']:.1f} ms" for name, row in
                         block.get("variants", {}).items())
    verdict = f"{block['variant']} kept" if block["kept"] else \
        f"float32 kept ({block['reason']})"
    return verdict + (f" [{measured}]" if measured else "")


def _replace_precision_files(folder: Path, manifest, precision: str, scratch: Path,
                             graphs: dict) -> None:
    for old in manifest.precisions.get(precision, {}).get("graphs", {}).values():
        (folder / old["file"]).unlink(missing_ok=True)
    for entry in graphs.values():
        shutil.move(str(scratch / entry["file"]), str(folder / entry["file"]))


def _save_precision(folder: Path, manifest, precision: str, graphs: dict, record: dict) -> None:
    precisions = {**manifest.precisions, precision: {"graphs": graphs, "record": record}}
    ordered = {name: precisions[name] for name in PRECISIONS if name in precisions}
    updated = replace(manifest, precisions=ordered)
    write_text_atomic(folder / MANIFEST_NAME, json.dumps(updated.to_dict(), indent=2) + "\n")
