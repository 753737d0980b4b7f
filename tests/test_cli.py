from dataclasses import asdict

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
    assert main(["city", "stats", str(out), "procedural:residential", "--seeds", "2", "--markdown", str(md)]) == 0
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


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["city", "show", "nowhere.json", "--png", "x.png"], "no such city file"),
        (["city", "show", "city.xyz", "--png", "x.png"], "unknown city source"),
        (["city", "import", "sionna:atlantis", "--out-dir", "x"], "no scene 'atlantis'"),
        (["city", "stats", "procedural:suburb:1"], "unknown procedural style 'suburb'"),
        (["city", "stats", "procedural:midrise:x"], "seed must be an integer"),
        # names and weights are checked before any work (a benchmark would load its maps first)
        (["bench", "closed-loop", "--planners", "nosuch", "--out-dir", "b"], "--planners 'nosuch': no planner named"),
        (["bench", "recon", "--reconstructors", "idw,nosuch", "--out-dir", "b"], "registered: "),
        (["render", "--reconstructor", "bayes_unet@missing.pt"], "its weights file missing.pt does not exist"),
        (["city", "generate", "--out", "/proc/no/c.json"], "--out /proc/no/c.json: cannot make the folder"),
        (["city", "mesh", "procedural:midrise:0", "--out", "c.ply", "--format", "glb"], "should end in .glb"),
        (["fly", "--city", "procedural:midrise:1", "--waypoints", "0,0,10;9,9,-1"], "is not above the ground"),
        (["fly", "--city", "procedural:midrise:1", "--waypoints", "32.9,51,5;9,9,20"], "inside building 'p0'"),
        # a mistyped dataset name is not planned as a new full-size dataset
        (["dataset", "build", "--name", "uram-15"], "'uram-15' is not a layout (uram-150, fixture)"),
        (["dataset", "info", "uram-15"], "`uram-sim dataset build --name uram-15 --layout uram-150`"),
        (["dataset", "verify", "data/empty"], "`uram-sim dataset build --out-dir data/empty`"),
        (["bench", "recon", "--dataset", "nosuch", "--out-dir", "b"], "--dataset 'nosuch': no dataset at"),
        # the shipped UNet is trained on uram-150's 4 layers; the fixture has 2
        (["render", "--dataset", "fixture", "--out-dir", "o"], "'bayes_unet' on dataset 'fixture', whose grid is 2"),
        (["train", "policy", "--dataset", "fixture", "--out-dir", "p"], "'bayes_unet' on dataset 'fixture', whose"),
        (["bench", "env", "--dataset", "fixture"], "'bayes_unet' on dataset 'fixture', whose grid is 2"),
        (
            ["render", "--dataset", "fixture", "--reconstructor", "idw", "--planner", "ppo", "--out-dir", "o"],
            "planner 'ppo' was trained on observations {'agent': (4,), 'candidates': (16, 6), "
            "'uncertainty': (4, 50, 50)}",
        ),
    ],
)
def test_bad_input_is_a_clear_error_and_exit_2(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_train_recon_takes_the_network_layers_from_the_dataset(tmp_path, capsys):
    import torch

    out = tmp_path / "unet"
    argv = ["train", "recon", "--dataset", "fixture", "--epochs", "1", "--batch-size", "4", "--width", "8"]
    assert main([*argv, "--out-dir", str(out)]) == 0
    assert torch.load(out / "model.pt", weights_only=False)["unet"]["layers"] == 2  # the fixture's two layers
    assert "trained" in capsys.readouterr().out


def test_train_gp_dkl_reports_whether_the_features_ended_alive(tmp_path, capsys, monkeypatch):
    import torch

    from uram_sim.recon import gp_dkl

    out = tmp_path / "dkl"
    argv = ["train", "gp-dkl", "--dataset", "fixture", "--steps", "2", "--maps-per-step", "2", "--out-dir", str(out)]
    assert main([*argv, "--members", "2"]) == 0
    record = torch.load(out / "model.pt", weights_only=False)
    stats = record["stats"]
    assert stats["members"] == 2 and [m["config"]["seed"] for m in record["members"]] == [0, 1]
    text = capsys.readouterr().out
    spreads = ", ".join(f"{v:.3f}" for v in stats["feature_spread"])
    assert f"2 member(s), φ's spread over a training map's cells {spreads}" in text and "saturated" not in text
    monkeypatch.setattr(gp_dkl, "feature_spread", lambda model, heights: 0.0)  # as the weights before session 34
    assert main([*argv, "--members", "1"]) == 0
    assert "warning: the feature CNN of member(s) [0] ended saturated" in capsys.readouterr().out


def test_dataset_build_continues_a_dataset_as_it_was_planned(tmp_path, monkeypatch, capsys):
    import shutil

    import uram_sim.radio.dataset as dataset

    folder = tmp_path / "mine"
    folder.mkdir()
    shutil.copy(dataset.DATASETS_DIR / "fixture" / "manifest.json", folder)  # planned as the fixture, nothing traced
    argv = ["dataset", "build", "--name", "mine", "--out-dir", str(folder)]
    assert main([*argv, "--layout", "uram-150"]) == 2
    assert "was planned with another layout (its seed, real_sources" in capsys.readouterr().err
    planned = []
    fake_build = lambda cfg, *a, **k: planned.append(cfg) or {"name": "mine", "scenes": []}  # noqa: E731
    monkeypatch.setattr(dataset, "build_dataset", fake_build)
    for layout in ([], ["--layout", "fixture"]):
        assert main(argv + layout) == 0
    # its own two transmitters per scene, not the ten of uram-150's defaults
    assert [cfg.quality == dataset.fixture_config().quality for cfg in planned] == [True, True]


def test_dataset_build_sets_the_transmitters_per_call_of_a_new_dataset_only(tmp_path, capsys):
    from uram_sim.radio.dataset import fixture_config, load_manifest

    folder = tmp_path / "alone"
    argv = ["dataset", "build", "--name", "alone", "--out-dir", str(folder)]
    assert main([*argv, "--layout", "fixture", "--tx-per-call", "1", "--max-scenes", "1"]) == 0
    manifest = load_manifest(folder)
    assert manifest["config"]["radio"] == {**asdict(fixture_config().radio), "tx_per_call": 1}  # nothing else moved
    assert sum(1 for s in manifest["scenes"] if s.get("sha256")) == 1
    capsys.readouterr()
    assert main([*argv, "--tx-per-call", "5"]) == 2
    err = capsys.readouterr().err
    assert "was planned with 1 transmitter(s) per solver call" in err and "--tx-per-call 5" in err
    assert main([*argv, "--tx-per-call", "1", "--max-scenes", "1"]) == 0  # the same value goes on
    assert sum(1 for s in load_manifest(folder)["scenes"] if s.get("sha256")) == 2


def test_a_weights_file_that_does_not_load_is_named_before_any_work(tmp_path, capsys):
    from uram_sim.recon.spectrum_surveying import DEFAULT_MODEL as SPECTRUM_SURVEYING_MODEL

    (tmp_path / "empty.pt").touch()
    (tmp_path / "junk.zip").write_text("not a policy")
    for part, message in (
        (f"--reconstructor=bayes_unet@{tmp_path / 'empty.pt'}", "cannot be read as a trained Bayesian UNet (EOFError"),
        (
            f"--reconstructor=bayes_unet@{SPECTRUM_SURVEYING_MODEL}",
            "is not a bayes_unet reconstructor's weights (KeyError",
        ),
        (f"--planner=ppo@{tmp_path / 'junk.zip'}", "junk.zip cannot be read as a trained policy"),
    ):
        assert main(["render", part, "--out-dir", str(tmp_path / "out")]) == 2
        assert message in capsys.readouterr().err
    assert main(["train", "recon", "--recalibrate", "--out-dir", str(tmp_path / "none")]) == 2
    assert "no " + str(tmp_path / "none" / "model.pt") + " to recalibrate" in capsys.readouterr().err


def test_bad_arguments_exit_non_zero(capsys):
    with pytest.raises(SystemExit) as err:
        main(["city", "generate", "--style", "suburb", "--out", "x.json"])
    assert err.value.code == 2
    with pytest.raises(SystemExit) as err:
        main(["city", "import", "x.osm", "--out-dir", "d", "--tile-m", "-5"])
    assert err.value.code == 2
    for argv in (
        ["train", "policy", "--envs", "0"],
        ["bench", "sim", "--laps", "0"],
        ["render", "--budget-km", "inf"],
        ["city", "generate", "--seed", "-1", "--out", "x.json"],
        ["dataset", "build", "--name", "fixture", "--tx-per-scene", "-1"],
        ["train", "recon", "--floor-share", "50"],
        ["train", "recon", "--lr", "0"],
    ):
        with pytest.raises(SystemExit) as err:
            main(argv)
        assert err.value.code == 2, argv
    assert "must be at least 1" in capsys.readouterr().err


def test_fly_writes_trajectory_summary_and_video(tmp_path, capsys):
    import json

    traj, summary, video = tmp_path / "traj.csv", tmp_path / "summary.json", tmp_path / "fly.mp4"
    argv = [
        "fly",
        "--city",
        "procedural:residential:1",
        "--start",
        "20,20,30",
        "--waypoints",
        "60,30,30;60,60,25",
        "--trajectory-out",
        str(traj),
        "--summary-out",
        str(summary),
        "--video",
        str(video),
    ]
    assert main(argv) == 0
    doc = json.loads(summary.read_text())
    assert doc["outcome"] == "arrived" and doc["distance_m"] == pytest.approx(41.2 + 30.4, rel=0.03)
    assert {"sim_time_s", "wall_time_s", "real_time_factor"} <= set(doc)
    assert traj.read_text().startswith("t,x,y,z,vx,vy,vz,qw,qx,qy,qz\n")
    import imageio.v2 as imageio

    reader = imageio.get_reader(video)
    assert reader.get_meta_data()["fps"] == 25 and reader.count_frames() > 100
    frame = reader.get_data(10)
    assert frame.shape == (480, 640, 3) and frame[20:150, -150:-20].std() > 0  # the depth inset
    reader.close()


def test_fly_into_a_building_reports_the_crash(tmp_path, capsys):
    city = tmp_path / "c.json"
    assert main(["city", "generate", "--style", "downtown", "--seed", "1", "--out", str(city)]) == 0
    from uram_sim.city import load_city

    b = max(load_city(city).buildings, key=lambda b: b.area_m2)
    (cx, cy), h = b.footprint.centroid.coords[0], b.height_m / 2
    summary = tmp_path / "s.json"
    argv = [
        "fly",
        "--city",
        str(city),
        "--waypoints",
        f"{cx},{cy},{h + 200};{cx},{cy},{h}",
        "--summary-out",
        str(summary),
    ]
    assert main(argv) == 0
    import json

    assert json.loads(summary.read_text())["outcome"] == "crashed"
    assert "crashed" in capsys.readouterr().out


def test_fly_bad_waypoints_are_clear_errors(capsys):
    assert main(["fly", "--city", "procedural:midrise:0", "--waypoints", "1,2;3,4,5"]) == 2
    assert "'1,2' is not a point" in capsys.readouterr().err
    assert main(["fly", "--city", "procedural:midrise:0", "--waypoints", "10,10,30"]) == 2
    assert "--start" in capsys.readouterr().err


def test_bench_sim_reports_ratios(tmp_path, capsys):
    import json

    out = tmp_path / "bench.json"
    assert (
        main(
            [
                "bench",
                "sim",
                "--city",
                "procedural:industrial:0",
                "--laps",
                "1",
                "--repeats",
                "1",
                "--json-out",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    loops = {row["loop"].split(",")[1].split()[0]: row for row in doc["loops"]}
    assert set(loops) == {"no", "gl", "raycast"}
    assert all(0 < row["ratio_to_raw_mj_step"] < 1.5 for row in doc["loops"])
    assert {r["resolution"] for r in doc["depth_frame_rates"]} == {"32x32", "64x64", "128x128", "256x256"}
    assert "real-time factor" in capsys.readouterr().out


def test_unet_channel_multipliers_are_five_positive_whole_numbers(capsys):
    from uram_sim.cli import build_parser

    args = build_parser().parse_args(["train", "recon", "--multipliers", "1,1,2,8,8"])
    assert args.multipliers == (1, 1, 2, 8, 8)
    assert build_parser().parse_args(["train", "recon"]).multipliers is None  # UNetConfig's default
    for bad in ("1,2,3", "1,2,4,8,0", "1,2,4,8,1.5", "a,b"):
        with pytest.raises(SystemExit) as err:
            build_parser().parse_args(["train", "recon", "--multipliers", bad])
        assert err.value.code == 2
        assert "five positive whole multipliers" in capsys.readouterr().err
