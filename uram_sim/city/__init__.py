"""Building geometry: the city model, its sources and its derived forms."""

from uram_sim.city.cityfile import FORMAT_VERSION, load_city, save_city
from uram_sim.city.grid import GridSpec
from uram_sim.city.model import OSM_ATTRIBUTION, Building, City, CityError
from uram_sim.city.procedural import DISTRICT_STYLES, ProceduralCityConfig, generate_city

__all__ = [
    "DISTRICT_STYLES",
    "FORMAT_VERSION",
    "OSM_ATTRIBUTION",
    "Building",
    "City",
    "CityError",
    "GridSpec",
    "ProceduralCityConfig",
    "generate_city",
    "load_city",
    "save_city",
]
