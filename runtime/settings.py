"""What a user of the runtime can change, as sections of one ``RuntimeConfig``; the model's own
config (``uppnet_runtime.config.ModelConfig``, the voxel, the network, the k's the model was
trained with) comes with the model and is separate.

    geometry      how the clouds are framed: levelled by their dominant plane or not, and the
                  scale a scan is processed at (``uppnet_runtime.scales``)
    search        SearchPolicy: which submaps each round matches, when the search stops
    places        PlaceConfig: the top-down place ranking (None: the paper's learned proposal)
    matching      MatchingCriteria: Sinkhorn tolerance, caps, structured matching's score
    verification  the free-space check (None: off) and the acceptance threshold
    refinement    the final point-to-plane ICP (on or off, its criteria)

Lengths inside the criteria are in units of the model's voxel, as the model sees the clouds
(``--voxel`` scales a cloud in other units to it); the ``uppnet-infer`` options map onto these
fields one to one (``uppnet_runtime.cli.runtime_config``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from dataclasses import fields as fields_of

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.free_space import FreeSpaceCriteria
from uppnet_runtime.local_frame import LevellingCriteria
from uppnet_runtime.matches import MatchingCriteria
from uppnet_runtime.places import PlaceConfig
from uppnet_runtime.refine import IcpCriteria
from uppnet_runtime.scales import ScaleLadder
from uppnet_runtime.search import SearchPolicy

__all__ = ["GeometrySettings", "RefinementSettings", "RuntimeConfig", "VerificationSettings"]


@dataclass(frozen=True)
class GeometrySettings:
    """level: level both clouds by their dominant plane before tiling (False: their z axes
    already point up; a ``local_frame.LevellingCriteria``: under those criteria, e.g. a tilt
    prior; a query's gravity vector, when given per scan, wins over all).
    scales: the ladder a scan's scale is chosen from by its extent (None: every scan at the
    model's own scale, or ``--voxel``'s)."""

    level: bool | LevellingCriteria = True
    scales: ScaleLadder | None = field(default_factory=ScaleLadder)


@dataclass(frozen=True)
class VerificationSettings:
    """free_space: the free-space check's criteria (None: off, whatever the sensor).
    min_confidence: register when the calibrated confidence reaches this (None: the threshold
    the model's calibration chose).
    twin_margin: a registered pose must fit the map better than its 180-degree twin (the scan
    turned about its vertical axis through its centre, refined by the same ICP) by at least
    this share of the scan (ICP fitness); else it is refused as ambiguous (a corridor, a
    symmetric room). None: the twin is not tried.
    twin_stride: the twin's ICP iterates on every ``twin_stride``-th scan point (its fitness is
    still that of every point: ``IcpCriteria.source_stride``); the winner's ICP uses them all."""

    free_space: FreeSpaceCriteria | None = field(default_factory=FreeSpaceCriteria)
    min_confidence: float | None = None
    twin_margin: float | None = 0.05
    twin_stride: int = 4

    def __post_init__(self) -> None:
        for name in ("min_confidence", "twin_margin"):
            value = getattr(self, name)
            if value is not None and not 0.0 <= float(value) <= 1.0:
                raise UppnetError(f"verification: {name} must lie in [0, 1], got {value}")
        if isinstance(self.twin_stride, bool) or not isinstance(self.twin_stride, int) or \
                self.twin_stride < 1:
            raise UppnetError(f"verification: twin_stride must be an integer >= 1, got "
                              f"{self.twin_stride!r}")


@dataclass(frozen=True)
class RefinementSettings:
    """enabled: run the final point-to-plane ICP (and the place rounds, which need it).
    icp: its criteria."""

    enabled: bool = True
    icp: IcpCriteria = field(default_factory=IcpCriteria)


@dataclass(frozen=True)
class RuntimeConfig:
    """The runtime's settings by section (module docstring)."""

    geometry: GeometrySettings = field(default_factory=GeometrySettings)
    search: SearchPolicy = field(default_factory=SearchPolicy)
    places: PlaceConfig | None = field(default_factory=PlaceConfig)
    matching: MatchingCriteria = field(default_factory=MatchingCriteria)
    verification: VerificationSettings = field(default_factory=VerificationSettings)
    refinement: RefinementSettings = field(default_factory=RefinementSettings)

    def replace(self, **sections) -> "RuntimeConfig":
        """A copy with whole sections replaced (``search=SearchPolicy(first=3)``)."""
        unknown = sorted(set(sections) - set(self.__dataclass_fields__))
        if unknown:
            raise UppnetError(f"RuntimeConfig: unknown sections {unknown} (known: "
                              f"{', '.join(self.__dataclass_fields__)})")
        return replace(self, **sections)

    def with_place_ranking(self, on: bool) -> "RuntimeConfig":
        """A copy ranking submaps by places (its own PlaceConfig, or the default one) when
        ``on``, else by the learned proposal (``places`` None)."""
        return self.replace(places=(self.places or PlaceConfig()) if on else None)


#: The sections a model folder's runtime defaults (``runtime.json``) may set: the search, the
#: place ranking and its rounds, the decision. The rest belongs to the user or the machine.
MODEL_DEFAULT_SECTIONS = {"search": SearchPolicy, "places": PlaceConfig,
                          "verification": VerificationSettings}


def with_model_defaults(settings: "RuntimeConfig", values: dict | None,
                        source: object = None) -> "RuntimeConfig":
    """``settings`` with the fields a model's runtime defaults name replaced (``values``:
    {section: {field: value}}, the model folder's ``runtime.json``; None: unchanged). A
    ``places`` section leaves a None ``settings.places`` (the learned proposal) as it is.

    Raises:
        UppnetError naming ``source``: an unknown section or field, a value of another type
        than the field's default, or one the section refuses.
    """
    if values is None:
        return settings
    if not (isinstance(values, dict) and all(isinstance(s, dict) for s in values.values())):
        raise UppnetError("runtime defaults must be an object of sections, each an object of "
                          "fields", source)
    sections = {}
    for name, fields in values.items():
        kind = MODEL_DEFAULT_SECTIONS.get(name)
        if kind is None:
            raise UppnetError(f"runtime defaults: unknown section '{name}' (known: "
                              f"{', '.join(MODEL_DEFAULT_SECTIONS)})", source)
        current = getattr(settings, name)
        if current is None:
            continue
        known = {f.name: f for f in fields_of(kind)}
        for field_name, value in fields.items():
            if field_name not in known:
                raise UppnetError(f"runtime defaults: {name} has no field '{field_name}'", source)
            _check_default_type(name, field_name, getattr(current, field_name), value, source)
        try:
            sections[name] = replace(current, **fields)
        except UppnetError as exc:
            raise UppnetError(f"runtime defaults: {exc}", source) from None
    return settings.replace(**sections)


def _check_default_type(section: str, name: str, current: object, value: object,
                        source: object) -> None:
    """A default's JSON value must be a number for a number field (an int for an int field),
    a bool for a bool field; a field whose default is None takes a number."""
    if isinstance(current, bool) or isinstance(value, bool):
        ok = isinstance(current, bool) and isinstance(value, bool)
    elif isinstance(current, int):
        ok = isinstance(value, int)
    elif current is None or isinstance(current, float):
        ok = isinstance(value, (int, float))
    else:
        ok = False          # nested criteria (free_space, ...) are not model defaults
    if not ok:
        raise UppnetError(f"runtime defaults: {section}.{name} = {value!r} is not a value of its "
                          f"type ({type(current).__name__})", source)
