"""Point cloud files in and out: PLY, PCD and XYZ through open3d, KITTI ``.bin`` and NumPy ``.npy``.

Every reader returns ``(N, 3) float32`` coordinates, and on request ``(N,) float32`` intensities (or
``None`` when the format carries none). Rows with a non-finite value are dropped with a
:class:`UppnetWarning` that names the file and the count. Anything the caller can fix (a missing
file, an unknown extension, an empty cloud, a truncated ``.bin``, a ``.npy`` of the wrong shape, a
cloud with no finite row) raises :class:`uppnet_runtime.errors.UppnetError` with a one-line message
that names the file.

open3d is imported inside the functions that need it, so ``import uppnet_runtime.io`` stays fast.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError

OPEN3D_SUFFIXES = (".ply", ".pcd", ".xyz")
KITTI_SUFFIX = ".bin"
NUMPY_SUFFIX = ".npy"
READABLE_SUFFIXES = OPEN3D_SUFFIXES + (KITTI_SUFFIX, NUMPY_SUFFIX)
WRITABLE_SUFFIXES = (".ply", NUMPY_SUFFIX)

KITTI_DTYPE = np.dtype("<f4")  # KITTI Velodyne records: little-endian float32 x, y, z, reflectance
KITTI_COLUMNS = 4
KITTI_RECORD_BYTES = KITTI_COLUMNS * KITTI_DTYPE.itemsize  # 16

INTENSITY_ATTRIBUTE = "intensity"  # name of the per-point scalar in PLY/PCD files


class UppnetWarning(UserWarning):
    """Input was usable but not clean (for example, rows with NaN coordinates were dropped)."""


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------
def read_point_cloud(path: str | Path, return_intensity: bool = False):
    """Read a point cloud file.

    Args:
        path: a ``.ply``, ``.pcd`` or ``.xyz`` file (read with open3d), a KITTI ``.bin`` (float32
            x, y, z, reflectance records) or a ``.npy`` holding an ``(N, 3)`` or ``(N, 4)`` array of
            any real dtype (the 4th column is the intensity).
        return_intensity: also return the intensities.

    Returns:
        points ``(N, 3) float32``; with ``return_intensity`` a tuple ``(points, intensity)`` where
        intensity is ``(N,) float32``, or ``None`` when the file has none (PLY/PCD files carry one
        only when they hold an ``intensity`` property; ``.xyz`` never does).

    Rows with a non-finite coordinate or intensity are dropped with a :class:`UppnetWarning`.

    Raises:
        UppnetError: missing file, unknown extension, unreadable or empty cloud, ``.bin`` size not a
            multiple of 16 bytes, bad ``.npy`` shape or dtype, or no finite row at all.
    """
    path = Path(path)
    suffix = _readable_suffix(path)
    _require_file(path)
    if suffix == KITTI_SUFFIX:
        records = _load_kitti_records(path)
        points, intensity = records[:, :3], records[:, 3]
    elif suffix == NUMPY_SUFFIX:
        points, intensity = _load_npy(path)
    else:
        points, intensity = _load_open3d(path)
    points, intensity = _drop_non_finite_rows(points, intensity, path)
    points = np.ascontiguousarray(points, dtype=np.float32)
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
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UppnetError(f"not a readable .npy array ({reason})", path) from None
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


def _load_open3d(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import open3d as o3d

    if path.stat().st_size == 0:
        raise UppnetError("empty file (0 bytes)", path)
    suffix = path.suffix.lower()
    # open3d fills a truncated PLY/PCD with uninitialised values and only prints a warning (or
    # nothing, for ASCII PCD), so the header is checked against the file's length first.
    if suffix == ".ply":
        expected_points = _check_ply_complete(path)
    elif suffix == ".pcd":
        expected_points = _check_pcd_complete(path)
    else:
        expected_points = None
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.t.io.read_point_cloud(str(path))
    attributes = cloud.point
    if "positions" not in attributes:
        raise UppnetError(
            f"could not read {suffix} point cloud (corrupt or unsupported contents)", path
        )
    points = attributes["positions"].numpy()
    if points.ndim != 2 or points.shape[1] != 3:
        raise UppnetError(f"unexpected coordinate shape {tuple(points.shape)}", path)
    if points.shape[0] == 0 or expected_points == 0:
        raise UppnetError("empty point cloud (0 points)", path)
    if expected_points is not None and points.shape[0] != expected_points:
        raise UppnetError(
            f"header declares {expected_points} points but {points.shape[0]} were read", path
        )
    intensity = None
    if INTENSITY_ATTRIBUTE in attributes:
        values = attributes[INTENSITY_ATTRIBUTE].numpy().reshape(points.shape[0], -1)
        if values.shape[1] == 1:
            intensity = values[:, 0]
    return points, intensity


PLY_PROPERTY_BYTES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1,
    "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}
MAX_HEADER_LINES = 10_000  # a PLY/PCD header longer than this is treated as not a header


def _read_header(path: Path, is_last_line) -> tuple[list[str], int]:
    """Header lines of a PLY/PCD file (up to and including the one ``is_last_line`` accepts) and
    the byte offset where the data starts."""
    lines: list[str] = []
    offset = 0
    with open(path, "rb") as handle:
        for raw in handle:
            offset += len(raw)
            line = raw.decode("ascii", errors="replace").strip()
            lines.append(line)
            if is_last_line(line):
                return lines, offset
            if len(lines) >= MAX_HEADER_LINES:
                break
    raise UppnetError(f"not a valid {path.suffix.lower()} file (header has no end)", path)


def _count_data_lines(path: Path, offset: int) -> int:
    with open(path, "rb") as handle:
        handle.seek(offset)
        return sum(1 for line in handle if line.strip())


def _check_ply_complete(path: Path) -> int:
    """Check that a PLY file holds all the vertices its header declares; return their count."""
    with open(path, "rb") as handle:
        magic = handle.readline().strip()
    if magic != b"ply":
        raise UppnetError("not a PLY file (first line is not 'ply')", path)
    lines, data_offset = _read_header(path, lambda line: line == "end_header")
    data_format = None
    elements: list[list] = []  # [name, count, fixed record bytes or None when a list property]
    for line in lines:
        words = line.split()
        if not words:
            continue
        if words[0] == "format" and len(words) >= 2:
            data_format = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append([words[1], int(words[2]), 0])
        elif words[0] == "property" and elements:
            if len(words) >= 2 and words[1] == "list":
                elements[-1][2] = None
            elif elements[-1][2] is not None:
                size = PLY_PROPERTY_BYTES.get(words[1]) if len(words) >= 3 else None
                if size is None:
                    raise UppnetError(f"PLY header has a bad property line {line!r}", path)
                elements[-1][2] += size
    if data_format not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise UppnetError(f"PLY header has an unknown format {data_format!r}", path)
    names = [element[0] for element in elements]
    if "vertex" not in names:
        raise UppnetError("PLY file has no vertex element", path)
    upto_vertex = elements[: names.index("vertex") + 1]
    vertex_count = upto_vertex[-1][1]
    if data_format == "ascii":
        _check_data_present(path, "PLY", f"{vertex_count} vertices", data_offset,
                            needed_lines=sum(element[1] for element in upto_vertex))
    elif all(element[2] is not None for element in upto_vertex):
        _check_data_present(path, "PLY", f"{vertex_count} vertices", data_offset,
                            needed_bytes=sum(element[1] * element[2] for element in upto_vertex))
    return vertex_count


def _check_data_present(path: Path, kind: str, declared: str, data_offset: int,
                        needed_lines: int | None = None, needed_bytes: int | None = None) -> None:
    """Raise "truncated <kind>" when the body after the header (at ``data_offset``) holds fewer
    data lines (ASCII) or bytes (binary) than the header declares."""
    if needed_lines is not None:
        found_lines = _count_data_lines(path, data_offset)
        if found_lines < needed_lines:
            raise UppnetError(f"truncated {kind}: header declares {declared}, the file holds only "
                              f"{found_lines} data lines", path)
    if needed_bytes is not None:
        size = path.stat().st_size
        if size < data_offset + needed_bytes:
            raise UppnetError(f"truncated {kind}: header declares {declared} "
                              f"({data_offset + needed_bytes} bytes), the file has {size} bytes", path)


def _check_pcd_complete(path: Path) -> int:
    """Check that a PCD file holds all the points its header declares; return their count."""
    lines, data_offset = _read_header(path, lambda line: line.upper().startswith("DATA"))
    fields: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if words and not words[0].startswith("#"):
            fields[words[0].upper()] = words[1:]
    try:
        sizes = [int(value) for value in fields.get("SIZE", [])]
        counts = [int(value) for value in fields.get("COUNT", ["1"] * len(sizes))]
        if "POINTS" in fields:
            point_count = int(fields["POINTS"][0])
        else:
            point_count = int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
        data_format = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise UppnetError("not a valid PCD file (bad header)", path) from None
    if data_format == "ascii":
        _check_data_present(path, "PCD", f"{point_count} points", data_offset, needed_lines=point_count)
    elif data_format == "binary" and sizes and len(counts) == len(sizes):
        _check_data_present(path, "PCD", f"{point_count} points", data_offset,
                            needed_bytes=point_count * sum(s * c for s, c in zip(sizes, counts)))
    return point_count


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
) -> Path:
    """Write a point cloud as binary PLY (open3d) or ``.npy``.

    Args:
        path: destination ending in ``.ply`` or ``.npy``; missing parent folders are created.
        points: ``(N, 3)`` real array, stored as float32.
        intensity: optional ``(N,)`` real array, stored as float32 (a PLY ``intensity`` property,
            or the 4th column of the ``.npy`` array).
        overwrite: when False, an existing file is left untouched and UppnetError is raised.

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
    points32, intensity32 = _checked_cloud(points, intensity, path)
    _prepare_destination(path, overwrite)
    if suffix == NUMPY_SUFFIX:
        array = points32 if intensity32 is None else np.column_stack([points32, intensity32])
        with open(path, "wb") as handle:
            np.save(handle, np.ascontiguousarray(array, dtype=np.float32), allow_pickle=False)
        return path

    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points32))
    if intensity32 is not None:
        cloud.point[INTENSITY_ATTRIBUTE] = o3d.core.Tensor(intensity32.reshape(-1, 1))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        written = o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False)
    if not written:
        raise UppnetError("open3d could not write the PLY file", path)
    return path


def write_kitti_bin(path: str | Path, points_xyzr: np.ndarray, overwrite: bool = True) -> Path:
    """Write a KITTI Velodyne scan.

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
    np.ascontiguousarray(array, dtype=KITTI_DTYPE).tofile(path)
    return path


def _checked_cloud(
    points: np.ndarray, intensity: np.ndarray | None, path: Path
) -> tuple[np.ndarray, np.ndarray | None]:
    points = np.asarray(points)
    if points.dtype.kind not in "fiu" or points.ndim != 2 or points.shape[1] != 3:
        raise UppnetError(
            f"points must be a real (N, 3) array, got {tuple(points.shape)} {points.dtype}", path
        )
    if points.shape[0] == 0:
        raise UppnetError("refusing to write an empty point cloud", path)
    points32 = np.ascontiguousarray(points, dtype=np.float32)
    if intensity is None:
        return points32, None
    intensity = np.asarray(intensity)
    if intensity.dtype.kind not in "fiu" or intensity.shape != (points.shape[0],):
        raise UppnetError(
            f"intensity must be a real ({points.shape[0]},) array, got "
            f"{tuple(intensity.shape)} {intensity.dtype}",
            path,
        )
    return points32, np.ascontiguousarray(intensity, dtype=np.float32)


def _prepare_destination(path: Path, overwrite: bool) -> None:
    if path.exists():
        if not overwrite:
            raise UppnetError("file exists and overwrite=False", path)
        if not path.is_file():
            raise UppnetError("destination exists and is not a regular file", path)
    path.parent.mkdir(parents=True, exist_ok=True)
