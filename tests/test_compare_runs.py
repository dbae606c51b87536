"""benchmarks/compare_runs.py: two bench outputs compared pair by pair (made-up rows)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _compare_runs():
    spec = importlib.util.spec_from_file_location("compare_runs",
                                                  REPO / "benchmarks" / "compare_runs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(pair: str, shift: float = 0.0, accepted: bool = True, score: float = 0.9) -> dict:
    transform = np.eye(4)
    transform[0, 3] = 3.0 + shift
    return {"method": "uppnet_onnx", "pair_id": pair, "query_frame": 5, "negative": False,
            "transformation": transform.tolist(), "accepted": accepted, "score": score,
            "num_correspondences": 100, "error": None, "extra": {"submaps_tried": 1}}


def _write(folder: Path, rows: list[dict]) -> Path:
    folder.mkdir(parents=True)
    (folder / "pairs.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    return folder


def test_the_same_answers_pass_and_each_kind_of_difference_is_named(tmp_path):
    compare_runs = _compare_runs()
    before = _write(tmp_path / "a", [_row("p1"), _row("p2"), _row("p3")])
    same = _write(tmp_path / "b", [_row("p3"), _row("p1"), _row("p2", shift=1e-12)])
    assert compare_runs.main([str(before), str(same)]) == 0

    changed = _write(tmp_path / "c", [_row("p1", shift=0.01), _row("p2", accepted=False),
                                      _row("p4")])
    report = compare_runs.compare(before, changed, None, 1e-9)
    assert report["shared_pairs"] == 2 and report["only_before"] == 1 \
        and report["only_after"] == 1
    problems = {key.split("|")[1]: value for key, value in report["differing"].items()}
    assert problems["p1"] == ["transformation differs by 0.01"]
    assert problems["p2"] == ["accepted True -> False"]
    assert report["accepted"] == {"before": 2, "after": 1}
    assert compare_runs.main([str(before), str(changed)]) == 1
    assert compare_runs.main([str(before), str(tmp_path / "missing")]) == 2
