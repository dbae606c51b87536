"""The scale a scan is processed at, chosen from its extent, and the map side at each scale.

The model was trained on scans that span tens of its voxels; a scan that sees 10 m holds too few
voxels at the model's own scale for the backbone, the super points and the degeneracy check. So
both clouds are multiplied by a factor (the model then sees them at a finer voxel, in the
clouds' units ``model voxel / factor``) picked from a short ladder by the scan's **extent**:

    extent = the ``extent_quantile`` distance of the scan's occupied cells (a grid of
             ``extent_voxel`` model voxels, so a dense near field does not shrink it) from
             their centroid, in model voxels at the base scale.

The factor is the smallest one of the ladder that brings the extent to ``min_extent`` voxels
(the largest when none does). The ladder is fixed and short, so the map side is prepared once
per factor it is queried at (``MapScales``: built on first need and kept); ``--voxel`` fixes the
scale instead (the user's override); a map index answers at its own scale, or at the ladder's
factor when an index of that factor was built beside it (``uppnet-index --scales 1,2``).

Fitted on the real KITTI excerpt (``scripts/fit_scale_ladder.py``: right answers per crop
radius and factor, ``results/short_range/scale_ladder.json``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Generic, TypeVar

import numpy as np

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.subsample import voxel_subsample

__all__ = ["MapScales", "ScaleChoice", "ScaleLadder", "fixed_scale", "scaled_cache_path",
           "scan_extent"]

Side = TypeVar("Side")


@dataclass(frozen=True)
class ScaleLadder:
    """factors: the scale factors a scan may get, ascending (1: the model's own voxel). The
    default stops at 2: a map at 4 holds 16 times the points at the model's scale, and 5 m
    crops of real scans registered at no factor (``results/short_range/``).
    min_extent: the smallest extent (model voxels, after scaling) the model registers at;
    a smaller scan gets the smallest factor that reaches it.
    extent_voxel: the grid the extent is measured on (model voxels).
    extent_quantile: which distance of the occupied cells from their centroid is the extent.
    min_registrable_extent: a scan whose extent (model voxels at its own scale) is below this is
    refused before matching: 5 m crops (extent about 5) registered right on no benchmark row
    at any factor (real, simulated validation and held-out), and crops of 10 m (about 9.5-10)
    do; under it the calibrated decision accepted wrong poses of 5 m crops."""

    factors: tuple[float, ...] = (1.0, 2.0)
    min_extent: float = 16.0
    extent_voxel: float = 1.0
    extent_quantile: float = 0.9
    min_registrable_extent: float = 7.0

    def __post_init__(self) -> None:
        factors = tuple(float(f) for f in self.factors)
        if not factors or any(f <= 0 for f in factors) or list(factors) != sorted(set(factors)):
            raise UppnetError(f"scales: the factors must be positive and ascending, got "
                              f"{list(self.factors)}")
        if self.min_extent <= 0 or self.extent_voxel <= 0 or not 0 < self.extent_quantile <= 1:
            raise UppnetError("scales: min_extent and extent_voxel must be positive and "
                              "extent_quantile in (0, 1]")
        object.__setattr__(self, "factors", factors)

    def too_small(self, extent: float) -> str | None:
        """The refusal of a scan of ``extent`` (model voxels at its own scale), None when it
        may be registered."""
        if extent >= self.min_registrable_extent:
            return None
        return (f"not registered: the scan sees too little to fix its place (extent {extent:.1f} "
                f"< min_registrable_extent {self.min_registrable_extent:g} model voxels)")

    def choose(self, points: np.ndarray, base: float = 1.0, model_voxel: float = 1.0) -> "ScaleChoice":
        """The ScaleChoice of (N, 3) ``points`` (the caller's units; ``base``: the factor that
        brings them to the model's units, where its voxel is ``model_voxel``)."""
        extent = scan_extent(points, base, self, model_voxel)
        reaching = [f for f in self.factors if extent * f >= self.min_extent]
        factor = reaching[0] if reaching else self.factors[-1]
        return ScaleChoice(scale=base * factor, factor=factor, extent=extent, chosen_by="extent")


@dataclass(frozen=True)
class ScaleChoice:
    """scale: what both clouds are multiplied by before the network (base x factor).
    factor: the ladder's factor (1: the model's own voxel). extent: the scan's extent, model
    voxels at the base scale (``scan_extent``). chosen_by: "extent", "--voxel", "index" or
    "fixed" (settings without a ladder). wanted_factor: the ladder's factor for the scan when
    it could not be had (an index without that scale beside it), else None."""

    scale: float
    factor: float
    extent: float
    chosen_by: str
    wanted_factor: float | None = None

    def summary(self, model_voxel: float, base: float) -> dict:
        """The choice for a JSON summary: the extent and the processing voxel in the caller's
        units."""
        return {"scale": self.scale, "factor": self.factor, "chosen_by": self.chosen_by,
                "scan_extent": self.extent * model_voxel / base,
                "voxel": model_voxel / self.scale, "wanted_factor": self.wanted_factor}

    def describe(self, model_voxel: float, base: float) -> str:
        """One line for the console."""
        summary = self.summary(model_voxel, base)
        how = {"extent": "chosen from the scan's extent", "--voxel": "set by --voxel",
               "index": "the index's scale", "fixed": "no scale ladder"}[self.chosen_by]
        if self.wanted_factor is not None:
            how += (f"; its extent asks for x{self.wanted_factor:g}, which the index was not "
                    f"built at (uppnet-index --scales)")
        return (f"scale: scan extent {summary['scan_extent']:.1f}, processed at voxel "
                f"{summary['voxel']:.3g} (x{self.factor:g} the model's; {how})")


def scan_extent(points: np.ndarray, base: float, ladder: ScaleLadder, model_voxel: float = 1.0) -> float:
    """The extent of (N, 3) ``points`` in model voxels at scale ``base`` (module docstring), the
    model's voxel being ``model_voxel`` in the scaled units (1 m for the shipped model, 0.05 m
    for an indoor one); 0 for an empty cloud."""
    points = np.asarray(points, dtype=np.float64)
    if points.shape[0] == 0:
        return 0.0
    cells = voxel_subsample(points * (base / model_voxel), ladder.extent_voxel)
    distances = np.linalg.norm(cells - cells.mean(axis=0), axis=1)
    return float(np.quantile(distances, ladder.extent_quantile))


def fixed_scale(points: np.ndarray, scale: float, chosen_by: str,
                ladder: ScaleLadder = ScaleLadder(), model_voxel: float = 1.0) -> ScaleChoice:
    """The ScaleChoice when the scale is not the ladder's to choose (``--voxel``, an index);
    the extent is still measured and reported."""
    return ScaleChoice(scale=scale, factor=1.0, extent=scan_extent(points, scale, ladder, model_voxel),
                       chosen_by=chosen_by)


def scaled_cache_path(path: str | Path, factor: float) -> Path:
    """Where the map cache of ladder ``factor`` lives: ``path`` itself for 1, else beside it
    (``map.cache.npz`` -> ``map.cache.x2.npz``)."""
    path = Path(path)
    if factor == 1.0:
        return path
    return path.with_name(f"{path.stem}.x{factor:g}{path.suffix}")


class MapScales(Generic[Side]):
    """One map side per scale, each made on first need by ``make(scale)`` and kept."""

    def __init__(self, make: Callable[[float], Side]):
        self._make = make
        self._sides: dict[float, Side] = {}

    def at(self, scale: float) -> Side:
        """The map side at ``scale`` (made now if this is its first query)."""
        scale = float(scale)
        if scale not in self._sides:
            self._sides[scale] = self._make(scale)
        return self._sides[scale]

    @property
    def scales(self) -> list[float]:
        """The scales made so far, ascending."""
        return sorted(self._sides)
