"""PCD point clouds (``DATA ascii``, ``binary`` or ``binary_compressed``), parsed here; the LZF
codec of ``binary_compressed`` comes from ``python-neo-lzf``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io_common import check_data_present, named_columns, read_header
from uppnet_runtime.io_text import parse_text_table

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
    lines, data_offset = read_header(path, lambda line: line.upper().startswith("DATA"))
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


def load_pcd(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The x, y, z and optional intensity of a PCD file (single-element fields only)."""
    header = _pcd_header(path)
    declared = f"{header.points} points"
    if header.points == 0:
        raise UppnetError("empty point cloud (0 points)", path)
    record = header.record_dtype
    if header.data_format == "ascii":
        check_data_present(path, "PCD", declared, header.data_offset, needed_lines=header.points)
        table = parse_text_table(path, header.data_offset, "PCD")
        if table.shape[1] != sum(header.counts):
            raise UppnetError(f"PCD rows have {table.shape[1]} values, the header declares "
                              f"{sum(header.counts)}", path)
        table = table[: header.points]
        starts = np.cumsum((0,) + header.counts)
        columns = {name: table[:, start] for name, start, count in
                   zip(header.fields, starts, header.counts) if count == 1}
        return named_columns(columns, path, "PCD")
    with open(path, "rb") as handle:
        handle.seek(header.data_offset)
        body = handle.read()
    if header.data_format == "binary":
        check_data_present(path, "PCD", declared, header.data_offset,
                           needed_bytes=header.points * record.itemsize)
        array = np.frombuffer(body, dtype=record, count=header.points)
        columns = {name: array[name] for name, count in zip(header.fields, header.counts)
                   if count == 1}
        return named_columns(columns, path, "PCD")
    return named_columns(_pcd_compressed_columns(body, header, path), path, "PCD")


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
