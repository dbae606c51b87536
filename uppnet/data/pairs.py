"""The KITTI-UPP pair index: ``pairs.jsonl``, one JSON object per map/query pair.

Required keys of each line: ``map`` and ``query`` (paths relative to the index file), ``T`` (4x4
list of lists taking query coordinates into map coordinates), ``rho_s``, ``rho_p``, ``overlap``,
``sequence``, ``query_frame``, ``map_frames``, ``range``, ``hop``. Other keys are kept in
``PairRecord.extra``.

Negative pairs (a query of no place in its map: ``uppnet.data.negatives``) carry
``"negative": true`` and ``"T": null`` (there is no transform to find); their ``kind`` says how
they were made. A positive line has no ``negative`` key (or ``false``) and a rigid ``T``, exactly
as before. ``load_pairs(..., include_negatives=False)`` keeps only the positives.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import read_point_cloud

REQUIRED_KEYS = ("map", "query", "T", "rho_s", "rho_p", "overlap", "sequence", "query_frame",
                 "map_frames", "range", "hop")


def relative_path(path: Path, folder: Path) -> str:
    """``path`` relative to ``folder`` (posix; with ``..`` when it lies outside the folder)."""
    try:
        return Path(path).relative_to(folder).as_posix()
    except ValueError:
        return Path(os.path.relpath(path, folder)).as_posix()


@dataclass(frozen=True, eq=False)
class PairRecord:
    """One pair. map / query: absolute paths; T: (4,4) float64 with map ~= T @ query, or None for
    a negative pair (``negative`` True: the query shows no place of the map)."""

    map: Path
    query: Path
    T: np.ndarray | None
    rho_s: float
    rho_p: float
    overlap: float
    sequence: str
    query_frame: int
    map_frames: tuple[int, ...]
    range: int
    hop: int
    extra: dict = field(default_factory=dict)
    negative: bool = False

    def load_map(self) -> np.ndarray:
        """Map points (N,3) float32 in the map frame."""
        return read_point_cloud(self.map)

    def load_query(self) -> np.ndarray:
        """Query points (M,3) float32 in the query's sensor frame."""
        return read_point_cloud(self.query)

    def to_json(self, index_folder: Path) -> dict:
        """The index line of this record, paths relative to ``index_folder``."""
        line = {"map": relative_path(self.map, index_folder), "query": relative_path(self.query, index_folder),
                "T": None if self.T is None else [[float(v) for v in row] for row in self.T], "rho_s": self.rho_s,
                "rho_p": self.rho_p, "overlap": self.overlap, "sequence": self.sequence,
                "query_frame": self.query_frame, "map_frames": list(self.map_frames),
                "range": self.range, "hop": self.hop}
        if self.negative:
            line["negative"] = True
        return {**line, **self.extra}


def _transform(value: object, where: str, path: Path) -> np.ndarray:
    try:
        matrix = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise UppnetError(f"{where}: 'T' is not a 4x4 list of numbers", path) from None
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise UppnetError(f"{where}: 'T' must be a finite 4x4 matrix, got shape {matrix.shape}", path)
    if not np.allclose(matrix[3], [0, 0, 0, 1]) or not np.allclose(matrix[:3, :3] @ matrix[:3, :3].T,
                                                                  np.eye(3), atol=1e-4):
        raise UppnetError(f"{where}: 'T' is not a rigid transform", path)
    return matrix


def parse_pair(values: object, folder: Path, where: str, path: Path) -> PairRecord:
    """Validate one decoded index line; paths are resolved against ``folder``."""
    if not isinstance(values, dict):
        raise UppnetError(f"{where}: expected a JSON object", path)
    missing = [k for k in REQUIRED_KEYS if k not in values]
    if missing:
        raise UppnetError(f"{where}: missing keys {missing}", path)
    numbers = {}
    for key in ("rho_s", "rho_p", "overlap"):
        value = values[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise UppnetError(f"{where}: '{key}' must be a finite number", path)
        numbers[key] = float(value)
    integers = {}
    for key in ("query_frame", "range", "hop"):
        if isinstance(values[key], bool) or not isinstance(values[key], int):
            raise UppnetError(f"{where}: '{key}' must be an integer", path)
        integers[key] = values[key]
    frames = values["map_frames"]
    if not isinstance(frames, list) or not frames or not all(isinstance(f, int) for f in frames):
        raise UppnetError(f"{where}: 'map_frames' must be a non-empty list of integers", path)
    for key in ("map", "query", "sequence"):
        if not isinstance(values[key], str) or not values[key]:
            raise UppnetError(f"{where}: '{key}' must be a non-empty string", path)
    negative = values.get("negative", False)
    if not isinstance(negative, bool):
        raise UppnetError(f"{where}: 'negative' must be true or false", path)
    if negative and values["T"] is not None:
        raise UppnetError(f"{where}: a negative pair must have 'T': null", path)
    if not negative and values["T"] is None:
        raise UppnetError(f"{where}: 'T' is null but the pair is not marked \"negative\": true", path)
    extra = {k: v for k, v in values.items() if k not in REQUIRED_KEYS and k != "negative"}
    transform = None if negative else _transform(values["T"], where, path)
    return PairRecord(map=(folder / values["map"]).resolve(), query=(folder / values["query"]).resolve(),
                      T=transform, sequence=values["sequence"], map_frames=tuple(frames), extra=extra,
                      negative=negative, **numbers, **integers)


def load_pairs(index_path: str | Path, include_negatives: bool = True) -> list[PairRecord]:
    """Read and validate a pairs.jsonl; UppnetError naming the file and line on a bad line.

    include_negatives: False keeps only the positive pairs (those with a ground-truth T).
    """
    path = Path(index_path)
    if not path.is_file():
        raise UppnetError("pair index not found", path)
    records = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = json.loads(line)
        except json.JSONDecodeError as exc:
            raise UppnetError(f"line {number}: not valid JSON ({exc.msg})", path) from None
        record = parse_pair(values, path.parent.resolve(), f"line {number}", path)
        if include_negatives or not record.negative:
            records.append(record)
    if not records:
        raise UppnetError("pair index holds no pairs", path)
    return records


MERGE_FILE = "merge.json"


def merge_indexes(indexes: list[str | Path], out: str | Path) -> Path:
    """Write one index ``out`` holding every line of ``indexes`` (in order), paths rewritten
    relative to ``out``'s folder; ``merge.json`` beside it lists the sources and their KITTI roots
    (from each source's build.json), so negatives can find the poses. Lines are validated first;
    a finished merge of the same sources is left as it is. Returns ``out``."""
    out = Path(out).resolve()
    sources = [Path(i).resolve() for i in indexes]
    if not sources:
        raise UppnetError("merge: no indexes given")
    roots = []
    for source in sources:
        settings = source.parent / "build.json"
        root = json.loads(settings.read_text()).get("root") if settings.is_file() else None
        if root and root not in roots:
            roots.append(root)
    info = {"sources": [str(s) for s in sources], "roots": roots}
    info_path = out.parent / MERGE_FILE
    if out.is_file() and info_path.is_file() and json.loads(info_path.read_text()) == info:
        return out
    lines = [json.dumps(record.to_json(out.parent)) for source in sources for record in load_pairs(source)]
    out.parent.mkdir(parents=True, exist_ok=True)
    for path, text in ((info_path, json.dumps(info, indent=1) + "\n"), (out, "".join(f"{line}\n" for line in lines))):
        write_text_atomic(path, text)
    return out
