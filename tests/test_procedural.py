import numpy as np
import pytest

from uram_sim.city import DISTRICT_STYLES, ProceduralCityConfig, generate_city
from uram_sim.city.cityfile import city_to_json
from uram_sim.city.procedural import STYLE_NAMES


def test_same_seed_same_bytes_other_seed_differs():
    a = city_to_json(generate_city(ProceduralCityConfig(style="downtown", seed=3)))
    b = city_to_json(generate_city(ProceduralCityConfig(style="downtown", seed=3)))
    c = city_to_json(generate_city(ProceduralCityConfig(style="downtown", seed=4)))
    assert a == b
    assert a != c


@pytest.mark.parametrize("style", STYLE_NAMES)
def test_every_style_gives_valid_buildings_inside_the_scene(style):
    city = generate_city(ProceduralCityConfig(style=style, seed=1))
    city.validate()
    assert len(city.buildings) >= 5
    for b in city.buildings:
        x0, y0, x1, y1 = b.footprint.bounds
        assert x0 >= -1e-6 and y0 >= -1e-6 and x1 <= 200 + 1e-6 and y1 <= 200 + 1e-6
    # footprints do not overlap each other
    total = sum(b.area_m2 for b in city.buildings)
    from shapely import union_all

    assert union_all([b.footprint for b in city.buildings]).area == pytest.approx(total, rel=1e-6)


def test_styles_differ_the_way_their_names_say():
    def stats(style):
        cities = [generate_city(ProceduralCityConfig(style=style, seed=s)) for s in range(4)]
        heights = [b.height_m for c in cities for b in c.buildings]
        built = np.mean([sum(b.area_m2 for b in c.buildings) / c.area_m2 for c in cities])
        count = np.mean([len(c.buildings) for c in cities])
        return np.median(heights), built, count

    downtown, residential, industrial = stats("downtown"), stats("residential"), stats("industrial")
    assert downtown[0] > 2 * residential[0]  # taller
    assert downtown[1] > residential[1]  # denser
    assert residential[2] > 3 * industrial[2]  # many small houses against few big halls
    for style in DISTRICT_STYLES.values():
        assert style.height_range_m[0] < style.height_median_m < style.height_range_m[1]


def test_shapes_include_l_u_and_courtyards():
    cities = [generate_city(ProceduralCityConfig(style="downtown", seed=s)) for s in range(3)]
    corners = [len(b.footprint.exterior.coords) - 1 for c in cities for b in c.buildings]
    holes = sum(len(b.footprint.interiors) for c in cities for b in c.buildings)
    assert holes > 0  # perimeter blocks with courtyards
    assert max(corners) >= 8  # U shapes
    assert any(n == 6 for n in corners)  # L shapes


def test_config_errors_name_the_value():
    with pytest.raises(ValueError, match="unknown district style 'suburb'"):
        ProceduralCityConfig(style="suburb")
    with pytest.raises(ValueError, match="block_size_m"):
        ProceduralCityConfig(block_size_m=(80, 40))
    with pytest.raises(ValueError, match="size_m"):
        ProceduralCityConfig(size_m=(0, 200))


def test_rotation_and_size_are_respected():
    city = generate_city(ProceduralCityConfig(style="midrise", seed=2, size_m=(300, 150), rotation_deg=0))
    assert city.extent_m == (0, 0, 300, 150)
    assert city.metadata["config"]["rotation_deg"] == 0
    # with an unrotated grid most building edges are axis aligned
    edges = []
    for b in city.buildings:
        xy = np.asarray(b.footprint.exterior.coords)
        d = np.diff(xy, axis=0)
        edges.extend(np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 90)
    edges = np.minimum(np.asarray(edges), 90 - np.asarray(edges))
    assert np.median(edges) < 5
