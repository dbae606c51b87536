"""Installed size of the lean runtime: a fresh virtual environment, ``pip install .`` without
extras, then the size of its site-packages (and the largest distributions in it).

Two variants, each in its own fresh environment: ``pip install .`` (pip byte-compiles every
module, ``.pyc`` files included) and ``pip install --no-compile .`` (Python compiles only what is
imported, on first use). Per variant the JSON (default results/install_size.json) holds the total
size in MB (10^6 bytes) and MiB, what of it is ``.pyc`` files, test suites shipped inside the
wheels, and the environment's own pip/setuptools, the time pip took, and per distribution its
size; the command fails when ``import open3d`` works in such an environment.

Usage: python benchmarks/install_size.py [--output PATH]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MEGABYTE = 1_000_000
MEBIBYTE = 1 << 20
LARGEST_SHOWN = 12  # distributions listed in the printout


def folder_bytes(folder: Path) -> int:
    """Bytes of every regular file under ``folder`` (links not followed)."""
    return sum(path.stat().st_size for path in folder.rglob("*")
               if path.is_file() and not path.is_symlink())


def site_packages(venv: Path) -> Path:
    found = sorted(venv.glob("lib/python3*/site-packages"))
    if not found:
        raise SystemExit(f"install_size: no site-packages under {venv}")
    return found[0]


def distribution_sizes(packages: Path) -> dict[str, int]:
    """Bytes per installed distribution, from each ``*.dist-info/RECORD``."""
    sizes: dict[str, int] = {}
    for record in packages.glob("*.dist-info/RECORD"):
        name = record.parent.name.split("-")[0]
        total = 0
        for line in record.read_text().splitlines():
            relative = line.split(",")[0]
            path = (packages / relative).resolve()
            if path.is_file():
                total += path.stat().st_size
        sizes[name] = total
    return dict(sorted(sizes.items(), key=lambda item: -item[1]))


BOOTSTRAP = ("pip", "setuptools")  # what `python -m venv` puts in every environment


def part_bytes(packages: Path) -> dict[str, int]:
    """Bytes of .pyc files and of folders named ``tests`` under ``packages``."""
    pyc = sum(path.stat().st_size for path in packages.rglob("*.pyc"))
    tests = sum(folder_bytes(folder) for folder in packages.rglob("tests") if folder.is_dir()
                and not any(parent.name == "tests" for parent in folder.parents))
    return {"pyc_bytes": pyc, "tests_bytes": tests}


def measure(venv: Path, pip_options: tuple[str, ...]) -> dict:
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    started = time.perf_counter()
    subprocess.run([str(python), "-m", "pip", "install", "-q", *pip_options, str(REPO)],
                   check=True)
    install_s = time.perf_counter() - started
    packages = site_packages(venv)
    total = folder_bytes(packages)
    probe = subprocess.run([str(python), "-c", "import open3d"], capture_output=True)
    if probe.returncode == 0:
        raise SystemExit("install_size: open3d is importable in the runtime-only environment")
    torch_probe = subprocess.run([str(python), "-c", "import torch"], capture_output=True)
    sizes = distribution_sizes(packages)
    return {"command": " ".join(["pip install", *pip_options, "."]),
            "site_packages_bytes": total, "site_packages_mb": round(total / MEGABYTE, 1),
            "site_packages_mib": round(total / MEBIBYTE, 1), **part_bytes(packages),
            "venv_bootstrap_bytes": sum(sizes.get(name, 0) for name in BOOTSTRAP),
            "install_seconds": round(install_s, 1), "open3d_importable": False,
            "torch_importable": torch_probe.returncode == 0, "distributions_bytes": sizes}


VARIANTS = ((), ("--no-compile",))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=REPO / "results" / "install_size.json")
    args = parser.parse_args(argv)
    from uppnet_runtime.atomic import write_text_atomic
    from uppnet_runtime.provenance import git_commit, machine_info

    variants = []
    for options in VARIANTS:
        with tempfile.TemporaryDirectory(prefix="uppnet-install-size-") as folder:
            variant = measure(Path(folder) / "venv", options)
        variants.append(variant)
        print(f"{variant['command']} (no extras): {variant['site_packages_mb']} MB "
              f"({variant['site_packages_mib']} MiB) in site-packages; .pyc "
              f"{variant['pyc_bytes'] / MEGABYTE:.1f} MB, tests "
              f"{variant['tests_bytes'] / MEGABYTE:.1f} MB, the venv's pip/setuptools "
              f"{variant['venv_bootstrap_bytes'] / MEGABYTE:.1f} MB; pip took "
              f"{variant['install_seconds']} s")
        for name, size in list(variant["distributions_bytes"].items())[:LARGEST_SHOWN]:
            print(f"  {name:24s} {size / MEGABYTE:7.1f} MB")
    report = {"benchmark": "install_size", "machine": machine_info(), "commit": git_commit(REPO),
              "python": sys.version.split()[0], "variants": variants}
    write_text_atomic(args.output, json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
