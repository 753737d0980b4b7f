import pytest

from uram_sim.city import load_city
from uram_sim.cli import main


def test_generate_show_stats_mesh(tmp_path, capsys):
    out = tmp_path / "city.json"
    assert main(["city", "generate", "--style", "downtown", "--seed", "3", "--out", str(out)]) == 0
    first = out.read_bytes()
    assert main(["city", "generate", "--style", "downtown", "--seed", "3", "--out", str(out)]) == 0
    assert out.read_bytes() == first
    assert "buildings on 200 m × 200 m" in capsys.readouterr().out
    png = tmp_path / "city.png"
    assert main(["city", "show", str(out), "--png", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = tmp_path / "stats.md"
    assert (
        main(["city", "stats", str(out), "procedural:residential", "--seeds", "2", "--markdown", str(md)])
        == 0
    )
    text = capsys.readouterr().out
    assert "| source | tiles |" in text and "procedural:residential (seeds 0-1)" in text
    assert md.read_text().startswith("| source")
    assert main(["city", "mesh", str(out), "--out", str(tmp_path / "city.glb"), "--format", "glb"]) == 0
    assert (tmp_path / "city.glb").stat().st_size > 1000


def test_import_osm_writes_city_tiles_and_summary(tmp_path, helsinki_pbf, capsys):
    assert main(["city", "import", str(helsinki_pbf), "--out-dir", str(tmp_path)]) == 0
    city = load_city(tmp_path / "Helsinki.json")
    tiles = sorted((tmp_path / "tiles").glob("*.json"))
    assert len(city.buildings) > 400 and len(tiles) >= 20
    assert load_city(tiles[0]).extent_m == (0, 0, 200, 200)
    summary = (tmp_path / "summary.md").read_text()
    assert "building ways: 433" in summary and "OpenStreetMap contributors" in summary


def test_demo_writes_its_png(tmp_path, capsys):
    assert main(["demo", "--out-dir", str(tmp_path)]) == 0
    assert (tmp_path / "city.png").stat().st_size > 10_000
    assert load_city(tmp_path / "city.json").buildings


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["city", "show", "nowhere.json", "--png", "x.png"], "no such city file"),
        (["city", "show", "city.xyz", "--png", "x.png"], "unknown city source"),
        (["city", "import", "sionna:atlantis", "--out-dir", "x"], "no scene 'atlantis'"),
        (["city", "stats", "procedural:suburb:1"], "unknown procedural style 'suburb'"),
        (["city", "stats", "procedural:midrise:x"], "seed must be an integer"),
    ],
)
def test_bad_input_is_a_clear_error_and_exit_2(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_bad_arguments_exit_non_zero(capsys):
    with pytest.raises(SystemExit) as err:
        main(["city", "generate", "--style", "suburb", "--out", "x.json"])
    assert err.value.code == 2
    with pytest.raises(SystemExit) as err:
        main(["city", "import", "x.osm", "--out-dir", "d", "--tile-m", "-5"])
    assert err.value.code == 2
