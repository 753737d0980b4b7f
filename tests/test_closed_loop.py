"""The closed-loop benchmark, episode rendering and the episode runner, on the fixture dataset."""

import csv
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from conftest import load_script

from uram_sim.bench.closed_loop import (
    ClosedLoopConfig,
    markdown_table,
    plan_tasks,
    run_closed_loop,
    summarize,
)
from uram_sim.envs import RadioMappingConfig, RadioMappingEnv
from uram_sim.envs.rollout import run_episode
from uram_sim.fileio import JsonLinesStore
from uram_sim.planning.planners import available_planners, make_planner
from uram_sim.sim.scene import SceneConfig
from uram_sim.viz.episode import EpisodeVideoConfig, panel_states


def _env(**kw):
    base = {"dataset": "fixture", "split": "eval", "budget_km": 0.15, "reconstructor": "idw"}
    return RadioMappingConfig(**(base | kw))


def _bench(tmp_path, **kw):
    base = {
        "dataset": "fixture",
        "reconstructors": ("idw",),
        "planners": ("greedy", "random"),
        "budgets_km": (0.1, 0.15),
        "env": _env(flight_mode="kinematic"),
        "out_dir": str(tmp_path / "bench"),
        "workers": 1,
    }
    return ClosedLoopConfig(**(base | kw))


def test_run_episode_records_every_step_within_the_budget():
    env = RadioMappingEnv(_env())
    result = run_episode(env, make_planner("greedy"), seed=0, episode=env.episodes[0]["id"], keep_history=True)
    assert result.scene == env.episodes[0]["scene"] and result.tx == env.episodes[0]["tx"]
    assert len(result.history) == result.steps == len(result.rmse_per_step) - 1
    assert result.distance_m <= 150.0 + 1e-6 and result.distance_per_step_m[-1] == pytest.approx(result.distance_m)
    assert np.all(np.diff(result.distance_per_step_m) > 0)
    assert result.start_mean is not None and result.history[-1].mean.shape == env.truth.shape
    assert "history" not in result.row() and json.dumps(result.row())
    # the video's panels: each step beside the belief it was chosen from, then the final belief
    states = panel_states(result)
    assert len(states) == result.steps + 1 and states[0].mean is result.start_mean
    assert all(s.mean is h.mean for s, h in zip(states[1:], result.history, strict=True))
    assert f"step 1: RMSE {result.rmse_per_step[0]:.4f}, budget left 150 m" in states[0].title
    end = states[-1]
    assert end.candidates_xy is None and end.flown_steps == result.steps
    assert end.title.endswith(f"end after {result.steps} steps: RMSE {result.rmse:.4f}, 150 m flown, budget left 0 m")
    assert panel_states(replace(result, crashed=True))[-1].title.endswith("budget left 0 m, crashed")
    with pytest.raises(
        ValueError, match=r"no episode 'nope' among the 2 closed-loop episodes of split 'eval' \(e000 to e001\)"
    ):
        env.reset(seed=0, options={"episode": "nope"})
    env.close()
    rl = RadioMappingEnv(_env(split="rl"))
    with pytest.raises(ValueError, match=r"split 'rl' has no fixed closed-loop episodes.*leave the episode out"):
        rl.reset(seed=0, options={"episode": "e000"})
    rl.close()


def test_closed_loop_writes_the_reports_and_resumes(tmp_path, monkeypatch):
    cfg = _bench(tmp_path)
    tasks = plan_tasks(cfg)
    assert len(tasks) == 2 * 2 * 2 and len({t.key for t in tasks}) == len(tasks)  # 2 episodes × 2 planners × 2 budgets
    summary = run_closed_loop(cfg, progress=False)
    out = Path(cfg.out_dir)
    assert summary["episodes"] == 8 and summary["over_budget"] == 0 and summary["crashes"] == 0
    for name in ("episodes.jsonl", "episodes.csv", "cells.csv", "summary.json", "table.md", "config.json"):
        assert (out / name).stat().st_size > 0
    for name in ("rmse_vs_budget.png", "rmse_vs_step.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    table = (out / "table.md").read_text()
    assert "| B = 0.1 km | Greedy |" in table and "Paired against `greedy`" in table
    cells = {(c["budget_km"], c["planner"]): c for c in summary["cells"]}
    assert cells[(0.1, "greedy")]["episodes"] == 2
    assert (
        cells[(0.1, "greedy")]["rmse_best"]
        <= cells[(0.1, "greedy")]["rmse_avg"]
        <= cells[(0.1, "greedy")]["rmse_worst"]
    )
    # an interrupted store (a torn last line) resumes: the torn episode is flown again, nothing else
    store = out / "episodes.jsonl"
    lines = store.read_text().splitlines()
    store.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:20])
    assert len(JsonLinesStore(store).rows()) == 7
    again = run_closed_loop(cfg, progress=False)
    assert again["episodes"] == 8 and len(store.read_text().splitlines()) == 8
    flown = {json.loads(x)["key"]: json.loads(x)["rmse"] for x in store.read_text().splitlines()}
    first = {json.loads(x)["key"]: json.loads(x)["rmse"] for x in lines}
    assert flown == pytest.approx(first)  # the same episode, flown again, gives the same result
    # episodes flown with other settings never mix into the store
    with pytest.raises(ValueError, match="holds episodes flown with other env"):
        run_closed_loop(replace(cfg, env=replace(cfg.env, candidates=8)), progress=False)
    # nor do episodes flown in other physics (the scene settings are not the env's config)
    import uram_sim.bench.closed_loop as closed_loop

    monkeypatch.setattr(closed_loop, "scene_config", lambda camera: SceneConfig(timestep_s=0.001, camera=camera))
    with pytest.raises(ValueError, match="holds episodes flown with other scene"):
        run_closed_loop(cfg, progress=False)
    monkeypatch.undo()
    # nor episodes whose randomness was drawn another way
    monkeypatch.setattr(closed_loop, "EPISODE_RNG_VERSION", 1)
    with pytest.raises(ValueError, match="holds episodes flown with other episode_rng_version"):
        run_closed_loop(cfg, progress=False)


def test_a_stored_episode_counts_only_for_the_same_scene_transmitter_seed_and_fields(tmp_path, monkeypatch):
    import uram_sim.bench.closed_loop as closed_loop

    cfg = _bench(tmp_path, budgets_km=(0.1,), planners=("random",))
    run_closed_loop(cfg, progress=False)
    store = Path(cfg.out_dir) / "episodes.jsonl"
    assert len(store.read_text().splitlines()) == 2
    listed = closed_loop.episode_list

    def changed(key, value):  # the first episode id now names another episode, or rebuilt fields
        def episodes(c):
            eps = listed(c)
            return [eps[0] | {key: value}, *eps[1:]]

        return episodes

    for key, value in (("truth_sha256", "0" * 64), ("seed", 12345), ("tx", 1)):
        monkeypatch.setattr(closed_loop, "episode_list", changed(key, value))
        before = len(store.read_text().splitlines())
        run_closed_loop(cfg, progress=False)
        assert len(store.read_text().splitlines()) == before + 1, key  # that one episode is flown again


def test_closed_loop_in_a_process_pool_matches_one_process(tmp_path):
    one = run_closed_loop(_bench(tmp_path / "a", budgets_km=(0.1,), planners=("greedy",)), progress=False)
    two = run_closed_loop(_bench(tmp_path / "b", budgets_km=(0.1,), planners=("greedy",), workers=2), progress=False)
    assert [c["rmse_avg"] for c in one["cells"]] == pytest.approx([c["rmse_avg"] for c in two["cells"]])


def test_closed_loop_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="planners is empty"):
        _bench(tmp_path, planners=())
    with pytest.raises(ValueError, match="budgets_km must be positive"):
        _bench(tmp_path, budgets_km=(0.0,))
    for name in ("scenes", "tx_per_scene"):
        with pytest.raises(ValueError, match=f"{name} is 0; give at least 1, or leave it out for all"):
            _bench(tmp_path, **{name: 0})
    # the shipped UNet reads uram-150's 4 layers as channels: refused before an episode is flown
    with pytest.raises(
        ValueError,
        match=r"reconstructor 'bayes_unet' on dataset 'fixture', whose grid is 2 altitude layers \(10, 30 m\) "
        r"of 25 × 25 cells failed \(RuntimeError: .*train them on this dataset.*bayes_unet@<weights file>",
    ):
        run_closed_loop(_bench(tmp_path, reconstructors=("bayes_unet",)), progress=False)
    # and the shipped policy reads 4 × 50 × 50 uncertainties and 16 candidates
    with pytest.raises(
        ValueError,
        match=r"planner 'ppo' was trained on .*gives \{'agent': \(4,\), 'candidates': \(16, 6\), "
        r"'uncertainty': \(2, 25, 25\)\}.*`uram-sim train policy --dataset fixture`",
    ):
        run_closed_loop(_bench(tmp_path, planners=("ppo", "greedy")), progress=False)
    episodes = tmp_path / "bench" / "episodes.jsonl"
    assert not episodes.exists() or not episodes.read_text()
    with pytest.raises(ValueError, match="damaged"):
        store = tmp_path / "s.jsonl"
        store.write_text('{"a": 1}\nnot json\n{"b": 2}\n')
        JsonLinesStore(store).rows()


def test_markdown_table_has_the_papers_layout():
    cells = [
        {"budget_km": 1.0, "planner": p, "reconstructor": r, "rmse_best": 0.1, "rmse_avg": 0.2, "rmse_worst": 0.3}
        for p in ("ppo", "random")
        for r in ("bayes_unet", "gp_dkl")
    ]
    table = markdown_table(cells, ["ppo", "random"], ["gp_dkl", "bayes_unet"])
    lines = table.splitlines()
    assert "GP-DKL best / avg / worst | Bayesian UNet best / avg / worst" in lines[0]
    assert lines[2].startswith("| B = 1 km | Proposed (PPO) | 0.1000 / **0.2000** / 0.3000")


def test_a_cells_sigma_reduction_is_not_led_by_an_episode_that_started_sure():
    def row(sigma0, sigma):
        keys = ("rmse", "crashed", "stuck", "distance_m", "steps", "wall_s")
        cell = {"budget_km": 1.0, "planner": "ppo", "reconstructor": "gp_att", "scene": "s000"}
        return cell | {"sigma0": sigma0, "sigma": sigma} | {k: 0.1 for k in keys}

    # four episodes halve Σ; one starts from a tiny Σ₀ and ends ten times higher
    (cell,) = summarize([row(100.0, 50.0)] * 4 + [row(2.0, 20.0)])
    assert cell["sigma_reduction_median"] == pytest.approx(0.5)
    assert cell["sigma_reduction_avg"] == pytest.approx((4 * 0.5 - 9.0) / 5)
    assert cell["sigma_rose"] == 1


def test_the_demo_writes_a_video_a_verified_recording_and_a_summary(tmp_path):
    from uram_sim.cli import main

    argv = ["demo", "--dataset", "fixture", "--planner", "greedy", "--reconstructor", "idw", "--budget-km", "0.1"]
    assert main([*argv, "--out-dir", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["distance_m"] <= 100.0 + 1e-6 and summary["rmse"] > 0 and summary["planner"] == "greedy"
    assert (tmp_path / "episode.mp4").stat().st_size > 10_000
    assert (tmp_path / "belief.png").read_bytes()[:4] == b"\x89PNG"
    poster = imageio.imread(tmp_path / "episode.png")
    # the video ends holding the episode's end for two seconds, and the poster is that frame
    with imageio.get_reader(tmp_path / "episode.mp4") as video:
        frames = [frame.astype(float) for frame in video]
    end = round(EpisodeVideoConfig().end_hold_s * EpisodeVideoConfig().fps)
    assert len(frames) > end and frames[-1].shape == poster.shape
    assert all(np.abs(f - frames[-1]).mean() < 0.5 for f in frames[-end:])
    assert np.abs(frames[-1] - poster).mean() < 2.0 < np.abs(frames[-end - 1] - poster).max()
    rerun = Path(sys.executable).parent / "rerun"
    check = subprocess.run([str(rerun), "rrd", "verify", str(tmp_path / "episode.rrd")], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


def test_planner_registry_lists_the_policy_and_explains_a_missing_one(tmp_path):
    assert {"random", "greedy", "lawnmower", "cmaes", "mcts", "ppo"} <= set(available_planners())
    with pytest.raises(FileNotFoundError, match="uram-sim train policy"):
        make_planner("ppo", path=tmp_path / "none.zip")


def test_field_test_script_compares_the_tour_with_a_lawnmower_from_the_same_start(tmp_path):
    module = load_script("field_test")
    argv = ["--dataset", "fixture", "--reconstructor", "idw", "--initial-m", "50", "--refine-m", "60"]
    assert module.main([*argv, "--flight-mode", "kinematic", "--workers", "1", "--out-dir", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "field_test.json").read_text())
    assert summary["episodes"] == 2 and "lawnmower of the same length" in (tmp_path / "field_test.md").read_text()
    rows = {(r["planner"], r["episode"]): r for r in JsonLinesStore(tmp_path / "episodes.jsonl").rows()}
    for ep in ("e000", "e001"):
        tour, mower = rows[("field_tour", ep)], rows[("field_lawnmower", ep)]
        k = next(i for i, d in enumerate(tour["distance_per_step_m"]) if d >= 50)
        # the same initial flight: identical until the refinement starts
        assert tour["rmse_per_step"][: k + 1] == mower["rmse_per_step"][: k + 1]
        assert tour["distance_m"] == pytest.approx(110.0) and mower["distance_m"] == pytest.approx(110.0)


def _lines(cfg):
    return len((Path(cfg.out_dir) / "episodes.jsonl").read_text().splitlines())


def _tiny_unet(tmp_path, epochs=1):
    """A Bayesian UNet trained on the fixture for ``epochs``; returns its ``bayes_unet@`` spec."""
    from uram_sim.recon.train import TrainConfig, train_bayes_unet
    from uram_sim.recon.unet import UNetConfig

    agent = tmp_path / "agent"
    unet = UNetConfig(layers=2, width=8)
    cfg = TrainConfig(dataset="fixture", out_dir=str(agent), epochs=epochs, batch_size=4, unet=unet)
    train_bayes_unet(cfg, progress=False)
    return f"bayes_unet@{agent / 'model.pt'}"


def test_retrained_weights_fly_again_only_the_episodes_that_loaded_them(tmp_path):
    spec = _tiny_unet(tmp_path)
    cfg = _bench(tmp_path, reconstructors=(spec, "idw"), planners=("greedy",), budgets_km=(0.1,))
    summary = run_closed_loop(cfg, progress=False)
    assert summary["episodes"] == 4 and {c["reconstructor"] for c in summary["cells"]} == {spec, "idw"}
    rows = {r["reconstructor"]: r for r in JsonLinesStore(Path(cfg.out_dir) / "episodes.jsonl").rows()}
    every_row = {"episode", "reconstructor_code", "planner_code", "environment_code"}
    assert (
        set(rows[spec]["provenance"]) == {"reconstructor"} | every_row and set(rows["idw"]["provenance"]) == every_row
    )
    assert run_closed_loop(cfg, progress=False)["episodes"] == 4 and _lines(cfg) == 4  # the same weights resume
    before = {c["reconstructor"]: c["rmse_avg"] for c in summary["cells"]}
    _tiny_unet(tmp_path, epochs=2)  # other weights at the same path (it resumes to epoch 2)
    again = run_closed_loop(cfg, progress=False)
    assert again["episodes"] == 4 and _lines(cfg) == 6  # the UNet's two episodes flown again, not IDW's
    after = {c["reconstructor"]: c["rmse_avg"] for c in again["cells"]}
    assert after["idw"] == before["idw"]
    flown = [r["provenance"] for r in JsonLinesStore(Path(cfg.out_dir) / "episodes.jsonl").rows()]
    assert flown[-1] != rows[spec]["provenance"] and flown[-1]["reconstructor"] == flown[-2]["reconstructor"]
    with pytest.raises(FileNotFoundError, match="no weights at"):
        run_closed_loop(replace(cfg, reconstructors=(f"bayes_unet@{tmp_path / 'none.pt'}",)), progress=False)


def test_changed_code_flies_again_only_the_episodes_it_ran(tmp_path):
    cfg = _bench(tmp_path, reconstructors=("idw", "gp_dkl"), planners=("greedy",), budgets_km=(0.1,))
    run_closed_loop(cfg, progress=False)
    store = Path(cfg.out_dir) / "episodes.jsonl"
    rows = JsonLinesStore(store).rows()
    # as if GP-DKL's code had changed since its episodes were flown, and as a row from before
    # rows carried their provenance
    for r in rows:
        if r["reconstructor"] == "gp_dkl":
            r["provenance"]["reconstructor_code"] = "0" * 64
    del rows[0]["provenance"]
    store.write_text("".join(json.dumps(r) + "\n" for r in rows))
    redone = {rows[0]["key"]} | {r["key"] for r in rows if r["reconstructor"] == "gp_dkl"}
    assert run_closed_loop(cfg, progress=False)["episodes"] == 4 and _lines(cfg) == 4 + len(redone)
    assert {r["key"] for r in JsonLinesStore(store).rows()[4:]} == redone


def test_a_parts_code_digest_covers_what_it_imports_and_not_the_other_parts(tmp_path, monkeypatch):
    from uram_sim.recon.registry import RECONSTRUCTORS
    from uram_sim.registry import source_digest

    package = tmp_path / "mypkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "helper.py").write_text("SCALE = 2\n")
    (package / "part.py").write_text("def make():\n    from mypkg.helper import SCALE\n    return SCALE\n")
    (package / "other.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    first = source_digest("mypkg.part")
    (package / "other.py").write_text("X = 2\n")
    assert source_digest("mypkg.part") == first  # a module it does not import
    (package / "helper.py").write_text("SCALE = 3\n")
    changed = source_digest("mypkg.part")
    assert changed != first  # imported inside a function, still its code
    (package / "helper.py").write_text('"""Scales."""\n\nSCALE = 3  # three\n')
    assert source_digest("mypkg.part") == changed  # documentation is not code
    (package / "helper.py").write_text('SCALE = 3\nif SCALE < 0:\n    raise ValueError(f"SCALE is {SCALE}")\n')
    checked = source_digest("mypkg.part")
    assert checked != changed
    (package / "helper.py").write_text('SCALE = 3\nif SCALE < 0:\n    raise ValueError("give SCALE >= 0")\n')
    assert source_digest("mypkg.part") == checked  # nor is an error's message
    (package / "helper.py").write_text('SCALE = 3\nif SCALE < 0:\n    raise TypeError("give SCALE >= 0")\n')
    assert source_digest("mypkg.part") != checked  # but what is raised is
    # GP-DKL's code covers the exact GP it conditions with and the GP module it borrows from;
    # the UNet's covers neither, though the registry's loader imports every built-in part
    dkl, unet = RECONSTRUCTORS.code_modules("gp_dkl"), RECONSTRUCTORS.code_modules("bayes_unet")
    assert {"uram_sim.recon.exact_gp", "uram_sim.recon.baselines", "uram_sim.recon.gp_dkl"} <= set(dkl)
    assert "uram_sim.recon.unet" in unet and not {"uram_sim.recon.gp_dkl", "uram_sim.recon.baselines"} & set(unet)
    # the policy's network is unpickled from its model.zip, and its code is the planner's still
    from uram_sim.planning.planners import PLANNERS

    assert {"uram_sim.policy.network", "uram_sim.policy.sb3_policy"} <= set(PLANNERS.code_modules("ppo"))


def test_the_environments_code_digest_covers_the_episode_loop_and_not_the_parts():
    from uram_sim.planning.planners import PLANNERS
    from uram_sim.recon.registry import RECONSTRUCTORS
    from uram_sim.registry import source_modules

    env = set(source_modules("uram_sim.envs.rollout", skip=(PLANNERS.loader, RECONSTRUCTORS.loader)))
    assert {
        "uram_sim.envs.radio_mapping",
        "uram_sim.planning.prm",
        "uram_sim.mapping.occupancy",
        "uram_sim.mapping.heightmap",
        "uram_sim.radio.scanner",
        "uram_sim.sim.flight",
    } <= env
    assert not {"uram_sim.recon.bayes_unet", "uram_sim.recon.gp_dkl", "uram_sim.policy.planner"} & env


def test_registries_name_the_weights_a_part_loads(tmp_path):
    from uram_sim.policy.planner import DEFAULT_POLICY
    from uram_sim.recon.bayes_unet import DEFAULT_MODEL
    from uram_sim.recon.registry import RECONSTRUCTORS, reconstructor_weights_file

    assert reconstructor_weights_file("bayes_unet") == DEFAULT_MODEL
    assert reconstructor_weights_file(f"bayes_unet@{tmp_path / 'm.pt'}") == tmp_path / "m.pt"
    assert reconstructor_weights_file("idw") is None
    from uram_sim.planning.planners import PLANNERS

    assert PLANNERS.weights_file("ppo") == DEFAULT_POLICY and PLANNERS.weights_file("greedy") is None
    assert PLANNERS.weights_file("ppo", path="other.zip") == Path("other.zip")
    assert PLANNERS.weights_file("ppo@other.zip") == Path("other.zip")
    assert PLANNERS.code_digest("ppo@other.zip") == PLANNERS.code_digest("ppo")
    with pytest.raises(ValueError, match="'greedy' has no trained weights"):
        PLANNERS.make("greedy@x.zip")
    with pytest.raises(ValueError, match="needs a weights file after '@'"):
        reconstructor_weights_file("bayes_unet@")
    with pytest.raises(ValueError, match="also given as path="):
        PLANNERS.weights_file("ppo@a.zip", path="b.zip")
    with pytest.raises(ValueError, match="takes no argument 'weights'"):
        RECONSTRUCTORS.register("broken", weights_arg="weights")(lambda model_path=None: None)
    with pytest.raises(KeyError, match="no reconstructor named 'nope'"):
        RECONSTRUCTORS.weights_file("nope")


def test_store_comparison_pairs_episodes_by_cell_across_csv_and_jsonl(tmp_path):
    module = load_script("compare_closed_loop_stores")
    cell = {"planner": "ppo", "reconstructor": "bayes_unet"}
    old = [{"episode": f"e{i}", "budget_km": "1.0", "rmse": 0.1 + 0.01 * i, **cell} for i in range(4)]
    with (tmp_path / "episodes.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(old[0]))
        writer.writeheader()
        writer.writerows(old)
    # the new run: three of the old episodes, each 0.002 worse, one new episode, and a 2 km cell alone
    new = [{**r, "budget_km": 1.0, "rmse": r["rmse"] + 0.002} for r in old[1:]]
    new += [{**old[0], "episode": "e9", "budget_km": 1.0}, {**old[0], "budget_km": 2.0}]
    store = tmp_path / "store"
    store.mkdir()
    (store / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in new))
    (row,) = module.compare(module.load_episodes(tmp_path), module.load_episodes(store))
    assert row["episodes"] == 3 and row["budget_km"] == 1.0
    assert row["rmse_old"] == pytest.approx(0.12) and row["rmse_new"] == pytest.approx(0.122)
    assert row["new_minus_old"] == pytest.approx(0.002) and row["old_better_share"] == 1.0
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no episodes\.jsonl or episodes\.csv"):
        module.load_episodes(tmp_path / "empty")


def test_store_comparison_pairs_a_renamed_planner_with_its_counterpart():
    module = load_script("compare_closed_loop_stores")
    cell = {"budget_km": 1.0, "reconstructor": "bayes_unet"}
    old = [{"episode": f"e{i}", "planner": "lawnmower", "rmse": 0.1, **cell} for i in range(3)]
    new = [{"episode": f"e{i}", "planner": "ppo@runs/x.zip", "rmse": 0.09, **cell} for i in range(3)]
    new += [{"episode": f"e{i}", "planner": "lawnmower", "rmse": 0.5, **cell} for i in range(3)]
    (row,) = module.compare(old, module.pair_planners(new, ["ppo@runs/x.zip=lawnmower"]))
    # the candidate is paired with the old lawnmower, and the new run's own lawnmower is left out
    assert row["planner"] == "lawnmower" and row["episodes"] == 3
    assert row["new_minus_old"] == pytest.approx(-0.01)
    with pytest.raises(ValueError, match="expected NEW=OLD"):
        module.pair_planners(new, ["ppo"])
    with pytest.raises(ValueError, match=r"has no planner \['cmaes'\]"):
        module.pair_planners(new, ["cmaes=ppo"])
