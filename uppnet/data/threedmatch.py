"""3DMatch / 3DLoMatch geometric registration benchmark: fragments, gt.log, gt.info, pair index.

Layouts read (the fragments are the same for both benchmarks; only the pair lists differ)::

    ROOT/<scene>/cloud_bin_<k>.ply                  fragments (the 3DMatch test download; PLY,
                                                    ASCII or binary, vertices x y z)
    ROOT/<scene>-evaluation/gt.log, gt.info         3DMatch pairs (the original download), or
    ROOT/<scene>/gt.log, gt.info                    the same files inside the scene folder, or
    GT/<scene>/gt.log, gt.info[, gt_overlap.log]    a benchmark folder (``--gt-root``): Predator's
                                                    ``configs/benchmarks/<3DMatch|3DLoMatch>`` or
                                                    GeoTransformer's ``metadata/benchmarks/...``;
                                                    also looked for as ROOT/<benchmark>/<scene>

ROOT may also be one scene folder. For 3DLoMatch the pair list always comes from a benchmark
folder (its gt.log holds the pairs of 10-30 % overlap; the scene's own gt.log is 3DMatch's).

**gt.log** (Redwood "trajectory" format, http://redwood-data.org/indoor/fileformat.html): blocks of
a line ``i j n`` (fragment indices, number of fragments in the scene) and four lines of a 4x4
matrix. The matrix is the pose of fragment j in fragment i's frame: it takes the points of
cloud_bin_j into the frame of cloud_bin_i. The 3DMatch toolbox builds it as
``inv(cam2world_i) @ cam2world_j`` (``evaluation/geometric-registration/getGtInfoLog.m``), and the
benchmark scores an estimate ``T`` of pair (i, j) by ``inv(gt) @ T``
(ElasticReconstruction's ``mrEvaluateRegistration.m``, Predator's ``lib/benchmark.py``).
So in the project's terms: **map = fragment i, query = fragment j, T = the gt.log matrix**
(``map ~= T @ query``), with no inversion.

**gt.info**: the same ``i j n`` lines, each followed by six lines of the 6x6 information matrix
of the pair's ground-truth correspondences (``uppnet_runtime.metrics_indoor``); it gives the
benchmark's RMSE. **gt_overlap.log** (optional, GeoTransformer's benchmark folders): lines
``i,j,overlap``.

Pair records: ``sequence`` = the scene, ``query_frame`` = j, ``map_frames`` = [i], ``range`` = 1
(one fragment), ``hop`` = j - i. Extras: ``dataset`` ("3dmatch"), ``benchmark``, ``fragment_map``
(i), ``fragment_query`` (j), ``num_fragments`` (n), ``consecutive`` (j == i + 1: the official
protocol leaves these pairs out of RR), ``info`` (the 6x6 gt.info matrix, when there is one),
``overlap_source`` ("gt_overlap.log" or "computed"), ``n_map``, ``n_query``.
The ``overlap`` field is gt_overlap.log's value when the file has the pair, else computed as in
Predator (both fragments voxelised at 2.5 cm, share of query points with a map point within
3.75 cm under T). ``rho_s`` / ``rho_p`` are measured on the same voxelised clouds.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.pairs import PairRecord, load_pairs
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.io_common import read_text
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud
from uppnet_runtime.metrics import point_imbalance, spatial_imbalance
from uppnet_runtime.metrics_indoor import check_information
from uppnet_runtime.se3 import transform_points
from uppnet_runtime.subsample import voxel_subsample

BENCHMARKS = ("3DMatch", "3DLoMatch")
FRAGMENT_PATTERN = re.compile(r"^cloud_bin_(\d+)\.ply$")
STATS_VOXEL = 0.025  # metres: Predator's voxel for 3DMatch
OVERLAP_RADIUS = 0.0375  # metres: Predator's overlap radius (1.5 voxels)
RIGID_TOLERANCE = 1e-4


@dataclass(frozen=True)
class LogEntry:
    """One block of a gt.log / gt.info file: fragments i and j of n, and the matrix."""

    i: int
    j: int
    n: int
    matrix: np.ndarray


def read_log(path: str | Path, rows: int) -> list[LogEntry]:
    """The blocks of a Redwood-format log: a line ``i j n`` then ``rows`` lines of ``rows`` numbers
    (4 for gt.log, 6 for gt.info). Whitespace (tabs, spaces) separates the numbers; blank lines
    are skipped. UppnetError naming the file and the line on anything else."""
    path = Path(path)
    text = read_text(path)
    lines = [(number, line.split()) for number, line in enumerate(text.splitlines(), 1) if line.strip()]
    if not lines:
        raise UppnetError("the file holds no pairs", path)
    entries = []
    for start in range(0, len(lines), rows + 1):
        number, header = lines[start]
        if len(header) != 3:
            raise UppnetError(f"line {number}: expected 'i j n' (3 integers), got {len(header)} values", path)
        try:
            i, j, n = (int(v) for v in header)
        except ValueError:
            raise UppnetError(f"line {number}: expected 'i j n' (3 integers), got {' '.join(header)!r}", path) from None
        block = lines[start + 1:start + 1 + rows]
        if len(block) < rows:
            raise UppnetError(f"line {number}: pair {i} {j} has {len(block)} of its {rows} matrix rows "
                              "(the file is cut short)", path)
        matrix = np.empty((rows, rows))
        for row, (row_number, values) in enumerate(block):
            if len(values) != rows:
                raise UppnetError(f"line {row_number}: expected {rows} numbers, got {len(values)}", path)
            try:
                matrix[row] = [float(v) for v in values]
            except ValueError:
                raise UppnetError(f"line {row_number}: values are not numbers", path) from None
        if not np.isfinite(matrix).all():
            raise UppnetError(f"line {number}: pair {i} {j} has a non-finite matrix entry", path)
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise UppnetError(f"line {number}: bad fragment indices {i} {j} of {n}", path)
        entries.append(LogEntry(i, j, n, matrix))
    return entries


def read_gt_log(path: str | Path) -> list[LogEntry]:
    """gt.log: one LogEntry per pair, matrix (4, 4) float64 taking fragment j into fragment i's
    frame; UppnetError (file and line) for a matrix that is not rigid or a pair given twice."""
    path = Path(path)
    entries = read_log(path, 4)
    seen = set()
    for entry in entries:
        matrix = entry.matrix
        rotation = matrix[:3, :3]
        if not np.allclose(matrix[3], [0, 0, 0, 1], atol=RIGID_TOLERANCE) or not np.allclose(
                rotation @ rotation.T, np.eye(3), atol=RIGID_TOLERANCE) or np.linalg.det(rotation) < 0:
            raise UppnetError(f"pair {entry.i} {entry.j}: the matrix is not a rigid transform", path)
        if (entry.i, entry.j) in seen:
            raise UppnetError(f"pair {entry.i} {entry.j} is listed twice", path)
        seen.add((entry.i, entry.j))
    return entries


def read_gt_info(path: str | Path) -> dict[tuple[int, int], np.ndarray]:
    """gt.info: {(i, j): (6, 6) float64 information matrix}; UppnetError naming the file."""
    path = Path(path)
    infos = {}
    for entry in read_log(path, 6):
        try:
            infos[(entry.i, entry.j)] = check_information(entry.matrix, f"pair {entry.i} {entry.j}: information")
        except UppnetError as exc:
            raise UppnetError(str(exc), path) from None
    return infos


def read_gt_overlap(path: str | Path) -> dict[tuple[int, int], float]:
    """gt_overlap.log: {(i, j): overlap} from lines ``i,j,overlap`` (commas or whitespace)."""
    path = Path(path)
    overlaps = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        values = line.replace(",", " ").split()
        try:
            i, j, overlap = int(values[0]), int(values[1]), float(values[2])
        except (ValueError, IndexError):
            raise UppnetError(f"line {number}: expected 'i,j,overlap'", path) from None
        if len(values) != 3 or not 0.0 <= overlap <= 1.0:
            raise UppnetError(f"line {number}: expected 'i,j,overlap' with an overlap in [0, 1]", path)
        overlaps[(i, j)] = overlap
    return overlaps


def format_log(entries: list[LogEntry]) -> str:
    """Redwood-format text of LogEntry blocks (gt.log, gt.info, or an estimate log for the
    official evaluation scripts): ``i\\tj\\tn`` then the matrix rows, tab separated."""
    out = []
    for entry in entries:
        out.append(f"{entry.i}\t{entry.j}\t{entry.n}\n")
        out.extend("\t".join(f"{v:.12e}" for v in row) + "\n" for row in np.asarray(entry.matrix))
    return "".join(out)


def scene_fragments(scene: Path) -> dict[int, Path]:
    """{k: cloud_bin_k.ply} of a scene folder (may be empty)."""
    if not scene.is_dir():
        return {}
    found = {}
    for path in scene.iterdir():
        match = FRAGMENT_PATTERN.match(path.name)
        if match and path.is_file():
            found[int(match.group(1))] = path
    return dict(sorted(found.items()))


def find_scenes(root: Path) -> list[Path]:
    """The scene folders under ``root`` (those holding cloud_bin_*.ply), or [root] when ``root``
    is itself one; sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise UppnetError("not a folder", root)
    if scene_fragments(root):
        return [root]
    scenes = sorted((p for p in root.iterdir() if p.is_dir() and scene_fragments(p)), key=lambda p: p.name)
    if not scenes:
        raise UppnetError("no 3DMatch scene here: no folder with cloud_bin_*.ply fragments", root)
    return scenes


def ground_truth_folder(scene: Path, benchmark: str, gt_root: Path | None = None) -> Path:
    """The folder holding gt.log (and gt.info) of ``scene`` for ``benchmark`` (see the module
    docstring for the order); UppnetError listing the places looked in when there is none."""
    if benchmark not in BENCHMARKS:
        raise UppnetError(f"unknown benchmark {benchmark!r}; expected one of {', '.join(BENCHMARKS)}")
    name, parent = scene.name, scene.parent
    candidates = []
    if gt_root is not None:
        candidates += [Path(gt_root) / name, Path(gt_root) / benchmark / name]
    candidates += [parent / benchmark / name, scene / benchmark, parent / "benchmarks" / benchmark / name]
    if benchmark == "3DMatch":
        candidates += [parent / f"{name}-evaluation", scene]
    for folder in candidates:
        if (folder / "gt.log").is_file():
            return folder
    shown = ", ".join(str(c / "gt.log") for c in candidates)
    hint = " (give the benchmark folder with --gt-root)" if gt_root is None else ""
    raise UppnetError(f"no {benchmark} gt.log for this scene; looked for {shown}{hint}", scene)


@dataclass(frozen=True)
class IndoorStats:
    """How the pair statistics are measured: both clouds voxelised at ``voxel`` (metres); overlap =
    share of query points with a map point within ``overlap_radius`` under T."""

    voxel: float = STATS_VOXEL
    overlap_radius: float = OVERLAP_RADIUS


def _voxelised(path: Path, voxel: float, cache: dict) -> tuple[np.ndarray, int]:
    if path not in cache:
        points = read_point_cloud(path)
        cache[path] = (voxel_subsample(points, voxel), len(points))
    return cache[path]


def scene_pairs(scene: Path, benchmark: str = "3DMatch", gt_root: Path | None = None,
                stats: IndoorStats = IndoorStats(), progress: bool = False) -> list[PairRecord]:
    """The pair records of one scene (see the module docstring), in gt.log order."""
    folder = ground_truth_folder(scene, benchmark, gt_root)
    log_path = folder / "gt.log"
    entries = read_gt_log(log_path)
    infos = read_gt_info(folder / "gt.info") if (folder / "gt.info").is_file() else {}
    overlaps = read_gt_overlap(folder / "gt_overlap.log") if (folder / "gt_overlap.log").is_file() else {}
    fragments = scene_fragments(scene)
    counts = {e.n for e in entries}
    if len(counts) != 1:
        raise UppnetError(f"pairs disagree on the number of fragments ({sorted(counts)})", log_path)
    missing = sorted({k for e in entries for k in (e.i, e.j)} - set(fragments))
    if missing:
        raise UppnetError(f"gt.log names fragments missing from the scene folder (first: cloud_bin_{missing[0]}.ply)",
                          log_path)
    if infos:
        lacking = [(e.i, e.j) for e in entries if (e.i, e.j) not in infos]
        if lacking:
            raise UppnetError(f"gt.info has no matrix for pair {lacking[0][0]} {lacking[0][1]} of gt.log",
                              folder / "gt.info")
    cache: dict = {}
    trees: dict = {}
    records = []
    for entry in tqdm(entries, desc=f"3dmatch {scene.name}", unit="pair", disable=not progress):
        map_path, query_path = fragments[entry.i], fragments[entry.j]
        map_points, n_map = _voxelised(map_path, stats.voxel, cache)
        query_points, n_query = _voxelised(query_path, stats.voxel, cache)
        extra = {"dataset": "3dmatch", "benchmark": benchmark, "fragment_map": entry.i,
                 "fragment_query": entry.j, "num_fragments": entry.n, "consecutive": entry.j == entry.i + 1}
        if (entry.i, entry.j) in infos:
            extra["info"] = [[float(v) for v in row] for row in infos[(entry.i, entry.j)]]
        if (entry.i, entry.j) in overlaps:
            overlap, extra["overlap_source"] = overlaps[(entry.i, entry.j)], "gt_overlap.log"
        else:
            if map_path not in trees:
                trees[map_path] = cKDTree(map_points)
            distance, _ = trees[map_path].query(transform_points(entry.matrix, query_points),
                                                distance_upper_bound=stats.overlap_radius)
            overlap, extra["overlap_source"] = float(np.mean(np.isfinite(distance))), "computed"
        extra.update(n_map=int(n_map), n_query=int(n_query), stats_voxel=stats.voxel)
        records.append(PairRecord(
            map=map_path.resolve(), query=query_path.resolve(), T=entry.matrix.copy(),
            rho_s=float(spatial_imbalance(map_points, query_points)),
            rho_p=float(point_imbalance(map_points, query_points)), overlap=float(overlap),
            sequence=scene.name, query_frame=entry.j, map_frames=(entry.i,), range=1,
            hop=entry.j - entry.i, extra=extra))
    return records


def build_3dmatch_index(root: str | Path, out: str | Path, benchmark: str = "3DMatch",
                        gt_root: str | Path | None = None, scenes: list[str] | None = None,
                        stats: IndoorStats = IndoorStats(), progress: bool = True) -> Path:
    """Write ``out/pairs.jsonl`` (and ``out/build.json``) for the scenes under ``root``; the index
    points at the original fragments (relative paths, no copies). Resumable: a finished index
    built with the same settings is returned as it is. Returns the index path.

    scenes: keep only these scene names (default: every scene found).
    """
    root, out = Path(root).resolve(), Path(out).resolve()
    if benchmark not in BENCHMARKS:
        raise UppnetError(f"unknown benchmark {benchmark!r}; expected one of {', '.join(BENCHMARKS)}")
    found = find_scenes(root)
    if scenes:
        by_name = {p.name: p for p in found}
        unknown = [s for s in scenes if s not in by_name]
        if unknown:
            raise UppnetError(f"scene {unknown[0]!r} not found (scenes here: {', '.join(sorted(by_name))})", root)
        found = [by_name[s] for s in scenes]
    settings = {"dataset": "3dmatch", "benchmark": benchmark, "root": str(root),
                "gt_root": None if gt_root is None else str(Path(gt_root).resolve()),
                "scenes": [p.name for p in found], "stats_voxel": stats.voxel,
                "overlap_radius": stats.overlap_radius}
    index, settings_path = out / "pairs.jsonl", out / "build.json"
    if settings_path.is_file():
        if json.loads(settings_path.read_text()) != settings:
            raise UppnetError("output was built with other settings; choose another --out", settings_path)
        if index.is_file():
            return index
    records = []
    for scene in found:
        records.extend(scene_pairs(scene, benchmark, None if gt_root is None else Path(gt_root), stats, progress))
    write_text_atomic(index, "".join(json.dumps(r.to_json(out)) + "\n" for r in records))
    write_text_atomic(settings_path, json.dumps(settings, indent=1) + "\n")
    load_pairs(index)
    return index
