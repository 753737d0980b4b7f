"""The measurement scripts behind the cards run end to end on the fixture dataset.

Each runs its ``main`` as its command line would, on the smallest inputs that exercise every
step, and its outputs are read back; the figures themselves come from the full runs each
script's docstring gives.
"""

from __future__ import annotations

import csv
import sys

import numpy as np
import pytest
import torch
from conftest import load_script


@pytest.fixture
def run_script(monkeypatch):
    threads = torch.get_num_threads()

    def run(name: str, *argv: str) -> None:
        monkeypatch.setattr(sys, "argv", [f"{name}.py", *argv])
        load_script(name).main()

    yield run
    torch.set_num_threads(threads)  # a script may set its own


def _rows(path):
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_gp_hyperprior_script_fits_maps_and_writes_the_prior_they_imply(tmp_path, run_script):
    run_script("gp_hyperprior", "--dataset", "fixture", "--maps", "2", "--steps", "5", "--out-dir", str(tmp_path))
    fits = _rows(tmp_path / "fits.csv")
    assert len(fits) == 2 and all(float(r["lengthscale_x_m"]) > 0 and float(r["noise"]) > 0 for r in fits)
    summary = (tmp_path / "summary.md").read_text()
    assert "on `fixture` (2 training maps" in summary and "GPHyperprior(" in summary


def test_free_space_prior_script_locates_the_transmitter_from_samples(tmp_path, run_script):
    out = tmp_path / "free-space.md"
    run_script("recon_free_space_prior", "--dataset", "fixture", "--fields", "1", "--keep", "0.05", "--out", str(out))
    text = out.read_text()
    assert text.startswith("# Free-space prior on 1 fixture evaluation fields")
    assert "| 5 % |" in text and "nan" not in text


def test_uncertainty_vs_samples_script_follows_each_reconstructor_along_a_flight(tmp_path, run_script):
    argv = ("--dataset", "fixture", "--fields", "1", "--reconstructors", "gp_dkl,idw", "--out-dir", str(tmp_path))
    run_script("recon_uncertainty_vs_samples", *argv)
    rows = _rows(tmp_path / "rows.csv")
    assert {r["reconstructor"] for r in rows} == {"gp_dkl", "idw"}
    for name in ("gp_dkl", "idw"):
        counts = [int(r["n"]) for r in rows if r["reconstructor"] == name]
        assert counts == sorted(counts) and counts[0] == 1 and len(counts) >= 3
    assert "gp_dkl" in (tmp_path / "summary.md").read_text()


@pytest.fixture(scope="module")
def fixture_unet(tmp_path_factory):
    """A one-epoch UNet for the fixture's 2 layers (the shipped one reads uram-150's 4)."""
    from uram_sim.recon.train import TrainConfig, train_bayes_unet
    from uram_sim.recon.unet import UNetConfig

    out = tmp_path_factory.mktemp("unet")
    cfg = TrainConfig(dataset="fixture", out_dir=str(out), epochs=1, batch_size=4, unet=UNetConfig(layers=2, width=8))
    train_bayes_unet(cfg, progress=False)
    return out / "model.pt"


def test_residual_kriging_script_conditions_the_unets_belief_on_its_samples(fixture_unet, run_script, capsys):
    run_script("recon_residual_kriging", "--dataset", "fixture", "--fields", "1", "--gp", "--unet", str(fixture_unet))
    table = capsys.readouterr().out
    for variant in ("| unet |", "| gp |", "UNet + GP fitted to its residuals", "a=2 l=32 m"):
        assert table.count(variant) == 2, variant  # once per mask: i.i.d. and flight
    assert "nan" not in table


def test_test_time_symmetries_script_scores_the_variant_beside_the_unet(fixture_unet, tmp_path, run_script):
    run_script(
        "recon_test_time_symmetries",
        "--dataset",
        "fixture",
        "--max-maps",
        "1",
        "--unet",
        str(fixture_unet),
        "--out-dir",
        str(tmp_path),
    )
    rows = _rows(tmp_path / "summary.csv")
    names = {r["reconstructor"] for r in rows}
    assert names == {f"bayes_unet@{fixture_unet}", f"bayes_unet_symmetries@{fixture_unet}"}
    assert all(0 < float(r["rmse"]) < 1 for r in rows) and len(rows) == 4  # 2 % i.i.d. and 1 km flights


def _fixture_observation(share: float):
    """An observation of the fixture's first evaluation field: ``share`` of its valid cells
    sampled at random (seed 0), the whole height map; and the grid."""
    from uram_sim.recon.belief import Observation
    from uram_sim.recon.train import load_maps

    maps, grid = load_maps("fixture", splits=("eval",))
    observed = maps.valid[0] & (np.random.default_rng(0).random(maps.valid[0].shape) < share)
    radio = np.where(observed, maps.target[0], 0.0)
    return Observation(grid, radio, observed.astype(np.int32), maps.height[0], np.ones(grid.shape, bool)), grid


def test_test_time_training_script_scores_each_adapted_variant_beside_the_unet(fixture_unet, tmp_path, run_script):
    argv = ("--dataset", "fixture", "--max-maps", "1", "--unet", str(fixture_unet), "--variants", "2:1e-3,2:1e-3:last")
    run_script("recon_test_time_training", *argv, "--gp", "--out-dir", str(tmp_path))
    rows = _rows(tmp_path / "summary.csv")
    names = {r["reconstructor"] for r in rows}
    assert names == {f"{n}@{fixture_unet}" for n in ("bayes_unet", "bayes_unet_ttt0", "bayes_unet_ttt1")} | {"gp"}
    assert all(0 < float(r["rmse"]) < 1 for r in rows) and len(rows) == 8  # 2 % i.i.d. and 1 km flights


def test_test_time_training_adapts_to_the_episode_and_restores_the_shipped_weights(fixture_unet):

    script = load_script("recon_test_time_training")
    obs, grid = _fixture_observation(0.2)

    x = torch.from_numpy(obs.network_input())
    batch, targets, hidden = script.self_supervised_batch(
        x, 2, script.Adaptation(copies=4), torch.Generator().manual_seed(0)
    )
    assert batch.shape == (4, *x.shape) and targets.shape == hidden.shape == (4, 2, *grid.shape)
    assert hidden.any() and not (batch[:, 2:4][hidden > 0]).any()  # a hidden cell is neither a value nor a mask
    assert ((batch[:, 2:4] > 0) | (hidden > 0)).sum() == 4 * obs.radio_observed.sum()  # hides observed cells only

    shipped = script.BayesUNetReconstructor(fixture_unet, seed=3).reconstruct(obs)
    variant = type(
        "Adapted", (script.EpisodeAdaptedUNet,), {"adaptation": script.Adaptation(steps=3, learning_rate=1e-2)}
    )
    adapted = variant(fixture_unet, seed=3)
    before = {k: v.clone() for k, v in adapted.model.state_dict().items()}
    first = adapted.reconstruct(obs)
    assert all(torch.equal(v, adapted.model.state_dict()[k]) for k, v in before.items())  # restored after the call
    assert np.abs(first.mean - shipped.mean).max() > 1e-4  # the steps changed the prediction
    adapted.seed(3)
    assert np.array_equal(adapted.reconstruct(obs).mean, first.mean)  # seeded: the same adaptation again
    blocks = script._hidden_cells((2, 50, 50), script.Adaptation(hide="blocks"), torch.Generator().manual_seed(0))
    assert torch.equal(blocks[0], blocks[1]) and 0 < blocks.float().mean() < 0.5  # whole blocks through the layers
    assert script.parse_variants("5:1e-3:last:blocks") == [script.Adaptation(5, 1e-3, part="last", hide="blocks")]
    with pytest.raises(ValueError, match="part must be one of"):
        script.Adaptation(part="stem")
    with pytest.raises(SystemExit, match="STEPS:LEARNING_RATE"):
        script.parse_variants("20")


def test_unet_ensemble_script_scores_the_mixture_of_the_members_beliefs(fixture_unet, tmp_path, run_script):
    from uram_sim.recon import make_reconstructor

    members = f"{fixture_unet},{fixture_unet}"
    run_script(
        "recon_unet_ensemble",
        "--dataset",
        "fixture",
        "--max-maps",
        "1",
        "--members",
        members,
        "--out-dir",
        str(tmp_path),
    )
    rows = _rows(tmp_path / "summary.csv")
    assert {r["reconstructor"] for r in rows} == {f"bayes_unet@{fixture_unet}", "bayes_unet_ensemble"}
    assert all(0 < float(r["rmse"]) < 1 for r in rows) and len(rows) == 4

    obs, _ = _fixture_observation(0.1)
    ensemble = make_reconstructor("bayes_unet_ensemble", seed=5)
    mixed = ensemble.reconstruct(obs)
    ensemble.seed(5)
    alone = [m.reconstruct(obs) for m in ensemble.unets]  # member k seeded from 5 + k
    assert not np.array_equal(alone[0].mean, alone[1].mean)  # the members' dropout masks differ
    np.testing.assert_allclose(mixed.mean, (alone[0].mean + alone[1].mean) / 2, atol=1e-6)
    spread = ((alone[0].mean - alone[1].mean) / 2) ** 2
    np.testing.assert_allclose(
        mixed.epistemic_var, (alone[0].epistemic_var + alone[1].epistemic_var) / 2 + spread, atol=1e-6
    )
    np.testing.assert_allclose(
        mixed.uncertainty,
        mixed.epistemic_var + alone[0].eta * (alone[0].aleatoric_var + alone[1].aleatoric_var) / 2,
        atol=1e-6,
    )


def test_sample_replay_script_scores_each_reconstructor_on_a_flights_growing_samples(tmp_path, run_script):
    argv = ("--dataset", "fixture", "--budget-km", "0.1", "--episodes", "1", "--reconstructors", "idw,gp_dkl")
    run_script("recon_sample_replay", *argv, "--out-dir", str(tmp_path))
    rows = _rows(tmp_path / "replay.csv")
    assert len(rows) == 8 * 2 and {r["reconstructor"] for r in rows} == {"idw", "gp_dkl"}
    cells = [int(r["observed_cells"]) for r in rows if r["reconstructor"] == "idw"]
    assert cells == sorted(cells) and cells[-1] > 0  # the samples of ever more of the flight
    assert "| 1.000 |" in (tmp_path / "README.md").read_text()


def test_trained_on_test_script_trains_the_recipe_on_the_test_fields(tmp_path, run_script, capsys):
    from uram_sim.recon import make_reconstructor
    from uram_sim.recon.belief import Observation
    from uram_sim.recon.train import load_maps

    out = tmp_path / "unet"
    run_script(
        "recon_trained_on_test", "--dataset", "fixture", "--epochs", "1", "--threads", "1", "--out-dir", str(out)
    )
    maps, grid = load_maps("fixture", splits=("rl", "eval"))
    assert f"training on {len(maps.target)} test fields" in capsys.readouterr().out
    # weights for the fixture's 2 layers (the recipe's own 4 would not load on it)
    empty = np.zeros_like(maps.target[0])
    obs = Observation(grid, empty, empty.astype(np.int32), maps.height[0], np.ones(grid.shape, bool))
    belief = make_reconstructor(f"bayes_unet@{out / 'model.pt'}").reconstruct(obs)
    assert belief.mean.shape == maps.target[0].shape and np.isfinite(belief.mean).all()


@pytest.mark.slow
def test_radio_experiments_script_traces_every_variant_of_the_dataset_card(tmp_path, run_script, capsys):
    out = tmp_path / "experiments.md"
    run_script(
        "radio_experiments",
        *("--dataset", "fixture", "--scenes", "1", "--tx", "1", "--samples", "1e4", "--drjit-threads", "1"),
        *("--out", str(out)),
    )
    lines = out.read_text().splitlines()
    rows = [line.strip("| ").split(" | ") for line in lines if line.startswith("| ") and "| variant |" not in line]
    assert [r[0] for r in rows] == [
        "concrete walls, brick roofs",
        "all concrete",
        "with diffuse reflection (scattering coefficient 0.3)",
        "each transmitter traced alone (the dataset's calls trace 5 together)",
    ]
    assert all(0 <= float(r[1]) <= 100 for r in rows)  # no-ray cells %
    for r in rows:  # per layer: the overall share is their mean weighted by each layer's valid cells
        per_layer = [float(v) for v in r[2].split(" / ")]
        assert len(per_layer) == 2 and min(per_layer) - 0.05 <= float(r[1]) <= max(per_layer) + 0.05  # 10, 30 m
    # one transmitter: traced alone is the same call as the reference's
    assert rows[3][1:3] == rows[0][1:3] and [abs(float(v)) for v in rows[3][5].split(" / ")] == [0, 0]
    with pytest.raises(SystemExit):
        run_script("radio_experiments", "--dataset", "fixture", "--variants", "alone,bogus")
    assert "--variants bogus: no such variant; choose from concrete, diffuse, alone" in capsys.readouterr().err


def test_radio_reproducibility_script_traces_one_seed_twice_and_times_the_thread_counts(tmp_path, run_script):
    out = tmp_path / "reproducibility.md"
    argv = ("--dataset", "fixture", "--scene", "s000", "--tx", "1", "--samples", "2e4", "--busy", "1")
    run_script("radio_reproducibility", *argv, "--timing-scenes", "s001", "--timing-samples", "2e4", "--out", str(out))
    rows = [line.strip("| ").split(" | ") for line in out.read_text().splitlines() if line.startswith("| ")]
    same_seed = {(r[0], r[1], r[2]): r for r in rows if len(r) == 5 and r[0] != "Dr.Jit threads"}
    assert set(same_seed) == {
        ("every core", "on", "0"),
        ("1", "on", "0"),
        ("every core", "off", "0"),
        ("every core", "on", "1"),
        ("1", "on", "1"),
    }
    assert same_seed["1", "on", "0"][3:] == same_seed["1", "on", "1"][3:] == ["0", "0"]  # one thread: bit for bit
    seconds = [float(r[1]) for r in rows if len(r) == 2 and r[0] != "how"]
    assert len(seconds) == 3 and all(s > 0 for s in seconds)


def test_traced_prior_script_rebuilds_the_city_the_height_map_shows():
    from uram_sim.city.cuboids import cuboid_city
    from uram_sim.city.grid import GridSpec
    from uram_sim.city.model import City
    from uram_sim.city.raster import rasterize_city

    script = load_script("recon_traced_prior")
    height = np.zeros((6, 7))
    height[1:3, 1:5] = 12.0  # one rectangle
    height[3, 1:3] = 12.0  # the same height below part of it: an L, two rectangles
    height[4:6, 5:7] = 30.0
    height[5, 0] = 7.5
    rects = script.height_map_rectangles(height)
    tiled = np.zeros_like(height)
    for r0, c0, r1, c1, h in rects:
        assert (tiled[r0:r1, c0:c1] == 0).all() and (height[r0:r1, c0:c1] == h).all()  # disjoint, one height each
        tiled[r0:r1, c0:c1] = h
    assert (tiled == height).all() and len(rects) == 4
    grid = GridSpec(origin_m=(100.0, 50.0), cell_m=4.0, shape=(6, 7), layer_heights_m=(10.0,))
    observed = np.ones(height.shape, bool)
    observed[5, 0] = False  # an unseen roof is not in the city
    like = City("c", (100.0, 50.0, 128.0, 74.0), ())
    city = script.city_from_height_map(height, observed, grid, like)
    assert city.extent_m == like.extent_m and len(city.buildings) == 3
    back = rasterize_city(cuboid_city(city).boxes, grid).height_m  # the boxes the tracer meshes
    assert np.array_equal(back, np.where(observed, height, 0))
    fine = script.fine_grid(grid, 2.0)  # the scene rasterised finer than the observation's cells
    assert fine.shape == (12, 14) and fine.origin_m == grid.origin_m and fine.cell_m == 2.0
    assert np.array_equal(script.at_cell_centres(np.kron(height, np.ones((2, 2))), fine, grid), height)
    with pytest.raises(ValueError, match="--city-cell-m 3: give a cell that divides the grid's 4 m"):
        script.fine_grid(grid, 3.0)


def test_traced_prior_script_fits_oriented_boxes_that_rasterise_back_to_the_height_map():
    from shapely import affinity, union_all
    from shapely.geometry import box

    from uram_sim.city.grid import GridSpec
    from uram_sim.city.model import Building, City
    from uram_sim.city.raster import rasterize_city

    def iou(plan, shape):
        return plan.intersection(shape).area / plan.union(shape).area

    script = load_script("recon_traced_prior")
    grid = GridSpec(origin_m=(0.0, 0.0), cell_m=4.0, shape=(16, 16), layer_heights_m=(10.0,))
    turned = affinity.rotate(box(12, 14, 44, 30), 27.0, origin="centroid")  # 32 m x 16 m at 27 degrees
    truth = (Building("t", turned, 18.0), Building("low", box(44, 44, 56, 52), 6.0))
    height = rasterize_city(truth, grid).height_m
    like = City("c", (0.0, 0.0, 64.0, 64.0), ())
    observed = np.ones(height.shape, bool)
    city = script.city_from_oriented_boxes(height, observed, grid, like)
    assert np.array_equal(rasterize_city(city, grid).height_m, height)  # what the observation shows, cell for cell
    fitted = [f for f in script.oriented_boxes(city) if f.intersects(turned)]
    assert fitted, "the turned building is fitted by oriented boxes, not cell squares"
    edge = np.diff(np.array(max(fitted, key=lambda f: f.area).exterior.coords)[:2], axis=0)[0]
    yaw = np.degrees(np.arctan2(edge[1], edge[0])) % 90
    assert min(abs(yaw - 27.0), 90 - abs(yaw - 27.0)) < 6  # the walls' angle, which the cells square off
    stairs = script.city_from_height_map(np.where(height == 18.0, height, 0), observed, grid, like)
    assert iou(union_all(fitted), turned) > iou(union_all([b.footprint for b in stairs.buildings]), turned)
    hidden = observed.copy()
    hidden[:, 8:] = False  # an unseen roof is not in the city
    assert all(b.height_m == 18.0 for b in script.city_from_oriented_boxes(height, hidden, grid, like).buildings)
    # a second pass holds the boxes at the scene's prevailing yaws: here the one building's
    again = script.city_from_oriented_boxes(height, observed, grid, like, scene_yaws=True)
    assert np.array_equal(rasterize_city(again, grid).height_m, height)
    boxes = lambda *rows: (np.array(rows, float), np.zeros((0, 2)))  # noqa: E731
    yaws = script.prevailing_yaws(
        [
            boxes([0, 0, 5, 5, np.radians(10.2)], [9, 9, 1, 1, np.radians(50.5)]),
            None,
            boxes([3, 3, 5, 5, np.radians(99.6)]),
        ]
    )
    assert np.degrees(yaws) == pytest.approx([9.9])  # 50.5 degrees holds under 15 % of the area


def test_traced_prior_script_moves_each_building_by_at_most_the_shift_asked():
    from shapely.geometry import box

    from uram_sim.city.model import Building, City

    script = load_script("recon_traced_prior")
    buildings = (
        Building("a", box(10, 10, 30, 20), 15.0),
        Building("b", box(50, 50, 60, 80), 9.0),
        Building("c", box(80, 0, 90, 10), 30.0),  # the transmitter stands at its wall
    )
    city = City("c", (0.0, 0.0, 100.0, 100.0), buildings)
    tx = np.array([90.2, 5.0, 4.0])
    same, kept = script.perturbed_city(city, 0.0, 0.0, tx, seed=1)
    assert kept == 0 and all(a.footprint.equals(b.footprint) for a, b in zip(same.buildings, buildings, strict=True))
    moved, kept = script.perturbed_city(city, 1.0, 3.0, tx, seed=1)
    assert kept == 1 and moved.buildings[2].footprint.equals(buildings[2].footprint)
    for before, after in zip(buildings[:2], moved.buildings[:2], strict=True):
        shift = np.subtract(after.footprint.centroid.coords[0], before.footprint.centroid.coords[0])
        assert 0 < np.abs(shift).max() <= 1.02
        assert after.footprint.area == pytest.approx(before.footprint.area, rel=0.01)
        assert after.height_m == before.height_m and not after.footprint.equals(before.footprint)
    again, _ = script.perturbed_city(city, 1.0, 3.0, tx, seed=1)  # the seed decides every draw
    assert all(a.footprint.equals(b.footprint) for a, b in zip(again.buildings, moved.buildings, strict=True))


def test_traced_prior_script_traces_the_located_and_true_transmitters(fixture_unet, tmp_path, run_script, capsys):
    argv = ("--dataset", "fixture", "--max-maps", "1", "--rays", "2e4", "--refine-m", "4", "--refine-rays", "1e4")
    argv += ("--drjit-threads", "1")
    run_script("recon_traced_prior", *argv, "--unet", f"bayes_unet@{fixture_unet}", "--out-dir", str(tmp_path))
    rows = _rows(tmp_path / "rows.csv")
    by = {r["predictor"]: r for r in rows}
    assert set(by) == {"gp", f"bayes_unet@{fixture_unet}"} | {
        f"tracer[{p}]{s}" for p in ("located", "true") for s in ("", "+affine", "+gp")
    }
    assert all(0 < float(r["rmse"]) < 1 for r in rows)
    assert float(by["tracer[true]"]["tx_error_m"]) == 0 and float(by["tracer[located]"]["tx_error_m"]) >= 0
    summary = (tmp_path / "summary.md").read_text()
    assert "| tracer[located]+gp | 1 |" in summary and "the city the height map shows" in summary
    run_script("recon_traced_prior", *argv, "--unet", f"bayes_unet@{fixture_unet}", "--out-dir", str(tmp_path))
    assert _rows(tmp_path / "rows.csv") == rows  # the field already scored is not traced again
    with pytest.raises(SystemExit):
        run_script("recon_traced_prior", "--refine-m", "8,four", "--out-dir", str(tmp_path))
    assert "--refine-m '8,four': give steps in metres separated by commas" in capsys.readouterr().err
    geometry = tmp_path / "geometry"
    run_script("recon_traced_prior", *argv[:4], "--unet", f"bayes_unet@{fixture_unet}", "--city", "oriented",
               "--geometry-only", "--out-dir", str(geometry))  # fmt: skip
    (row,) = _rows(geometry / "geometry.csv")
    assert int(row["oriented_boxes"]) + int(row["cell_squares"]) > 0 and 0 <= float(row["oriented_area_share"]) <= 1
    assert 0 <= float(row["yaw_error_deg_median"]) <= 45 and int(row["cells_off"]) >= 0
    assert not (geometry / "rows.csv").exists() and "| yaw off, fitted boxes" in (geometry / "geometry.md").read_text()
    with pytest.raises(SystemExit):
        run_script("recon_traced_prior", "--geometry-only", "--out-dir", str(tmp_path))
    assert "--geometry-only scores fitted oriented boxes: give --city oriented" in capsys.readouterr().err


def test_traced_prior_script_fits_a_trace_to_the_samples():
    from uram_sim.city.grid import GridSpec
    from uram_sim.recon.belief import Observation

    script = load_script("recon_traced_prior")
    grid = GridSpec(shape=(4, 5), layer_heights_m=(10.0, 20.0))
    trace = np.random.default_rng(0).random((2, 4, 5)).astype(np.float32)
    seen = np.zeros((2, 4, 5), bool)
    seen[0, 1, :] = seen[1, :, 2] = True
    radio = np.where(seen, 0.1 + 0.5 * trace, 0).astype(np.float32)
    obs = Observation(grid, radio, seen.astype(np.int32), np.zeros((4, 5), np.float32), np.ones((4, 5), bool))
    a, b, sse = script.affine_fit(trace, obs)
    assert (a, b) == pytest.approx((0.1, 0.5), abs=1e-5) and sse == pytest.approx(0, abs=1e-9)
    assert np.allclose(script.affine_to_samples(trace, obs), 0.1 + 0.5 * trace, atol=1e-5)
    # cells inside a building above a layer take the nearest outside cell's value on that layer
    height = np.zeros((4, 5))
    height[0, 0] = 15.0
    filled = script.fill_inside_buildings(trace, height, grid.layer_heights_m)
    assert filled[0, 0, 0] in (trace[0, 0, 1], trace[0, 1, 0]) and filled[1, 0, 0] == trace[1, 0, 0]
    assert np.array_equal(np.delete(filled[0].ravel(), 0), np.delete(trace[0].ravel(), 0))
