"""Surface materials of the simulated world and their LiDAR albedo (KITTI-like reflectance 0..1)."""

from enum import IntEnum

import numpy as np


class Material(IntEnum):
    TERRAIN = 0
    ASPHALT = 1
    CONCRETE = 2
    FACADE = 3
    GLASS = 4
    CAR_PAINT = 5
    METAL = 6
    BARK = 7
    FOLIAGE = 8
    FENCE = 9
    WOOD = 10
    PAVING = 11


# Diffuse return strength of each material at normal incidence (index = Material value).
ALBEDO = np.array([0.30, 0.18, 0.35, 0.40, 0.08, 0.55, 0.65, 0.25, 0.22, 0.45, 0.30, 0.33], dtype=np.float32)
