"""PLY point clouds. The header is checked against the file's size first (plyfile, like most
readers, would not notice every short file). A binary file whose elements up to ``vertex`` have
fixed-size records (a point cloud, or a mesh that stores its vertices first) has its vertices
read straight into NumPy; anything else (ASCII, list properties before the vertices) goes
through ``plyfile``, which parses every element."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io_common import (COORDINATE_NAMES, INTENSITY_ATTRIBUTE, check_data_present,
                                      first_line, named_columns, read_header)

PLY_NUMPY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}


@dataclass
class PlyElement:
    """One element of a PLY header: its name, count and properties ((name, type) pairs;
    ``fixed`` False when one is a list)."""

    name: str
    count: int
    properties: list
    fixed: bool = True

    @property
    def record_bytes(self) -> int:
        return sum(int(PLY_NUMPY_TYPES[kind][1]) for _, kind in self.properties)


def load_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The x, y, z and optional intensity of a PLY file's ``vertex`` element."""
    data_format, data_offset, elements = _check_ply_complete(path)
    names = [element.name for element in elements]
    upto_vertex = elements[: names.index("vertex") + 1]
    if upto_vertex[-1].count == 0:
        raise UppnetError("empty point cloud (0 points)", path)
    if data_format != "ascii" and all(element.fixed for element in upto_vertex):
        vertex = _binary_vertices(path, data_format, data_offset, upto_vertex)
    else:
        vertex = _plyfile_vertices(path, upto_vertex[-1].count)
    names = vertex.dtype.names or ()
    fields = {name: vertex[name] for name in names
              if name in COORDINATE_NAMES + (INTENSITY_ATTRIBUTE,) and vertex.dtype[name].shape == ()}
    return named_columns(fields, path, "PLY")


def _binary_vertices(path: Path, data_format: str, data_offset: int,
                     upto_vertex: list) -> np.ndarray:
    """The vertex records of a binary PLY whose elements up to ``vertex`` are fixed-size."""
    order = "<" if data_format == "binary_little_endian" else ">"
    vertex = upto_vertex[-1]
    dtype = np.dtype([(name, order + PLY_NUMPY_TYPES[kind]) for name, kind in vertex.properties])
    skip = sum(element.count * element.record_bytes for element in upto_vertex[:-1])
    with open(path, "rb") as handle:
        handle.seek(data_offset + skip)
        records = np.fromfile(handle, dtype=dtype, count=vertex.count)
    if records.shape[0] != vertex.count:
        raise UppnetError(
            f"header declares {vertex.count} points but {records.shape[0]} were read", path)
    return records


def _plyfile_vertices(path: Path, expected_points: int) -> np.ndarray:
    from plyfile import PlyData, PlyParseError

    try:
        with open(path, "rb") as handle:
            data = PlyData.read(handle, mmap=False)
        vertex = data["vertex"].data
    except (PlyParseError, ValueError, KeyError, IndexError, EOFError, OSError) as exc:
        raise UppnetError(f"could not read .ply point cloud ({first_line(exc)})", path) from None
    if vertex.shape[0] != expected_points:
        raise UppnetError(
            f"header declares {expected_points} points but {vertex.shape[0]} were read", path)
    return vertex


def _check_ply_complete(path: Path) -> tuple[str, int, list]:
    """Check that a PLY file holds all the vertices its header declares; return (format, the
    data's byte offset, the header's elements)."""
    with open(path, "rb") as handle:
        magic = handle.readline().strip()
    if magic != b"ply":
        raise UppnetError("not a PLY file (first line is not 'ply')", path)
    lines, data_offset = read_header(path, lambda line: line == "end_header")
    data_format = None
    elements: list[PlyElement] = []
    for line in lines:
        words = line.split()
        if not words:
            continue
        if words[0] == "format" and len(words) >= 2:
            data_format = words[1]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append(PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if len(words) >= 2 and words[1] == "list":
                elements[-1].fixed = False
            elif elements[-1].fixed:
                if len(words) < 3 or words[1] not in PLY_NUMPY_TYPES:
                    raise UppnetError(f"PLY header has a bad property line {line!r}", path)
                elements[-1].properties.append((words[2], words[1]))
    if data_format not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise UppnetError(f"PLY header has an unknown format {data_format!r}", path)
    names = [element.name for element in elements]
    if "vertex" not in names:
        raise UppnetError("PLY file has no vertex element", path)
    upto_vertex = elements[: names.index("vertex") + 1]
    vertex_count = upto_vertex[-1].count
    if data_format == "ascii":
        check_data_present(path, "PLY", f"{vertex_count} vertices", data_offset,
                           needed_lines=sum(element.count for element in upto_vertex))
    elif all(element.fixed for element in upto_vertex):
        check_data_present(path, "PLY", f"{vertex_count} vertices", data_offset,
                           needed_bytes=sum(element.count * element.record_bytes
                                            for element in upto_vertex))
    return data_format, data_offset, elements
