"""The city file: a versioned JSON document (format described in ``docs/city-format.md``).

Writing is deterministic (sorted keys, coordinates rounded to a millimetre), so the
same city always gives the same bytes, and atomic, so a crash never leaves half a file.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from shapely.geometry import Polygon

from uram_sim.city.model import Building, City, CityError
from uram_sim.fileio import atomic_write_text

FORMAT_NAME = "uram-sim.city"
FORMAT_VERSION = 1
COORD_DECIMALS = 3  # millimetres: far below any building feature, keeps files small


def _ring(coords: Any) -> list[list[float]]:
    pts = [[round(float(x), COORD_DECIMALS), round(float(y), COORD_DECIMALS)] for x, y, *_ in coords]
    return pts[:-1] if len(pts) > 1 and pts[0] == pts[-1] else pts


def _number(value: float) -> float:
    return round(float(value), COORD_DECIMALS)


def city_to_dict(city: City) -> dict[str, Any]:
    """The JSON-ready document of ``city``."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "name": city.name,
        "extent_m": [_number(v) for v in city.extent_m],
        "source": city.source,
        "attribution": city.attribution,
        "metadata": dict(city.metadata),
        "buildings": [
            {
                "id": b.id,
                "footprint": _ring(b.footprint.exterior.coords),
                "holes": [_ring(h.coords) for h in b.footprint.interiors],
                "height_m": _number(b.height_m),
                "min_height_m": _number(b.min_height_m),
                "tags": dict(b.tags),
            }
            for b in city.buildings
        ],
    }


def city_to_json(city: City) -> str:
    """Serialise ``city`` to the canonical JSON text of format version 1."""
    return json.dumps(city_to_dict(city), sort_keys=True, ensure_ascii=False, indent=1) + "\n"


def save_city(city: City, path: str | os.PathLike[str]) -> Path:
    """Validate ``city`` and write it to ``path`` atomically. Returns the path."""
    city.validate()
    atomic_write_text(path, city_to_json(city))
    return Path(path)


def _require(doc: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in doc:
        raise CityError(f"{where}: missing field {key!r}")
    value = doc[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise CityError(f"{where}: field {key!r} has the wrong type ({type(value).__name__})")
    return value


def _parse_ring(value: Any, where: str) -> list[tuple[float, float]]:
    if not isinstance(value, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(v, int | float) for v in p) for p in value
    ):
        raise CityError(f"{where}: a ring must be a list of [x, y] number pairs")
    return [(float(x), float(y)) for x, y in value]


def city_from_dict(doc: Any, origin: str = "<document>") -> City:
    """Build and validate a :class:`City` from a parsed document.

    Raises:
        CityError: the document is not a city file, is of another version, or holds a
            building with an empty or self-intersecting footprint (the message names it).
    """
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        raise CityError(f'{origin}: not a uram-sim city file (expected "format": "{FORMAT_NAME}")')
    version = doc.get("version")
    if version != FORMAT_VERSION:
        raise CityError(
            f"{origin}: city file version {version!r} is not supported; this uram-sim "
            f"reads version {FORMAT_VERSION} (re-create the file with this version)"
        )
    extent = _require(doc, "extent_m", list, origin)
    if len(extent) != 4 or not all(isinstance(v, int | float) and math.isfinite(v) for v in extent):
        raise CityError(f"{origin}: extent_m must be four finite numbers [x_min, y_min, x_max, y_max]")
    buildings = []
    for i, item in enumerate(_require(doc, "buildings", list, origin)):
        if not isinstance(item, dict):
            raise CityError(f"{origin}: buildings[{i}] is not an object")
        bid = item.get("id", f"#{i}")
        where = f"{origin}: building {bid!r}"
        bid = _require(item, "id", str, where)
        shell = _parse_ring(_require(item, "footprint", list, where), f"{where} footprint")
        holes = [_parse_ring(h, f"{where} hole") for h in _require(item, "holes", list, where)]
        if len(shell) < 3:
            raise CityError(f"{where}: empty footprint (a polygon needs at least three corners, got {len(shell)})")
        for k, hole in enumerate(holes):
            if len(hole) < 3:
                raise CityError(f"{where}: hole {k} has {len(hole)} corners; a hole needs at least three, or remove it")
        tags = _require(item, "tags", dict, where)
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in tags.items()):
            raise CityError(f"{where}: tags must map strings to strings")
        building = Building(
            id=bid,
            footprint=Polygon(shell, holes),
            height_m=float(_require(item, "height_m", int | float, where)),
            min_height_m=float(_require(item, "min_height_m", int | float, where)),
            tags=tags,
        )
        try:
            building.validate()
        except CityError as err:
            raise CityError(f"{origin}: {err}") from None
        buildings.append(building)
    city = City(
        name=_require(doc, "name", str, origin),
        extent_m=tuple(float(v) for v in extent),  # type: ignore[arg-type]
        buildings=tuple(buildings),
        source=_require(doc, "source", str, origin),
        attribution=_require(doc, "attribution", str, origin),
        metadata=_require(doc, "metadata", dict, origin),
    )
    try:
        city.validate()
    except CityError as err:
        raise CityError(f"{origin}: {err}") from None
    return city


def load_city(path: str | os.PathLike[str]) -> City:
    """Read a city file.

    Raises:
        CityError: the file is missing, corrupt (not JSON), of another version, or holds
            an invalid building; the message names the file, the building and the problem.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CityError(f"{p}: no such city file") from None
    except UnicodeDecodeError as err:
        raise CityError(f"{p}: corrupt city file (not UTF-8 text: {err.reason})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise CityError(
            f"{p}: corrupt city file (invalid JSON at line {err.lineno}, column {err.colno}: {err.msg})"
        ) from None
    return city_from_dict(doc, origin=str(p))
