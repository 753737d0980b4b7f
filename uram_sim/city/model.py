"""Buildings and cities: footprint polygons in local metres with heights.

A :class:`City` is the one description of geometry that the whole project reads:
the MuJoCo scene, the ray-traced radio mesh and the planner all start from it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import shapely
from shapely.geometry import Polygon
from shapely.validation import explain_validity

FOOTPRINT_GRID_M = 1e-3  # footprints live on a millimetre grid, the precision of the city file
OSM_ATTRIBUTION = "© OpenStreetMap contributors, ODbL 1.0 (https://www.openstreetmap.org/copyright)"


class CityError(ValueError):
    """A city or one of its buildings is not valid; the message names which and why."""


@dataclass(frozen=True)
class Building:
    """One building: a footprint polygon extruded from ``min_height_m`` to ``height_m``.

    Attributes:
        id: Identifier unique within its city (``"w123"`` for an OSM way, ``"p17"``
            for a procedural building; ``"…#2"`` for the second piece of a clipped one).
        footprint: Footprint in local metres (x east, y north); may have holes
            (courtyards). Exterior counter-clockwise, holes clockwise.
        height_m: Roof height above ground [m].
        min_height_m: Height of the underside above ground [m]; 0 for ordinary buildings.
        tags: Free-form string tags (OSM tags, the procedural district, ...).
    """

    id: str
    footprint: Polygon
    height_m: float
    min_height_m: float = 0.0
    tags: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tags", MappingProxyType(dict(self.tags)))
        fp = self.footprint
        if isinstance(fp, Polygon) and fp.is_valid and not fp.is_empty:
            # snapped here so that writing to the file (at FOOTPRINT_GRID_M) keeps it valid
            fp = shapely.set_precision(fp, FOOTPRINT_GRID_M)
        if isinstance(fp, Polygon) and not fp.is_empty:
            # one canonical ring order, so that a file read and written again is byte-identical
            fp = shapely.geometry.polygon.orient(shapely.normalize(fp), 1.0)
        object.__setattr__(self, "footprint", fp)

    @property
    def area_m2(self) -> float:
        """Footprint area [m²]."""
        return float(self.footprint.area)

    def validate(self) -> None:
        """Raise :class:`CityError` naming this building if its geometry is unusable."""
        problem = building_problem(self)
        if problem:
            raise CityError(f"building {self.id!r}: {problem}")


def footprint_pieces(geometry: shapely.Geometry, min_area_m2: float = 0.0) -> list[Polygon]:
    """The valid polygons of any plan geometry, snapped to the footprint grid.

    Every source (generator, OSM, meshes, tiling) turns its shapes into footprints through
    this, so a building made from its output never fails validation for precision reasons.
    """
    if geometry.is_empty:
        return []
    if not geometry.is_valid:
        geometry = shapely.make_valid(geometry)
    snapped = shapely.set_precision(geometry, FOOTPRINT_GRID_M)
    parts = [snapped] if isinstance(snapped, Polygon) else list(getattr(snapped, "geoms", []))
    out = []
    for part in parts:
        if isinstance(part, Polygon) and not part.is_empty and part.area >= max(min_area_m2, 1e-6):
            out.append(part)
        elif hasattr(part, "geoms"):
            out.extend(footprint_pieces(part, min_area_m2))
    return out


def building_problem(building: Building) -> str | None:
    """Why ``building`` is unusable, or ``None`` if it is fine."""
    fp = building.footprint
    if not isinstance(fp, Polygon):
        return f"footprint must be a Polygon, got {type(fp).__name__}"
    if fp.is_empty or len(fp.exterior.coords) < 4:
        return "empty footprint (a polygon needs at least three distinct corners)"
    coords = list(fp.exterior.coords) + [c for ring in fp.interiors for c in ring.coords]
    if not all(math.isfinite(v) for xy in coords for v in xy):
        return "footprint has non-finite coordinates"
    if not fp.is_valid:
        return f"invalid footprint ({explain_validity(fp)}); fix the ring so it does not cross itself"
    if fp.area <= 1e-6:
        return "empty footprint (zero area)"
    if not (math.isfinite(building.height_m) and math.isfinite(building.min_height_m)):
        return f"non-finite height (height_m={building.height_m!r}, min_height_m={building.min_height_m!r})"
    if building.min_height_m < 0:
        return f"min_height_m={building.min_height_m} is below ground; use 0 or more"
    if building.height_m <= building.min_height_m:
        return (
            f"height_m={building.height_m} is not above min_height_m={building.min_height_m}; "
            "a building needs a positive vertical extent"
        )
    return None


@dataclass(frozen=True)
class City:
    """A set of buildings in one local metric frame.

    Attributes:
        name: Short name (used in file names).
        extent_m: ``(x_min, y_min, x_max, y_max)`` of the scene [m]; a scene's origin is
            its south-west ground corner, so tiles have ``extent_m = (0, 0, w, h)``.
        buildings: The buildings; ids are unique.
        source: Where the geometry came from (``"procedural:downtown seed=3"``,
            ``"osm:bremen.osm.pbf"``, ``"sionna:munich"``, ...).
        attribution: Licence and attribution text that must travel with the data.
        metadata: Provenance details (generator config, geographic origin, tile offset).
    """

    name: str
    extent_m: tuple[float, float, float, float]
    buildings: tuple[Building, ...]
    source: str = ""
    attribution: str = ""
    metadata: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "buildings", tuple(self.buildings))
        object.__setattr__(self, "extent_m", tuple(float(v) for v in self.extent_m))
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    @property
    def size_m(self) -> tuple[float, float]:
        """``(width, depth)`` of the extent [m]."""
        x_min, y_min, x_max, y_max = self.extent_m
        return (x_max - x_min, y_max - y_min)

    @property
    def area_m2(self) -> float:
        """Area of the extent [m²]."""
        w, h = self.size_m
        return w * h

    def validate(self) -> None:
        """Raise :class:`CityError` for a bad extent, a duplicate id or a bad building."""
        x_min, y_min, x_max, y_max = self.extent_m
        if not all(math.isfinite(v) for v in self.extent_m) or x_max <= x_min or y_max <= y_min:
            raise CityError(
                f"city {self.name!r}: extent_m={self.extent_m} must be "
                "(x_min, y_min, x_max, y_max) with x_max > x_min and y_max > y_min"
            )
        seen: set[str] = set()
        for b in self.buildings:
            if b.id in seen:
                raise CityError(f"city {self.name!r}: building id {b.id!r} appears twice; ids must be unique")
            seen.add(b.id)
            b.validate()

    def with_buildings(self, buildings: Iterable[Building], **changes: object) -> City:
        """A copy with other buildings (and optionally other fields)."""
        fields = {
            "name": self.name,
            "extent_m": self.extent_m,
            "source": self.source,
            "attribution": self.attribution,
            "metadata": dict(self.metadata),
        }
        fields.update(changes)
        return City(buildings=tuple(buildings), **fields)  # type: ignore[arg-type]
