"""LAS / LAZ point clouds, read through ``laspy`` (LAZ with the ``lazrs`` backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io_common import check_data_present, first_line


def load_las(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Scaled x, y, z (float64) and the raw intensity of a LAS/LAZ file."""
    import laspy

    kind = path.suffix.lower().lstrip(".").upper()
    stage = "could not read"  # becomes "truncated or corrupt" once the header has been read
    try:
        with laspy.open(str(path)) as reader:
            header = reader.header
            if not header.are_points_compressed:
                check_data_present(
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
        raise UppnetError(f"{stage} {kind} file ({first_line(exc)})", path) from None
    if coordinates.shape[0] != header.point_count:
        raise UppnetError(f"truncated {kind}: header declares {header.point_count} points, "
                          f"{coordinates.shape[0]} were read", path)
    return coordinates, intensity
