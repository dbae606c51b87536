"""The model folder's manifest: what an exported UPPNet is made of, and its checks.

A model folder holds ``manifest.json`` and one ONNX graph per learned block. The manifest records
everything the runtime needs and nothing it must guess:

```
{
  "format_version": 2,
  "config": {...ModelConfig.to_dict(): "geometry", "network", "matching", "pose" objects...},
  "graphs": {"<block>": {"file": "<block>.onnx", "sha256": "<hex>",
                         "inputs":  [{"name": "points", "dtype": "float32", "shape": ["n", 3]}],
                         "outputs": [{"name": "features", "dtype": "float32", "shape": ["n", 64]}]}},
  "constants": {"<learned scalar>": <float>},
  "opset": 20, "torch_version": "2.13.0+cpu",
  "parity": {"<block>": {"max_abs": <float>, "max_rel": <float>}, ...},
  "created": "<ISO 8601 UTC>",
  "checkpoint": {"file": "<name>", "sha256": "<hex>"},
  "calibration": {"file": "calibration.json", "sha256": "<hex>"},    (optional)
  "precisions": {"int8": {"graphs": {"<block>": {"file": "<block>.int8.onnx", "sha256": "<hex>"}},
                          "record": {...how they were made and measured...}}}     (optional)
}
```

``precisions`` holds graphs derived from the float32 ones (``uppnet-export --precision``): a
precision lists only the blocks it replaces; every other block runs its float32 graph. Their
files are hash-checked like the float32 graphs.

A shape entry is an int for a fixed size or a string naming a dynamic size. ``load_model_dir``
refuses a folder it does not understand with one-line UppnetErrors. ``calibration.json``
(``uppnet_runtime.verification.Calibration``, written by ``uppnet-train calibrate``) is checked by
its sha256 like the graphs; without it the decision falls back to the pose section's minimums. Format 1 (the same manifest
with ``config`` as one flat record) is read and converted (``ModelConfig.from_flat_dict``); any
other version is refused. This module never imports torch.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.verification import Calibration

FORMAT_VERSION = 2
#: Older formats this runtime converts on load (format 1: the flat config record).
CONVERTED_FORMAT_VERSIONS = (1,)
MANIFEST_NAME = "manifest.json"

#: Bytes read per step when hashing a file (the file is never held in memory at once).
HASH_CHUNK_BYTES = 1 << 20

#: Element types a graph input or output may declare.
TENSOR_DTYPES = ("float32", "int64", "bool")

_OPTIONAL_KEYS = ("calibration", "precisions", "runtime")
#: The precisions a model folder may hold graphs of; float32 is the exported graphs themselves.
PRECISIONS = ("float32", "int8", "fp16")
CALIBRATION_NAME = "calibration.json"
#: The runtime settings a model was measured with (``uppnet_runtime.settings.with_model_defaults``).
RUNTIME_NAME = "runtime.json"
_REQUIRED_KEYS = ("format_version", "config", "graphs", "constants", "opset", "torch_version",
                  "parity", "created", "checkpoint")


@dataclass(frozen=True)
class TensorSpec:
    """One named input or output of a graph.

    Attributes:
        name: the ONNX value name.
        dtype: one of TENSOR_DTYPES.
        shape: per dimension an int (fixed size) or a str (the name of a dynamic size).
    """

    name: str
    dtype: str
    shape: tuple[int | str, ...]

    @property
    def dynamic_dims(self) -> tuple[int, ...]:
        """Indices of the dimensions whose size is dynamic."""
        return tuple(i for i, dim in enumerate(self.shape) if isinstance(dim, str))

    def to_dict(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class GraphSpec:
    """One ONNX graph of the model folder.

    Attributes:
        file: file name inside the model folder (no directories).
        sha256: hex digest of the file's bytes.
        inputs: the graph inputs, in the graph's order.
        outputs: the graph outputs, in the graph's order.
    """

    file: str
    sha256: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def to_dict(self) -> dict:
        return {"file": self.file, "sha256": self.sha256,
                "inputs": [spec.to_dict() for spec in self.inputs],
                "outputs": [spec.to_dict() for spec in self.outputs]}


@dataclass(frozen=True)
class Manifest:
    """The parsed manifest of a model folder.

    Attributes:
        format_version: FORMAT_VERSION.
        config: the model configuration the graphs were exported with.
        graphs: block name -> GraphSpec.
        constants: learned scalars used by the NumPy stages (e.g. Sinkhorn slack scores).
        opset: the ONNX opset of the graphs.
        torch_version: the torch version that exported them.
        parity: per block (and for the pipeline) the differences to torch measured at export.
        created: ISO 8601 UTC time of the export.
        checkpoint: {"file": name, "sha256": hex} of the source checkpoint.
        model_dir: the folder the manifest was loaded from (None for one built in memory).
    """

    format_version: int
    config: ModelConfig
    graphs: dict[str, GraphSpec]
    constants: dict[str, float]
    opset: int
    torch_version: str
    parity: dict
    created: str
    checkpoint: dict
    model_dir: Path | None = field(default=None, compare=False)
    calibration: Calibration | None = None
    calibration_file: dict | None = None
    precisions: dict = field(default_factory=dict)
    runtime_defaults: dict | None = None
    runtime_file: dict | None = None

    def graph_path(self, name: str, precision: str = "float32") -> Path:
        """Absolute path of the ONNX file of block ``name`` at ``precision`` (the float32 graph
        where that precision does not replace the block)."""
        if self.model_dir is None:
            raise UppnetError(f"manifest has no model folder to find graph '{name}' in")
        if name not in self.graphs:
            raise UppnetError(f"model has no graph '{name}'", self.model_dir / MANIFEST_NAME)
        replaced = self.precision_graphs(precision)
        return self.model_dir / (replaced[name]["file"] if name in replaced
                                 else self.graphs[name].file)

    def precision_graphs(self, precision: str) -> dict:
        """block -> {"file", "sha256"} of the graphs ``precision`` replaces ({} for float32);
        UppnetError when the folder has no graphs of that precision."""
        if precision == "float32":
            return {}
        if precision not in PRECISIONS:
            raise UppnetError(f"unknown precision '{precision}' (known: {', '.join(PRECISIONS)})")
        if precision not in self.precisions:
            raise UppnetError(f"model has no {precision} graphs (make them with uppnet-export "
                              f"--precision {precision} MODEL_DIR)", self._manifest_path())
        return self.precisions[precision]["graphs"]

    def constant(self, name: str) -> float:
        """The learned scalar ``name``; UppnetError when the manifest lacks it."""
        if name not in self.constants:
            raise UppnetError(f"manifest has no constant '{name}'", self._manifest_path())
        return self.constants[name]

    def fingerprint(self, precision: str = "float32") -> str:
        """sha256 over the graphs' hashes and the constants: identifies the model's numbers (at
        ``precision``: its graphs' hashes replace those of the blocks it replaces)."""
        digest = hashlib.sha256()
        replaced = self.precision_graphs(precision)
        for name in sorted(self.graphs):
            sha = replaced[name]["sha256"] if name in replaced else self.graphs[name].sha256
            digest.update(f"{name}={sha};".encode())
        digest.update(json.dumps(self.constants, sort_keys=True).encode())
        digest.update(json.dumps(self.config.to_dict(), sort_keys=True).encode())
        return digest.hexdigest()

    def with_calibration(self, calibration: Calibration) -> "Manifest":
        """Write ``calibration.json`` into the model folder and return the manifest that records
        it (the caller saves the manifest)."""
        if self.model_dir is None:
            raise UppnetError("manifest has no model folder to write the calibration into")
        path = self.model_dir / CALIBRATION_NAME
        write_text_atomic(path, json.dumps(calibration.to_dict(), indent=2) + "\n")
        return replace(self, calibration=calibration,
                       calibration_file={"file": CALIBRATION_NAME, "sha256": sha256_file(path)})

    def with_runtime_defaults(self, values: dict) -> "Manifest":
        """Write ``runtime.json`` (``values``: {section: {field: value}}, checked by the caller
        with ``settings.with_model_defaults``) into the model folder and return the manifest
        that records it (the caller saves the manifest)."""
        if self.model_dir is None:
            raise UppnetError("manifest has no model folder to write the runtime defaults into")
        path = self.model_dir / RUNTIME_NAME
        write_text_atomic(path, json.dumps(values, indent=2) + "\n")
        return replace(self, runtime_defaults=dict(values),
                       runtime_file={"file": RUNTIME_NAME, "sha256": sha256_file(path)})

    def to_dict(self) -> dict:
        return {"format_version": self.format_version, "config": self.config.to_dict(),
                "graphs": {name: spec.to_dict() for name, spec in self.graphs.items()},
                "constants": dict(self.constants), "opset": self.opset,
                "torch_version": self.torch_version, "parity": self.parity,
                "created": self.created, "checkpoint": dict(self.checkpoint),
                **({} if self.calibration_file is None else
                   {"calibration": dict(self.calibration_file)}),
                **({} if self.runtime_file is None else {"runtime": dict(self.runtime_file)}),
                **({"precisions": self.precisions} if self.precisions else {})}

    def save(self, folder: str | Path) -> Path:
        """Write ``manifest.json`` into ``folder``; returns its path."""
        path = Path(folder) / MANIFEST_NAME
        path.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=False) + "\n")
        return path

    def _manifest_path(self) -> Path | None:
        return None if self.model_dir is None else self.model_dir / MANIFEST_NAME


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in HASH_CHUNK_BYTES steps."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(HASH_CHUNK_BYTES), b""):
            digest.update(chunk)
    return digest.hexdigest()


def load_model_dir(model_dir: str | Path, verify_hashes: bool = True) -> Manifest:
    """Parse and check the manifest of a model folder.

    Args:
        model_dir: folder holding ``manifest.json`` and the ONNX graphs.
        verify_hashes: recompute every graph's sha256 and compare it with the manifest.

    Returns:
        The Manifest (model_dir set to the resolved folder).

    Raises:
        UppnetError: missing folder or manifest, invalid JSON, another format version, a missing
            or malformed entry, unknown config keys, a missing graph file, a hash mismatch.
    """
    folder = Path(model_dir)
    manifest_path = folder / MANIFEST_NAME
    values = _read_manifest(folder)
    version = _checked_version_and_keys(values, manifest_path)
    config = _parse_config(values["config"], version, manifest_path)
    graphs = _parse_graphs(values["graphs"], manifest_path)
    constants = _parse_constants(values["constants"], manifest_path)
    opset = _checked_scalars(values, manifest_path)
    resolved = folder.resolve()
    _check_graph_files(graphs, resolved, verify_hashes)
    calibration, calibration_file = _load_calibration(values.get("calibration"), resolved,
                                                      manifest_path, verify_hashes)
    # {section: {field: value}}, checked by settings.with_model_defaults when a Registrar loads
    runtime_values, runtime_file = _load_side_file(values.get("runtime"), RUNTIME_NAME,
                                                   "runtime defaults", resolved, manifest_path,
                                                   verify_hashes)
    precisions = _parse_precisions(values.get("precisions", {}), graphs, resolved, manifest_path,
                                   verify_hashes)
    return Manifest(format_version=FORMAT_VERSION, config=config, graphs=graphs, constants=constants,
                    opset=opset, torch_version=values["torch_version"], parity=values["parity"],
                    created=values["created"], checkpoint=values["checkpoint"],
                    model_dir=resolved, calibration=calibration, calibration_file=calibration_file,
                    precisions=precisions, runtime_defaults=runtime_values,
                    runtime_file=runtime_file)


def _parse_precisions(raw: object, graphs: dict[str, GraphSpec], folder: Path,
                      manifest_path: Path, verify_hashes: bool) -> dict:
    """The manifest's ``precisions`` after checking names, blocks, files and hashes."""
    if not isinstance(raw, dict):
        raise UppnetError("manifest 'precisions' must be an object", manifest_path)
    for precision, entry in raw.items():
        if precision not in PRECISIONS or precision == "float32":
            raise UppnetError(f"manifest 'precisions' has unknown precision '{precision}' "
                              f"(known: {', '.join(PRECISIONS[1:])})", manifest_path)
        if not isinstance(entry, dict) or not isinstance(entry.get("graphs"), dict) or \
                not isinstance(entry.get("record", {}), dict):
            raise UppnetError(f"manifest precision '{precision}' must hold 'graphs' and "
                              "'record' objects", manifest_path)
        for name, graph in entry["graphs"].items():
            if name not in graphs:
                raise UppnetError(f"manifest precision '{precision}' replaces unknown graph "
                                  f"'{name}'", manifest_path)
            if not isinstance(graph, dict) or set(graph) != {"file", "sha256"}:
                raise UppnetError(f"manifest precision '{precision}' graph '{name}' must be "
                                  "{'file': ..., 'sha256': ...}", manifest_path)
            path = folder / graph["file"]
            if not path.is_file():
                raise UppnetError(f"{precision} graph '{name}' file is missing", path)
            if verify_hashes and sha256_file(path) != graph["sha256"]:
                raise UppnetError(f"sha256 of {precision} graph '{name}' does not match the "
                                  "manifest (file changed or corrupt)", path)
    return raw


def _read_manifest(folder: Path) -> dict:
    """The JSON object of ``folder``'s manifest (the folder and the file checked first)."""
    if not folder.is_dir():
        raise UppnetError("model folder not found", folder)
    manifest_path = folder / MANIFEST_NAME
    if not manifest_path.is_file():
        raise UppnetError(f"not a model folder: {MANIFEST_NAME} not found", folder)
    try:
        values = json.loads(manifest_path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise UppnetError("manifest is not UTF-8 text", manifest_path) from None
    except json.JSONDecodeError as exc:
        raise UppnetError(f"manifest is not valid JSON ({exc.msg} at line {exc.lineno})",
                          manifest_path) from None
    if not isinstance(values, dict):
        raise UppnetError("manifest must hold a JSON object", manifest_path)
    return values


def _checked_version_and_keys(values: dict, manifest_path: Path) -> int:
    """The manifest's format version, after checking that this runtime reads it and that the
    manifest has every required key and no unknown one."""
    version = values.get("format_version")
    if version != FORMAT_VERSION and version not in CONVERTED_FORMAT_VERSIONS:
        raise UppnetError(f"model manifest format {version} is not supported by this runtime "
                          f"(expects {FORMAT_VERSION})", manifest_path)
    missing = [key for key in _REQUIRED_KEYS if key not in values]
    if missing:
        raise UppnetError(f"manifest lacks {missing}", manifest_path)
    unknown = sorted(set(values) - set(_REQUIRED_KEYS) - set(_OPTIONAL_KEYS))
    if unknown:
        raise UppnetError(f"manifest has unknown keys {unknown}", manifest_path)
    return version


def _parse_config(raw: object, version: int, manifest_path: Path) -> ModelConfig:
    """The manifest's ``config`` (format 1: the flat record, converted)."""
    if not isinstance(raw, dict):
        raise UppnetError("manifest 'config' must be an object", manifest_path)
    try:
        return ModelConfig.from_flat_dict(raw, source=manifest_path) \
            if version == 1 else ModelConfig.from_dict(raw, source=manifest_path)
    except TypeError as exc:
        raise UppnetError(f"manifest 'config' is malformed ({exc})", manifest_path) from None


def _checked_scalars(values: dict, manifest_path: Path) -> int:
    """The manifest's opset, after checking the types of opset, torch_version, created,
    parity and checkpoint."""
    opset = values["opset"]
    if isinstance(opset, bool) or not isinstance(opset, int) or opset < 1:
        raise UppnetError(f"manifest 'opset' must be a positive integer, got {opset!r}",
                          manifest_path)
    for key in ("torch_version", "created"):
        if not isinstance(values[key], str):
            raise UppnetError(f"manifest '{key}' must be a string", manifest_path)
    for key in ("parity", "checkpoint"):
        if not isinstance(values[key], dict):
            raise UppnetError(f"manifest '{key}' must be an object", manifest_path)
    return opset


def _check_graph_files(graphs: dict[str, GraphSpec], folder: Path, verify_hashes: bool) -> None:
    """Every graph's file exists in ``folder`` (and, with ``verify_hashes``, has its sha256)."""
    for name, spec in graphs.items():
        graph_file = folder / spec.file
        if not graph_file.is_file():
            raise UppnetError(f"graph '{name}' file is missing", graph_file)
        if verify_hashes and sha256_file(graph_file) != spec.sha256:
            raise UppnetError(f"sha256 of graph '{name}' does not match the manifest "
                              "(file changed or corrupt)", graph_file)


def _load_calibration(entry, folder: Path, manifest_path: Path,
                      verify_hashes: bool) -> tuple[Calibration | None, dict | None]:
    """The calibration a manifest entry {"file", "sha256"} names, hash-checked (None: none)."""
    values, entry = _load_side_file(entry, CALIBRATION_NAME, "calibration", folder,
                                    manifest_path, verify_hashes)
    if values is None:
        return None, None
    return Calibration.from_dict(values, source=folder / CALIBRATION_NAME), entry


def _load_side_file(entry, name: str, what: str, folder: Path, manifest_path: Path,
                    verify_hashes: bool) -> tuple[object, dict | None]:
    """The JSON of the file ``name`` a manifest entry {"file", "sha256"} names, hash-checked,
    and the entry ((None, None): no entry)."""
    if entry is None:
        return None, None
    key = name.removesuffix(".json")
    if not isinstance(entry, dict) or set(entry) != {"file", "sha256"} or entry["file"] != name:
        raise UppnetError(f"manifest '{key}' must be {{'file': '{name}', 'sha256': ...}}",
                          manifest_path)
    path = folder / name
    if not path.is_file():
        raise UppnetError(f"{what} file is missing", path)
    if verify_hashes and sha256_file(path) != entry["sha256"]:
        raise UppnetError(f"sha256 of the {what} does not match the manifest (file changed "
                          "or corrupt)", path)
    try:
        return json.loads(path.read_text(encoding="utf-8")), dict(entry)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UppnetError(f"{what} is not valid JSON", path) from None


def _parse_graphs(raw: object, source: Path) -> dict[str, GraphSpec]:
    if not isinstance(raw, dict) or not raw:
        raise UppnetError("manifest 'graphs' must be a non-empty object", source)
    graphs = {}
    for name, entry in raw.items():
        if not isinstance(entry, dict):
            raise UppnetError(f"graph '{name}' entry must be an object", source)
        lacking = [key for key in ("file", "sha256", "inputs", "outputs") if key not in entry]
        if lacking:
            raise UppnetError(f"graph '{name}' lacks {lacking}", source)
        file_name = entry["file"]
        if not isinstance(file_name, str) or not file_name or Path(file_name).name != file_name \
                or file_name in (".", ".."):
            raise UppnetError(f"graph '{name}' file must be a plain file name, got {file_name!r}",
                              source)
        digest = entry["sha256"]
        if not isinstance(digest, str) or len(digest) != 64 \
                or any(c not in "0123456789abcdef" for c in digest):
            raise UppnetError(f"graph '{name}' sha256 must be 64 lowercase hex digits", source)
        graphs[name] = GraphSpec(file=file_name, sha256=digest,
                                 inputs=_parse_tensors(entry["inputs"], f"graph '{name}' inputs",
                                                       source),
                                 outputs=_parse_tensors(entry["outputs"],
                                                        f"graph '{name}' outputs", source))
    return graphs


def _parse_tensors(raw: object, what: str, source: Path) -> tuple[TensorSpec, ...]:
    if not isinstance(raw, list) or not raw:
        raise UppnetError(f"{what} must be a non-empty list", source)
    specs = []
    for entry in raw:
        if not isinstance(entry, dict) or set(entry) != {"name", "dtype", "shape"}:
            raise UppnetError(f"{what}: each entry needs exactly name, dtype and shape", source)
        name, dtype, shape = entry["name"], entry["dtype"], entry["shape"]
        if not isinstance(name, str) or not name:
            raise UppnetError(f"{what}: name must be a non-empty string", source)
        if dtype not in TENSOR_DTYPES:
            raise UppnetError(f"{what}: '{name}' has dtype {dtype!r}, expected one of "
                              f"{list(TENSOR_DTYPES)}", source)
        if not isinstance(shape, list) or not all(
                (isinstance(d, int) and not isinstance(d, bool) and d >= 0)
                or (isinstance(d, str) and d) for d in shape):
            raise UppnetError(f"{what}: '{name}' shape must list ints and dimension names",
                              source)
        specs.append(TensorSpec(name=name, dtype=dtype, shape=tuple(shape)))
    names = [spec.name for spec in specs]
    if len(set(names)) != len(names):
        raise UppnetError(f"{what}: duplicate names {names}", source)
    return tuple(specs)


def _parse_constants(raw: object, source: Path) -> dict[str, float]:
    if not isinstance(raw, dict):
        raise UppnetError("manifest 'constants' must be an object", source)
    constants = {}
    for name, value in raw.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            raise UppnetError(f"constant '{name}' must be a finite number, got {value!r}", source)
        constants[name] = float(value)
    return constants
