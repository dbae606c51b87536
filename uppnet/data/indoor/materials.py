"""Surface materials of the indoor world and how a depth camera sees them.

Indoor surfaces are a family of their own (the outdoor ``uppnet.data.materials`` stays as it is):
the number is the triangle's material id in ``IndoorWorld.materials``. ``IR_REFLECTIVITY`` is the
near-infrared return strength (0..1) a structured-light or time-of-flight camera gets at normal
incidence; dark fabric and leather lose far returns, glass and mirrors give none (the projector's
pattern passes through or is reflected away).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class IndoorMaterial(IntEnum):
    PLASTER = 0        # painted walls
    CEILING = 1
    WOOD_FLOOR = 2
    TILE = 3
    CARPET = 4
    WOOD = 5           # furniture
    LAMINATE = 6       # white / light furniture boards
    FABRIC = 7
    DARK_FABRIC = 8
    LEATHER = 9
    METAL = 10
    GLASS = 11
    MIRROR = 12
    PLASTIC = 13
    CERAMIC = 14
    PLANT = 15
    PAPER = 16         # books, boxes
    SCREEN = 17        # monitors and TVs (black, glossy)


IR_REFLECTIVITY = np.array([0.85, 0.9, 0.6, 0.7, 0.55, 0.5, 0.8, 0.6, 0.15, 0.2, 0.6, 0.0, 0.0, 0.6,
                            0.8, 0.4, 0.7, 0.1], dtype=np.float32)
# materials that return (almost) nothing: the ray passes through or is mirrored away
NO_RETURN = np.zeros(len(IndoorMaterial), dtype=bool)
NO_RETURN[[IndoorMaterial.GLASS, IndoorMaterial.MIRROR]] = True
