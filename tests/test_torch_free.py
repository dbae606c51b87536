"""The runtime package must import, and keep working, on a machine without torch."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

RUNTIME_DIR = Path(__file__).resolve().parents[1] / "runtime"

# Installed first in the child interpreter: any import of torch or torch.* fails, as it would where
# torch is not installed.
BLOCK_TORCH = textwrap.dedent(
    """
    import sys

    class _NoTorch:
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch."):
                raise ImportError(f"torch is blocked in this test ({name})")
            return None

    sys.meta_path.insert(0, _NoTorch())
    for _loaded in [n for n in sys.modules if n == "torch" or n.startswith("torch.")]:
        del sys.modules[_loaded]
    """
)

IMPORT_EVERY_RUNTIME_MODULE = textwrap.dedent(
    """
    import importlib
    import pkgutil

    try:
        import torch  # noqa: F401
    except ImportError:
        print("TORCH_BLOCKED")
    else:
        print("TORCH_IMPORTED")
        raise SystemExit(3)

    import uppnet_runtime

    names = sorted(info.name for info in pkgutil.iter_modules(uppnet_runtime.__path__))
    failed = []
    for name in names:
        try:
            importlib.import_module(f"uppnet_runtime.{name}")
        except Exception as exc:  # report every module, not only the first failure
            failed.append(f"uppnet_runtime.{name}: {type(exc).__name__}: {exc}")
    torch_loaded = sorted(n for n in sys.modules if n == "torch" or n.startswith("torch."))
    print("MODULES " + " ".join(names))
    for line in failed:
        print("FAILED " + line)
    if torch_loaded:
        print("TORCH_LOADED " + " ".join(torch_loaded))
    raise SystemExit(1 if failed or torch_loaded else 0)
    """
)


def _run_without_torch(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", BLOCK_TORCH + code],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_blocker_really_blocks_torch():
    result = _run_without_torch("import torch\n")
    assert result.returncode != 0
    assert "torch is blocked in this test" in result.stderr
    result = _run_without_torch("import torch.nn\n")
    assert result.returncode != 0


def test_every_runtime_module_imports_without_torch():
    result = _run_without_torch(IMPORT_EVERY_RUNTIME_MODULE)
    report = result.stdout + result.stderr
    assert "TORCH_BLOCKED" in result.stdout, report
    modules_line = next(line for line in result.stdout.splitlines() if line.startswith("MODULES "))
    modules = modules_line.split()[1:]
    # the modules every runtime has; new ones are found by pkgutil and imported too
    assert {"errors", "config", "io", "se3", "metrics"} <= set(modules), modules
    assert result.returncode == 0, report


TORCH_IMPORT_LINE = re.compile(r"^\s*(import\s+torch\b|from\s+torch(\.|\s))", re.MULTILINE)


def test_no_torch_import_statement_in_runtime_sources():
    sources = sorted(RUNTIME_DIR.rglob("*.py"))
    assert sources, f"no sources found under {RUNTIME_DIR}"
    offenders = [
        f"{path.relative_to(RUNTIME_DIR.parent)}:{text[: match.start()].count(chr(10)) + 1}"
        for path in sources
        for text in [path.read_text(encoding="utf-8")]
        for match in TORCH_IMPORT_LINE.finditer(text)
    ]
    assert offenders == []


def test_static_check_catches_a_torch_import():
    assert TORCH_IMPORT_LINE.search("x = 1\n    import torch.nn as nn\n")
    assert TORCH_IMPORT_LINE.search("from torch import nn\n")
    assert TORCH_IMPORT_LINE.search("import torch\n")
    assert not TORCH_IMPORT_LINE.search("import torchvision_like_name_is_not_torch\n")
    assert not TORCH_IMPORT_LINE.search("# the torch twin lives in uppnet/sinkhorn.py\n")
