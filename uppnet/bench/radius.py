"""Accuracy by scan radius (``uppnet-bench radius``): short-range scans, real and simulated.

Every query is cropped to a radius around its sensor (ground-plane distance, in the sensor's
frame) and moved by a random yaw and horizontal offset, for each radius of
``RadiusParams.radii``:

* real: the KITTI excerpt's frames (``uppnet.bench.real.real_pairs``, one pair per frame) and,
  as negatives, the same crops against a map of another place (the first map of the
  simulated negatives' index, when one is given);
* simulated: the pairs of each ``--index`` (e.g. the held-out industrial style and its
  negatives), their queries cropped the same way (``cropped_pairs``).

A pair's rows carry ``crop_radius``; its index is the source's index with ``:r<radius>``, so one
map cache serves every radius. Per method, source and radius: positives, RR, accepted and right,
wrong poses accepted (positives), negatives accepted, the median cached latency and the scales
the runtime chose (``summarize_radius``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from uppnet.bench.evaluate import BenchPair, summarize_rows
from uppnet_runtime.se3 import invert_transform, make_transform, rotation_about_z, transform_points

DEFAULT_METHODS = ("uppnet_onnx", "fpfh_ransac_icp", "bev")


@dataclass(frozen=True)
class RadiusParams:
    """radii: the crop radii (m). max_offset: largest random horizontal offset of a cropped
    query (m). A crop too small for the runtime (e.g. a VLP-16 scan within 5 m of its sensor,
    mostly in its own shadow) is a row with the runtime's error, counted as not registered."""

    radii: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0, 30.0)
    max_offset: float = 10.0


def _crop_loader(pair: BenchPair, radius: float, motion: np.ndarray):
    origin = np.zeros(3) if pair.sensor_origin is None else np.asarray(pair.sensor_origin)

    def load() -> np.ndarray:
        query = np.asarray(pair.load_query(), dtype=np.float64)
        keep = np.linalg.norm(query[:, :2] - origin[:2], axis=1) <= radius
        return transform_points(motion, query[keep]).astype(np.float32)
    return load


def cropped_pairs(pairs: Sequence[BenchPair], radius: float, params: RadiusParams = RadiusParams(),
                  seed: int = 0) -> list[BenchPair]:
    """``pairs`` with each query cropped to ``radius`` around its sensor and moved by a random
    yaw and offset (drawn from ``seed``, the same for every radius); the ground truth and the
    sensor origin follow the motion."""
    rng = np.random.default_rng(seed)
    out = []
    for pair in pairs:
        yaw = rng.uniform(0.0, 2.0 * np.pi)
        offset = np.zeros(3)
        offset[:2] = rng.uniform(-params.max_offset, params.max_offset, size=2)
        motion = make_transform(rotation_about_z(yaw), offset)
        origin = np.zeros(3) if pair.sensor_origin is None else np.asarray(pair.sensor_origin)
        truth = None if pair.T is None else np.asarray(pair.T) @ invert_transform(motion)
        out.append(replace(pair, index=f"{pair.index}:r{radius:g}",
                           load_query=_crop_loader(pair, radius, motion), T=truth,
                           labels={**pair.labels, "crop_radius": float(radius)},
                           sensor_origin=tuple(float(v) for v in transform_points(
                               motion, origin[None])[0])))
    return out


def real_radius_pairs(root, radius: float, seed: int = 0,
                      other_map: tuple[str, object] | None = None) -> list[BenchPair]:
    """The real excerpt's pairs at ``radius`` (``crop_radius`` label) and, with ``other_map``
    (map_key, loader) of another place, each crop against it as a negative."""
    from uppnet.bench.real import RealPairParams, real_pairs

    pairs = [replace(p, labels={**p.labels, "crop_radius": float(radius)})
             for p in real_pairs(root, RealPairParams(crop_radius=radius), seed=seed)]
    if other_map is None:
        return pairs
    key, load_map = other_map
    negatives = [replace(p, pair_id=f"{p.pair_id}@other", index=f"{p.index}:negatives",
                         load_map=load_map, map_key=key, T=None, negative=True,
                         labels={**p.labels, "kind": "other_place"})
                 for p in pairs]
    return pairs + negatives


def source_of(index: str) -> str:
    """The source of a radius row's index: the index less its ``:r<radius>`` part (the real
    excerpt: ``real``)."""
    if index.startswith("real:"):
        return "real" + (" negatives" if index.endswith(":negatives") else "")
    return index.rsplit(":r", 1)[0]


def summarize_radius(rows: Sequence[dict], method_order: Sequence[str]) -> list[dict]:
    """One record per (method, source, radius): the ``summarize_rows`` counts plus wrong poses
    accepted on positives and the scale factors our rows chose (``extra.scale``)."""
    groups: dict[tuple[str, str, float], list[dict]] = {}
    for row in rows:
        if row.get("crop_radius") is None:
            continue
        source = source_of(row["index"]).removesuffix(" negatives")
        groups.setdefault((row["method"], source, float(row["crop_radius"])), []).append(row)
    order = {name: i for i, name in enumerate(method_order)}
    table = []
    for (method, source, radius), group in sorted(
            groups.items(), key=lambda item: (order.get(item[0][0], 99), item[0][1], item[0][2])):
        summary = summarize_rows(group)
        positives = [r for r in group if not r.get("negative")]
        wrong = [r for r in positives if not r.get("registered") and r.get("accepted")]
        scales = sorted({float((r.get("extra") or {}).get("scale")) for r in group
                         if (r.get("extra") or {}).get("scale") is not None})
        table.append({"method": method, "source": source, "crop_radius": radius,
                      "num_positives": summary["num_positives"],
                      "num_negatives": summary["num_negatives"], "rr": summary["rr"],
                      "ar": summary["ar"], "num_accepted_right": summary["num_accepted_right"],
                      "num_wrong_accepted": len(wrong),
                      "num_false_accepts": summary["num_false_accepts"],
                      "latency_cached_median_s": summary["latency_cached_median_s"],
                      "latency_cold_median_s": summary["latency_cold_median_s"],
                      "scales": scales})
    return table


def format_radius(table: Sequence[dict]) -> str:
    """The table as fixed-width text."""
    def percent(value):
        return "   -" if value is None else f"{100 * value:5.1f}"

    def seconds(value):
        return "    -" if value is None else f"{value:5.2f}"

    lines = [f"{'method':18s} {'source':34s} {'r (m)':>5s} {'pos':>4s} {'RR%':>5s} {'AR%':>5s} "
             f"{'wrong':>5s} {'neg':>4s} {'FA':>3s} {'cached s':>8s} scales"]
    for row in table:
        lines.append(f"{row['method']:18s} {row['source'][-34:]:34s} {row['crop_radius']:5g} "
                     f"{row['num_positives']:4d} {percent(row['rr'])} {percent(row['ar'])} "
                     f"{row['num_wrong_accepted']:5d} {row['num_negatives']:4d} "
                     f"{row['num_false_accepts']:3d} {seconds(row['latency_cached_median_s']):>8s} "
                     f"{','.join(f'{s:g}' for s in row['scales'])}")
    return "\n".join(lines)


def radius_pairs(args, params: RadiusParams) -> tuple[list[BenchPair], list[str]]:
    """The pairs of ``uppnet-bench radius``'s ``args`` (real excerpt unless ``--no-real``; each
    ``--index``, ``--limit`` pairs at most) at every radius, and the sources used."""
    from uppnet.bench.evaluate import pairs_from_index
    from uppnet_runtime.io import portable_path
    from uppnet.bench.real import excerpt_available

    simulated = []
    sources = []
    for path in args.index or []:
        simulated.extend(pairs_from_index(path, args.limit))
        sources.append(portable_path(path))
    negatives = [p for p in simulated if p.negative]
    other_map = None if not negatives else (negatives[0].map_key, negatives[0].load_map)
    pairs = []
    real = args.real is not None and not args.no_real and excerpt_available(args.real)
    for radius in params.radii:
        if real:
            pairs.extend(real_radius_pairs(args.real, radius, args.seed, other_map))
        pairs.extend(cropped_pairs(simulated, radius, params, args.seed))
    if real:
        sources.append(portable_path(args.real))
    return pairs, sources


def markdown_radius(table: Sequence[dict]) -> str:
    """The table as Markdown: one row per source and radius, one column group per method
    (accepted and right of the positives, wrong poses accepted, negatives accepted) and the
    cached median of the first UPPNet method."""
    methods = list(dict.fromkeys(row["method"] for row in table))
    cells = {(row["source"], row["crop_radius"], row["method"]): row for row in table}
    keys = sorted({(row["source"], row["crop_radius"]) for row in table})
    header = ("| pairs | radius (m) | positives | negatives | " +
              " | ".join(f"{m}: accepted and right / wrong accepted / negatives accepted"
                         for m in methods) + " | uppnet cached median (s) |")
    lines = [header, "|" + "---|" * (5 + len(methods))]
    for source, radius in keys:
        rows = [cells.get((source, radius, m)) for m in methods]
        first = next(r for r in rows if r is not None)
        parts = []
        for row in rows:
            if row is None:
                parts.append("-")
                continue
            right = ("-" if row["num_positives"] == 0
                     else f"{row['num_accepted_right']} ({100 * row['ar']:.0f}%)")
            parts.append(f"{right} / {row['num_wrong_accepted']} / "
                         f"{row['num_false_accepts']} of {row['num_negatives']}")
        ours = next((cells[(source, radius, m)] for m in methods
                     if m.startswith("uppnet") and (source, radius, m) in cells), None)
        latency = ours["latency_cached_median_s"] if ours else None
        lines.append(f"| {source} | {radius:g} | {first['num_positives']} | "
                     f"{first['num_negatives']} | " + " | ".join(parts) +
                     f" | {'-' if latency is None else f'{latency:.2f}'} |")
    return "\n".join(lines) + "\n"
