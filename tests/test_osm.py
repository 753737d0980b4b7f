import bz2

import osmium
import pyproj
import pytest

from uram_sim.city import CityError
from uram_sim.city.osm import OsmImportConfig, building_heights, import_osm, parse_length_m, parse_levels

LAT0, LON0 = 48.137, 11.575
D = 1e-4  # ~11 m in latitude, ~7.4 m in longitude


def _square(node_id: int, i: int, j: int) -> tuple[list[str], list[int]]:
    """Four nodes of a D×D square at grid position (i, j) and the closed ring of their ids."""
    lat, lon = LAT0 + 2 * D * i, LON0 + 2 * D * j
    corners = [(lat, lon), (lat, lon + D), (lat + D, lon + D), (lat + D, lon)]
    nodes = [f'<node id="{node_id + k}" version="1" lat="{a:.7f}" lon="{b:.7f}"/>' for k, (a, b) in enumerate(corners)]
    return nodes, [node_id + k for k in range(4)] + [node_id]


def _way(way_id: int, refs: list[int], tags: dict[str, str]) -> str:
    nd = "".join(f'<nd ref="{r}"/>' for r in refs)
    tg = "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items())
    return f'<way id="{way_id}" version="1">{nd}{tg}</way>'


def small_osm_xml() -> str:
    nodes, ways = [], []
    cases = {
        1: {"building": "yes", "height": "12 m"},
        2: {"building": "house", "height": "40 ft"},
        3: {"building": "yes", "height": "12,5"},
        4: {"building": "yes", "building:levels": "3", "roof:levels": "1"},
        5: {"building": "yes"},
        6: {"building": "yes", "height": "10", "min_height": "4"},
        7: {"building": "yes", "height": "12'6&quot;"},
        8: {"building": "no", "height": "99"},
    }
    for k, tags in cases.items():
        n, refs = _square(100 * k, 0, k)
        nodes += n
        ways.append(_way(k, refs, tags))
    n, refs = _square(1000, 1, 0)
    nodes += n
    ways.append(_way(20, [*refs[:-1], 999999], {"building": "yes"}))  # incomplete: a missing node
    n, refs = _square(1100, 1, 1)
    nodes += n
    ways.append(_way(21, refs[:-1], {"building": "yes"}))  # not closed
    # a multipolygon relation with a courtyard: outer 3D×3D, inner D×D
    lat, lon = LAT0 + 4 * D, LON0
    outer = [(lat, lon), (lat, lon + 3 * D), (lat + 3 * D, lon + 3 * D), (lat + 3 * D, lon)]
    inner = [(lat + D, lon + D), (lat + D, lon + 2 * D), (lat + 2 * D, lon + 2 * D), (lat + 2 * D, lon + D)]
    for base, ring in ((2000, outer), (2100, inner)):
        nodes += [f'<node id="{base + k}" version="1" lat="{a:.7f}" lon="{b:.7f}"/>' for k, (a, b) in enumerate(ring)]
    ways.append(_way(30, [2000, 2001, 2002, 2003, 2000], {}))
    ways.append(_way(31, [2100, 2101, 2102, 2103, 2100], {}))
    relation = (
        '<relation id="40" version="1"><member type="way" ref="30" role="outer"/>'
        '<member type="way" ref="31" role="inner"/><tag k="type" v="multipolygon"/>'
        '<tag k="building" v="yes"/><tag k="height" v="20"/></relation>'
    )
    return "<?xml version='1.0' encoding='UTF-8'?>\n<osm version=\"0.6\">" + "".join(nodes + ways) + relation + "</osm>"


@pytest.fixture
def small_osm(tmp_path):
    path = tmp_path / "small.osm"
    path.write_text(small_osm_xml())
    return path


def _check_small(city, summary):
    by_id = {b.id: b for b in city.buildings}
    assert summary.building_ways == 9 and summary.building_relations == 1
    assert summary.skipped_incomplete_ways == 1 and summary.skipped_unclosed_ways == 1
    assert summary.imported_ways == 7 and summary.imported_relations == 1
    assert set(by_id) == {"w1", "w2", "w3", "w4", "w5", "w6", "w7", "r40"}
    assert by_id["w1"].height_m == 12.0
    assert by_id["w2"].height_m == pytest.approx(40 * 0.3048)
    assert by_id["w3"].height_m == 12.5
    assert by_id["w4"].height_m == 12.0  # (3 levels + 1 roof level) × 3 m
    assert by_id["w5"].height_m == OsmImportConfig().default_height_m
    assert (by_id["w6"].min_height_m, by_id["w6"].height_m) == (4.0, 10.0)
    assert by_id["w7"].height_m == pytest.approx(12.5 * 0.3048)
    assert summary.height_from == {"height": 6, "levels": 1, "default": 1}
    courtyard = by_id["r40"].footprint
    assert len(courtyard.interiors) == 1
    # projection to metres: compare with the geodesic area on the WGS84 ellipsoid
    lat, lon = LAT0 + 4 * D, LON0
    geod = pyproj.Geod(ellps="WGS84")
    outer_area = abs(
        geod.polygon_area_perimeter([lon, lon + 3 * D, lon + 3 * D, lon], [lat, lat, lat + 3 * D, lat + 3 * D])[0]
    )
    inner_area = outer_area / 9
    assert courtyard.area == pytest.approx(outer_area - inner_area, rel=2e-3)
    # origin at the south-west corner of the buildings' extent
    assert min(b.footprint.bounds[0] for b in city.buildings) == pytest.approx(0, abs=1e-3)
    assert min(b.footprint.bounds[1] for b in city.buildings) == pytest.approx(0, abs=1e-3)
    assert "OpenStreetMap" in city.attribution


def test_small_osm_xml(small_osm):
    _check_small(*import_osm(small_osm))


def test_small_osm_bz2(small_osm, tmp_path):
    path = tmp_path / "small.osm.bz2"
    path.write_bytes(bz2.compress(small_osm.read_bytes()))
    _check_small(*import_osm(path))


def test_small_osm_pbf(small_osm, tmp_path):
    path = tmp_path / "small.osm.pbf"
    with osmium.SimpleWriter(str(path)) as writer:
        for obj in osmium.FileProcessor(str(small_osm)):
            writer.add(obj)
    _check_small(*import_osm(path))


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(CityError, match="no such OSM file"):
        import_osm(tmp_path / "nope.osm")
    other = tmp_path / "city.txt"
    other.write_text("x")
    with pytest.raises(CityError, match="not an OSM file"):
        import_osm(other)
    broken = tmp_path / "broken.osm"
    broken.write_text("<osm><node id=")
    with pytest.raises(CityError, match=r"broken\.osm"):
        import_osm(broken)


@pytest.mark.parametrize(
    ("text", "metres"),
    [
        ("12", 12.0),
        ("12.5 m", 12.5),
        ("12,5", 12.5),
        ("7m", 7.0),
        ("40 ft", 12.192),
        ("40'", 12.192),
        ("10'6\"", 3.2004),
        ("tall", None),
        ("", None),
        (None, None),
    ],
)
def test_parse_length(text, metres):
    value = parse_length_m(text)
    assert value == pytest.approx(metres) if metres is not None else value is None


def test_parse_levels_and_fallbacks():
    assert parse_levels("3;4") == 4 and parse_levels("2.5") == 2.5 and parse_levels("many") is None
    cfg = OsmImportConfig()
    assert building_heights({"height": "bogus", "building:levels": "2"}, cfg) == (6.0, 0.0, "levels")
    assert building_heights({"building:min_level": "1", "height": "9"}, cfg) == (9.0, 3.0, "height")
    assert building_heights({"min_height": "12", "height": "9"}, cfg) == (9.0, 0.0, "height")


def _independent_counts(path):
    """Count building ways, building relations and height tags straight from the file."""
    ways, relations, heights = 0, 0, {}
    for obj in osmium.FileProcessor(str(path)):
        if obj.is_way() and obj.tags.get("building", "no") != "no":
            ways += 1
            if "height" in obj.tags:
                heights[f"w{obj.id}"] = obj.tags["height"]
        elif obj.is_relation() and obj.tags.get("type") == "multipolygon" and obj.tags.get("building", "no") != "no":
            relations += 1
    return ways, relations, heights


def test_real_helsinki_extract_matches_the_file(helsinki_pbf):
    city, summary = import_osm(helsinki_pbf)
    ways, relations, heights = _independent_counts(helsinki_pbf)
    assert (summary.building_ways, summary.building_relations) == (ways, relations) == (433, 67)
    assert (
        summary.imported_ways
        + summary.skipped_incomplete_ways
        + summary.skipped_unclosed_ways
        + summary.ways_drawn_by_relations
        == ways
    )
    assert summary.skipped_incomplete_ways == 48  # the extract is cut at its edges
    assert summary.imported_relations + summary.skipped_incomplete_relations == relations
    by_id = {b.id: b for b in city.buildings}
    checked = 0
    for osm_id, text in heights.items():
        if osm_id in by_id:
            assert by_id[osm_id].height_m == pytest.approx(parse_length_m(text))
            checked += 1
    assert checked >= 15
    assert [b.height_m for b in city.buildings if b.tags.get("height") == "12.13 m"] == [12.13]
    assert summary.buildings == len(city.buildings) > 400
    w, h = city.size_m
    assert 950 < w < 1050 and 1600 < h < 1700  # the extract is about 1.0 km × 1.65 km


def test_a_self_crossing_building_way_is_repaired_and_counted(tmp_path):
    # a square and a bow-tie (its ring crosses itself): osmium assembles no area for the latter
    nodes, refs = _square(100, 0, 0)
    lat, lon = LAT0, LON0 + 4 * D
    tie = [(lat, lon), (lat + D, lon + D), (lat, lon + D), (lat + D, lon)]
    nodes += [f'<node id="{200 + k}" version="1" lat="{a:.7f}" lon="{b:.7f}"/>' for k, (a, b) in enumerate(tie)]
    ways = [_way(100, refs, {"building": "yes"}), _way(200, [200, 201, 202, 203, 200], {"building": "yes"})]
    path = tmp_path / "bowtie.osm"
    path.write_text("<?xml version='1.0' encoding='UTF-8'?>\n<osm version=\"0.6\">" + "".join(nodes + ways) + "</osm>")
    city, summary = import_osm(path)
    assert summary.building_ways == 2 and summary.imported_ways == 2 and summary.repaired_invalid == 1
    assert {b.id.split("#")[0] for b in city.buildings} == {"w100", "w200"}
    assert all(b.footprint.is_valid and b.footprint.area > 1 for b in city.buildings)


def test_an_import_whose_every_footprint_is_too_small_says_so(small_osm):
    with pytest.raises(CityError, match=r"every footprint of its 8 building areas was dropped.*min_area_m2=1000"):
        import_osm(small_osm, OsmImportConfig(min_area_m2=1000.0))
