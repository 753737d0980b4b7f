"""One entry point for every kind of city source the command line accepts.

A source is ``sionna:<scene>``, ``procedural:<style>[:<seed>]``, an OSM file
(``.osm``, ``.osm.bz2``, ``.pbf``) or a uram-sim city file (``.json``).
"""

from __future__ import annotations

from pathlib import Path

from uram_sim.city.cityfile import load_city
from uram_sim.city.model import City, CityError
from uram_sim.city.osm import OSM_SUFFIXES, import_osm
from uram_sim.city.procedural import STYLE_NAMES, ProceduralCityConfig, generate_city
from uram_sim.city.sionna_scenes import import_sionna_scene

SOURCE_HELP = (
    "sionna:<scene> (munich, florence, etoile, san_francisco), procedural:<style>[:<seed>] "
    f"({', '.join(STYLE_NAMES)}), an OSM file ({', '.join(OSM_SUFFIXES)}) or a city .json file"
)


def load_source(spec: str) -> tuple[City, list[str]]:
    """The city a source names, with summary lines of how it was read.

    Raises:
        CityError: the source is of no known kind, or reading it failed.
    """
    if spec.startswith("sionna:"):
        city, summary = import_sionna_scene(spec.removeprefix("sionna:"))
        return city, summary.lines()
    if spec.startswith("procedural:"):
        style, _, seed = spec.removeprefix("procedural:").partition(":")
        if style not in STYLE_NAMES:
            raise CityError(f"unknown procedural style {style!r}; choose one of {', '.join(STYLE_NAMES)}")
        try:
            seed_value = int(seed) if seed else 0
        except ValueError:
            raise CityError(f"procedural seed must be an integer, got {seed!r} in {spec!r}") from None
        city = generate_city(ProceduralCityConfig(style=style, seed=seed_value))
        return city, [f"generated {len(city.buildings)} buildings"]
    path = Path(spec)
    if path.name.lower().endswith(OSM_SUFFIXES):
        city, osm_summary = import_osm(path)
        return city, osm_summary.lines()
    if path.suffix.lower() == ".json":
        city = load_city(path)
        return city, [f"loaded {len(city.buildings)} buildings"]
    raise CityError(f"unknown city source {spec!r}; expected {SOURCE_HELP}")
