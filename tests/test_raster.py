import numpy as np
import pytest
from shapely.geometry import box

from uram_sim.city import Building, City, GridSpec
from uram_sim.city.cuboids import cuboid_city
from uram_sim.city.raster import rasterize_city


def test_aligned_box_fills_its_cells_exactly():
    city = City("one", (0, 0, 40, 40), (Building("a", box(8, 12, 20, 24), height_m=15),))
    r = rasterize_city(city, GridSpec(cell_m=4, shape=(10, 10)))
    expected = np.zeros((10, 10), bool)
    expected[3:6, 2:5] = True  # rows are y (south first), columns x
    assert (r.mask == expected).all()
    assert (r.height_m[expected] == 15).all() and (r.height_m[~expected] == 0).all()
    assert r.coverage.sum() * 16 == pytest.approx(12 * 12)


def test_edges_are_supersampled():
    # covers the left 3/4 of cell (0, 0) and half of cell (0, 1) along x
    city = City("edge", (0, 0, 8, 4), (Building("a", box(1, 0, 6, 4), height_m=7),))
    r = rasterize_city(city, GridSpec(cell_m=4, shape=(1, 2)), supersample=4)
    assert r.coverage[0, 0] == pytest.approx(0.75)
    assert r.coverage[0, 1] == pytest.approx(0.5)
    assert r.mask.tolist() == [[True, True]]
    coarse = rasterize_city(city, GridSpec(cell_m=4, shape=(1, 2)), supersample=1)
    assert coarse.coverage.tolist() == [[1.0, 0.0]]  # centre sampling alone misses the half cell


def test_grid_origin_and_the_tallest_building_wins(three_building_city):
    grid = GridSpec(origin_m=(-10, -10), cell_m=2, shape=(60, 70))
    r = rasterize_city(three_building_city, grid)
    built = sum(b.area_m2 for b in three_building_city.buildings)
    assert r.coverage.sum() * 4 == pytest.approx(built, rel=0.02)
    assert r.height_m.max() == 30
    # the courtyard is open
    x, y = grid.cell_centers()
    court = (np.abs(x - 25) < 5) & (np.abs(y - 62.5) < 3)
    assert not r.mask[court].any()
    # rasterising the cuboid boxes gives nearly the same mask
    boxes = rasterize_city(cuboid_city(three_building_city).boxes, grid)
    assert (boxes.mask == r.mask).mean() > 0.97


def test_gridspec_rejects_bad_values():
    with pytest.raises(ValueError, match="cell_m"):
        GridSpec(cell_m=0)
    with pytest.raises(ValueError, match="shape"):
        GridSpec(shape=(0, 5))
    for heights in ((), (40.0, 10.0), (10.0, 10.0), (10.0, float("nan"))):
        with pytest.raises(ValueError, match="layer_heights_m must be one or more finite altitudes in increasing"):
            GridSpec(layer_heights_m=heights)
    g = GridSpec.covering((0, 0, 200, 200), cell_m=4)
    assert g.shape == (50, 50) and g.extent_m == (0, 0, 200, 200)
