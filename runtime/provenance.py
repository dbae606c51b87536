"""Where a measured number came from: the machine and the git commit (for benchmark JSON files)."""

from __future__ import annotations

import os
import platform
import socket
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def machine_info() -> dict:
    """Host, platform, Python/NumPy versions, CPU model and core counts of this machine."""
    import numpy
    import scipy

    cpu_model = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"host": socket.gethostname(), "platform": platform.platform(),
            "machine": platform.machine(), "python": platform.python_version(),
            "numpy": numpy.__version__, "scipy": scipy.__version__, "cpu_model": cpu_model,
            "logical_cores": os.cpu_count(), "usable_cores": usable}


def git_commit(repo: Path | None = None) -> str | None:
    """HEAD of the checkout (with "+dirty" when the tree has changes), or None outside git."""
    repo = REPO if repo is None else Path(repo)
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "")


def write_measurement(path: str | Path, document: dict) -> Path:
    """Write ``document`` as JSON to ``path`` (folders made) with this machine (``machine``) and
    commit (``commit``) added: how the scripts under ``scripts/`` save what they measured."""
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**document, "machine": machine_info(), "commit": git_commit()},
                               indent=1) + "\n")
    return path
