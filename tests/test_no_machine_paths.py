"""No tracked file names a path of one machine (/work, /root, /home): results, docs and code
record paths relative to the checkout, so they read the same on every clone."""

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve()
# an absolute path under one of these roots; "network/" or "data/home/x" do not count
MACHINE_PATH = re.compile(rb"(?<![\w.~-])/(?:work|root|home)/")


def _tracked_files() -> list[Path]:
    try:
        listed = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True,
                                check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout (or no git): nothing tracked to check")
    return [REPO / name.decode() for name in listed.split(b"\0") if name]


def _is_binary(data: bytes) -> bool:
    return b"\0" in data[:8192]


def machine_path_hits(files: list[Path], root: Path = REPO) -> dict[str, list[int]]:
    """{name relative to ``root``: the first line numbers with a machine path} of the text files
    (binary files and this test skipped)."""
    hits = {}
    for path in files:
        if path.resolve() == THIS or not path.is_file():
            continue
        data = path.read_bytes()
        if _is_binary(data):
            continue
        lines = [number for number, line in enumerate(data.splitlines(), 1)
                 if MACHINE_PATH.search(line)]
        if lines:
            hits[path.relative_to(root).as_posix()] = lines[:5]
    return hits


def test_pattern_finds_machine_paths_only():
    assert MACHINE_PATH.search(b'{"index": "/work/data/x/pairs.jsonl"}')
    assert MACHINE_PATH.search(b"cd /root/uppnet && make")
    assert MACHINE_PATH.search(b"model `/home/me/models/uppnet-default`")
    assert not MACHINE_PATH.search(b"the network/ folder, ../data/grid/cells, data/home/x")
    assert not MACHINE_PATH.search(b"models/uppnet-default and /tmp/scratch")


def test_helper_reports_file_and_line(tmp_path):
    text, binary = tmp_path / "a.json", tmp_path / "b.bin"
    text.write_text('{"a": 1}\n{"model_dir": "/work/main/models"}\n')
    binary.write_bytes(b"\0\x01/work/main/")
    assert machine_path_hits([text, binary, THIS], root=tmp_path) == {"a.json": [2]}


def test_no_tracked_file_holds_a_machine_path():
    hits = machine_path_hits(_tracked_files())
    assert hits == {}, f"absolute machine paths (file: first lines) {hits}"


def test_no_tracked_file_holds_a_merge_conflict_marker():
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    files = subprocess.run(["git", "ls-files"], cwd=repo, capture_output=True, text=True,
                           check=True).stdout.split()
    marked = []
    for name in files:
        path = repo / name
        if not path.is_file() or path.suffix in (".pt", ".onnx", ".npy", ".png", ".bin", ".ply"):
            continue
        try:
            lines = path.read_text().splitlines()
        except (UnicodeDecodeError, OSError):
            continue
        if any(line.startswith(("<<<<<<< ", ">>>>>>> ")) for line in lines):
            marked.append(name)
    assert not marked, f"merge conflict markers in {marked}"
