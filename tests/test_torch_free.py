"""The runtime package must import, and keep working, on a machine without torch."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

RUNTIME_DIR = Path(__file__).resolve().parents[1] / "runtime"

IMPORT_EVERY_RUNTIME_MODULE = textwrap.dedent(
    """
    import importlib
    import pkgutil
    import sys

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


def _run_without_torch(code: str, env: dict) -> subprocess.CompletedProcess:
    """``code`` in a child interpreter under conftest's torch blocker (``torch_free_env``)."""
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=300)


def test_blocker_really_blocks_torch(torch_free_env):
    result = _run_without_torch("import torch\n", torch_free_env)
    assert result.returncode != 0
    assert "torch is blocked in this test" in result.stderr
    result = _run_without_torch("import torch.nn\n", torch_free_env)
    assert result.returncode != 0
    assert "torch is blocked in this test" in result.stderr
    # torch is installed here, so the block is what fails the import, and nothing of it loads
    probe = "import sys\ntry:\n    import torch.nn.functional\nexcept ImportError:\n    pass\n" \
            "print(sorted(n for n in sys.modules if n.split('.')[0] == 'torch'))\n"
    result = _run_without_torch(probe, torch_free_env)
    assert result.returncode == 0 and result.stdout.strip() == "[]", result.stdout + result.stderr


def test_every_runtime_module_imports_without_torch(torch_free_env):
    result = _run_without_torch(IMPORT_EVERY_RUNTIME_MODULE, torch_free_env)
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
