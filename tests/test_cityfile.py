import json

import pytest
from shapely.geometry import box

from uram_sim.city import Building, City, CityError, load_city, save_city
from uram_sim.city.cityfile import city_to_dict, city_to_json


def test_round_trip_keeps_geometry_heights_and_tags(tmp_path, three_building_city):
    path = save_city(three_building_city, tmp_path / "c.json")
    loaded = load_city(path)
    assert loaded.name == "three" and loaded.extent_m == (0, 0, 100, 80)
    for a, b in zip(three_building_city.buildings, loaded.buildings, strict=True):
        assert a.id == b.id and a.height_m == b.height_m and a.min_height_m == b.min_height_m
        assert a.footprint.symmetric_difference(b.footprint).area < 1e-6
        assert dict(a.tags) == dict(b.tags)
    assert len(loaded.buildings[2].footprint.interiors) == 1
    # writing what was read gives the same bytes
    assert city_to_json(loaded) == path.read_text()


def _write(tmp_path, doc):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return p


def test_corrupt_file_is_a_clear_error(tmp_path, three_building_city):
    text = city_to_json(three_building_city)
    p = _write(tmp_path, text[: len(text) // 2])
    with pytest.raises(CityError, match="corrupt city file"):
        load_city(p)
    with pytest.raises(CityError, match="no such city file"):
        load_city(tmp_path / "missing.json")
    with pytest.raises(CityError, match="not a uram-sim city file"):
        load_city(_write(tmp_path, {"hello": 1}))


def test_other_version_is_refused(tmp_path, three_building_city):
    doc = city_to_dict(three_building_city)
    doc["version"] = 99
    with pytest.raises(CityError, match="version 99 is not supported"):
        load_city(_write(tmp_path, doc))


def test_self_intersecting_footprint_names_the_building(tmp_path, three_building_city):
    doc = city_to_dict(three_building_city)
    doc["buildings"][1]["footprint"] = [[0, 0], [10, 10], [10, 0], [0, 10]]  # a bow tie
    with pytest.raises(CityError, match=r"building 'b'.*Self-intersection"):
        load_city(_write(tmp_path, doc))


def test_empty_footprint_names_the_building(tmp_path, three_building_city):
    doc = city_to_dict(three_building_city)
    doc["buildings"][0]["footprint"] = [[0, 0], [1, 1]]
    with pytest.raises(CityError, match=r"building 'a'.*empty footprint"):
        load_city(_write(tmp_path, doc))
    doc["buildings"][0]["footprint"] = [[0, 0], [1, 1], [2, 2]]  # three collinear corners
    with pytest.raises(CityError, match=r"building 'a'"):
        load_city(_write(tmp_path, doc))
    doc = city_to_dict(three_building_city)
    doc["buildings"][0]["holes"] = [[[1, 1], [2, 2]]]
    with pytest.raises(CityError, match=r"building 'a': hole 0 has 2 corners; a hole needs at least three"):
        load_city(_write(tmp_path, doc))


def test_bad_heights_and_duplicate_ids_are_refused(tmp_path, three_building_city):
    doc = city_to_dict(three_building_city)
    doc["buildings"][0]["height_m"] = 0.0
    with pytest.raises(CityError, match=r"building 'a'.*not above min_height_m"):
        load_city(_write(tmp_path, doc))
    city = City("dup", (0, 0, 10, 10), (Building("x", box(0, 0, 1, 1), 3.0), Building("x", box(2, 2, 3, 3), 3.0)))
    with pytest.raises(CityError, match="appears twice"):
        save_city(city, tmp_path / "dup.json")
    assert not (tmp_path / "dup.json").exists()


def test_failed_save_keeps_the_old_file(tmp_path, three_building_city):
    path = save_city(three_building_city, tmp_path / "c.json")
    before = path.read_bytes()
    bad = three_building_city.with_buildings([*three_building_city.buildings, three_building_city.buildings[0]])
    with pytest.raises(CityError):
        save_city(bad, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["c.json"]  # no temporary file left behind
