"""Where ``uppnet-infer`` finds its model: ``--model`` a folder or a shipped model's name.

Without ``--model``: ``$UPPNET_MODEL_DIR`` when set, else the shipped model ``uppnet-default`` of the package
``uppnet_models`` (the repository's top-level ``models/`` folder, installed as package data: its
``manifest.json`` and ``*.onnx`` graphs), found with importlib.resources, so an installed
``uppnet-infer`` works from any folder, editable install or wheel alike.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from uppnet_runtime.errors import UppnetError

MODEL_DIR_VARIABLE = "UPPNET_MODEL_DIR"
MODEL_PACKAGE = "uppnet_models"
DEFAULT_MODEL_NAME = "uppnet-default"
MANIFEST_NAME = "manifest.json"


def shipped_model_dir() -> Path:
    """The folder of the shipped model inside the installed ``uppnet_models`` package.

    Raises:
        UppnetError: the package is not installed, or holds no ``uppnet-default/manifest.json``.
    """
    try:
        root = resources.files(MODEL_PACKAGE)
    except ModuleNotFoundError:
        raise UppnetError(f"the shipped model package {MODEL_PACKAGE!r} is not installed; give "
                          f"--model DIR or set ${MODEL_DIR_VARIABLE}") from None
    folder = root / DEFAULT_MODEL_NAME
    if not folder.joinpath(MANIFEST_NAME).is_file():
        raise UppnetError(f"the installed package {MODEL_PACKAGE!r} holds no "
                          f"{DEFAULT_MODEL_NAME}/{MANIFEST_NAME}; give --model DIR or set "
                          f"${MODEL_DIR_VARIABLE}", folder)
    # Wheels and editable installs keep package data as plain files: a real folder on disk.
    return Path(str(folder))


def default_model_dir() -> Path:
    """``$UPPNET_MODEL_DIR`` when set (not checked here: the manifest loader does that), else
    :func:`shipped_model_dir`."""
    override = os.environ.get(MODEL_DIR_VARIABLE)
    if override:
        return Path(override)
    return shipped_model_dir()


def shipped_models() -> dict[str, Path]:
    """Every model the installed ``uppnet_models`` package holds, by its short name: a folder
    ``uppnet-NAME`` with a manifest.json is ``NAME`` (``uppnet-default`` is ``default``).
    Empty when the package is not installed."""
    try:
        root = Path(str(resources.files(MODEL_PACKAGE)))
    except ModuleNotFoundError:
        return {}
    return {folder.name.removeprefix("uppnet-"): folder for folder in sorted(root.iterdir())
            if folder.name.startswith("uppnet-") and (folder / MANIFEST_NAME).is_file()}


def resolve_model(value: str | Path | None) -> Path:
    """The folder ``--model`` names: None, the default (:func:`default_model_dir`); an existing
    folder, itself; else a shipped model's short or full name (``indoor``, ``uppnet-indoor``).

    Raises:
        UppnetError: neither a folder nor a shipped model's name (the message lists those).
    """
    if value is None:
        return default_model_dir()
    path = Path(value)
    if path.is_dir():
        return path
    shipped = shipped_models()
    name = str(value).removeprefix("uppnet-")
    if name in shipped and len(path.parts) == 1:
        return shipped[name]
    names = ", ".join(shipped) or "none installed"
    raise UppnetError(f"model folder not found, nor is it a shipped model's name (shipped: "
                      f"{names})", path)


def add_model_options(parser) -> None:
    """``--model DIR|NAME``, ``--precision`` and ``--provider`` of the commands that load a model."""
    names = ", ".join(shipped_models()) or "none installed"
    parser.add_argument("--model", type=Path, default=None,
                        help=f"model folder, or the name of a shipped model (shipped: {names}); "
                             f"without it, $UPPNET_MODEL_DIR or the shipped models/uppnet-default")
    from uppnet_runtime.manifest import PRECISIONS

    parser.add_argument("--precision", choices=PRECISIONS, default="float32",
                        help="graphs to run: float32 (default) or a precision the model folder "
                             "holds (uppnet-export --precision); blocks it does not replace "
                             "run in float32")
    parser.add_argument("--provider", default=None,
                        help="onnxruntime execution provider, e.g. openvino or cuda when "
                             "installed (default: the CPU provider, also every fallback)")


def registrar_from_args(args, settings=None, threads: int | None = None):
    """The Registrar of ``--model``, ``--precision`` and ``--provider`` (``add_model_options``)."""
    from uppnet_runtime.pipeline import Registrar

    return Registrar(resolve_model(args.model), settings, threads=threads,
                     precision=args.precision, provider=args.provider)
