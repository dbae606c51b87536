"""KITTI odometry layout: reading and writing calib.txt, poses, times and Velodyne scans.

Layout under a root folder::

    sequences/XX/velodyne/NNNNNN.bin   float32 x, y, z, reflectance
    sequences/XX/calib.txt             key: values lines; ``Tr`` = velodyne -> cam0, 3x4 row-major
    sequences/XX/times.txt             seconds since the sequence start, one per frame
    poses/XX.txt                       3x4 row-major P_i: cam0 of frame i -> cam0 of frame 0

The Velodyne pose of frame i in the frame-0 Velodyne frame is Tr^-1 P_i Tr (4x4 padded).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_kitti_bin, write_kitti_bin

# KITTI's velodyne -> cam0 calibration of sequences 00-02 (row-major 3x4), used for written data.
KITTI_TR = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
])
FRAME_PERIOD_S = 0.1


def pad_to_4x4(matrix_3x4: np.ndarray) -> np.ndarray:
    """(3,4) or (4,4) -> (4,4) float64 with last row [0,0,0,1]."""
    out = np.eye(4)
    out[:3, :] = np.asarray(matrix_3x4, dtype=np.float64)[:3, :4]
    return out


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """calib.txt -> {key: (k,) float64 values}; keys like P0..P3, Tr (lines are ``key: v v v``)."""
    if not path.is_file():
        raise UppnetError("calibration file not found", path)
    entries: dict[str, np.ndarray] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, values = line.partition(":")
        if not sep:
            raise UppnetError(f"line {number}: expected 'key: values'", path)
        try:
            entries[key.strip()] = np.array([float(v) for v in values.split()])
        except ValueError:
            raise UppnetError(f"line {number}: values are not numbers", path) from None
    if "Tr" not in entries or entries["Tr"].size != 12:
        raise UppnetError("no 'Tr:' line with 12 numbers (velodyne -> cam0)", path)
    return entries


def read_poses(path: Path) -> np.ndarray:
    """poses/XX.txt -> (N,4,4) float64 cam0 poses P_i."""
    if not path.is_file():
        raise UppnetError("poses file not found", path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise UppnetError(f"line {number}: values are not numbers", path) from None
        if len(values) != 12:
            raise UppnetError(f"line {number}: expected 12 numbers, got {len(values)}", path)
        rows.append(pad_to_4x4(np.reshape(values, (3, 4))))
    if not rows:
        raise UppnetError("poses file is empty", path)
    return np.stack(rows)


def format_poses(poses: np.ndarray) -> str:
    """(N,4,4) -> KITTI text: one 3x4 row-major pose per line."""
    return "".join(" ".join(f"{v:.9e}" for v in pose[:3, :4].ravel()) + "\n" for pose in poses)


def velodyne_to_cam_poses(velodyne_poses: np.ndarray, tr: np.ndarray = KITTI_TR) -> np.ndarray:
    """Velodyne poses (N,4,4) in frame-0 Velodyne -> cam0 poses P_i = Tr Pvelo_i Tr^-1 (N,4,4)."""
    tr4 = pad_to_4x4(tr)
    return tr4 @ velodyne_poses @ np.linalg.inv(tr4)


@dataclass(frozen=True)
class KittiSequence:
    """One sequence of a KITTI-layout root: scans, times, calibration and Velodyne poses."""

    root: Path
    name: str

    @property
    def folder(self) -> Path:
        return self.root / "sequences" / self.name

    def scan_path(self, frame: int) -> Path:
        return self.folder / "velodyne" / f"{frame:06d}.bin"

    @cached_property
    def tr(self) -> np.ndarray:
        """velodyne -> cam0 (4,4) float64 from calib.txt's ``Tr`` line."""
        return pad_to_4x4(read_calib(self.folder / "calib.txt")["Tr"].reshape(3, 4))

    @cached_property
    def velodyne_poses(self) -> np.ndarray:
        """(N,4,4) float64: Velodyne of frame i -> Velodyne of frame 0, i.e. Tr^-1 P_i Tr."""
        cam = read_poses(self.root / "poses" / f"{self.name}.txt")
        return np.linalg.inv(self.tr) @ cam @ self.tr

    @property
    def num_frames(self) -> int:
        return len(self.velodyne_poses)

    def positions(self) -> np.ndarray:
        """Velodyne positions of all frames in the frame-0 Velodyne frame: (N,3) float64."""
        return self.velodyne_poses[:, :3, 3]

    def load_scan(self, frame: int) -> np.ndarray:
        """(N,4) float32 x, y, z, reflectance of ``frame`` in its sensor frame."""
        if not 0 <= frame < self.num_frames:
            raise UppnetError(f"frame {frame} out of range (sequence has {self.num_frames})", self.folder)
        return read_kitti_bin(self.scan_path(frame))

    def check_scans(self) -> None:
        """UppnetError unless a scan file exists for every pose."""
        missing = [f for f in range(self.num_frames) if not self.scan_path(f).is_file()]
        if missing:
            raise UppnetError(f"{len(missing)} of {self.num_frames} scans missing (first: frame {missing[0]})",
                              self.folder / "velodyne")


def list_sequences(root: Path) -> list[str]:
    """Names of the sequences under root/sequences that have a poses file, sorted."""
    folder = root / "sequences"
    if not folder.is_dir():
        raise UppnetError("no 'sequences' folder (not a KITTI odometry root)", root)
    return sorted(p.name for p in folder.iterdir() if (root / "poses" / f"{p.name}.txt").is_file())


def write_scan(path: Path, points_xyzr: np.ndarray) -> None:
    """Write one .bin scan atomically (``write_kitti_bin`` writes through a partial file)."""
    write_kitti_bin(path, points_xyzr)


def write_sequence_metadata(root: Path, name: str, velodyne_poses: np.ndarray,
                            tr: np.ndarray = KITTI_TR) -> None:
    """calib.txt (``Tr:`` only), times.txt and poses/XX.txt for Velodyne poses (N,4,4) in frame 0."""
    folder = root / "sequences" / name
    write_text_atomic(folder / "calib.txt", "Tr: " + " ".join(f"{v:.12e}" for v in tr[:3, :4].ravel()) + "\n")
    times = np.arange(len(velodyne_poses)) * FRAME_PERIOD_S
    write_text_atomic(folder / "times.txt", "".join(f"{t:.6e}\n" for t in times))
    write_text_atomic(root / "poses" / f"{name}.txt", format_poses(velodyne_to_cam_poses(velodyne_poses, tr)))
