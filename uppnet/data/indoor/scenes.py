"""Indoor scenes on disk, in the layout of ScanNet's exported frames (resumable), and their splits.

``write_scene`` builds a world, walks a handheld trajectory through it and writes::

    ROOT/scenes/NAME/scene.json                    settings, world counts (the resume check)
    ROOT/scenes/NAME/intrinsic/intrinsic_depth.txt  4x4 intrinsics (fx, fy, cx, cy), as ScanNet's
    ROOT/scenes/NAME/pose/F.txt                    4x4 camera-to-world of frame F (x right, y down,
                                                   z forward; world z up, metres)
    ROOT/scenes/NAME/depth/F.png                   16-bit depth in millimetres, 0 = missing
    ROOT/scenes/NAME/mesh.ply                      the world's triangles with a material per face

Names are ``STYLE_LAYOUT_NNN``; a scene's world and walk come from the base seed and its name
(``synth.sequence_seed``), each frame's sensor noise from (seed, name, frame), so a resumed scene
equals an uninterrupted one byte for byte. ``IndoorScene`` reads such a folder (and real ScanNet
exports, which have the same ``depth``, ``pose`` and ``intrinsic`` folders and no scene.json).

``split_scenes`` assigns the scenes of a root to train / val / test by scene (the paper's 12 / 2 /
5 by default), optionally sending every scene of one style to test only (a held-out style); the
result is ``ROOT/splits.json``.
"""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uppnet.data.indoor.camera import DepthCamera, backproject, render_depth
from uppnet.data.indoor.handheld import HandheldConfig, handheld_trajectory
from uppnet.data.indoor.styles import get_layout, get_style
from uppnet.data.indoor.world import IndoorConfig, build_indoor_world, write_mesh_ply
from uppnet.data.synth import sequence_seed
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError

SCENE_FILE = "scene.json"
SPLITS_FILE = "splits.json"
SPLIT_NAMES = ("train", "val", "test")
DEFAULT_RATIO = (12, 2, 5)


def scene_name(style: str, layout: str, index: int) -> str:
    return f"{style}_{layout}_{index:03d}"


def _matrix_text(matrix: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in np.asarray(matrix))


def _read_matrix(path: Path) -> np.ndarray:
    if not path.is_file():
        raise UppnetError("matrix file not found", path)
    try:
        values = np.array([float(v) for v in path.read_text().split()])
    except ValueError:
        raise UppnetError("not a 4x4 matrix of numbers", path) from None
    if values.size != 16 or not np.isfinite(values).all():
        raise UppnetError(f"expected 16 finite numbers, got {values.size}", path)
    return values.reshape(4, 4)


def write_depth_png(path: Path, depth: np.ndarray, unit: float = 0.001) -> None:
    """A depth image (H, W) in metres as a 16-bit PNG in ``unit`` steps (atomic)."""
    import open3d as o3d

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    counts = np.clip(np.round(np.asarray(depth, dtype=np.float64) / unit), 0, 65535).astype(np.uint16)
    temporary = path.with_name(f".{path.stem}.partial-{os.getpid()}.png")
    try:
        if not o3d.t.io.write_image(str(temporary), o3d.t.geometry.Image(o3d.core.Tensor(counts))):
            raise UppnetError("could not write the depth image", path)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def read_depth_png(path: Path, unit: float = 0.001) -> np.ndarray:
    """A 16-bit depth PNG as (H, W) float32 metres."""
    import open3d as o3d

    if not Path(path).is_file():
        raise UppnetError("depth image not found", path)
    image = o3d.t.io.read_image(str(path)).as_tensor().numpy()
    if image.dtype != np.uint16:
        raise UppnetError(f"depth image must be 16-bit, got {image.dtype}", path)
    return (image[..., 0] if image.ndim == 3 else image).astype(np.float32) * np.float32(unit)


@dataclass(frozen=True)
class IndoorScene:
    """A scene folder in ScanNet's exported layout (see the module docstring)."""

    folder: Path

    @property
    def name(self) -> str:
        return self.folder.name

    @cached_property
    def info(self) -> dict:
        path = self.folder / SCENE_FILE
        if not path.is_file():
            return {}
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise UppnetError(f"not valid JSON ({exc.msg})", path) from None

    @cached_property
    def camera(self) -> DepthCamera:
        if "camera" in self.info:
            return DepthCamera(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.info["camera"].items()})
        intrinsics = _read_matrix(self.folder / "intrinsic" / "intrinsic_depth.txt")
        first = read_depth_png(self.depth_path(0))
        height, width = first.shape
        hfov = 2 * np.degrees(np.arctan(width / 2.0 / intrinsics[0, 0]))
        vfov = 2 * np.degrees(np.arctan(height / 2.0 / intrinsics[1, 1]))
        return DepthCamera(width=width, height=height, hfov_deg=float(hfov), vfov_deg=float(vfov))

    @cached_property
    def poses(self) -> np.ndarray:
        """Camera-to-world poses (N,4,4) float64, frames 0..N-1."""
        folder = self.folder / "pose"
        if not folder.is_dir():
            raise UppnetError("no pose folder (not a scene in ScanNet's exported layout)", self.folder)
        count = len([p for p in folder.iterdir() if p.suffix == ".txt" and p.stem.isdigit()])
        return np.stack([_read_matrix(folder / f"{i}.txt") for i in range(count)]) if count else np.zeros((0, 4, 4))

    @property
    def num_frames(self) -> int:
        return len(self.poses)

    def depth_path(self, frame: int) -> Path:
        return self.folder / "depth" / f"{frame}.png"

    def depth(self, frame: int) -> np.ndarray:
        return read_depth_png(self.depth_path(frame))

    def points(self, frame: int, max_depth: float | None = None) -> np.ndarray:
        """Points (N,3) float32 of ``frame`` in its camera frame."""
        return backproject(self.depth(frame), self.camera, max_depth)

    @property
    def style(self) -> str:
        return str(self.info.get("style", "real"))


def _scene_settings(name: str, style: str, layout: str, frames: int, seed: int, camera: DepthCamera,
                    handheld: HandheldConfig) -> dict:
    return {"generator": "uppnet.data.indoor", "scene": name, "style": style, "layout": layout, "frames": frames,
            "seed": seed, "world_seed": sequence_seed(seed, name), "camera": asdict(camera),
            "handheld": asdict(handheld)}


def write_scene(root: Path, name: str, style: str, layout: str, frames: int, seed: int = 0,
                camera: DepthCamera = DepthCamera(), handheld: HandheldConfig = HandheldConfig(),
                threads: int = 1, progress: bool = True) -> IndoorScene:
    """Write (or finish) one scene under ``root/scenes/name`` (see the module docstring)."""
    get_style(style)
    get_layout(layout)
    if frames < 1:
        raise UppnetError(f"--frames must be >= 1, got {frames}")
    scene = IndoorScene(Path(root) / "scenes" / name)
    settings = json.loads(json.dumps(_scene_settings(name, style, layout, frames, seed, camera, handheld)))
    path = scene.folder / SCENE_FILE
    if path.is_file():
        previous = {k: v for k, v in scene.info.items() if k in settings}
        if previous != settings:
            raise UppnetError(f"scene {name} exists with other settings; choose another --out", path)
    todo = [f for f in range(frames) if not scene.depth_path(f).is_file()]
    if path.is_file() and not todo:
        return scene
    world_seed = sequence_seed(seed, name)
    world = build_indoor_world(IndoorConfig(world_seed, style, layout))
    poses = handheld_trajectory(world, frames, world_seed, handheld)
    if not path.is_file():
        write_mesh_ply(scene.folder / "mesh.ply", world)
        write_text_atomic(scene.folder / "intrinsic" / "intrinsic_depth.txt", _matrix_text(camera.intrinsics()))
        for frame, pose in enumerate(poses):
            write_text_atomic(scene.folder / "pose" / f"{frame}.txt", _matrix_text(pose))
        rooms = [{"kind": r.kind, "inner": [round(v, 4) for v in r.inner]} for r in world.plan.rooms]
        write_text_atomic(path, json.dumps({**settings, "world_counts": world.counts, "rooms": rooms,
                                            "footprint": [world.plan.width, world.plan.depth],
                                            "ceiling": world.plan.height}, indent=1) + "\n")
    for frame in tqdm(todo, desc=f"indoor {name}", unit="frame", disable=not progress):
        rng = np.random.default_rng([seed, zlib.crc32(name.encode()), frame])
        write_depth_png(scene.depth_path(frame), render_depth(world.scene, world.materials, camera, poses[frame],
                                                              rng, threads), camera.depth_unit)
    return IndoorScene(scene.folder)


def write_scenes(root: Path, style: str, layouts: list[str], count: int, frames: int, seed: int = 0, start: int = 0,
                 camera: DepthCamera = DepthCamera(), handheld: HandheldConfig = HandheldConfig(),
                 threads: int = 1, progress: bool = True) -> list[IndoorScene]:
    """``count`` scenes of ``style`` numbered from ``start``, cycling through ``layouts``."""
    if count < 1:
        raise UppnetError(f"--scenes must be >= 1, got {count}")
    for layout in layouts:
        get_layout(layout)
    out = []
    for k in tqdm(range(count), desc=f"indoor scenes ({style})", unit="scene", disable=not progress or count == 1):
        layout = layouts[(start + k) % len(layouts)]
        out.append(write_scene(root, scene_name(style, layout, start + k), style, layout, frames, seed, camera,
                               handheld, threads, progress))
    return out


def list_scenes(root: Path) -> list[IndoorScene]:
    """The finished scenes under ``root/scenes`` (those with a pose folder), sorted by name."""
    folder = Path(root) / "scenes"
    if not folder.is_dir():
        raise UppnetError("no 'scenes' folder (make some with: uppnet-data indoor scenes)", root)
    return [IndoorScene(p) for p in sorted(folder.iterdir()) if (p / "pose").is_dir()]


def split_scenes(names_and_styles: list[tuple[str, str]], ratio: tuple[int, int, int] = DEFAULT_RATIO,
                 holdout_style: str | None = None, seed: int = 0) -> dict[str, list[str]]:
    """Scenes by split. Without a held-out style every scene goes to train / val / test in
    ``ratio`` (seeded shuffle, at least one scene in each split that has a share, when there are
    enough); with one, all its scenes are the test split and the others fill train and val in the
    ratio of those two."""
    if len(ratio) != 3 or min(ratio) < 0 or sum(ratio) <= 0:
        raise UppnetError(f"split ratio needs three non-negative numbers, got {list(ratio)}")
    rng = np.random.default_rng([seed, 0x5C1])
    names = sorted(names_and_styles)
    if holdout_style is not None:
        if holdout_style not in {s for _, s in names}:
            raise UppnetError(f"no scene of the held-out style '{holdout_style}' "
                              f"(styles present: {', '.join(sorted({s for _, s in names}))})")
        test = [n for n, s in names if s == holdout_style]
        rest = [n for n, s in names if s != holdout_style]
        shares = (ratio[0], ratio[1], 0)
    else:
        test, rest, shares = [], [n for n, _ in names], ratio
    order = [rest[int(i)] for i in rng.permutation(len(rest))]
    total = sum(shares)
    counts = [int(np.floor(len(order) * s / total)) for s in shares]
    for k in np.argsort([-s for s in shares], kind="stable"):
        if sum(counts) < len(order):
            counts[k] += len(order) - sum(counts)
    for k in range(3):
        # a split with a share gets a scene when another can spare one
        if shares[k] > 0 and counts[k] == 0:
            donor = int(np.argmax(counts))
            if counts[donor] > 1:
                counts[donor] -= 1
                counts[k] += 1
    parts, cursor = {}, 0
    for name, n in zip(SPLIT_NAMES, counts):
        parts[name] = sorted(order[cursor:cursor + n])
        cursor += n
    parts["test"] = sorted(parts["test"] + test)
    return parts


def write_splits(root: Path, ratio: tuple[int, int, int] = DEFAULT_RATIO, holdout_style: str | None = None,
                 seed: int = 0) -> Path:
    """``root/splits.json`` for the scenes now under ``root`` (see ``split_scenes``)."""
    scenes = list_scenes(root)
    if not scenes:
        raise UppnetError("no scenes to split", Path(root) / "scenes")
    parts = split_scenes([(s.name, s.style) for s in scenes], tuple(ratio), holdout_style, seed)
    info = {**parts, "ratio": list(ratio), "holdout_style": holdout_style, "seed": seed,
            "styles": {s.name: s.style for s in scenes}}
    return write_text_atomic(Path(root) / SPLITS_FILE, json.dumps(info, indent=1) + "\n")


def split_members(root: Path, split: str) -> list[str]:
    """Scene names of ``split`` ("train", "val", "test" or "all") from ``root/splits.json``."""
    if split == "all":
        return [s.name for s in list_scenes(root)]
    path = Path(root) / SPLITS_FILE
    if not path.is_file():
        raise UppnetError("no splits.json (write one with: uppnet-data indoor split --root ROOT)", root)
    info = json.loads(path.read_text())
    if split not in SPLIT_NAMES:
        raise UppnetError(f"unknown split '{split}' (choose from {', '.join(SPLIT_NAMES)}, all)")
    return list(info[split])
