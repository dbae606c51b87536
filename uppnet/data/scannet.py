"""ScanNet scenes: exported depth frames, camera poses and intrinsics, the reconstructed mesh, and
unbalanced frame-vs-scene pairs (the paper's ScanNet task: one RGB-D frame against its scene).

Layout read (a scene as downloaded, its ``.sens`` exported with ScanNet's ``SensReader/python``
``reader.py --export_depth_images --export_poses --export_intrinsics``)::

    ROOT/SCENE/SCENE_vh_clean_2.ply   the scene's reconstructed mesh (world frame)
    FRAMES/depth/<n>.png                            16-bit depth, millimetres (depth shift 1000),
                                                    0 = no measurement
    FRAMES/pose/<n>.txt                             4x4 camera-to-world pose, row-major; ScanNet
                                                    writes -inf entries where tracking was lost
    FRAMES/intrinsic/intrinsic_depth.txt            4x4 (or 3x3) depth camera matrix: fx, fy, cx, cy

where FRAMES is the first of ``ROOT/SCENE`` itself, ``ROOT/SCENE/exported``,
``ROOT/SCENE/frames`` or ``FRAMES_ROOT/SCENE`` (``--frames-root``) that holds the
three folders. ``SCENE`` is a scene's name, e.g. ``scene0000_00``. ``<n>`` is the frame number (``reader.py`` writes ``0.png, 1.png, ...``; zero-padded
names are read too).

Conventions (from ``SensReader/python/SensorData.py``): the pose of frame n takes points of the
depth camera's frame into the world frame of the scene, which is the frame of the
``_vh_clean_2.ply`` mesh (the mesh is not axis-aligned; ``scene.txt``'s ``axisAlignment`` is not
applied to either). The camera frame is the pinhole (OpenCV) frame: x right, y down, z forward;
pixel (u = column, v = row) at depth z back-projects to ``((u - cx) z / fx, (v - cy) z / fy, z)``.

Pair records: map = the mesh (its vertices, read straight from the original file; or with
``map_sampling="faces"`` a seeded area-weighted sampling of its triangles, written as
``OUT/maps/<scene>.npy``), query = one depth frame back-projected into its camera frame, written as
``OUT/queries/<scene>/<n:06d>.npy`` (float32 (M, 3)), T = the frame's camera-to-world pose
(``map ~= T @ query``). ``sequence`` = the scene, ``query_frame`` = n, ``map_frames`` = [-1] (the
whole reconstruction, no frame list), ``range`` = the scene's number of depth frames, ``hop`` =
the frame step. Extras: ``dataset`` ("scannet"), ``depth`` / ``pose_file`` (relative paths of the
original files), ``intrinsics`` [fx, fy, cx, cy], ``depth_scale``, ``depth_range``,
``query_voxel``, ``map_sampling``, ``n_map``, ``n_query``, ``stats_voxel``. Frames skipped (no pose
file, an invalid pose, too few valid depth pixels) are listed in ``OUT/skipped.json``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.pairs import PairRecord, load_pairs, relative_path
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud, write_point_cloud
from uppnet_runtime.io_common import first_line, read_text
from uppnet_runtime.metrics import point_imbalance, spatial_imbalance
from uppnet_runtime.se3 import transform_points
from uppnet_runtime.subsample import voxel_subsample

DEPTH_SCALE = 1000.0  # ScanNet depth PNGs: millimetres (the .sens depth shift)
MIN_DEPTH = 0.3  # metres
MAX_DEPTH = 5.0  # metres
MIN_QUERY_POINTS = 1000
STATS_VOXEL = 0.025
OVERLAP_RADIUS = 0.05  # metres: depth points to the mesh's vertices (vh_clean_2 spacing is a few cm)
RIGID_TOLERANCE = 1e-4
MAP_SAMPLINGS = ("vertices", "faces")
FRAME_FOLDERS = ("depth", "pose", "intrinsic")


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the depth camera, in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float


def read_matrix(path: str | Path, rows: int = 4, cols: int = 4) -> np.ndarray:
    """A text file of ``rows`` lines of ``cols`` numbers (ScanNet's pose and intrinsic files) ->
    (rows, cols) float64; non-finite entries (``-inf``, ``nan``) are kept. UppnetError naming the
    file for a missing file, a wrong count or a non-number."""
    path = Path(path)
    text = read_text(path)
    lines = [line.split() for line in text.splitlines() if line.strip()]
    if len(lines) != rows or any(len(line) != cols for line in lines):
        counts = [len(line) for line in lines]
        raise UppnetError(f"expected {rows} lines of {cols} numbers, got {len(lines)} lines ({counts})", path)
    try:
        return np.array([[float(v) for v in line] for line in lines], dtype=np.float64)
    except ValueError:
        raise UppnetError("values are not numbers", path) from None


def read_pose(path: str | Path) -> np.ndarray | None:
    """A ScanNet camera-to-world pose (4, 4) float64, or None when it is invalid: a non-finite entry
    (ScanNet writes -inf where tracking failed), a last row other than [0 0 0 1] or a rotation
    block that is not a rotation. A malformed file is an UppnetError naming it."""
    pose = read_matrix(path)
    if not np.isfinite(pose).all():
        return None
    rotation = pose[:3, :3]
    if not np.allclose(pose[3], [0, 0, 0, 1], atol=RIGID_TOLERANCE) or not np.allclose(
            rotation @ rotation.T, np.eye(3), atol=RIGID_TOLERANCE) or np.linalg.det(rotation) < 0:
        return None
    return pose


def read_intrinsics(path: str | Path) -> CameraIntrinsics:
    """``intrinsic_depth.txt`` (4x4, as SensReader writes it, or 3x3) -> CameraIntrinsics."""
    path = Path(path)
    try:
        matrix = read_matrix(path, 4, 4)
    except UppnetError as four_by_four:
        try:
            matrix = read_matrix(path, 3, 3)
        except UppnetError:
            raise four_by_four from None
    fx, fy, cx, cy = matrix[0, 0], matrix[1, 1], matrix[0, 2], matrix[1, 2]
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise UppnetError(f"not a camera matrix: fx {fx}, fy {fy}, cx {cx}, cy {cy}", path)
    return CameraIntrinsics(float(fx), float(fy), float(cx), float(cy))


def read_depth_png(path: str | Path) -> np.ndarray:
    """A 16-bit single-channel depth PNG -> (H, W) uint16 raw values (Pillow)."""
    path = Path(path)
    if not path.is_file():
        raise UppnetError("file not found", path)
    try:
        from PIL import Image
    except ImportError:
        raise UppnetError("reading depth PNGs needs Pillow (pip install pillow)", path) from None
    try:
        with Image.open(path) as image:
            mode = image.mode
            if mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise UppnetError(f"not a 16-bit depth image (PNG mode {mode!r}; expected 16-bit grayscale)",
                                  path)
            values = np.asarray(image)
    except UppnetError:
        raise
    except (OSError, ValueError, SyntaxError) as exc:
        raise UppnetError(f"not a readable PNG image ({first_line(exc)})", path) from None
    if values.ndim != 2:
        raise UppnetError(f"a depth image must have one channel, got shape {values.shape}", path)
    if values.dtype != np.uint16:
        if values.min(initial=0) < 0 or values.max(initial=0) > 65535:
            raise UppnetError("depth values outside the 16-bit range", path)
        values = values.astype(np.uint16)
    return values


def depth_to_points(depth_m: np.ndarray, intrinsics: CameraIntrinsics, min_depth: float = MIN_DEPTH,
                    max_depth: float = MAX_DEPTH) -> np.ndarray:
    """Back-project a depth image (H, W) in metres into the camera frame: (N, 3) float32, one point
    per pixel with a finite depth in [min_depth, max_depth] (zero = no measurement is skipped),
    row by row (v), then column by column (u)."""
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2:
        raise UppnetError(f"a depth image must be (H, W), got shape {depth.shape}")
    if not 0 <= min_depth < max_depth:
        raise UppnetError(f"need 0 <= min_depth < max_depth, got {min_depth} and {max_depth}")
    valid = np.isfinite(depth) & (depth > 0) & (depth >= min_depth) & (depth <= max_depth)
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols]
    x = (cols - intrinsics.cx) * z / intrinsics.fx
    y = (rows - intrinsics.cy) * z / intrinsics.fy
    return np.column_stack([x, y, z]).astype(np.float32)


def load_depth_frame(path: str | Path, intrinsics: CameraIntrinsics, depth_scale: float = DEPTH_SCALE,
                     min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """A ScanNet depth PNG -> (N, 3) float32 camera-frame points (raw value / depth_scale metres)."""
    if not depth_scale > 0:
        raise UppnetError(f"depth scale must be positive, got {depth_scale}")
    raw = read_depth_png(path)
    return depth_to_points(raw.astype(np.float64) / depth_scale, intrinsics, min_depth, max_depth)


def _read_ply(path: Path):
    """PlyData of a mesh file; triangle faces through plyfile's fast fixed-length path (a general
    read of a ScanNet mesh's 300k faces takes seconds), other polygons through the general one."""
    from plyfile import PlyData, PlyElementParseError

    triangles = {"face": {"vertex_indices": 3, "vertex_index": 3}}
    try:
        with open(path, "rb") as handle:
            data = PlyData.read(handle, mmap="c", known_list_len=triangles)
            return data, {e.name: np.array(e.data) for e in data.elements}
    except PlyElementParseError as exc:
        if "unexpected list length" not in str(exc):
            raise
    with open(path, "rb") as handle:
        data = PlyData.read(handle, mmap=False)
        return data, {e.name: e.data for e in data.elements}


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A PLY mesh -> vertices (N, 3) float64 and triangles (F, 3) int64 (polygons fan-split)."""
    from plyfile import PlyParseError

    path = Path(path)
    if not path.is_file():
        raise UppnetError("file not found", path)
    try:
        _, elements = _read_ply(path)
        if "vertex" not in elements:
            raise UppnetError("PLY file has no vertex element", path)
        vertex = elements["vertex"]
        vertices = np.column_stack([vertex[k] for k in ("x", "y", "z")]).astype(np.float64)
        if "face" not in elements:
            raise UppnetError("PLY file has no face element (not a mesh)", path)
        face = elements["face"]
        field = next((n for n in ("vertex_indices", "vertex_index") if n in (face.dtype.names or ())), None)
        if field is None:
            raise UppnetError("PLY faces have no 'vertex_indices' property", path)
        polygons = face[field]
        if polygons.dtype != object:  # the fast path: already (F, 3)
            triangles = np.asarray(polygons, dtype=np.int64).reshape(-1, 3)
        else:
            triangles = []
            for polygon in polygons:
                polygon = np.asarray(polygon, dtype=np.int64)
                triangles.extend((polygon[0], polygon[k], polygon[k + 1]) for k in range(1, polygon.shape[0] - 1))
    except UppnetError:
        raise
    except (PlyParseError, ValueError, KeyError, IndexError, EOFError, OSError) as exc:
        raise UppnetError(f"could not read the PLY mesh ({first_line(exc)})", path) from None
    if vertices.shape[0] == 0 or not np.isfinite(vertices).all():
        raise UppnetError("the mesh has no vertices or non-finite ones", path)
    triangles = np.array(triangles, dtype=np.int64).reshape(-1, 3)
    if triangles.shape[0] == 0:
        raise UppnetError("the mesh has no triangles", path)
    if triangles.min() < 0 or triangles.max() >= vertices.shape[0]:
        raise UppnetError(f"a face refers to a vertex beyond the {vertices.shape[0]} vertices", path)
    return vertices, triangles


def sample_mesh_surface(vertices: np.ndarray, triangles: np.ndarray, density: float,
                        seed: int = 0) -> np.ndarray:
    """Points drawn uniformly on the mesh surface: round(area x density) of them (at least one per
    call), each in a triangle chosen with probability proportional to its area, at uniform
    barycentric coordinates. Returns (N, 3) float32; the same seed gives the same points."""
    if not density > 0:
        raise UppnetError(f"sampling density must be positive (points per square metre), got {density}")
    corners = np.asarray(vertices, dtype=np.float64)[np.asarray(triangles)]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    total = float(areas.sum())
    if not total > 0:
        raise UppnetError("the mesh has no surface area")
    count = max(1, int(round(total * density)))
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(areas), size=count, p=areas / total)
    a, b = rng.random(count), rng.random(count)
    flip = a + b > 1.0
    a[flip], b[flip] = 1.0 - a[flip], 1.0 - b[flip]
    tri = corners[chosen]
    points = tri[:, 0] + a[:, None] * (tri[:, 1] - tri[:, 0]) + b[:, None] * (tri[:, 2] - tri[:, 0])
    return points.astype(np.float32)


@dataclass(frozen=True)
class ScanNetScene:
    """One scene: its folder, mesh and exported frames (see the module docstring)."""

    folder: Path
    frames_root: Path | None = None

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def mesh_path(self) -> Path:
        return self.folder / f"{self.name}_vh_clean_2.ply"

    @cached_property
    def frames_folder(self) -> Path:
        """The folder holding depth/, pose/ and intrinsic/ (UppnetError listing where it looked)."""
        candidates = [self.folder, self.folder / "exported", self.folder / "frames"]
        if self.frames_root is not None:
            candidates.append(Path(self.frames_root) / self.name)
        for candidate in candidates:
            if all((candidate / sub).is_dir() for sub in FRAME_FOLDERS):
                return candidate
        shown = ", ".join(str(c) for c in candidates)
        raise UppnetError(f"no exported frames (depth/, pose/, intrinsic/) in any of {shown}; export the .sens "
                          "with ScanNet's SensReader or give --frames-root", self.folder)

    @cached_property
    def intrinsics(self) -> CameraIntrinsics:
        return read_intrinsics(self.frames_folder / "intrinsic" / "intrinsic_depth.txt")

    def depth_path(self, frame: int) -> Path:
        return self._frame_files["depth"][frame]

    def pose_path(self, frame: int) -> Path | None:
        return self._frame_files["pose"].get(frame)

    @cached_property
    def _frame_files(self) -> dict[str, dict[int, Path]]:
        found: dict[str, dict[int, Path]] = {}
        for sub, suffix in (("depth", ".png"), ("pose", ".txt")):
            files = {}
            for path in (self.frames_folder / sub).iterdir():
                if path.suffix.lower() == suffix and path.stem.isdigit():
                    files[int(path.stem)] = path
            found[sub] = dict(sorted(files.items()))
        if not found["depth"]:
            raise UppnetError("no depth frames (<n>.png)", self.frames_folder / "depth")
        return found

    @property
    def frames(self) -> list[int]:
        """The frame numbers that have a depth image, ascending."""
        return list(self._frame_files["depth"])

    def pose(self, frame: int) -> np.ndarray | None:
        """The frame's camera-to-world pose, or None when it has no pose file or an invalid one."""
        path = self.pose_path(frame)
        return None if path is None else read_pose(path)

    def load_frame(self, frame: int, depth_scale: float = DEPTH_SCALE, min_depth: float = MIN_DEPTH,
                   max_depth: float = MAX_DEPTH) -> np.ndarray:
        """The frame's depth back-projected into its camera frame: (N, 3) float32."""
        return load_depth_frame(self.depth_path(frame), self.intrinsics, depth_scale, min_depth, max_depth)


def find_scannet_scenes(root: str | Path, names: list[str] | None = None,
                        frames_root: str | Path | None = None) -> list[ScanNetScene]:
    """The scenes under ``root`` (folders holding ``<name>_vh_clean_2.ply``; ``root`` may be one),
    or those named; UppnetError for a named scene that is missing or has no mesh."""
    root = Path(root)
    if not root.is_dir():
        raise UppnetError("not a folder", root)
    frames_root = None if frames_root is None else Path(frames_root)
    if (root / f"{root.name}_vh_clean_2.ply").is_file():
        folders = [root]
    else:
        folders = sorted((p for p in root.iterdir() if p.is_dir() and (p / f"{p.name}_vh_clean_2.ply").is_file()),
                         key=lambda p: p.name)
    if names:
        by_name = {p.name: p for p in folders}
        for name in names:
            if name not in by_name:
                where = root / name
                problem = "mesh not found" if where.is_dir() else "scene folder not found"
                raise UppnetError(problem, where / f"{name}_vh_clean_2.ply" if where.is_dir() else where)
        folders = [by_name[n] for n in names]
    if not folders:
        raise UppnetError("no ScanNet scene here: no folder with a <scene>_vh_clean_2.ply mesh", root)
    return [ScanNetScene(folder, frames_root) for folder in folders]


@dataclass(frozen=True)
class ScanNetSettings:
    """How the pairs are built (see the module docstring).

    frame_step: every frame_step-th depth frame (in frame order, from the first) becomes a query;
    min_depth / max_depth: metres kept; depth_scale: raw units per metre; query_voxel: metres
    (0: every valid pixel); min_points: frames with fewer valid points are skipped;
    map_sampling: "vertices" or "faces"; map_density: points per square metre for "faces";
    stats_voxel / overlap_radius: the pair statistics (rho_s, rho_p, overlap) on both clouds
    voxelised at stats_voxel, overlap = share of query points with a map point within the radius.
    """

    frame_step: int = 50
    min_depth: float = MIN_DEPTH
    max_depth: float = MAX_DEPTH
    depth_scale: float = DEPTH_SCALE
    query_voxel: float = 0.0
    min_points: int = MIN_QUERY_POINTS
    map_sampling: str = "vertices"
    map_density: float = 2500.0
    seed: int = 0
    stats_voxel: float = STATS_VOXEL
    overlap_radius: float = OVERLAP_RADIUS

    def __post_init__(self) -> None:
        if self.frame_step < 1:
            raise UppnetError(f"frame step must be at least 1, got {self.frame_step}")
        if not 0 <= self.min_depth < self.max_depth:
            raise UppnetError(f"need 0 <= min depth < max depth, got {self.min_depth} and {self.max_depth}")
        if self.map_sampling not in MAP_SAMPLINGS:
            raise UppnetError(f"map sampling must be one of {', '.join(MAP_SAMPLINGS)}, got {self.map_sampling!r}")
        if not (self.depth_scale > 0 and self.query_voxel >= 0 and self.map_density > 0
                and self.stats_voxel > 0 and self.overlap_radius > 0 and self.min_points >= 1):
            raise UppnetError("depth scale, map density, stats voxel and overlap radius must be positive, "
                              "query voxel >= 0, min points >= 1")


def _scene_map(scene: ScanNetScene, out: Path, settings: ScanNetSettings) -> Path:
    if not scene.mesh_path.is_file():
        raise UppnetError("mesh not found", scene.mesh_path)
    if settings.map_sampling == "vertices":
        return scene.mesh_path.resolve()
    path = out / "maps" / f"{scene.name}.npy"
    if not path.is_file():
        vertices, triangles = read_mesh(scene.mesh_path)
        write_point_cloud(path, sample_mesh_surface(vertices, triangles, settings.map_density, settings.seed))
    return path


def scene_pairs(scene: ScanNetScene, out: Path, settings: ScanNetSettings = ScanNetSettings(),
                progress: bool = False) -> tuple[list[PairRecord], list[dict]]:
    """The pair records of one scene (queries written under ``out/queries/<scene>/``) and the
    skipped frames ({scene, frame, reason})."""
    out = Path(out)
    map_path = _scene_map(scene, out, settings)
    full_map = read_mesh(map_path)[0] if settings.map_sampling == "vertices" else read_point_cloud(map_path)
    map_points = voxel_subsample(full_map, settings.stats_voxel)
    if not np.prod(map_points.max(axis=0) - map_points.min(axis=0)) > 0:
        raise UppnetError("the map is flat (zero bounding-box volume): not a scene reconstruction", map_path)
    tree = cKDTree(map_points)
    intrinsics = scene.intrinsics
    frames = scene.frames
    records, skipped = [], []
    for frame in tqdm(frames[::settings.frame_step], desc=f"scannet {scene.name}", unit="frame",
                      disable=not progress):
        pose_path = scene.pose_path(frame)
        if pose_path is None:
            skipped.append({"scene": scene.name, "frame": frame, "reason": "no pose file"})
            continue
        pose = read_pose(pose_path)
        if pose is None:
            skipped.append({"scene": scene.name, "frame": frame, "reason": "invalid pose (non-finite or not rigid)"})
            continue
        query_path = out / "queries" / scene.name / f"{frame:06d}.npy"
        if query_path.is_file():
            points = read_point_cloud(query_path)
        else:
            points = scene.load_frame(frame, settings.depth_scale, settings.min_depth, settings.max_depth)
            if settings.query_voxel > 0 and len(points):
                points = voxel_subsample(points, settings.query_voxel)
            if len(points) < settings.min_points:
                skipped.append({"scene": scene.name, "frame": frame,
                                "reason": f"{len(points)} valid depth points (< {settings.min_points})"})
                continue
            write_point_cloud(query_path, points)
        stats_query = voxel_subsample(points, settings.stats_voxel)
        try:
            rho_s = float(spatial_imbalance(map_points, stats_query))
        except UppnetError:  # a frame of one flat surface: no bounding-box volume, no rho_s
            skipped.append({"scene": scene.name, "frame": frame, "reason": "flat query (zero bounding-box volume)"})
            continue
        distance, _ = tree.query(transform_points(pose, stats_query), distance_upper_bound=settings.overlap_radius)
        extra = {"dataset": "scannet", "depth": relative_path(scene.depth_path(frame).resolve(), out),
                 "pose_file": relative_path(pose_path.resolve(), out),
                 "intrinsics": [intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy],
                 "depth_scale": settings.depth_scale, "depth_range": [settings.min_depth, settings.max_depth],
                 "query_voxel": settings.query_voxel, "map_sampling": settings.map_sampling,
                 "n_map": int(len(full_map)), "n_query": int(len(points)), "stats_voxel": settings.stats_voxel}
        records.append(PairRecord(
            map=map_path, query=query_path.resolve(), T=pose, rho_s=rho_s,
            rho_p=float(point_imbalance(map_points, stats_query)), overlap=float(np.mean(np.isfinite(distance))),
            sequence=scene.name, query_frame=frame, map_frames=(-1,), range=len(frames), hop=settings.frame_step,
            extra=extra))
    return records, skipped


def build_scannet_index(root: str | Path, out: str | Path, scenes: list[str] | None = None,
                        settings: ScanNetSettings = ScanNetSettings(), frames_root: str | Path | None = None,
                        progress: bool = True) -> Path:
    """Write ``out/pairs.jsonl``, ``out/build.json`` and ``out/skipped.json`` for the ScanNet scenes
    under ``root`` (all, or those named). Resumable: written queries are reused and a finished
    index built with the same settings is returned as it is. Returns the index path."""
    root, out = Path(root).resolve(), Path(out).resolve()
    found = find_scannet_scenes(root, scenes, frames_root)
    build = {"dataset": "scannet", "root": str(root),
             "frames_root": None if frames_root is None else str(Path(frames_root).resolve()),
             "scenes": [s.name for s in found], "settings": asdict(settings)}
    index, settings_path = out / "pairs.jsonl", out / "build.json"
    if settings_path.is_file():
        if json.loads(settings_path.read_text()) != build:
            raise UppnetError("output was built with other settings; choose another --out", settings_path)
        if index.is_file():
            return index
    else:
        for scene in found:  # a bad layout fails here, before the output folder is claimed
            _ = (scene.intrinsics, scene.frames)
        write_text_atomic(settings_path, json.dumps(build, indent=1) + "\n")
    records, skipped = [], []
    for scene in found:
        scene_records, scene_skipped = scene_pairs(scene, out, settings, progress)
        records += scene_records
        skipped += scene_skipped
    skipped_path = write_text_atomic(out / "skipped.json", json.dumps(skipped, indent=1) + "\n")
    if not records:
        raise UppnetError(f"no usable frame in {len(found)} scene(s): {len(skipped)} skipped (the reasons are "
                          "in this file)", skipped_path)
    write_text_atomic(index, "".join(json.dumps(r.to_json(out)) + "\n" for r in records))
    load_pairs(index)
    return index
