"""PLY point clouds, read through ``plyfile`` after a check of the header against the file's
size (plyfile, like most readers, would not notice every short file)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io_common import (COORDINATE_NAMES, INTENSITY_ATTRIBUTE, check_data_present,
                                      first_line, named_columns, read_header)


def load_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The x, y, z and optional intensity of a PLY file's ``vertex`` element."""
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
        raise UppnetError(f"could not read .ply point cloud ({first_line(exc)})", path) from None
    if vertex.shape[0] != expected_points:
        raise UppnetError(
            f"header declares {expected_points} points but {vertex.shape[0]} were read", path)
    names = vertex.dtype.names or ()
    fields = {name: vertex[name] for name in names
              if name in COORDINATE_NAMES + (INTENSITY_ATTRIBUTE,) and vertex.dtype[name].shape == ()}
    return named_columns(fields, path, "PLY")


PLY_PROPERTY_BYTES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1,
    "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}


def _check_ply_complete(path: Path) -> int:
    """Check that a PLY file holds all the vertices its header declares; return their count."""
    with open(path, "rb") as handle:
        magic = handle.readline().strip()
    if magic != b"ply":
        raise UppnetError("not a PLY file (first line is not 'ply')", path)
    lines, data_offset = read_header(path, lambda line: line == "end_header")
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
        check_data_present(path, "PLY", f"{vertex_count} vertices", data_offset,
                           needed_lines=sum(element[1] for element in upto_vertex))
    elif all(element[2] is not None for element in upto_vertex):
        check_data_present(path, "PLY", f"{vertex_count} vertices", data_offset,
                           needed_bytes=sum(element[1] * element[2] for element in upto_vertex))
    return vertex_count
