"""``uppnet-bench indoor``: the paper's indoor table (RR, IR, FMR) on indoor pair indexes.

Pair sets: any ``pairs.jsonl`` of indoor pairs, e.g. the simulated ScanNet-style frame-vs-scene
pairs (``uppnet-data indoor scannet-pairs``), the 3DMatch- and 3DLoMatch-style fragment pairs
(``uppnet-data indoor fragments``), or the real layouts' indexes (``uppnet-data 3dmatch`` /
``scannet``). A set's name comes from its records: the real 3DMatch benchmark name, the real
ScanNet dataset, the simulated ``kind``, else the index's folder.

The protocol (``uppnet_runtime.metrics_indoor``, the paper's appendix):

* **RR**: share of pairs whose RMSE of the ground-truth correspondences under the estimate is
  below 0.2 m. With a gt.info matrix (real 3DMatch) the RMSE is the benchmark's closed form;
  otherwise it is measured over ground-truth correspondence points: the query points with a map
  point within ``IndoorProtocol.gt_radius`` under the ground truth (at most 5000, seeded), or all
  query points when none are that close. A failed call counts as not registered. Beside it, RR
  over the non-consecutive fragment pairs only (the official 3DMatch count; "-" for sets
  without fragments).
* **IR**: share of the method's putative correspondences (``MethodResult.correspondences``;
  classical rows: nearest-FPFH matches, UPPNet: its final point matches) within 0.1 m under the
  ground truth, averaged over the pairs. **FMR**: share of pairs with IR > 5 %. A pair on which a
  method that gives correspondences failed or gave none counts with IR 0; a method that gives
  none on any pair has no IR or FMR (None, "-").
* Latency and memory: ``uppnet.bench.evaluate`` (cold = map work + query; cached = the query
  against the prepared map, where the method has a map cache; peak RSS of the process during
  the call).

UPPNet's rows: ``uppnet_torch_learned`` (``TorchLearnedProposalMethod``) registers as the
training evaluation does (``uppnet.evaluate.register_with_proposal``: the learned proposal over
every submap, no levelling, no final ICP; ``scripts/eval_indoor_pairs.py`` uses the same class),
and the registry's ``uppnet_torch`` runs the full reference pipeline. ``uppnet_torch_learned_outdoor``
registers the same way with one model for both domains (project issue 29): the shipped outdoor
weights (the indoor training config's ``init_weights``) at the config's [model], i.e. the indoor
voxel, as ``uppnet.checkpoint.load_initial_weights`` warm-starts the indoor model (its step 0;
``outdoor_weights_at_config``, which ``scripts/eval_indoor_pairs.py --outdoor-at-config`` uses
too). The classical rows get every length scaled to the indoor voxel (``scale_classical_lengths``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet.bench.evaluate import (BenchPair, ResultStore, _named_records, evenly_spaced, jsonable,
                                   pairs_from_index, run_benchmark, summarize_rows)
from uppnet.bench.method_types import ORIGIN, MethodResult, MethodUnavailable
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import portable_path
from uppnet_runtime.metrics_indoor import (INDOOR_INLIER_THRESHOLD, INDOOR_MIN_INLIER_RATIO,
                                           MAX_GT_CORRESPONDENCES, RMSE_THRESHOLD,
                                           IndoorPairMetrics, evaluate_indoor_pair,
                                           ground_truth_correspondences, summarize_indoor)

RESULTS_JSON = "indoor.json"
RESULTS_MARKDOWN = "indoor.md"
SETTINGS_FILE = "settings.json"
# the pair sets under the data root, in the table's order (uppnet.bench.locations)
DEFAULT_SETS = (Path("indoor-scannet/test/pairs.jsonl"),
                Path("indoor-3dmatch/test/3dmatch/pairs.jsonl"),
                Path("indoor-3dmatch/test/3dlomatch/pairs.jsonl"))
DEFAULT_METHODS = ("fpfh_ransac", "fpfh_ransac_icp", "fgr", "fgr_icp", "uppnet_torch_learned")
SIMULATED_SET_NAMES = {"scannet": "ScanNet-style", "3dmatch": "3DMatch-style",
                       "3dlomatch": "3DLoMatch-style"}


@dataclass(frozen=True)
class ClassicalIndoorParams:
    """The classical rows indoors. voxel: their downsampling voxel (m); every other length of
    theirs is scaled with it (``scale_classical_lengths``). Chosen on the 6 val pairs
    (``data/indoor-scannet/val``, one scene), never on test (results/indoor/voxel-choice/val-voxel-*):
    RR of FPFH + RANSAC + ICP 16.7 / 33.3 / 83.3 / 33.3 / 16.7 % at 0.025 / 0.05 / 0.1 / 0.15 /
    0.2 m, mean RR of the four classical rows 4.2 / 20.8 / 37.5 / 29.2 / 8.3 %."""

    voxel: float = 0.1


@dataclass(frozen=True)
class IndoorProtocol:
    """The indoor protocol (lengths in metres).

    gt_radius / gt_max_count / gt_seed: the ground-truth correspondence points of a pair
        without gt.info (``ground_truth_correspondences``).
    rmse_threshold / inlier_threshold / min_inlier_ratio: RR, IR and FMR thresholds.
    """

    gt_radius: float = INDOOR_INLIER_THRESHOLD / 2
    gt_max_count: int = MAX_GT_CORRESPONDENCES
    gt_seed: int = 0
    rmse_threshold: float = RMSE_THRESHOLD
    inlier_threshold: float = INDOOR_INLIER_THRESHOLD
    min_inlier_ratio: float = INDOOR_MIN_INLIER_RATIO


@dataclass
class IndoorPair(BenchPair):
    """A BenchPair with its gt.info matrix ((6, 6) float64, or None: RMSE over ground-truth
    correspondence points instead)."""

    information: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------
# pairs
# ---------------------------------------------------------------------------------------------

def set_name(extra: dict, index_path: Path) -> str:
    """The name of a record's pair set (module docstring)."""
    if extra.get("benchmark"):
        return str(extra["benchmark"])
    if extra.get("dataset") == "scannet":
        return "ScanNet"
    kind = str(extra.get("kind", ""))
    return SIMULATED_SET_NAMES.get(kind, kind or index_path.parent.name)


def consecutive_fragments(extra: dict) -> bool | None:
    """Whether a pair joins consecutive fragments (j = i + 1, left out of the official RR);
    None for pairs that are not fragment pairs (a frame against its scene)."""
    if extra.get("consecutive") is not None:
        return bool(extra["consecutive"])
    first, second = extra.get("map_fragment"), extra.get("query_fragment")
    if first is None or second is None:
        return None
    return int(second) == int(first) + 1


def indoor_pairs(index_path: str | Path, limit: int | None = None) -> list[IndoorPair]:
    """The positive pairs of an indoor index (at most ``limit``, evenly spaced), named as
    ``pairs_from_index`` names them, labelled with their ``set`` and ``consecutive`` flag."""
    from uppnet.data.pairs import load_pairs

    index_path = Path(index_path)
    records = dict(_named_records(load_pairs(index_path)))
    positives = [p for p in pairs_from_index(index_path) if not p.negative]
    if not positives:
        raise UppnetError("the indoor index holds no positive pairs", index_path)
    out = []
    for pair in evenly_spaced(positives, limit):
        extra = records[pair.pair_id].extra
        fields = {f.name: getattr(pair, f.name) for f in dataclasses.fields(BenchPair)}
        fields["labels"] = {**pair.labels, "set": set_name(extra, index_path),
                            "consecutive": consecutive_fragments(extra)}
        info = extra.get("info")
        out.append(IndoorPair(**fields, information=None if info is None
                              else np.asarray(info, dtype=np.float64)))
    return out


# ---------------------------------------------------------------------------------------------
# scoring
# ---------------------------------------------------------------------------------------------

def indoor_ground_truth(map_points: np.ndarray, query_points: np.ndarray, transform_gt: np.ndarray,
                        params: IndoorProtocol = IndoorProtocol()) -> np.ndarray:
    """(K, 3) query-frame points the RMSE is measured over: the ground-truth correspondences of
    (N, 3) ``map_points`` and (M, 3) ``query_points`` under (4, 4) ``transform_gt``, or every
    query point when none has a map point within ``params.gt_radius``."""
    points = ground_truth_correspondences(map_points, query_points, transform_gt,
                                          radius=params.gt_radius, max_count=params.gt_max_count,
                                          seed=params.gt_seed)
    return points if len(points) else np.asarray(query_points, dtype=np.float64)


def score_indoor(result: MethodResult, transform_gt: np.ndarray, gt_points: np.ndarray | None,
                 information: np.ndarray | None = None,
                 params: IndoorProtocol = IndoorProtocol()) -> IndoorPairMetrics:
    """RMSE, registered and IR (None without correspondences) of one method's answer.

    Args:
        result: the method's answer (its (4, 4) transformation, its (K, 3) correspondences).
        transform_gt: (4, 4) ground truth, query -> map.
        gt_points: (K, 3) points of ``indoor_ground_truth`` (unused with ``information``).
        information: the pair's (6, 6) gt.info matrix, or None.
    """
    src, dst = result.correspondences if result.correspondences is not None else (None, None)
    return evaluate_indoor_pair(result.transformation, transform_gt, information=information,
                                gt_points=gt_points, src_corr=src, dst_corr=dst,
                                rmse_threshold=params.rmse_threshold,
                                inlier_threshold=params.inlier_threshold)


class IndoorScorer:
    """The ``score_hook`` of ``run_benchmark``: adds the indoor protocol to each row.

    ``registered`` becomes the indoor flag (RMSE below the threshold; the RE < 5 deg / TE < 2 m
    flag stays as ``registered_re_te``), ``inlier_ratio`` the IR at the indoor threshold, and
    ``rmse_m``, ``rmse_source``, ``num_gt_correspondences`` are added. The ground-truth points
    of the last pair are kept for the next method on it.
    """

    def __init__(self, params: IndoorProtocol = IndoorProtocol()) -> None:
        self.params = params
        self._key: tuple[str, str] | None = None
        self._points: np.ndarray | None = None

    def ground_truth(self, pair: BenchPair, map_points: np.ndarray,
                     query_points: np.ndarray) -> np.ndarray:
        """``indoor_ground_truth`` of ``pair``, computed once per pair."""
        key = (pair.index, pair.pair_id)
        if key != self._key:
            self._points = indoor_ground_truth(map_points, query_points, pair.T, self.params)
            self._key = key
        return self._points

    def __call__(self, row: dict, result: MethodResult, pair: BenchPair, map_points: np.ndarray,
                 query_points: np.ndarray) -> None:
        if pair.T is None:
            return
        information = getattr(pair, "information", None)
        points = None if information is not None else self.ground_truth(pair, map_points, query_points)
        metrics = score_indoor(result, pair.T, points, information, self.params)
        row.update(registered_re_te=row.get("registered"), registered=metrics.registered,
                   rmse_m=metrics.rmse, inlier_ratio=metrics.inlier_ratio,
                   inlier_threshold_m=self.params.inlier_threshold,
                   rmse_source="gt.info" if information is not None else "gt correspondences",
                   num_gt_correspondences=None if points is None else int(points.shape[0]))


def run_indoor(methods: Sequence, pairs: Sequence[IndoorPair], store: ResultStore,
               params: IndoorProtocol = IndoorProtocol(), seed: int = 0, use_map_cache: bool = True,
               progress: bool = True) -> list[dict]:
    """Every method on every pair not yet in ``store`` (``run_benchmark`` with the indoor
    scorer); returns the rows of these methods and pairs, earlier and new."""
    run_benchmark(methods, pairs, store, seed=seed, use_map_cache=use_map_cache,
                  progress=progress, score_hook=IndoorScorer(params))
    wanted = {(m.name, p.index, p.pair_id) for m in methods for p in pairs}
    return [r for r in store.rows if (r["method"], r["index"], r["pair_id"]) in wanted]


# ---------------------------------------------------------------------------------------------
# the table
# ---------------------------------------------------------------------------------------------

def _indoor_metrics(rows: Sequence[dict]) -> list[IndoorPairMetrics]:
    """The rows as IndoorPairMetrics: a failed call is not registered; when some row has an IR,
    a row without one counts with IR 0 (module docstring)."""
    has_ratio = any(r.get("inlier_ratio") is not None for r in rows)
    metrics = []
    for row in rows:
        ratio = row.get("inlier_ratio")
        if has_ratio and ratio is None:
            ratio = 0.0
        rmse = row.get("rmse_m")
        metrics.append(IndoorPairMetrics(rmse=math.nan if rmse is None else float(rmse),
                                         registered=bool(row.get("registered")),
                                         inlier_ratio=ratio))
    return metrics


def _finite_or_none(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def summarize_indoor_rows(rows: Sequence[dict], params: IndoorProtocol = IndoorProtocol()) -> dict:
    """One table row from the rows of one method on one pair set: the indoor RR (all pairs and
    non-consecutive fragment pairs), IR, FMR, and ``summarize_rows``'s accepted-and-right,
    errors, latency and peak memory."""
    metrics = _indoor_metrics(rows)
    fragments = any(r.get("consecutive") is not None for r in rows)
    indoor = summarize_indoor(metrics, scenes=[str(r.get("sequence", "")) for r in rows],
                              counted=[not r.get("consecutive") for r in rows],
                              min_inlier_ratio=params.min_inlier_ratio)
    base = summarize_rows(rows)
    rmses = [m.rmse for m in metrics if math.isfinite(m.rmse)]
    return {
        "num_pairs": indoor.num_pairs,
        "num_registered": int(sum(m.registered for m in metrics)),
        "rr": indoor.registration_recall,
        "num_non_consecutive": indoor.num_counted if fragments else None,
        "rr_non_consecutive": _finite_or_none(indoor.registration_recall_counted) if fragments else None,
        "ir": _finite_or_none(indoor.mean_inlier_ratio),
        "fmr": _finite_or_none(indoor.feature_matching_recall),
        "num_with_correspondences": sum(1 for r in rows if r.get("inlier_ratio") is not None),
        "num_accepted_right": base["num_accepted_right"], "ar": base["ar"],
        "num_errors": base["num_errors"],
        "median_rmse_m": float(np.median(rmses)) if rmses else None,
        "latency_cold_median_s": base["latency_cold_median_s"],
        "latency_cached_median_s": base["latency_cached_median_s"],
        "peak_rss_median_mb": base["peak_rss_median_mb"],
        "peak_rss_max_mb": base["peak_rss_max_mb"],
        "acceptance_rule": base["acceptance_rule"],
    }


def indoor_table(rows: Sequence[dict], index_order: Sequence[str], method_order: Sequence[str],
                 params: IndoorProtocol = IndoorProtocol()) -> list[dict]:
    """One record per (index, method), in the given orders: ``summarize_indoor_rows`` plus the
    set's name, the index and the method."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["index"], row["method"]), []).append(row)
    indexes = {name: i for i, name in enumerate(index_order)}
    methods = {name: i for i, name in enumerate(method_order)}
    table = []
    for index, method in sorted(groups, key=lambda k: (indexes.get(k[0], len(indexes)), k[0],
                                                       methods.get(k[1], len(methods)), k[1])):
        group = groups[(index, method)]
        table.append({"set": str(group[0].get("set", "")), "index": index, "method": method,
                      **summarize_indoor_rows(group, params)})
    return table


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def _number(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown_indoor(table: Sequence[dict]) -> str:
    """The table as Markdown, one line per pair set and method."""
    lines = ["| pairs | method | n | RR | RR non-consecutive (n) | IR | FMR | accepted and right | "
             "median s | median s, map cached | peak RSS MiB | errors |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in table:
        counted = ("-" if row["num_non_consecutive"] is None
                   else f"{_percent(row['rr_non_consecutive'])} ({row['num_non_consecutive']})")
        lines.append(
            f"| {row['set']} (`{row['index']}`) | {row['method']} | {row['num_pairs']} | "
            f"{_percent(row['rr'])} | {counted} | {_percent(row['ir'])} | {_percent(row['fmr'])} | "
            f"{row['num_accepted_right']} | {_number(row['latency_cold_median_s'], 2)} | "
            f"{_number(row['latency_cached_median_s'], 2)} | "
            f"{_number(row['peak_rss_max_mb'], 0)} | {row['num_errors']} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# methods
# ---------------------------------------------------------------------------------------------

def scale_classical_lengths(method, voxel: float) -> None:
    """Scale every length of a classical row (``uppnet.bench.classical.FeatureRegistration``:
    voxel, normal and FPFH radii, RANSAC / FGR distances, ICP distances) by
    ``voxel / its current voxel``; other methods are left as they are."""
    from uppnet.bench.classical import FeatureRegistration

    if not isinstance(method, FeatureRegistration):
        return
    if not voxel > 0:
        raise UppnetError(f"--voxel must be positive, got {voxel}")
    factor = voxel / method.features.voxel
    features = method.features
    method.features = dataclasses.replace(features, voxel=voxel,
                                          normal_radius=features.normal_radius * factor,
                                          fpfh_radius=features.fpfh_radius * factor)
    method.ransac = dataclasses.replace(
        method.ransac, max_correspondence_distance=method.ransac.max_correspondence_distance * factor)
    method.fgr = dataclasses.replace(
        method.fgr, maximum_correspondence_distance=method.fgr.maximum_correspondence_distance * factor)
    method.icp_params = dataclasses.replace(
        method.icp_params, distances=tuple(d * factor for d in method.icp_params.distances))


def outdoor_weights_at_config(train_config: str | Path):
    """The indoor model's step 0: a model at the [model] of the training config
    ``train_config`` (the indoor voxel) holding the config's ``init_weights`` (the shipped
    outdoor weights), loaded by ``uppnet.checkpoint.load_initial_weights`` as the warm start
    of ``uppnet-train`` loads them (every learned weight copied, the KPConv kernel length
    buffers kept at the config's voxel).

    Returns:
        (model in eval mode, its ModelConfig, the absolute path of the weights).

    Raises:
        UppnetError: the config is missing or invalid, names no init_weights, or its weights
            are missing or do not fit its [model].
    """
    from uppnet.checkpoint import load_initial_weights
    from uppnet.model import UPPNet
    from uppnet.train_config import load_train_config

    settings = load_train_config(train_config)
    if not settings.init_weights:
        raise UppnetError("the training config names no init_weights", train_config)
    config = settings.model
    model = UPPNet(config)
    load_initial_weights(model, settings.init_weights, config)
    model.eval()
    return model, config, Path(settings.init_weights)


class TorchLearnedProposalMethod:
    """UPPNet's torch model as the training evaluation registers (``uppnet.evaluate.
    register_with_proposal``): the learned proposal over every submap, no levelling, no place
    ranking, no final ICP. Accepted = the pipeline's registered decision (its minimums, not
    calibrated); correspondences = the winner's point matches; ``extra`` adds ``num_submaps``.

    Args:
        model / config: the model in eval mode and its ModelConfig.
        params: what the rows record about it (e.g. the checkpoint).
    """

    acceptance_rule = "the reference pipeline's registered decision (its minimums)"
    score_kind = "confidence"

    def __init__(self, model, config, params: dict, name: str = "uppnet_torch_learned") -> None:
        self.model, self.config, self.name = model, config, name
        self.params = {**params, "proposal": "learned, every submap", "level": False,
                       "refine": False, "config": config.to_dict()}

    @classmethod
    def from_checkpoint(cls, checkpoint: Path | None,
                        name: str = "uppnet_torch_learned") -> "TorchLearnedProposalMethod":
        """The method of a checkpoint; MethodUnavailable when there is none or torch is missing."""
        if checkpoint is None or not Path(checkpoint).is_file():
            raise MethodUnavailable(f"{name}: checkpoint not found: {checkpoint} (--checkpoint PATH)")
        try:
            from uppnet.bench.methods import _load_torch_model
        except ImportError as exc:
            raise MethodUnavailable(f"{name}: torch reference pipeline not importable ({exc})") from None
        model, config = _load_torch_model(Path(checkpoint), name)
        return cls(model, config, {"checkpoint": portable_path(checkpoint)}, name)

    @classmethod
    def from_outdoor_at_config(cls, train_config: Path | None,
                               name: str = "uppnet_torch_learned_outdoor"
                               ) -> "TorchLearnedProposalMethod":
        """The method of ``outdoor_weights_at_config(train_config)``; ``params`` name the
        weights, the training config and its voxel. MethodUnavailable when the config or its
        weights are missing or do not fit, or torch is missing."""
        if train_config is None or not Path(train_config).is_file():
            raise MethodUnavailable(f"{name}: indoor training config not found: {train_config} "
                                    "(--indoor-config PATH)")
        try:
            import torch  # noqa: F401
        except ImportError as exc:
            raise MethodUnavailable(f"{name}: torch reference pipeline not importable ({exc})") from None
        try:
            model, config, weights = outdoor_weights_at_config(train_config)
        except UppnetError as exc:
            raise MethodUnavailable(f"{name}: {exc}") from None
        return cls(model, config, {"weights": portable_path(weights),
                                   "weights_from": "init_weights of train_config (the shipped "
                                                   "outdoor weights), at its [model]",
                                   "train_config": portable_path(train_config),
                                   "voxel": config.geometry.voxel}, name)

    def register(self, map_points: np.ndarray, query_points: np.ndarray, seed: int,
                 sensor_origin: tuple | None = ORIGIN) -> MethodResult:
        """Register (M, 3) ``query_points`` against (N, 3) ``map_points`` (origin unused)."""
        import torch

        from uppnet.bench.methods import _from_registration_result
        from uppnet.evaluate import register_with_proposal

        start = time.perf_counter()
        with torch.no_grad():
            pair, sides = register_with_proposal(self.model, map_points, query_points,
                                                 self.config, seed=seed)
        result = _from_registration_result(pair.result(sides["timings"]),
                                           {"total_call": time.perf_counter() - start})
        result.extra["num_submaps"] = int(pair.submaps.num_submaps)
        return result


@dataclass(frozen=True)
class IndoorSources:
    """Where the indoor command's own rows find their models. checkpoint: the indoor weights
    (``uppnet_torch_learned``); indoor_config: the indoor training config
    (``uppnet_torch_learned_outdoor``: its init_weights at its [model])."""

    checkpoint: Path | None = None
    indoor_config: Path | None = None


def _learned_from_checkpoint(sources: IndoorSources) -> TorchLearnedProposalMethod:
    return TorchLearnedProposalMethod.from_checkpoint(sources.checkpoint)


def _learned_outdoor_at_config(sources: IndoorSources) -> TorchLearnedProposalMethod:
    return TorchLearnedProposalMethod.from_outdoor_at_config(sources.indoor_config)


# name -> (builder from IndoorSources, one-line description): the indoor command's own rows
INDOOR_METHODS = {
    "uppnet_torch_learned": (_learned_from_checkpoint,
                             "UPPNet torch, learned proposal over every submap, no levelling, "
                             "no ICP (the training evaluation's path)"),
    "uppnet_torch_learned_outdoor": (_learned_outdoor_at_config,
                                     "as uppnet_torch_learned, with the shipped outdoor weights "
                                     "at the indoor voxel (the indoor training config's "
                                     "init_weights at its [model]; one model for both domains)"),
}


# ---------------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------------

def check_settings(out: Path, settings: dict, fresh: bool) -> None:
    """Refuse to resume ``out`` when its earlier rows were made with other settings: another
    protocol, or another parameter of a method that both runs have. Writes the merged settings
    (``SETTINGS_FILE``) otherwise; ``fresh`` drops the earlier rows and settings first."""
    from uppnet.bench.evaluate import RESULTS_FILE

    path = out / SETTINGS_FILE
    if fresh:
        for stale in (path, out / RESULTS_FILE):
            stale.unlink(missing_ok=True)
    current = jsonable(settings)
    if path.is_file():
        earlier = json.loads(path.read_text())
        if earlier.get("protocol") != current["protocol"]:
            raise UppnetError("the results here were made with another protocol; give --fresh "
                              "or another --out", path)
        for name, values in current["methods"].items():
            if name in earlier.get("methods", {}) and earlier["methods"][name] != values:
                raise UppnetError(f"the rows of {name} here were made with other parameters; "
                                  "give --fresh or another --out", path)
        current["methods"] = {**earlier.get("methods", {}), **current["methods"]}
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(current, indent=1) + "\n")


def write_indoor(out: Path, table: list[dict], document: dict) -> list[Path]:
    """``out/indoor.json`` (``document`` with the table) and ``out/indoor.md`` (the Markdown
    table under a line naming the machine and commit); returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    json_path, markdown_path = out / RESULTS_JSON, out / RESULTS_MARKDOWN
    json_path.write_text(json.dumps(jsonable({**document, "table": table}), indent=2) + "\n")
    machine = document.get("machine", {})
    note = document.get("settings", {}).get("note")
    header = (f"Indoor registration ({machine.get('cpu_model', '?')}, "
              f"{machine.get('usable_cores', '?')} cores, commit {document.get('git_commit')})"
              + (f"; {note}" if note else "") + ".\n\n")
    markdown_path.write_text(header + markdown_indoor(table))
    return [json_path, markdown_path]
