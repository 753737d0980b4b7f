"""The real OSM-derived city meshes that ship inside sionna-rt."""

import numpy as np
import pytest

from uram_sim.city import CityError
from uram_sim.city.cuboids import cuboid_city
from uram_sim.city.sionna_scenes import available_sionna_scenes, import_sionna_scene
from uram_sim.city.tiling import tile_city

CITIES = ("munich", "florence", "etoile", "san_francisco")


def test_the_city_scenes_are_shipped():
    assert set(CITIES) <= set(available_sionna_scenes())
    with pytest.raises(CityError, match=r"no scene 'atlantis'.*munich"):
        import_sionna_scene("atlantis")


def test_etoile_buildings_have_footprints_and_heights():
    city, summary = import_sionna_scene("etoile")
    assert summary.groups == 280 and summary.buildings >= 280
    heights = np.array([b.height_m for b in city.buildings])
    assert 15 < np.median(heights) < 22
    assert heights.max() == pytest.approx(50, abs=1)  # the Arc de Triomphe
    assert 0.1e6 < sum(b.area_m2 for b in city.buildings) < 0.15e6
    assert city.extent_m[2] == pytest.approx(853.7, abs=1) and "OpenStreetMap" in city.attribution


@pytest.mark.slow
def test_sionna_cities_tile_into_at_least_60_scenes():
    kept, ious = 0, []
    for name in CITIES:
        city, _ = import_sionna_scene(name)
        tiles = tile_city(city).tiles
        kept += len(tiles)
        for tile in tiles[::4]:
            ious.extend(cuboid_city(tile).iou_by_building.values())
    assert kept >= 60
    assert np.mean(ious) >= 0.85
