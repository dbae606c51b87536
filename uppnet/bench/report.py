"""Reporting: the printed table, ``summary.json``, ``results.md`` and the PNG plots.

The JSON holds the machine (platform, CPU model, cores), the git commit, the settings (methods with
their parameters, indexes, seed, limits, threads) and every aggregated number (with the score
curves of the methods that report a score); the Markdown tables are what the README includes.
Plots: RR against imbalance, time and memory against map size, precision-recall and reliability
diagrams of the scores, RR against the query's tilt.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.provenance import git_commit, machine_info


def _fmt(value: object, digits: int = 3, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{float(value) * scale:.{digits}f}"


def index_label(row: dict) -> str:
    """Short name of a row's pair set: range/hop when known, else the index file's folder."""
    name = Path(str(row["index"])).parent.name or str(row["index"])
    if row.get("range", -1) not in (-1, None) and row.get("hop", -1) not in (-1, None):
        return f"{name} r{row['range']} h{row['hop']}"
    return name


COLUMNS = ("method", "pairs", "neg", "rho_s", "rho_p", "RR (%)", "AR (%)", "FA (%)", "TE (m)",
           "RE (deg)", "IR (%)", "cold med (s)", "cold p90 (s)", "cached med (s)", "peak RSS (MiB)")


def table_cells(row: dict) -> list[str]:
    return [row["method"], str(row.get("num_positives", row["num_pairs"])),
            str(row.get("num_negatives", 0)), _fmt(row["rho_s"], 1), _fmt(row["rho_p"], 1),
            _fmt(row["rr"], 1, 100.0), _fmt(row.get("ar"), 1, 100.0),
            _fmt(row.get("fa_rate"), 1, 100.0), _fmt(row["te_m"]), _fmt(row["re_deg"]),
            _fmt(row["ir"], 1, 100.0), _fmt(row["latency_cold_median_s"], 2),
            _fmt(row["latency_cold_p90_s"], 2), _fmt(row["latency_cached_median_s"], 2),
            _fmt(row["peak_rss_max_mb"], 0)]


DECISION_COLUMNS = ("method", "acceptance rule", "score", "samples", "right", "negatives",
                    "AUC-PR", "ECE")


def decision_cells(method: str, rule: str, curve: dict | None) -> list[str]:
    """One line of the decisions-and-scores table (``curve``: ``score_curves``' entry or None)."""
    if curve is None:
        return [method, rule, "-", "-", "-", "-", "-", "-"]
    return [method, rule, str(curve.get("score_kind") or "-"), str(curve["num_samples"]),
            str(curve["num_right"]), str(curve["num_negatives"]), _fmt(curve["ap"]),
            _fmt(curve["ece"])]


def _proposal_columns(ks: Sequence[int]) -> tuple[str, ...]:
    return (("method", "pairs") + tuple(f"best@{k} (%)" for k in ks)
            + tuple(f"half@{k} (%)" for k in ks) + ("submaps", "chosen in top-k (%)"))


def proposal_cells(row: dict, ks: Sequence[int]) -> list[str]:
    """One line of the proposal recall table from a benchmark row with a ``proposal`` summary."""
    summary = row["proposal"]
    return ([row["method"], str(summary["num_ranked"])]
            + [_fmt(summary.get(f"recall_best_at_{k}"), 1, 100.0) for k in ks]
            + [_fmt(summary.get(f"recall_half_at_{k}"), 1, 100.0) for k in ks]
            + [_fmt(summary["mean_num_submaps"], 1), _fmt(summary["chosen_in_proposed"], 1, 100.0)])


def _recall_ks(table: Sequence[dict]) -> tuple[int, ...]:
    """The k of the proposal recall columns present in the table (sorted)."""
    ks = set()
    for row in table:
        for key in (row.get("proposal") or {}):
            if key.startswith("recall_best_at_"):
                ks.add(int(key.rsplit("_", 1)[1]))
    return tuple(sorted(ks))


def _markdown_table(columns: Sequence[str], lines: Sequence[Sequence[str]],
                    text_columns: int = 1) -> list[str]:
    """A Markdown table, the first ``text_columns`` left-aligned, the numbers right-aligned."""
    return (["| " + " | ".join(columns) + " |",
             "|" + "|".join(["---"] * text_columns + ["---:"] * (len(columns) - text_columns)) + "|"]
            + ["| " + " | ".join(line) + " |" for line in lines])


def _grouped(table: Sequence[dict]) -> dict[str, list[dict]]:
    groups: dict[str, list[dict]] = {}
    for row in table:
        groups.setdefault(index_label(row), []).append(row)
    return groups


def _text_block(title: str, columns: Sequence[str], lines: Sequence[Sequence[str]],
                text_columns: int = 1) -> list[str]:
    """A plain-text table under ``== title``, the first ``text_columns`` left-aligned."""
    cells = [list(columns)] + [list(line) for line in lines]
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    out = [f"== {title}"]
    for number, line in enumerate(cells):
        out.append("  ".join(c.ljust(w) if i < text_columns else c.rjust(w)
                             for i, (c, w) in enumerate(zip(line, widths))))
        if number == 0:
            out.append("  ".join("-" * w for w in widths))
    return out + [""]


def format_table(table: Sequence[dict], curves: dict | None = None) -> str:
    """Plain-text tables: one block per pair set, then the proposal recall and (with
    ``curves``, from ``score_curves``) the decisions and scores."""
    lines: list[str] = []
    for label, rows in _grouped(table).items():
        lines += _text_block(label, COLUMNS, [table_cells(r) for r in rows])
    ks = _recall_ks(table)
    with_proposal = [r for r in table if r.get("proposal")]
    if with_proposal:
        lines += _text_block("submap proposal recall (positives)",
                             ("pair set",) + _proposal_columns(ks),
                             [[index_label(r)] + proposal_cells(r, ks) for r in with_proposal],
                             text_columns=2)
    if curves is not None:
        lines += _text_block("decisions and scores (all pair sets)", DECISION_COLUMNS,
                             [decision_cells(m, rule, curves.get(m))
                              for m, rule in _rules(table).items()], text_columns=3)
    return "\n".join(lines)


def _rules(table: Sequence[dict]) -> dict[str, str]:
    """method -> its acceptance rule, in table order."""
    rules: dict[str, str] = {}
    for row in table:
        rules.setdefault(row["method"], row.get("acceptance_rule") or "-")
    return rules


def format_markdown(table: Sequence[dict], machine: dict, commit: str | None,
                    settings: dict, ratios: Sequence[dict] = (), curves: dict | None = None) -> str:
    """The Markdown results page (tables per pair set, proposal recall, decisions and scores,
    latency ratios, provenance)."""
    out = ["# uppnet-bench results", "",
           f"Machine: {machine.get('cpu_model')} ({machine.get('usable_cores')} usable cores), "
           f"{machine.get('platform')}; commit `{commit}`; seed {settings.get('seed')}; "
           f"threads {settings.get('threads')}.", "",
           "pairs: positive pairs, neg: negative pairs (a query of no place in its map). "
           "RR: pose right (RE < 5 deg and TE < 2 m) / positives, whatever the method decided. "
           "AR: accepted by the method's own rule and right / positives. FA: accepted / "
           "negatives. TE and RE: means over the right poses. IR: fraction of a method's "
           "correspondences within 0.6 m under the ground truth (- where a method yields none). "
           "Latency: wall clock per pair, cold = map and query work, cached = query work with "
           "the map's work reused.", ""]
    if settings.get("limit"):
        out += [f"Subset: at most {settings['limit']} pairs per index, evenly spaced over the "
                f"index (`--limit {settings['limit']}`).", ""]
    for label, rows in _grouped(table).items():
        out += [f"## {label}", ""] + _markdown_table(COLUMNS, [table_cells(r) for r in rows]) + [""]
    with_proposal = [r for r in table if r.get("proposal")]
    if with_proposal:
        ks = _recall_ks(table)
        out += ["## Submap proposal recall", "",
                "Share of positive pairs whose ground-truth best submap (best@k), or a submap with "
                "at least half the best one's overlap (half@k), is among the proposal's first k "
                "(`uppnet.bench.proposal`); chosen in top-k: the pipeline's winner is one of the "
                "submaps it tried (a check of the recomputed ranking).", ""]
        out += _markdown_table(("pair set",) + _proposal_columns(ks),
                               [[index_label(r)] + proposal_cells(r, ks) for r in with_proposal],
                               text_columns=2)
        out.append("")
    if curves is not None:
        out += ["## Decisions and scores", "",
                "Over every pair set of the run, positives and negatives pooled: a sample is "
                "right when the pair is positive and the pose right. AUC-PR: average precision "
                "of the score; ECE: expected calibration error over 10 equal bins "
                "(`pr_curve.png`, `reliability.png`). A row without a score counts as score 0. "
                "A method without a rule of its own accepts every answer.", ""]
        out += _markdown_table(DECISION_COLUMNS, [decision_cells(m, rule, curves.get(m))
                                                  for m, rule in _rules(table).items()],
                               text_columns=3)
        out.append("")
    if ratios:
        out += ["## ONNX runtime / torch eager", "",
                "| index | pairs | ONNX median (s) | torch median (s) | ratio |", "|---|---:|---:|---:|---:|"]
        out += [f"| {Path(r['index']).parent.name} | {r['num_pairs']} | {r['median_numerator_s']:.3f} | "
                f"{r['median_denominator_s']:.3f} | {r['ratio']:.2f} |" for r in ratios]
        out.append("")
    return "\n".join(out)


def write_summary(out_dir: Path, table: Sequence[dict], settings: dict,
                  ratios: Sequence[dict] = (), skipped: dict | None = None,
                  extra: dict | None = None, curves: dict | None = None,
                  commit: str | None = None) -> dict:
    """Write ``summary.json`` and ``results.md`` into ``out_dir``; return the JSON document.
    ``curves``: ``score_curves`` (AUC-PR, ECE, the curve and the diagram per scored method).
    ``commit``: the code that produced the rows (taken when the run started; None: now)."""
    from uppnet.bench.evaluate import jsonable

    out_dir.mkdir(parents=True, exist_ok=True)
    machine = machine_info()
    commit = git_commit() if commit is None else commit
    document = {"machine": machine, "git_commit": commit, "settings": settings,
                "skipped_methods": skipped or {}, "results": list(table),
                "onnx_torch_ratio": list(ratios), "score_curves": curves or {}, **(extra or {})}
    (out_dir / "summary.json").write_text(json.dumps(jsonable(document), indent=2) + "\n")
    (out_dir / "results.md").write_text(format_markdown(table, machine, commit, settings, ratios,
                                                        curves))
    return document


# ---------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------

def agg_pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (imported on first use)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(figure, path: Path, dpi: int = 120) -> Path:
    """Lay out, write (creating the folder) and close a matplotlib figure; returns ``path``."""
    import matplotlib.pyplot as plt

    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=dpi)
    plt.close(figure)
    return path


def plot_recall_vs_imbalance(table: Sequence[dict], rows: Sequence[dict], path: Path,
                             fixed_range: int | None = None, fixed_hop: int | None = None,
                             bins: int = 5) -> Path:
    """The paper's figure: RR vs rho_p (fixed range, varying hop) and RR vs rho_s (fixed hop,
    varying range), one line per method. When a side has fewer than two pair sets, that side
    bins the individual pairs by their rho (quantile bins) instead.

    Defaults: the smallest range and the largest hop present (the paper's 100 and 25).
    """
    plt = agg_pyplot()
    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ranges = sorted({r["range"] for r in table if r.get("range", -1) not in (-1, None)})
    hops = sorted({r["hop"] for r in table if r.get("hop", -1) not in (-1, None)})
    fixed_range = fixed_range if fixed_range is not None else (ranges[0] if ranges else None)
    fixed_hop = fixed_hop if fixed_hop is not None else (hops[-1] if hops else None)
    methods = list(dict.fromkeys(r["method"] for r in table))
    for axis, key, fixed_key, fixed_value, label in (
            (axes[0], "rho_p", "range", fixed_range, r"point imbalance $\rho_p$"),
            (axes[1], "rho_s", "hop", fixed_hop, r"spatial imbalance $\rho_s$")):
        for method in methods:
            sets = [r for r in table if r["method"] == method and r.get(fixed_key) == fixed_value
                    and r.get("rr") is not None]
            if len(sets) >= 2:
                sets.sort(key=lambda r: r[key] or 0.0)
                axis.plot([r[key] for r in sets], [100.0 * r["rr"] for r in sets], "o-", label=method)
                title = f"{fixed_key} {fixed_value}: one point per pair set"
            else:
                x, y = _binned_recall([r for r in rows if r["method"] == method
                                       and not r.get("negative")], key, bins)
                axis.plot(x, y, "o-", label=method)
                title = f"pairs binned by {key} ({bins} quantile bins)"
            axis.set_title(title, fontsize=9)
        axis.set_xlabel(label)
        axis.set_ylabel("registration recall (%)")
        axis.set_ylim(-2, 102)
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return save_figure(figure, path, dpi=120)


def _binned_recall(rows: Sequence[dict], key: str, bins: int) -> tuple[list[float], list[float]]:
    """(mean rho, RR %) per quantile bin of the pairs' ``key``."""
    values = np.array([r.get(key) if r.get(key) is not None else np.nan for r in rows], dtype=float)
    flags = np.array([bool(r.get("registered")) for r in rows])
    keep = np.isfinite(values)
    values, flags = values[keep], flags[keep]
    if values.size == 0:
        return [], []
    edges = np.unique(np.quantile(values, np.linspace(0, 1, bins + 1)))
    if edges.size < 2:
        return [float(values.mean())], [100.0 * float(flags.mean())]
    which = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, edges.size - 2)
    x, y = [], []
    for b in range(edges.size - 1):
        members = which == b
        if members.any():
            x.append(float(values[members].mean()))
            y.append(100.0 * float(flags[members].mean()))
    return x, y


def plot_scaling(scaling: dict, path: Path) -> Path:
    """Time and peak memory against map area (log-log), one line per method, with the fitted
    log-log slope in the legend."""
    plt = agg_pyplot()
    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for method, entry in scaling["methods"].items():
        points = entry["points"]
        area = [p["map_area_m2"] for p in points]
        for axis, key, fit_key in ((axes[0], "time_median_s", "time_fit"),
                                   (axes[1], "peak_rss_mb", "memory_fit")):
            fit = entry.get(fit_key) or {}
            slope = fit.get("loglog_slope")
            label = method + (f" (slope {slope:.2f})" if slope is not None else "")
            axis.plot(area, [p[key] for p in points], "o-", label=label)
    axes[0].set_ylabel("time per registration (s, median)")
    axes[1].set_ylabel("peak resident memory (MiB)")
    for axis in axes:
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel("map area (occupied m$^2$ at 1 m cells)")
        axis.grid(alpha=0.3, which="both")
        axis.legend(fontsize=8)
    return save_figure(figure, path, dpi=120)


def plot_precision_recall(curves: dict, path: Path) -> Path:
    """Precision against recall, one step curve per scored method (``score_curves``), AUC-PR in
    the legend."""
    plt = agg_pyplot()
    figure, axis = plt.subplots(figsize=(5.5, 4.5))
    for method, curve in curves.items():
        recall, precision = curve["curve"]["recall"], curve["curve"]["precision"]
        if not recall or recall[0] is None:
            continue
        label = f"{method} ({curve.get('score_kind') or 'score'}, AP {_fmt(curve['ap'])})"
        axis.step([0.0] + list(recall), [precision[0]] + list(precision), where="pre", label=label)
    axis.set_xlabel("recall (right poses accepted / right poses)")
    axis.set_ylabel("precision (right / accepted)")
    axis.set_xlim(-0.02, 1.02)
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7, loc="lower left")
    return save_figure(figure, path, dpi=120)


def plot_reliability(curves: dict, path: Path) -> Path:
    """Reliability diagrams, one panel per scored method: share right per score bin (bars, with
    the count above) against the diagonal, the ECE in the title."""
    plt = agg_pyplot()
    count = max(len(curves), 1)
    columns = min(count, 3)
    rows = int(math.ceil(count / columns))
    figure, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.8 * rows), squeeze=False)
    for axis in axes.ravel()[len(curves):]:
        axis.set_visible(False)
    for axis, (method, curve) in zip(axes.ravel(), curves.items()):
        bins = curve["reliability"]
        width = bins[0]["upper"] - bins[0]["lower"] if bins else 0.1
        for entry in bins:
            if entry["count"]:
                axis.bar(entry["lower"], entry["right"], width=width, align="edge",
                         color="tab:blue", alpha=0.7, edgecolor="black", linewidth=0.5)
                axis.text(entry["lower"] + width / 2, min(entry["right"] + 0.03, 0.97),
                          str(entry["count"]), ha="center", fontsize=6)
        axis.plot([0, 1], [0, 1], "k--", linewidth=0.8)
        axis.set_title(f"{method}: ECE {_fmt(curve['ece'])}", fontsize=9)
        axis.set_xlabel(f"{curve.get('score_kind') or 'score'} (bin)")
        axis.set_ylabel("share right")
        axis.set_xlim(0, 1)
        axis.set_ylim(0, 1.02)
    return save_figure(figure, path, dpi=120)


def plot_tilt(tilt: dict, path: Path) -> Path:
    """RR (solid) and accepted-and-right (dashed) against the query's tilt, one colour per
    method (``uppnet.bench.tilt.summarize_tilt``)."""
    plt = agg_pyplot()
    figure, axis = plt.subplots(figsize=(6.5, 4.5))
    for number, (method, points) in enumerate(tilt["methods"].items()):
        colour = f"C{number}"
        angles = [p["tilt_deg"] for p in points]
        axis.plot(angles, [100.0 * p["rr"] for p in points], "o-", color=colour,
                  label=f"{method} RR")
        axis.plot(angles, [100.0 * p["ar"] for p in points], "s--", color=colour,
                  label=f"{method} accepted and right")
    axis.set_xlabel("tilt of the query about a random horizontal axis (deg)")
    axis.set_ylabel("share of pairs (%)")
    axis.set_ylim(-2, 102)
    axis.set_title(f"real KITTI excerpt, {tilt.get('pairs_per_angle', '?')} pairs per angle",
                   fontsize=9)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    return save_figure(figure, path, dpi=120)


README_START = "<!-- uppnet-bench results: start (generated by `uppnet-bench report --readme README.md`) -->"
README_END = "<!-- uppnet-bench results: end -->"


def splice_between(readme: Path, start_marker: str, end_marker: str, markdown: str) -> Path:
    """Replace the text between two marker lines of ``readme`` with ``markdown`` (both markers
    must be there, in order; nothing else of the file is touched)."""
    readme = Path(readme)
    if not readme.is_file():
        raise UppnetError("README not found", readme)
    text = readme.read_text()
    start, end = text.find(start_marker), text.find(end_marker)
    if start < 0 or end < start:
        raise UppnetError(f"the README lacks the markers {start_marker!r} ... {end_marker!r}", readme)
    readme.write_text(f"{text[:start + len(start_marker)]}\n{markdown.strip()}\n{text[end:]}")
    return readme


def splice_into_readme(readme: Path, markdown: str) -> Path:
    """Replace the text between the README's two result markers with ``markdown``."""
    return splice_between(readme, README_START, README_END, markdown)
