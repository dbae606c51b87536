"""Point cloud files in and out: PLY, PCD, XYZ, LAS/LAZ, KITTI ``.bin`` and NumPy ``.npy``.

Every reader returns ``(N, 3)`` coordinates (float32 by default, float64 on request: survey
coordinates such as UTM need it), and on request ``(N,) float32`` intensities (or ``None`` when the
format carries none). Rows with a non-finite value are dropped with a :class:`UppnetWarning` that
names the file and the count. Anything the caller can fix (a missing file, an unknown extension, an
empty cloud, a truncated file, a ``.npy`` of the wrong shape, a cloud with no finite row) raises
:class:`uppnet_runtime.errors.UppnetError` with a one-line message that names the file.

This module dispatches on the extension and reads KITTI ``.bin`` and ``.npy`` itself; the other
formats have one reader module each, small and torch/open3d-free: PLY through ``plyfile``
(``uppnet_runtime.io_ply``), LAS/LAZ through ``laspy`` with the ``lazrs`` backend for LAZ
(``io_las``), PCD (``ascii``, ``binary``, ``binary_compressed``; the LZF codec from
``python-neo-lzf``) parsed in ``io_pcd``, and XYZ parsed in ``io_text``; ``io_common`` holds what
they share. The third-party readers are imported inside the functions that need them, so
``import uppnet_runtime.io`` stays fast. Writing (PLY, ``.npy``, KITTI ``.bin``) is here too.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from uppnet_runtime.atomic import atomic_write
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io_common import COORDINATE_NAMES, INTENSITY_ATTRIBUTE, first_line
from uppnet_runtime.io_las import load_las
from uppnet_runtime.io_pcd import load_pcd
from uppnet_runtime.io_ply import load_ply
from uppnet_runtime.io_text import load_xyz

PLY_SUFFIX = ".ply"
PCD_SUFFIX = ".pcd"
XYZ_SUFFIX = ".xyz"
LAS_SUFFIXES = (".las", ".laz")
KITTI_SUFFIX = ".bin"
NUMPY_SUFFIX = ".npy"
READABLE_SUFFIXES = (PLY_SUFFIX, PCD_SUFFIX, XYZ_SUFFIX) + LAS_SUFFIXES + (KITTI_SUFFIX, NUMPY_SUFFIX)
WRITABLE_SUFFIXES = (PLY_SUFFIX, NUMPY_SUFFIX)
COORDINATE_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))

KITTI_DTYPE = np.dtype("<f4")  # KITTI Velodyne records: little-endian float32 x, y, z, reflectance
KITTI_COLUMNS = 4
KITTI_RECORD_BYTES = KITTI_COLUMNS * KITTI_DTYPE.itemsize  # 16


class UppnetWarning(UserWarning):
    """Input was usable but not clean (for example, rows with NaN coordinates were dropped)."""


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------
def read_point_cloud(path: str | Path, return_intensity: bool = False, dtype=np.float32):
    """Read a point cloud file.

    Args:
        path: a ``.ply`` (ASCII or binary, ``vertex`` element with ``x y z`` of any numeric type),
            ``.pcd`` (``DATA ascii``, ``binary`` or ``binary_compressed``; the VIEWPOINT is
            ignored), ``.xyz`` (text, the first three columns of each row), ``.las`` / ``.laz``
            (the scaled coordinates), a KITTI ``.bin`` (float32 x, y, z, reflectance records) or
            a ``.npy`` holding an ``(N, 3)`` or ``(N, 4)`` array of any real dtype (the 4th column
            is the intensity).
        return_intensity: also return the intensities.
        dtype: ``np.float32`` (the default) or ``np.float64`` for the coordinates. LAS/LAZ, double
            PLY/PCD properties, ``.xyz`` and float64 ``.npy`` files keep their full precision with
            float64 (a UTM coordinate of ~5e6 m has a float32 step of 0.5 m).

    Returns:
        points ``(N, 3)`` of ``dtype``; with ``return_intensity`` a tuple ``(points, intensity)``
        where intensity is ``(N,) float32``, or ``None`` when the file has none (PLY/PCD files
        carry one only when they hold an ``intensity`` property; LAS/LAZ always do: the raw
        ``intensity`` values, 0-65535; ``.xyz`` never does).

    Rows with a non-finite coordinate or intensity are dropped with a :class:`UppnetWarning`.

    Raises:
        UppnetError: missing file, unknown extension, unreadable, truncated or empty cloud, ``.bin``
            size not a multiple of 16 bytes, bad ``.npy`` shape or dtype, or no finite row at all.
    """
    path = Path(path)
    dtype = np.dtype(dtype)
    if dtype not in COORDINATE_DTYPES:
        raise UppnetError(f"read_point_cloud: dtype must be float32 or float64, got {dtype}", path)
    suffix = _readable_suffix(path)
    _require_file(path)
    if suffix == KITTI_SUFFIX:
        records = _load_kitti_records(path)
        points, intensity = records[:, :3], records[:, 3]
    elif suffix == NUMPY_SUFFIX:
        points, intensity = _load_npy(path)
    else:
        if path.stat().st_size == 0:
            raise UppnetError("empty file (0 bytes)", path)
        loader = {PLY_SUFFIX: load_ply, PCD_SUFFIX: load_pcd, XYZ_SUFFIX: load_xyz}.get(
            suffix, load_las)
        points, intensity = loader(path)
        if points.shape[0] == 0:
            raise UppnetError("empty point cloud (0 points)", path)
    points, intensity = _drop_non_finite_rows(points, intensity, path)
    points = np.ascontiguousarray(points, dtype=dtype)
    if intensity is not None:
        intensity = np.ascontiguousarray(intensity, dtype=np.float32)
    if return_intensity:
        return points, intensity
    return points


def read_kitti_bin(path: str | Path) -> np.ndarray:
    """Read a KITTI Velodyne scan.

    Args:
        path: a ``.bin`` file of little-endian float32 records (x, y, z, reflectance).

    Returns:
        ``(N, 4) float32``: x, y, z in metres and the reflectance. Rows with a non-finite value are
        dropped with a :class:`UppnetWarning`.

    Raises:
        UppnetError: missing file, size not a multiple of 16 bytes, no records, no finite record.
    """
    path = Path(path)
    _require_file(path)
    records = _load_kitti_records(path)
    points, intensity = _drop_non_finite_rows(records[:, :3], records[:, 3], path)
    return np.ascontiguousarray(np.column_stack([points, intensity]), dtype=np.float32)


def _readable_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in READABLE_SUFFIXES:
        shown = suffix if suffix else "(none)"
        raise UppnetError(
            f"unknown point cloud extension {shown}; expected one of {', '.join(READABLE_SUFFIXES)}",
            path,
        )
    return suffix


def _require_file(path: Path) -> None:
    if not path.exists():
        raise UppnetError("file not found", path)
    if not path.is_file():
        raise UppnetError("not a regular file", path)


def _load_kitti_records(path: Path) -> np.ndarray:
    """Raw ``(N, 4) float32`` records of a KITTI ``.bin`` (size checked, non-finite rows kept)."""
    size = path.stat().st_size
    if size % KITTI_RECORD_BYTES != 0:
        raise UppnetError(
            f"KITTI .bin size {size} bytes is not a multiple of {KITTI_RECORD_BYTES} "
            f"(float32 x, y, z, reflectance records); the file is truncated or not a KITTI scan",
            path,
        )
    if size == 0:
        raise UppnetError("empty point cloud (the file holds no records)", path)
    values = np.fromfile(path, dtype=KITTI_DTYPE)
    return values.reshape(-1, KITTI_COLUMNS).astype(np.float32, copy=False)


def _load_npy(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise UppnetError(f"not a readable .npy array ({first_line(exc)})", path) from None
    if not isinstance(array, np.ndarray):
        raise UppnetError("a .npy point cloud must hold one array", path)
    if array.dtype.kind not in "fiu":
        raise UppnetError(f"a .npy point cloud needs a real dtype, got {array.dtype}", path)
    if array.ndim != 2 or array.shape[1] not in (3, 4):
        raise UppnetError(
            f"a .npy point cloud must have shape (N, 3) or (N, 4), got {tuple(array.shape)}", path
        )
    if array.shape[0] == 0:
        raise UppnetError("empty point cloud (0 rows)", path)
    points = array[:, :3]
    intensity = array[:, 3] if array.shape[1] == 4 else None
    return points, intensity


def _drop_non_finite_rows(
    points: np.ndarray, intensity: np.ndarray | None, path: Path
) -> tuple[np.ndarray, np.ndarray | None]:
    """Keep the rows whose coordinates (and intensity, when present) are all finite."""
    finite = np.isfinite(points).all(axis=1)
    if intensity is not None:
        finite &= np.isfinite(intensity)
    kept = int(finite.sum())
    total = int(finite.shape[0])
    if kept == 0:
        raise UppnetError(f"all {total} points have non-finite values", path)
    if kept < total:
        warnings.warn(
            f"{path}: dropped {total - kept} of {total} points with non-finite values",
            UppnetWarning,
            stacklevel=3,
        )
        points = points[finite]
        intensity = None if intensity is None else intensity[finite]
    return points, intensity


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------
def write_point_cloud(
    path: str | Path,
    points: np.ndarray,
    intensity: np.ndarray | None = None,
    overwrite: bool = True,
    dtype=np.float32,
) -> Path:
    """Write a point cloud as binary little-endian PLY (plyfile) or ``.npy``, atomically.

    Args:
        path: destination ending in ``.ply`` or ``.npy``; missing parent folders are created.
        points: ``(N, 3)`` real array, stored as ``dtype``.
        intensity: optional ``(N,)`` real array, stored as float32 (a PLY ``intensity`` property,
            or the 4th column of the ``.npy`` array, then of ``dtype``).
        overwrite: when False, an existing file is left untouched and UppnetError is raised.
        dtype: ``np.float32`` (PLY ``float``) or ``np.float64`` (PLY ``double``) coordinates.

    Returns:
        the written path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITABLE_SUFFIXES:
        raise UppnetError(
            f"cannot write point cloud extension {suffix or '(none)'}; "
            f"expected one of {', '.join(WRITABLE_SUFFIXES)}",
            path,
        )
    dtype = np.dtype(dtype)
    if dtype not in COORDINATE_DTYPES:
        raise UppnetError(f"write_point_cloud: dtype must be float32 or float64, got {dtype}", path)
    coordinates, intensity32 = _checked_cloud(points, intensity, path, dtype)
    _prepare_destination(path, overwrite)
    if suffix == NUMPY_SUFFIX:
        array = coordinates if intensity32 is None else np.column_stack([coordinates, intensity32])
        with atomic_write(path) as handle:
            np.save(handle, np.ascontiguousarray(array, dtype=dtype), allow_pickle=False)
        return path

    from plyfile import PlyData, PlyElement

    layout = [(name, dtype.newbyteorder("<")) for name in COORDINATE_NAMES]
    if intensity32 is not None:
        layout.append((INTENSITY_ATTRIBUTE, np.dtype("<f4")))
    vertex = np.empty(coordinates.shape[0], dtype=layout)
    for column, name in enumerate(COORDINATE_NAMES):
        vertex[name] = coordinates[:, column]
    if intensity32 is not None:
        vertex[INTENSITY_ATTRIBUTE] = intensity32
    with atomic_write(path) as handle:
        PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(handle)
    return path


def write_kitti_bin(path: str | Path, points_xyzr: np.ndarray, overwrite: bool = True) -> Path:
    """Write a KITTI Velodyne scan, atomically.

    Args:
        path: destination ``.bin`` file; missing parent folders are created.
        points_xyzr: ``(N, 4)`` real array (x, y, z, reflectance), stored as little-endian float32.
        overwrite: when False, an existing file is left untouched and UppnetError is raised.

    Returns:
        the written path.
    """
    path = Path(path)
    if path.suffix.lower() != KITTI_SUFFIX:
        raise UppnetError(f"a KITTI scan file must end in {KITTI_SUFFIX}", path)
    array = np.asarray(points_xyzr)
    if array.dtype.kind not in "fiu" or array.ndim != 2 or array.shape[1] != KITTI_COLUMNS:
        raise UppnetError(
            f"KITTI records must be a real (N, 4) array, got {tuple(array.shape)} {array.dtype}", path
        )
    if array.shape[0] == 0:
        raise UppnetError("refusing to write an empty point cloud", path)
    _prepare_destination(path, overwrite)
    with atomic_write(path) as handle:
        handle.write(np.ascontiguousarray(array, dtype=KITTI_DTYPE).tobytes())
    return path


def _checked_cloud(
    points: np.ndarray, intensity: np.ndarray | None, path: Path, dtype: np.dtype = np.float32
) -> tuple[np.ndarray, np.ndarray | None]:
    points = np.asarray(points)
    if points.dtype.kind not in "fiu" or points.ndim != 2 or points.shape[1] != 3:
        raise UppnetError(
            f"points must be a real (N, 3) array, got {tuple(points.shape)} {points.dtype}", path
        )
    if points.shape[0] == 0:
        raise UppnetError("refusing to write an empty point cloud", path)
    coordinates = np.ascontiguousarray(points, dtype=dtype)
    if intensity is None:
        return coordinates, None
    intensity = np.asarray(intensity)
    if intensity.dtype.kind not in "fiu" or intensity.shape != (points.shape[0],):
        raise UppnetError(
            f"intensity must be a real ({points.shape[0]},) array, got "
            f"{tuple(intensity.shape)} {intensity.dtype}",
            path,
        )
    return coordinates, np.ascontiguousarray(intensity, dtype=np.float32)


def _prepare_destination(path: Path, overwrite: bool) -> None:
    if path.exists():
        if not overwrite:
            raise UppnetError("file exists and overwrite=False", path)
        if not path.is_file():
            raise UppnetError("destination exists and is not a regular file", path)
    path.parent.mkdir(parents=True, exist_ok=True)


def portable_path(path: str | Path) -> str:
    """``path`` as recorded in outputs other machines read: relative to the current folder
    (POSIX separators), never an absolute path of this machine."""
    return Path(os.path.relpath(Path(path).resolve(), Path.cwd())).as_posix()
