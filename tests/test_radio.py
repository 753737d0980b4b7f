"""Radio fields: the Sionna backend, the shard format, transmitters, scanner and rasteriser."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import load_script
from shapely.geometry import Point, box

from uram_sim.city import Building, City, GridSpec, ProceduralCityConfig, generate_city
from uram_sim.mapping.measurements import rasterize_measurements
from uram_sim.radio.field import (
    FieldFileError,
    RadioField,
    SceneFields,
    dequantize_gain_db,
    load_shard,
    normalize_gain_db,
    quantize_gain_db,
    save_shard,
    valid_cells,
)
from uram_sim.radio.llvm import LLVMNotFoundError, find_llvm
from uram_sim.radio.scanner import Measurements, ScannerConfig, SpectrumScanner, interpolate_field, sample_times
from uram_sim.radio.sionna_backend import RadioConfig, SionnaTracer, write_mitsuba_scene
from uram_sim.radio.transmitters import place_transmitters, transmitters_inside_buildings

LAMBDA_M = 299_792_458.0 / 2.4e9


@pytest.fixture(scope="module")
def tracer():
    return SionnaTracer(RadioConfig(samples_per_tx=2_000_000, runs=2))


def test_llvm_19_is_found_and_a_wrong_one_is_refused(monkeypatch):
    assert "19" in find_llvm()
    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM-15.so")
    with pytest.raises(LLVMNotFoundError, match=r"not libLLVM 19.*libllvm19"):
        find_llvm()


def test_free_space_on_line_of_sight_cells(tracer):
    city = City("open", (0, 0, 200, 200), ())
    grid = GridSpec(cell_m=4.0, shape=(50, 50), layer_heights_m=(10.0, 40.0))
    tx = np.array([100.0, 100.0, 25.0])
    result = tracer.trace(city, tx[None], grid, seed=1)
    x, y = grid.cell_centers()
    checked = 0
    for li, z in enumerate(grid.layer_heights_m):
        horiz = np.hypot(x - tx[0], y - tx[1])
        d = np.sqrt(horiz**2 + (z - tx[2]) ** 2)
        d_reflected = np.sqrt(horiz**2 + (z + tx[2]) ** 2)
        free_space = 20 * np.log10(LAMBDA_M / (4 * np.pi * d))
        # the ground reflection adds at most the free-space power of the reflected path
        ceiling = free_space + 10 * np.log10(1 + (d / d_reflected) ** 2)
        sel = (horiz > 30) & (horiz < 90)
        g = result.gain_db[0, li][sel]
        assert np.all(g >= free_space[sel] - 1.5)
        assert np.all(g <= ceiling[sel] + 1.5)
        checked += sel.sum()
    assert checked > 1000


def test_a_cell_behind_a_building_is_attenuated(tracer):
    wall = Building("wall", box(110, 30, 120, 90), height_m=45.0)
    city = City("shadow", (0, 0, 200, 200), (wall,))
    grid = GridSpec(cell_m=4.0, shape=(50, 50), layer_heights_m=(20.0,))
    result = tracer.trace(city, np.array([[60.0, 60.0, 5.0]]), grid, seed=2)
    g = result.gain_db[0, 0]
    behind = g[(60 // 4), (170 // 4)]  # 110 m east, behind the wall
    in_the_open = g[(170 // 4), (60 // 4)]  # 110 m north, line of sight
    assert np.isfinite(in_the_open)
    assert behind < in_the_open - 6


def test_the_same_seed_gives_the_same_field(tracer):
    import drjit as dr

    city = generate_city(ProceduralCityConfig(style="midrise", seed=4))
    grid = GridSpec(cell_m=8.0, shape=(25, 25), layer_heights_m=(20.0,))
    tx = np.array([[100.0, 100.0, 30.0]])
    small = replace(tracer.config, samples_per_tx=400_000)
    threads = dr.thread_count()
    one = SionnaTracer(small, threads=1)
    a = one.trace(city, tx, grid, seed=5)
    assert dr.thread_count() == threads and a.metadata["drjit_threads"] == 1
    assert np.array_equal(a.gain_db, one.trace(city, tx, grid, seed=5).gain_db)  # bit for bit on one thread
    # on every core the diffraction step orders its wedges as the threads finish: the same
    # seed then gives the same field in distribution, reflections and line of sight to 1e-5 dB
    b = SionnaTracer(small).trace(city, tx, grid, seed=5).gain_db
    c = one.trace(city, tx, grid, seed=6).gain_db
    assert (np.isfinite(a.gain_db) == np.isfinite(b)).mean() > 0.99
    both = np.isfinite(a.gain_db) & np.isfinite(b)
    same = np.median(np.abs(a.gain_db[both] - b[both]))
    assert same < 0.05
    both_c = np.isfinite(a.gain_db) & np.isfinite(c)
    assert np.median(np.abs(a.gain_db[both_c] - c[both_c])) > same
    with pytest.raises(ValueError, match="threads must be at least 1"):
        SionnaTracer(small, threads=0)


def test_bench_radio_times_and_scores_one_call_against_one_per_transmitter(tmp_path, capsys):
    import json

    from uram_sim.cli import main

    out = tmp_path / "radio.json"
    argv = ["bench", "radio", "--city", "procedural:residential:0", "--samples", "4e4", "--tx", "3"]
    assert main([*argv, "--json-out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert [r["tx_per_call"] for r in result["rows"]] == [3, 1]
    for r in result["rows"]:
        assert 0 < r["solver_seconds"] <= r["scene_seconds"] and r["rms_db_half_median"] > 0
        assert 0 <= r["no_ray_share"] < 1
    table = capsys.readouterr().out
    assert "| half-budget RMS dB (median) | no-ray cells % |" in table and "All 3 transmitters in one call" in table


def test_roof_pieces_are_brick_and_walls_concrete(tmp_path):
    city = City("one", (0, 0, 50, 50), (Building("a", box(10, 10, 30, 30), height_m=20.0),))
    xml = write_mitsuba_scene(city, tmp_path).read_text()
    assert 'value="meshes/b1_walls.ply"/><ref id="itu_concrete"' in xml
    assert 'value="meshes/b1_roof.ply"/><ref id="itu_brick"' in xml
    assert 'id="ground"' in xml and "itu_very_dry_ground" in xml
    import trimesh

    walls = trimesh.load(tmp_path / "meshes" / "b1_walls.ply", process=False)
    roof = trimesh.load(tmp_path / "meshes" / "b1_roof.ply", process=False)
    assert walls.bounds[1][2] == pytest.approx(19.7) and roof.bounds[0][2] == pytest.approx(19.7)
    assert walls.area + roof.area == pytest.approx(2 * 400 + 4 * 20 * 20, rel=1e-6)  # the closed box, cut
    for piece in (walls, roof):
        # faces share vertices (diffraction needs it): only the cut rim has edges with one face
        _, counts = np.unique(piece.edges_sorted, axis=0, return_counts=True)
        rim = piece.vertices[np.unique(piece.edges_sorted, axis=0)[counts == 1]]
        assert set(counts) == {1, 2} and np.allclose(rim[..., 2], 19.7)


def _scene_fields(n_tx=2):
    grid = GridSpec(cell_m=10.0, shape=(5, 6), layer_heights_m=(10.0, 20.0))
    rng = np.random.default_rng(0)
    gain = rng.uniform(-140, -40, size=(n_tx, 2, 5, 6)).astype(np.float32)
    gain[0, 0, 0, 0] = -np.inf
    return SceneFields(
        "s000",
        grid,
        gain,
        rng.uniform(0, 50, size=(n_tx, 3)),
        ("street", "rooftop")[:n_tx],
        {"rms_db_half": [1.0] * n_tx},
        {"radio": {"tx_power_dbm": 0.0}},
    )


def test_shard_round_trip_and_quantisation(tmp_path):
    fields = _scene_fields()
    sha = save_shard(fields, tmp_path / "s.npz")
    loaded = load_shard(tmp_path / "s.npz", sha)
    assert loaded.scene_id == "s000" and loaded.grid == fields.grid and loaded.tx_kinds == fields.tx_kinds
    finite = np.isfinite(fields.gain_db)
    assert np.array_equal(np.isfinite(loaded.gain_db), finite)
    assert np.abs(loaded.gain_db[finite] - fields.gain_db[finite]).max() <= 0.005 + 1e-6
    assert np.array_equal(dequantize_gain_db(quantize_gain_db(loaded.gain_db)), loaded.gain_db)
    f = loaded.field(1)
    assert isinstance(f, RadioField) and f.metadata["tx_kind"] == "rooftop"
    with pytest.raises(IndexError, match="2 transmitters"):
        loaded.field(2)


def test_a_truncated_or_tampered_shard_is_detected(tmp_path):
    path = tmp_path / "s.npz"
    sha = save_shard(_scene_fields(), path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(FieldFileError, match="checksum mismatch"):
        load_shard(path, sha)
    path.write_bytes(bytes(data[: len(data) // 3]))
    with pytest.raises(FieldFileError, match=r"corrupt radio shard|checksum"):
        load_shard(path)
    with pytest.raises(FieldFileError, match="no such radio shard"):
        load_shard(tmp_path / "missing.npz")


def test_normalised_view_and_valid_cells():
    g = np.array([0.0, -75.0, -150.0, -200.0, -np.inf])
    assert normalize_gain_db(g).tolist() == [1.0, 0.5, 0.0, 0.0, 0.0]  # 1 = no loss, 0 = 150 dB or no ray
    city = City("v", (0, 0, 40, 40), (Building("a", box(0, 0, 20, 20), height_m=25.0),))
    valid = valid_cells(city, GridSpec(cell_m=10.0, shape=(4, 4), layer_heights_m=(10.0, 30.0)))
    assert not valid[0, :2, :2].any() and valid[0, 2:, :].all()
    assert valid[1].all()  # 30 m is above the 25 m roof
    raised = City("r", (0, 0, 40, 40), (Building("b", box(0, 0, 20, 20), height_m=35.0, min_height_m=20.0),))
    valid = valid_cells(raised, GridSpec(cell_m=10.0, shape=(4, 4), layer_heights_m=(10.0, 30.0)))
    assert valid[0].all()  # the air under a raised building (a bridge, an overhang) is open
    assert not valid[1, :2, :2].any() and valid[1, 2:, :].all()


def test_transmitters_are_reproducible_extendable_and_outside_buildings():
    city = generate_city(ProceduralCityConfig(style="downtown", seed=2))
    layers = (10.0, 20.0, 30.0, 40.0)
    a = place_transmitters(city, 11, layers)
    assert a == place_transmitters(city, 11, layers)
    assert a != place_transmitters(city, 12, layers)
    assert len(a) == 25 and [t.kind for t in a[:5]] == ["street", "rooftop", "street", "rooftop", "street"]
    from shapely.geometry import Point

    for t in a:
        x, y, z = t.position_m
        assert all(abs(z - h) >= 1.0 for h in layers)
        inside = [b for b in city.buildings if b.footprint.contains(Point(x, y))]
        if t.kind == "street":
            assert not inside and 2 <= z <= 6
            assert min(b.footprint.distance(Point(x, y)) for b in city.buildings) >= 3 - 1e-6
        else:
            assert len(inside) == 1 and 3 <= z - inside[0].height_m <= 5
    assert transmitters_inside_buildings(city, [t.position_m for t in a]) == {}


def test_no_transmitter_lands_where_a_cuboid_box_reaches_past_its_footprint():
    # an L-shaped block whose one box fills the notch (its IoU target is met with one box):
    # the radio mesh and the physics have a solid there, so no transmitter may stand in it
    from shapely.geometry import Polygon

    from uram_sim.city.cuboids import cuboid_city

    ell = Polygon([(60, 60), (140, 60), (140, 120), (120, 120), (120, 140), (60, 140)])  # 80 × 80, a 20 × 20 notch
    city = City("ell", (0, 0, 200, 200), (Building("ell", ell, height_m=20.0),))
    notch = cuboid_city(city).plan_by_building()["ell"].difference(ell)
    assert notch.area > 300  # its one box (IoU 0.94) covers the notch
    for seed in range(20):
        txs = place_transmitters(city, seed, (10.0, 30.0))
        assert transmitters_inside_buildings(city, [t.position_m for t in txs]) == {}
        assert not any(notch.buffer(2.9).contains(Point(*t.position_m[:2])) for t in txs if t.kind == "street")


def _ramp_field():
    grid = GridSpec(cell_m=10.0, shape=(6, 8), layer_heights_m=(10.0, 20.0, 30.0))
    x, y = grid.cell_centers()
    gain = np.stack([-60 - 0.3 * x - 0.1 * y - 0.5 * z for z in grid.layer_heights_m]).astype(np.float32)
    return RadioField(gain, grid, (0.0, 0.0, 5.0), {"radio": {"tx_power_dbm": 10.0}})


def test_scanner_values_along_a_straight_path_equal_the_interpolated_field():
    field = _ramp_field()
    scanner = SpectrumScanner(field, ScannerConfig(rate_hz=10, noise_std_db=0, quantization_db=0, sensitivity_dbm=-300))
    t = np.linspace(0, 5, 251)
    path = np.column_stack([10 + 10 * t, 15 + 5 * t, 12 + 2 * t])  # straight, 10 m/s east, climbing
    m = scanner.sample(t, path)
    assert len(m) == 51 and np.allclose(np.diff(m.t_s), 0.1)
    expected = -60 - 0.3 * m.position_m[:, 0] - 0.1 * m.position_m[:, 1] - 0.5 * m.position_m[:, 2]
    assert np.allclose(m.gain_db, expected, atol=1e-9)  # trilinear is exact on a linear field
    assert np.allclose(m.power_dbm, m.gain_db + 10.0)
    # at a cell centre on a layer it is the cell's value
    x, y = field.grid.cell_centers()
    assert interpolate_field(field, np.array([[x[2, 3], y[2, 3], 20.0]]))[0] == pytest.approx(field.gain_db[1, 2, 3])


def test_scanner_noise_quantisation_and_floor():
    field = _ramp_field()
    rng = np.random.default_rng(3)
    noisy = SpectrumScanner(field, ScannerConfig(noise_std_db=2.0, quantization_db=0, sensitivity_dbm=-300), rng=rng)
    t = np.linspace(0, 200, 2001)
    path = np.column_stack([40 + 0 * t, 30 + 0 * t, 20 + 0 * t])
    m = noisy.sample(t, path)
    residual = m.gain_db - noisy.true_gain_db(m.position_m)
    assert residual.std() == pytest.approx(2.0, rel=0.1) and abs(residual.mean()) < 0.2
    quant = SpectrumScanner(field, ScannerConfig(noise_std_db=0, quantization_db=1.0, sensitivity_dbm=-70))
    q = quant.sample(t[:20], path[:20])
    assert np.allclose(q.power_dbm, np.round(q.power_dbm))
    assert q.below_floor.all() and (q.power_dbm == -70).all()  # the −75 dBm readings are censored


def test_consecutive_segments_never_sample_the_same_instant():
    assert sample_times(0.0, 1.0, 10).tolist() == pytest.approx([0.1 * k for k in range(10)])
    assert sample_times(1.0, 1.25, 10).tolist() == pytest.approx([1.0, 1.1, 1.2])


def test_rasteriser_means_and_counts():
    grid = GridSpec(cell_m=10.0, shape=(2, 2), layer_heights_m=(10.0, 20.0))
    pos = np.array([[5, 5, 10.0], [6, 6, 11.0], [15, 5, 19.0], [15, 15, 40.0], [-5, 5, 10.0]])
    gain = np.array([-50.0, -60.0, -70.0, -80.0, -90.0])
    m = Measurements(np.arange(5.0), pos, gain, gain, np.zeros(5, bool))
    obs = rasterize_measurements(m, grid)
    assert obs.count[0, 0, 0] == 2 and obs.mean_db[0, 0, 0] == pytest.approx(-55.0)
    assert obs.count[1, 0, 1] == 1 and obs.mean_db[1, 0, 1] == pytest.approx(-70.0)
    assert obs.count.sum() == 3  # 40 m is no layer's, x = −5 is off the grid
    assert np.isnan(obs.mean_db[~obs.observed]).all()


def test_scattering_coefficient_reaches_the_materials(tmp_path):
    city = City("one", (0, 0, 50, 50), (Building("a", box(10, 10, 30, 30), height_m=20.0),))
    tracer = SionnaTracer(RadioConfig(scattering_coefficient=0.3, diffuse_reflection=True))
    scene = tracer._load(city, tmp_path)
    assert {k: float(np.asarray(m.scattering_coefficient).ravel()[0]) for k, m in scene.radio_materials.items()} == {
        "itu_concrete": pytest.approx(0.3),
        "itu_brick": pytest.approx(0.3),
        "itu_very_dry_ground": pytest.approx(0.3),
    }


def test_truth_noise_script_compares_two_traces_in_the_benchmarks_unit():
    module = load_script("truth_noise_floor")
    stored = np.full((4, 5, 5), -90.0)
    valid = np.ones(stored.shape, bool)
    valid[:, 0, 0] = False
    assert module.compare(stored, stored.copy(), valid)["rmse_pair"] == 0.0
    again = stored.copy()
    again[0, 1, 1] = -np.inf  # a flip: no ray in one trace, which counts at the 150 dB clip
    again[0, 0, 0] = -np.inf  # outside the valid cells: ignored
    again[1, 2, 2] = -87.0  # 3 dB on a cell both reach
    got = module.compare(stored, again, valid)
    n = valid.sum()
    assert got["valid_cells"] == n and got["flip_share"] == pytest.approx(1 / n)
    sq = (60 / 150) ** 2 + (3 / 150) ** 2
    assert got["rmse_pair"] == pytest.approx(np.sqrt(sq / n)) and got["sigma"] == pytest.approx(
        got["rmse_pair"] / np.sqrt(2)
    )
    assert got["flip_sq_share"] == pytest.approx((60 / 150) ** 2 / sq)
    assert got["sigma_db_reached"] == pytest.approx(np.sqrt(9 / (n - 1)) / np.sqrt(2))


def test_truth_noise_script_takes_each_fields_noise_out_of_a_benchmark_rmse(tmp_path):
    module = load_script("truth_noise_floor")
    rows = tmp_path / "rows.csv"
    rows.write_text(
        "map,mask,amount,geometry_visible,reconstructor,rmse\n"
        "3,iid,0.02,1.0,gp,0.05\n7,iid,0.02,1.0,gp,0.10\n9,iid,0.02,1.0,gp,0.50\n"
    )
    lines = module.noise_removed(str(rows), {3: 0.03, 7: 0.06})  # field 9 was not traced
    assert lines[-1] == "| iid | 0.02 | 100% | gp | 2 | 0.0750 | 0.0600 |"  # √(0.05² − 0.03²) = 0.04, 0.08
    # The second trace scored as a reconstructor, against the GP on the same two fields.
    lines = module.noise_removed(str(rows), {3: 0.03, 7: 0.06}, {3: 0.03 * 2**0.5, 7: 0.06 * 2**0.5})
    tracer = (0.03 + 0.06) / 2 * 2**0.5
    assert lines[-1] == f"| iid | 0.02 | 2 | 0.0750 | 0.0450 | {tracer:.4f} | {tracer / 0.075:.2f} |"
    with pytest.raises(ValueError, match="scores none of the traced fields"):
        module.noise_removed(str(rows), {1: 0.01})
