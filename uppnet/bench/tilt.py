"""RR against tilt on the real row (``uppnet-bench tilt``).

The real KITTI excerpt's queries (``uppnet.bench.real.tilted_pairs``) are tipped by a set angle
about a random horizontal axis (after a random yaw and offset), for every angle of
``TiltParams.angles_deg``; the ONNX runtime registers them with levelling on (``uppnet_onnx``)
and off (``uppnet_onnx_no_level``, ``level=False``). Per method and angle: RR (pose right, RE <
5 deg and TE < 2 m, whatever the decision), AR (the runtime accepted it and it is right) and the
proposal recall@1 of the best submap. Rows go to ``pairs.jsonl`` (resumable, like ``run``), the
summary to ``tilt.json``, the plot to ``rr_vs_tilt.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from uppnet.bench.evaluate import summarize_rows

DEFAULT_METHODS = ("uppnet_onnx", "uppnet_onnx_no_level")


@dataclass(frozen=True)
class TiltParams:
    """angles_deg: the tilts of the query (deg). repeats: random (yaw, axis, offset) draws per
    frame, each tried at every angle (pairs per angle = frames x repeats)."""

    angles_deg: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 45.0, 60.0, 90.0)
    repeats: int = 1


def summarize_tilt(rows: Sequence[dict], method_order: Sequence[str] = DEFAULT_METHODS) -> dict:
    """{"methods": {method: [{"tilt_deg", "num_pairs", "rr", "ar", "num_registered",
    "num_accepted_right", "recall_best_at_1", "re_deg", "te_m"}, ...] by angle},
    "pairs_per_angle"} from tilt rows (rows without ``tilt_deg`` are ignored)."""
    groups: dict[tuple[str, float], list[dict]] = {}
    for row in rows:
        if row.get("tilt_deg") is not None:
            groups.setdefault((row["method"], float(row["tilt_deg"])), []).append(row)
    order = {name: i for i, name in enumerate(method_order)}
    methods: dict[str, list[dict]] = {}
    for method, angle in sorted(groups, key=lambda k: (order.get(k[0], len(order)), k[0], k[1])):
        summary = summarize_rows(groups[(method, angle)])
        proposal = summary["proposal"] or {}
        methods.setdefault(method, []).append({
            "tilt_deg": angle, "num_pairs": summary["num_positives"], "rr": summary["rr"],
            "ar": summary["ar"], "num_registered": summary["num_registered"],
            "num_accepted_right": summary["num_accepted_right"],
            "recall_best_at_1": proposal.get("recall_best_at_1"),
            "re_deg": summary["re_deg"], "te_m": summary["te_m"],
            "latency_cached_median_s": summary["latency_cached_median_s"]})
    counts = {p["num_pairs"] for points in methods.values() for p in points}
    return {"methods": methods, "pairs_per_angle": counts.pop() if len(counts) == 1 else None}


def format_tilt(tilt: dict) -> str:
    """Plain-text table: one line per angle, RR / AR (%) per method."""
    methods = list(tilt["methods"])
    angles = sorted({p["tilt_deg"] for points in tilt["methods"].values() for p in points})
    header = ["tilt (deg)"] + [f"{m} RR / AR (%)" for m in methods]
    lines = [header]
    for angle in angles:
        line = [f"{angle:g}"]
        for method in methods:
            point = next((p for p in tilt["methods"][method] if p["tilt_deg"] == angle), None)
            line.append("-" if point is None else
                        f"{100 * point['rr']:.0f} / {100 * point['ar']:.0f} ({point['num_pairs']})")
        lines.append(line)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in lines)
