import pytest
from shapely.geometry import box

from uram_sim.city import Building, City
from uram_sim.city.tiling import TilingConfig, tile_city


def test_buildings_are_clipped_at_tile_edges():
    city = City(
        "t",
        (0, 0, 400, 200),
        (
            Building("across", box(150, 50, 250, 100), height_m=20),  # straddles the edge x = 200
            Building("left", box(10, 10, 60, 60), height_m=10),
            Building("right", box(300, 120, 340, 180), height_m=10),
            Building("small", box(380, 10, 390, 20), height_m=5),
        ),
    )
    result = tile_city(city, TilingConfig(tile_m=200, min_built_fraction=0.01, min_buildings=1))
    assert result.candidates == 2 and len(result.tiles) == 2
    left, right = result.tiles
    assert left.name == "t_r00_c00" and right.name == "t_r00_c01"
    assert left.extent_m == right.extent_m == (0, 0, 200, 200)
    area = {b.id: b.area_m2 for b in left.buildings}
    assert area == pytest.approx({"across": 50 * 50, "left": 2500})
    r_area = {b.id: b.area_m2 for b in right.buildings}
    assert r_area["across"] == pytest.approx(2500)
    # shifted into the tile's own frame
    assert min(b.footprint.bounds[0] for b in right.buildings) == pytest.approx(0)
    assert right.metadata["tile_offset_m"] == [200.0, 0.0]
    total = sum(b.area_m2 for t in result.tiles for b in t.buildings)
    assert total == pytest.approx(sum(b.area_m2 for b in city.buildings))


def test_sparse_tiles_are_dropped_and_counted():
    city = City(
        "s",
        (0, 0, 400, 200),
        (Building("a", box(10, 10, 110, 110), 10), Building("b", box(300, 10, 305, 15), 3)),
    )
    result = tile_city(city, TilingConfig(min_built_fraction=0.05, min_buildings=1))
    assert [t.name for t in result.tiles] == ["s_r00_c00"]
    assert result.dropped_sparse == 1 and "1 tiles kept of 2" in result.line("s")


def test_overlapping_tiles_with_a_stride():
    city = City(
        "o",
        (0, 0, 400, 400),
        tuple(Building(f"b{i}", box(20 * i, 20 * i, 20 * i + 15, 20 * i + 15), 10) for i in range(19)),
    )
    result = tile_city(city, TilingConfig(tile_m=200, stride_m=100, min_built_fraction=0.0, min_buildings=0))
    assert result.candidates == 9
    with pytest.raises(ValueError, match="tile_m"):
        TilingConfig(tile_m=-1)
