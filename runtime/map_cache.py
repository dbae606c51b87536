"""The map cache: a map's PreparedCloud (pyramid, groups, backbone outputs), computed once and
reused for many queries.

The map's backbone features do not depend on the query (docs/design.md stage 3), so ``Registrar.index_map``
computes them once. A MapCache is saved as an uncompressed ``np.savez`` archive (no pickles):

    format            "uppnet-map-cache"      version   CACHE_VERSION
    model_fingerprint Manifest.fingerprint() of the model that computed the features
    points_sha256     sha256 of the map's input points (float32, C order) after scaling
    source_sha256     sha256 of the map file's bytes ("" when built from an array)
    scale             the factor the map file's coordinates were multiplied by
    origin, rotation  the map's LocalFrame (local = rotation @ (map - origin), float64)
    levelled          how the rotation levels the map (local_frame.levelling_key; "off": identity)
    points_<l>, neighbors_<l>, pools_<l>, upsamples_<l>   the Pyramid
    patches, patch_mask, assignment                       the point-to-super-point groups
    feature_<name>    the CloudFeatures (point_features, super_features, neighbor_features)
    normals           (N_0, 3) float32 normals of level 0 for the final ICP (may be (0, 3))
    places_<i>_key, places_<i>_xy, places_<i>_descriptors, places_<i>_structure, places_<i>_low
                      the map's places (``MapPlaces``) built before the save, one set per
                      ``PlaceConfig.map_key`` (a JSON list), so that a query of a cache read
                      from a file does not build them again (optional: built on first use)

``load_map_cache`` refuses a file that is not such an archive with a one-line UppnetError; the
caller compares the fingerprint and hashes with what it is about to register.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import asdict, dataclass, field, fields
from functools import cached_property
from pathlib import Path

import numpy as np

from uppnet_runtime.atomic import atomic_path
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.grouping import Grouping
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.local_frame import LocalFrame, levelling_key, make_frame
from uppnet_runtime.place_ranking import MapPlaces
from uppnet_runtime.places import PlaceConfig
from uppnet_runtime.prepared_cloud import CloudFeatures, PreparedCloud
from uppnet_runtime.pyramid import Pyramid
from uppnet_runtime.query import check_usable
from uppnet_runtime.verification import MapVerifier

CACHE_FORMAT = "uppnet-map-cache"
CACHE_VERSION = 4
_FEATURE_PREFIX = "feature_"


def points_sha256(points: np.ndarray) -> str:
    """sha256 of an (N, 3) cloud as float32 C-order bytes (plus its shape)."""
    array = np.ascontiguousarray(points, dtype=np.float32)
    digest = hashlib.sha256(str(array.shape).encode())
    digest.update(array.tobytes())
    return digest.hexdigest()


@dataclass(frozen=True, eq=False)
class MapPoints:
    """A map's points made ready for either map side (a MapCache or a map index).

    frame: the map's LocalFrame. local: (N, 3) float32 points in it. points_sha256: the hash
    of the (scaled) input points. levelled: how the frame was levelled
    (``local_frame.levelling_key``: "off", "plane", "plane, max tilt T deg").
    """

    frame: LocalFrame
    local: np.ndarray
    points_sha256: str
    levelled: str


def prepare_map_points(map_points: np.ndarray, config: ModelConfig, level) -> MapPoints:
    """The MapPoints of (N, 3) map points in model units: checked usable, in their local frame
    (levelled by the dominant plane under ``level``: True, False or a LevellingCriteria).

    Raises:
        UnusableCloud: fewer than ``pose.min_points`` points after the voxel grid.
    """
    map_points = np.asarray(map_points, dtype=np.float64)
    check_usable(map_points, config, "map")
    frame = make_frame(map_points, config.geometry.voxel, level)
    return MapPoints(frame=frame, local=frame.to_local(map_points).astype(np.float32),
                     points_sha256=points_sha256(map_points), levelled=levelling_key(level))


@dataclass(frozen=True, eq=False)
class MapCache:
    """A map's network inputs and backbone outputs.

    Attributes:
        cloud: the map's PreparedCloud, with its features.
        normals: (N_0, 3) float32 level-0 normals for the final ICP, or (0, 3) when not computed.
        model_fingerprint: Manifest.fingerprint() of the model that computed ``features``.
        points_sha256: ``points_sha256`` of the (scaled) input map points.
        source_sha256: sha256 of the map file's bytes, "" when built from an array.
        scale: factor the map file's coordinates were multiplied by (1.0 = none).
        voxel: the model's voxel (the unit of the verification distances).
        frame: the map's LocalFrame: ``cloud`` holds rotation @ (map - origin) as float32, so
            survey coordinates (UTM: 1e5-1e7 m) keep their resolution and the map is level.
        levelled: how the frame's rotation levels the map (``local_frame.levelling_key``;
            "off": not levelled).
    """

    cloud: PreparedCloud
    normals: np.ndarray
    model_fingerprint: str
    points_sha256: str
    source_sha256: str = ""
    scale: float = 1.0
    frame: LocalFrame = field(default_factory=LocalFrame)
    levelled: str = "off"
    voxel: float = 1.0

    @cached_property
    def verifier(self) -> MapVerifier:
        """The query-independent half of the verification (built on first use, not saved)."""
        return MapVerifier.build(self.cloud.points, self.voxel)

    @cached_property
    def _places(self) -> dict:
        return {}

    def places(self, config: PlaceConfig) -> MapPlaces:
        """The map's places for the place ranking of submaps (built on first use per
        ``config.map_key``, kept with the cache and saved with it)."""
        if config.map_key not in self._places:
            self._places[config.map_key] = MapPlaces.build(self.cloud.points, config)
        return self._places[config.map_key]

    def with_source(self, source_sha256: str, scale: float) -> "MapCache":
        """A copy that records the map file's hash and the scale applied to it (with the
        places built so far)."""
        copy = MapCache(cloud=self.cloud, normals=self.normals,
                        model_fingerprint=self.model_fingerprint,
                        points_sha256=self.points_sha256, source_sha256=source_sha256,
                        scale=float(scale), frame=self.frame, levelled=self.levelled,
                        voxel=self.voxel)
        copy._places.update(self._places)
        return copy

    def save(self, path: str | Path) -> Path:
        """Write the archive to ``path`` (written beside it first, then renamed)."""
        path = Path(path)
        pyramid = self.cloud.pyramid
        arrays = {"format": np.array(CACHE_FORMAT), "version": np.array(CACHE_VERSION),
                  "model_fingerprint": np.array(self.model_fingerprint),
                  "points_sha256": np.array(self.points_sha256),
                  "source_sha256": np.array(self.source_sha256),
                  "scale": np.array(self.scale, dtype=np.float64),
                  "origin": np.asarray(self.frame.origin, dtype=np.float64),
                  "rotation": np.asarray(self.frame.rotation, dtype=np.float64),
                  "levelled": np.array(levelling_key(self.levelled)),
                  "voxel": np.array(self.voxel, dtype=np.float64),
                  "normals": np.asarray(self.normals, dtype=np.float32),
                  "num_levels": np.array(pyramid.num_levels),
                  "patches": self.cloud.patches, "patch_mask": self.cloud.patch_mask,
                  "assignment": self.cloud.grouping.assignment}
        for level in range(pyramid.num_levels):
            arrays[f"points_{level}"] = pyramid.points[level]
            arrays[f"neighbors_{level}"] = pyramid.neighbors[level]
        for level in range(pyramid.num_levels - 1):
            arrays[f"pools_{level}"] = pyramid.pools[level]
            arrays[f"upsamples_{level}"] = pyramid.upsamples[level]
        for name, value in asdict(self.cloud.computed).items():
            arrays[_FEATURE_PREFIX + name] = np.asarray(value)
        arrays.update(_places_arrays(self._places))
        with atomic_path(path) as temporary:
            with open(temporary, "wb") as handle:
                np.savez(handle, **arrays)
        return path


_PLACE_ARRAYS = ("xy", "descriptors", "structure", "low")


def _places_arrays(places: dict) -> dict:
    """The archive's arrays of the built places, ``{map_key: MapPlaces}``."""
    arrays = {}
    for number, (key, built) in enumerate(places.items()):
        arrays[f"places_{number}_key"] = np.array(json.dumps(list(key)))
        for name in _PLACE_ARRAYS:
            arrays[f"places_{number}_{name}"] = np.asarray(getattr(built, name))
    return arrays


def _saved_places(values: dict) -> dict:
    """``{map_key: MapPlaces}`` of an archive's arrays (``_places_arrays``)."""
    places, number = {}, 0
    while f"places_{number}_key" in values:
        key = tuple(json.loads(str(values[f"places_{number}_key"])))
        places[key] = MapPlaces(**{name: values[f"places_{number}_{name}"]
                                   for name in _PLACE_ARRAYS})
        number += 1
    return places


def is_map_cache(path: str | Path) -> bool:
    """True when ``path`` is a readable map cache archive of this version's format."""
    try:
        load_map_cache(path)
    except UppnetError:
        return False
    return True


def load_map_cache(path: str | Path) -> MapCache:
    """Read a MapCache archive.

    Raises:
        UppnetError: missing file, not an npz archive, not a map cache, another cache version,
            missing or inconsistent arrays.
    """
    path = Path(path)
    if not path.is_file():
        raise UppnetError("map cache not found", path)
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        raise UppnetError("not a map cache (unreadable as an .npz archive)", path) from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise UppnetError("not a map cache (a plain .npy array, not an archive)", path)
    with archive:
        try:
            values = {name: archive[name] for name in archive.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError):
            raise UppnetError("map cache archive is corrupt", path) from None
    if str(values.get("format", "")) != CACHE_FORMAT:
        raise UppnetError(f"not a map cache (no format {CACHE_FORMAT!r})", path)
    if int(values.get("version", -1)) != CACHE_VERSION:
        raise UppnetError(f"map cache version {values.get('version')} is not supported "
                          f"(expects {CACHE_VERSION})", path)
    try:
        levels = int(values["num_levels"])
        pyramid = Pyramid(points=tuple(values[f"points_{l}"] for l in range(levels)),
                          neighbors=tuple(values[f"neighbors_{l}"] for l in range(levels)),
                          pools=tuple(values[f"pools_{l}"] for l in range(levels - 1)),
                          upsamples=tuple(values[f"upsamples_{l}"] for l in range(levels - 1)))
        features = CloudFeatures(**{f.name: values[_FEATURE_PREFIX + f.name]
                                    for f in fields(CloudFeatures)})
        grouping = Grouping(assignment=values["assignment"], patches=values["patches"],
                            mask=values["patch_mask"])
        cloud = PreparedCloud(pyramid=pyramid, grouping=grouping, features=features)
        cache = MapCache(cloud=cloud, normals=values["normals"],
                         model_fingerprint=str(values["model_fingerprint"]),
                         points_sha256=str(values["points_sha256"]),
                         source_sha256=str(values["source_sha256"]),
                         scale=float(values["scale"]),
                         frame=LocalFrame(np.asarray(values["origin"], dtype=np.float64),
                                          np.asarray(values["rotation"], dtype=np.float64)),
                         levelled=levelling_key(values["levelled"].item()),
                         voxel=float(values["voxel"]))
        cache._places.update(_saved_places(values))
    except KeyError as exc:
        raise UppnetError(f"map cache lacks array {exc.args[0]!r}", path) from None
    except ValueError as exc:
        raise UppnetError(f"map cache is inconsistent ({exc})", path) from None
    try:
        pyramid.validate()
    except UppnetError as exc:
        raise UppnetError(f"map cache is inconsistent ({exc})", path) from None
    return cache
