"""Point cloud files in and out: PLY, PCD, XYZ, LAS/LAZ, KITTI ``.bin`` and NumPy ``.npy``.

Every reader returns ``(N, 3)`` coordinates (float32 by default, float64 on request: survey
coordinates such as UTM need it), and on request ``(N,) float32`` intensities (or ``None`` when the
format carries none). Rows with a non-finite value are dropped with a :class:`UppnetWarning` that
names the file and the count. Anything the caller can fix (a missing file, an unknown extension, an
empty cloud, a truncated file, a ``.npy`` of the wrong shape, a cloud with no finite row) raises
:class:`uppnet_runtime.errors.UppnetError` with a one-line message that names the file.

The readers are small and torch/open3d-free: PLY through ``plyfile``, LAS/LAZ through ``laspy``
(LAZ with the ``lazrs`` backend), PCD (``ascii``, ``binary``, ``binary_compressed``; the LZF codec
from ``python-neo-lzf``) and XYZ parsed here. The third-party readers are imported inside the
functions that need them, so ``import uppnet_runtime.io`` stays fast.
"""

from __future__ import annotations

import os

import io as _io
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet_runtime.atomic import atomic_write
from uppnet_runtime.errors import UppnetError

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

INTENSITY_ATTRIBUTE = "intensity"  # name of the per-point scalar in PLY/PCD files
COORDINATE_NAMES = ("x", "y", "z")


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
        loader = {PLY_SUFFIX: _load_ply, PCD_SUFFIX: _load_pcd, XYZ_SUFFIX: _load_xyz}.get(
            suffix, _load_las)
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


def _first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type name when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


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
        raise UppnetError(f"not a readable .npy array ({_first_line(exc)})", path) from None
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


def _columns(fields: dict[str, np.ndarray], path: Path, kind: str
             ) -> tuple[np.ndarray, np.ndarray | None]:
    """``(N, 3)`` coordinates (float64 unless every coordinate field is float32) and the optional
    ``(N,)`` intensity from named per-point arrays."""
    missing = [name for name in COORDINATE_NAMES if name not in fields]
    if missing:
        raise UppnetError(f"{kind} file has no {', '.join(missing)} coordinate", path)
    columns = [np.asarray(fields[name]) for name in COORDINATE_NAMES]
    dtype = np.float32 if all(c.dtype == np.float32 for c in columns) else np.float64
    points = np.column_stack([c.astype(dtype, copy=False) for c in columns])
    intensity = fields.get(INTENSITY_ATTRIBUTE)
    return points, None if intensity is None else np.asarray(intensity)


# ---- PLY (plyfile) ---------------------------------------------------------------------------
def _load_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    from plyfile import PlyData, PlyParseError

    # plyfile (like most readers) would not notice every short file: check the header first.
    expected_points = _check_ply_complete(path)
    if expected_points == 0:
        raise UppnetError("empty point cloud (0 points)", path)
    try:
        with open(path, "rb") as handle:
            data = PlyData.read(handle, mmap=False)
        vertex = data["vertex"].data
    except (PlyParseError, ValueError, KeyError, IndexError, EOFError, OSError) as exc:
        raise UppnetError(f"could not read .ply point cloud ({_first_line(exc)})", path) from None
    if vertex.shape[0] != expected_points:
        raise UppnetError(
            f"header declares {expected_points} points but {vertex.shape[0]} were read", path)
    names = vertex.dtype.names or ()
    fields = {name: vertex[name] for name in names
              if name in COORDINATE_NAMES + (INTENSITY_ATTRIBUTE,) and vertex.dtype[name].shape == ()}
    return _columns(fields, path, "PLY")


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


# ---- PCD (parsed here) -----------------------------------------------------------------------
PCD_TYPE_KINDS = {"F": "f", "I": "i", "U": "u"}
PCD_FORMATS = ("ascii", "binary", "binary_compressed")
PCD_COMPRESSED_SIZES = np.dtype("<u4")  # binary_compressed: two uint32, compressed / raw size


@dataclass(frozen=True)
class PcdHeader:
    """What a PCD header declares.

    fields / counts: field names and their element counts; dtypes: their little-endian numpy
    dtypes; points: the point count (POINTS, else WIDTH x HEIGHT); data_format: one of
    PCD_FORMATS; data_offset: byte offset of the body.
    """

    fields: tuple[str, ...]
    dtypes: tuple[np.dtype, ...]
    counts: tuple[int, ...]
    points: int
    data_format: str
    data_offset: int

    @property
    def record_dtype(self) -> np.dtype:
        """The packed structured dtype of one point (binary layout)."""
        return np.dtype([(name, dtype, (count,)) if count > 1 else (name, dtype)
                         for name, dtype, count in zip(self.fields, self.dtypes, self.counts)])


def _pcd_header(path: Path) -> PcdHeader:
    """Parse and check a PCD header (see PcdHeader)."""
    lines, data_offset = _read_header(path, lambda line: line.upper().startswith("DATA"))
    values: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if words and not words[0].startswith("#"):
            values[words[0].upper()] = words[1:]
    try:
        fields = tuple(values["FIELDS"])
        sizes = [int(value) for value in values["SIZE"]]
        types = [value.upper() for value in values["TYPE"]]
        counts = [int(value) for value in values.get("COUNT", ["1"] * len(fields))]
        if "POINTS" in values:
            points = int(values["POINTS"][0])
        else:
            points = int(values["WIDTH"][0]) * int(values["HEIGHT"][0])
        data_format = values["DATA"][0].lower()
        dtypes = tuple(np.dtype(f"<{PCD_TYPE_KINDS[kind]}{size}") for kind, size in zip(types, sizes))
    except (KeyError, IndexError, ValueError, TypeError):
        raise UppnetError("not a valid PCD file (bad header)", path) from None
    if not len(fields) == len(sizes) == len(types) == len(counts) or min(counts, default=0) < 1:
        raise UppnetError("not a valid PCD file (FIELDS, SIZE, TYPE and COUNT disagree)", path)
    if data_format not in PCD_FORMATS:
        raise UppnetError(f"PCD header has an unknown DATA {data_format!r} (expected one of "
                          f"{', '.join(PCD_FORMATS)})", path)
    return PcdHeader(fields=fields, dtypes=dtypes, counts=tuple(counts), points=points,
                     data_format=data_format, data_offset=data_offset)


def _load_pcd(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    header = _pcd_header(path)
    declared = f"{header.points} points"
    if header.points == 0:
        raise UppnetError("empty point cloud (0 points)", path)
    record = header.record_dtype
    if header.data_format == "ascii":
        _check_data_present(path, "PCD", declared, header.data_offset, needed_lines=header.points)
        table = _parse_text_table(path, header.data_offset, "PCD")
        if table.shape[1] != sum(header.counts):
            raise UppnetError(f"PCD rows have {table.shape[1]} values, the header declares "
                              f"{sum(header.counts)}", path)
        table = table[: header.points]
        starts = np.cumsum((0,) + header.counts)
        columns = {name: table[:, start] for name, start, count in
                   zip(header.fields, starts, header.counts) if count == 1}
        return _columns(columns, path, "PCD")
    with open(path, "rb") as handle:
        handle.seek(header.data_offset)
        body = handle.read()
    if header.data_format == "binary":
        _check_data_present(path, "PCD", declared, header.data_offset,
                            needed_bytes=header.points * record.itemsize)
        array = np.frombuffer(body, dtype=record, count=header.points)
        columns = {name: array[name] for name, count in zip(header.fields, header.counts)
                   if count == 1}
        return _columns(columns, path, "PCD")
    return _columns(_pcd_compressed_columns(body, header, path), path, "PCD")


def _pcd_compressed_columns(body: bytes, header: PcdHeader, path: Path) -> dict[str, np.ndarray]:
    """The single-element fields of a ``binary_compressed`` PCD body: LZF-compressed, stored
    field by field (all points' x, then all y, ...)."""
    import lzf

    prefix = 2 * PCD_COMPRESSED_SIZES.itemsize
    raw_size = header.points * header.record_dtype.itemsize
    if len(body) < prefix:
        raise UppnetError(f"truncated PCD: header declares {header.points} points, the "
                          "compressed body is missing", path)
    compressed_size, stored_size = np.frombuffer(body[:prefix], dtype=PCD_COMPRESSED_SIZES)
    if len(body) < prefix + int(compressed_size):
        raise UppnetError(f"truncated PCD: header declares {header.points} points "
                          f"({int(compressed_size)} compressed bytes), the file holds "
                          f"{len(body) - prefix}", path)
    if int(stored_size) != raw_size:
        raise UppnetError(f"PCD compressed body holds {int(stored_size)} bytes, the header "
                          f"declares {header.points} points of {header.record_dtype.itemsize} "
                          f"bytes", path)
    raw = lzf.decompress(body[prefix: prefix + int(compressed_size)], raw_size) \
        if raw_size else b""
    if raw is None or len(raw) != raw_size:
        raise UppnetError("corrupt PCD: the LZF-compressed body does not decompress to "
                          f"{raw_size} bytes", path)
    columns, offset = {}, 0
    for name, dtype, count in zip(header.fields, header.dtypes, header.counts):
        nbytes = header.points * count * dtype.itemsize
        if count == 1:
            columns[name] = np.frombuffer(raw, dtype=dtype, count=header.points, offset=offset)
        offset += nbytes
    return columns


def _parse_text_table(path: Path, offset: int, kind: str) -> np.ndarray:
    """The whitespace-separated numbers after byte ``offset`` as a ``(rows, columns) float64``
    table ('nan' and 'inf' allowed; '#' starts a comment)."""
    with open(path, "rb") as handle:
        handle.seek(offset)
        text = handle.read().decode("ascii", errors="replace")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            table = np.loadtxt(_io.StringIO(text), dtype=np.float64, ndmin=2, comments="#")
    except ValueError as exc:
        raise UppnetError(f"could not read {kind} text rows ({_first_line(exc)})", path) from None
    return table


# ---- XYZ (parsed here) -----------------------------------------------------------------------
def _load_xyz(path: Path) -> tuple[np.ndarray, None]:
    """Rows of at least three numbers; the first three are x, y, z (more columns are ignored)."""
    try:
        table = _parse_text_table(path, 0, ".xyz")
    except UppnetError as exc:
        detail = str(exc).removeprefix(f"{path}: ").removeprefix("could not read .xyz text rows ")
        raise UppnetError(f"could not read .xyz point cloud {detail}", path) from None
    if table.shape[0] and table.shape[1] < len(COORDINATE_NAMES):
        raise UppnetError(f"could not read .xyz point cloud (rows have {table.shape[1]} values, "
                          "need x y z)", path)
    return table[:, :3], None


# ---- LAS / LAZ (laspy, lazrs) ----------------------------------------------------------------
def _load_las(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Scaled x, y, z (float64) and the raw intensity of a LAS/LAZ file."""
    import laspy

    kind = path.suffix.lower().lstrip(".").upper()
    stage = "could not read"  # becomes "truncated or corrupt" once the header has been read
    try:
        with laspy.open(str(path)) as reader:
            header = reader.header
            if not header.are_points_compressed:
                _check_data_present(
                    path, kind, f"{header.point_count} points", header.offset_to_point_data,
                    needed_bytes=header.point_count * header.point_format.size)
            if header.point_count == 0:
                raise UppnetError("empty point cloud (0 points)", path)
            stage = "truncated or corrupt"
            points = reader.read()
        coordinates = np.column_stack([np.asarray(points.x, dtype=np.float64),
                                       np.asarray(points.y, dtype=np.float64),
                                       np.asarray(points.z, dtype=np.float64)])
        intensity = np.asarray(points.intensity)
    except UppnetError:
        raise
    except Exception as exc:  # laspy/lazrs raise LaspyException, LazrsError, ValueError, ...
        raise UppnetError(f"{stage} {kind} file ({_first_line(exc)})", path) from None
    if coordinates.shape[0] != header.point_count:
        raise UppnetError(f"truncated {kind}: header declares {header.point_count} points, "
                          f"{coordinates.shape[0]} were read", path)
    return coordinates, intensity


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
