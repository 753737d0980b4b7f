"""Real OpenStreetMap buildings from ``.osm``, ``.osm.bz2`` and ``.pbf`` files (pyosmium).

Building ways and ``type=multipolygon`` building relations become :class:`Building`\\ s
projected to local metres (a transverse Mercator centred on the data, shifted so the
south-west corner of the buildings' extent is the origin). Heights come from
``height`` (metres, feet, comma decimals), else ``building:levels`` (+ ``roof:levels``)
× 3 m, else a default; ``min_height`` (else ``building:min_level`` × 3 m) gives the
underside. Ways with missing nodes (extracts are cut at their edges) and relations
with missing members are skipped and counted.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import osmium
import pyproj
import shapely
from shapely.geometry import Polygon

from uram_sim.city.model import (
    OSM_ATTRIBUTION,
    Building,
    City,
    CityError,
    building_problem,
    footprint_pieces,
)

LEVEL_HEIGHT_M = 3.0
FEET_TO_M = 0.3048
OSM_SUFFIXES = (".osm", ".osm.bz2", ".osm.gz", ".pbf", ".osm.pbf")


@dataclass(frozen=True)
class OsmImportConfig:
    """Settings of :func:`import_osm`.

    Attributes:
        default_height_m: Height of a building with no usable height or levels tag [m].
        level_height_m: Height of one storey for ``building:levels`` [m].
        min_area_m2: Footprint pieces smaller than this are dropped [m²].
        name: City name; ``None`` uses the file name.
    """

    default_height_m: float = 9.0
    level_height_m: float = LEVEL_HEIGHT_M
    min_area_m2: float = 1.0
    name: str | None = None


@dataclass
class OsmImportSummary:
    """What an import found and what it skipped (counts)."""

    building_ways: int = 0
    building_relations: int = 0
    imported_ways: int = 0
    imported_relations: int = 0
    buildings: int = 0
    skipped_incomplete_ways: int = 0
    skipped_unclosed_ways: int = 0
    skipped_incomplete_relations: int = 0
    skipped_invalid: int = 0
    repaired_invalid: int = 0
    ways_drawn_by_relations: int = 0
    height_from: dict[str, int] = field(default_factory=lambda: {"height": 0, "levels": 0, "default": 0})

    def lines(self) -> list[str]:
        """Human-readable summary lines."""
        return [
            f"building ways: {self.building_ways} (imported {self.imported_ways}, "
            f"skipped {self.skipped_incomplete_ways} incomplete, {self.skipped_unclosed_ways} unclosed, "
            f"{self.ways_drawn_by_relations} drawn by their relation)",
            f"building multipolygon relations: {self.building_relations} (imported "
            f"{self.imported_relations}, skipped {self.skipped_incomplete_relations} incomplete)",
            f"invalid geometry: {self.repaired_invalid} repaired, {self.skipped_invalid} skipped",
            f"buildings: {self.buildings}; height from tag {self.height_from['height']}, "
            f"from levels {self.height_from['levels']}, default {self.height_from['default']}",
        ]


_NUMBER = r"[-+]?\d+(?:[.,]\d+)?"


def parse_length_m(value: str | None) -> float | None:
    """Parse an OSM length tag to metres, or ``None`` if it is not a length.

    Accepts ``"12"``, ``"12.5 m"``, ``"12,5"``, ``"40 ft"``, ``"40'"``, ``"12'6\\""``,
    ``"3 km"`` is rejected (not a building height unit).
    """
    if value is None:
        return None
    v = value.strip().lower()
    m = re.fullmatch(rf"({_NUMBER})\s*'\s*(?:({_NUMBER})\s*(?:\"|''))?", v)
    if m:
        feet = float(m.group(1).replace(",", "."))
        inches = float(m.group(2).replace(",", ".")) if m.group(2) else 0.0
        return (feet + inches / 12) * FEET_TO_M
    m = re.fullmatch(rf"({_NUMBER})\s*(m|metres?|meters?|ft|feet|foot)?\.?", v)
    if not m:
        return None
    number = float(m.group(1).replace(",", "."))
    unit = m.group(2) or "m"
    result = number * FEET_TO_M if unit in ("ft", "feet", "foot") else number
    return result if math.isfinite(result) else None


def parse_levels(value: str | None) -> float | None:
    """Parse a ``building:levels``-style tag (``"3"``, ``"2.5"``, ``"3;4"`` → the largest)."""
    if value is None:
        return None
    numbers = [float(x.replace(",", ".")) for x in re.findall(_NUMBER, value)]
    numbers = [n for n in numbers if n >= 0 and math.isfinite(n)]
    return max(numbers) if numbers else None


def building_heights(tags: dict[str, str], cfg: OsmImportConfig) -> tuple[float, float, str]:
    """``(height_m, min_height_m, source)`` of a building from its OSM tags."""
    height = parse_length_m(tags.get("height"))
    source = "height"
    if height is None or height <= 0:
        levels = parse_levels(tags.get("building:levels"))
        if levels is not None and levels > 0:
            roof = parse_levels(tags.get("roof:levels")) or 0.0
            height, source = (levels + roof) * cfg.level_height_m, "levels"
        else:
            height, source = cfg.default_height_m, "default"
    min_height = parse_length_m(tags.get("min_height"))
    if min_height is None:
        min_level = parse_levels(tags.get("building:min_level"))
        min_height = min_level * cfg.level_height_m if min_level is not None else 0.0
    min_height = max(0.0, min_height)
    if min_height >= height:  # bad tagging: keep the building solid from the ground
        min_height = 0.0
    return float(height), float(min_height), source


def _is_building(tags: osmium.osm.TagList) -> bool:
    value = tags.get("building")
    return value is not None and value != "no"


def _read(path: Path) -> tuple[list[tuple[str, list, dict[str, str]]], OsmImportSummary]:
    """Rings in lon/lat of every building area, with the counts of what was skipped."""
    summary = OsmImportSummary()
    areas: list[tuple[str, list, dict[str, str]]] = []
    relation_outer_ways: dict[int, set[int]] = {}
    way_ids_with_area: set[int] = set()
    relation_ids_with_area: set[int] = set()
    building_way_ids: list[int] = []
    building_relation_ids: list[int] = []
    closed_ways: dict[int, tuple[list, dict[str, str]]] = {}
    for obj in osmium.FileProcessor(str(path)).with_areas():
        if obj.is_way():
            if not _is_building(obj.tags):
                continue
            summary.building_ways += 1
            building_way_ids.append(obj.id)
            if not all(n.location.valid() for n in obj.nodes):
                summary.skipped_incomplete_ways += 1
            elif len(obj.nodes) < 4 or obj.nodes[0].ref != obj.nodes[-1].ref:
                summary.skipped_unclosed_ways += 1
            else:
                closed_ways[obj.id] = ([(n.lon, n.lat) for n in obj.nodes], dict(obj.tags))
        elif obj.is_relation():
            if obj.tags.get("type") == "multipolygon" and _is_building(obj.tags):
                summary.building_relations += 1
                building_relation_ids.append(obj.id)
                relation_outer_ways[obj.id] = {m.ref for m in obj.members if m.type == "w" and m.role != "inner"}
        elif obj.is_area() and _is_building(obj.tags):
            polygons = []
            for outer in obj.outer_rings():
                shell = [(n.lon, n.lat) for n in outer]
                holes = [[(n.lon, n.lat) for n in inner] for inner in obj.inner_rings(outer)]
                polygons.append((shell, holes))
            if not polygons:  # osmium gave up on the rings (a way that crosses itself)
                continue
            prefix = "w" if obj.from_way() else "r"
            (way_ids_with_area if obj.from_way() else relation_ids_with_area).add(obj.orig_id())
            areas.append((f"{prefix}{obj.orig_id()}", polygons, dict(obj.tags)))
    # osmium assembles no area from a closed way whose ring crosses itself (a bow-tie); its
    # ring goes on as drawn, and the import repairs it like any invalid polygon
    for way_id, (ring, tags) in closed_ways.items():
        if way_id not in way_ids_with_area:
            areas.append((f"w{way_id}", [(ring, [])], tags))
    # A building way that is also an outer member of an imported building relation is
    # drawn by the relation; keeping both would stack two buildings on one footprint.
    drawn = set().union(*(relation_outer_ways[r] for r in relation_ids_with_area if r in relation_outer_ways))
    summary.ways_drawn_by_relations = sum(1 for a in areas if a[0][0] == "w" and int(a[0][1:]) in drawn)
    areas = [a for a in areas if not (a[0][0] == "w" and int(a[0][1:]) in drawn)]
    summary.skipped_incomplete_relations = len(set(building_relation_ids) - relation_ids_with_area)
    return areas, summary


def import_osm(path: str | os.PathLike[str], config: OsmImportConfig | None = None) -> tuple[City, OsmImportSummary]:
    """Import the buildings of an OSM file.

    Args:
        path: ``.osm``, ``.osm.bz2`` or ``.pbf`` file.
        config: Import settings.

    Returns:
        ``(city, summary)``: the city in local metres (origin at the south-west corner of
        the buildings' extent, geographic origin in ``city.metadata``) and the counts.

    Raises:
        CityError: the file does not exist, is not an OSM file, or holds no building.
    """
    cfg = config or OsmImportConfig()
    p = Path(path)
    if not p.is_file():
        raise CityError(f"{p}: no such OSM file")
    if not p.name.lower().endswith(OSM_SUFFIXES):
        raise CityError(f"{p}: not an OSM file; expected one of {', '.join(OSM_SUFFIXES)}")
    try:
        areas, summary = _read(p)
    except RuntimeError as err:
        raise CityError(f"{p}: cannot read OSM data ({err})") from None
    if not areas:
        raise CityError(
            f"{p}: no complete building found ({summary.building_ways} building ways, "
            f"{summary.building_relations} relations)"
        )
    lons = [lon for _, polys, _ in areas for shell, _ in polys for lon, _ in shell]
    lats = [lat for _, polys, _ in areas for shell, _ in polys for _, lat in shell]
    lon0, lat0 = 0.5 * (min(lons) + max(lons)), 0.5 * (min(lats) + max(lats))
    proj = pyproj.Proj(proj="tmerc", lat_0=lat0, lon_0=lon0, k=1, x_0=0, y_0=0, ellps="WGS84")
    raw: list[tuple[str, list[Polygon], dict[str, str]]] = []
    for osm_id, polys, tags in areas:
        shells = []
        for shell, holes in polys:
            sx, sy = proj(*zip(*shell, strict=True))
            hole_xy = [list(zip(*proj(*zip(*h, strict=True)), strict=True)) for h in holes]
            shells.append(Polygon(list(zip(sx, sy, strict=True)), hole_xy))
        raw.append((osm_id, shells, tags))
    x_min = min(poly.bounds[0] for _, shells, _ in raw for poly in shells)
    y_min = min(poly.bounds[1] for _, shells, _ in raw for poly in shells)
    projected: list[tuple[str, Polygon, dict[str, str]]] = []
    for osm_id, shells, tags in raw:
        pieces = []
        for poly in shells:
            if not poly.is_valid:
                summary.repaired_invalid += 1
            local = shapely.affinity.translate(poly, -x_min, -y_min)
            pieces.extend(footprint_pieces(local, min_area_m2=cfg.min_area_m2))
        for k, poly in enumerate(pieces):
            projected.append((osm_id if len(pieces) == 1 else f"{osm_id}#{k}", poly, tags))
    buildings: list[Building] = []
    imported_ids: set[str] = set()
    for bid, poly, tags in projected:
        height, min_height, source = building_heights(tags, cfg)
        b = Building(id=bid, footprint=poly, height_m=height, min_height_m=min_height, tags=tags)
        if building_problem(b):
            summary.skipped_invalid += 1
            continue
        buildings.append(b)
        summary.height_from[source] += 1
        imported_ids.add(bid.split("#")[0])
    summary.imported_ways = sum(1 for i in imported_ids if i.startswith("w"))
    summary.imported_relations = sum(1 for i in imported_ids if i.startswith("r"))
    summary.buildings = len(buildings)
    if not buildings:
        raise CityError(
            f"{p}: every footprint of its {len(areas)} building areas was dropped "
            f"({summary.skipped_invalid} invalid, the others smaller than min_area_m2={cfg.min_area_m2} m²); "
            "lower min_area_m2 or pick an area with buildings"
        )
    x_max = max(b.footprint.bounds[2] for b in buildings)
    y_max = max(b.footprint.bounds[3] for b in buildings)
    geo_origin_lon, geo_origin_lat = proj(x_min, y_min, inverse=True)
    name = cfg.name or re.sub(r"(\.osm)?(\.pbf|\.bz2|\.gz)?$", "", p.name)
    city = City(
        name=name,
        extent_m=(0.0, 0.0, float(x_max), float(y_max)),
        buildings=tuple(buildings),
        source=f"osm:{p.name}",
        attribution=OSM_ATTRIBUTION,
        metadata={
            "projection": proj.srs,
            "origin_lonlat": [geo_origin_lon, geo_origin_lat],
            "osm_file": p.name,
            "import": {"default_height_m": cfg.default_height_m, "level_height_m": cfg.level_height_m},
        },
    )
    city.validate()
    return city, summary
