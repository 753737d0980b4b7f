"""The gymnasium environment: API conformance, determinism, budget and masking."""

import gymnasium as gym
import numpy as np
import pytest

import uram_sim.envs  # noqa: F401  (registers the env)
from uram_sim.envs import RadioMappingConfig, RadioMappingEnv, radio_mapping


def _config(**kw):
    base = {"dataset": "fixture", "split": "eval", "budget_km": 0.25, "reconstructor": "idw"}
    return RadioMappingConfig(**(base | kw))


def _run(env, seed, policy=lambda mask, k: int(np.flatnonzero(mask)[k % mask.sum()])):
    obs, info = env.reset(seed=seed)
    trace, done, k = [obs["agent"].copy()], False, 0
    while not done:
        obs, r, term, trunc, info = env.step(policy(env.action_masks(), k))
        trace.append(np.concatenate([obs["agent"], [r, info["rmse"]]]))
        done, k = term or trunc, k + 1
    return trace, info


def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("uram_sim/RadioMapping-v0", config=_config(flight_mode="kinematic"))
    check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("mode", ["mujoco", "kinematic"])
def test_budget_is_never_exceeded_and_episodes_end(mode):
    env = RadioMappingEnv(_config(flight_mode=mode))
    _, info = _run(env, seed=3)
    assert info["distance_m"] == pytest.approx(250.0, abs=1e-6) and info["budget_left_m"] == 0.0
    assert not info["crashed"]
    env.close()


def test_the_same_seed_gives_the_same_episode():
    a, _ = _run(RadioMappingEnv(_config()), seed=5)
    b, _ = _run(RadioMappingEnv(_config()), seed=5)
    c, _ = _run(RadioMappingEnv(_config()), seed=6)
    assert len(a) == len(b) and all(np.allclose(x, y) for x, y in zip(a, b, strict=True))
    assert len(a) != len(c) or not all(np.allclose(x, y) for x, y in zip(a, c, strict=True))


def test_reset_reseeds_a_stochastic_reconstructor_from_the_episode_seed():
    from uram_sim.recon import register_reconstructor
    from uram_sim.recon.baselines import IDWReconstructor

    seeds = []

    @register_reconstructor("test-seeded-idw")
    class SeededIDW(IDWReconstructor):
        def seed(self, seed: int) -> None:
            seeds.append(seed)

    env = RadioMappingEnv(_config(reconstructor="test-seeded-idw", flight_mode="kinematic"))
    start = [env.reset(seed=s)[0]["agent"].copy() for s in (5, 5, 6)]
    assert seeds[0] == seeds[1] != seeds[2]
    # the reconstructor's seed is not drawn from the episode's generator: the start is as without it
    plain = RadioMappingEnv(_config(flight_mode="kinematic"))
    assert np.allclose(plain.reset(seed=5)[0]["agent"], start[0])
    env.close()
    plain.close()


def test_observation_layout_and_masking():
    env = RadioMappingEnv(_config())
    obs, info = env.reset(seed=1)
    assert obs["uncertainty"].shape == (2, 25, 25) and obs["candidates"].shape == (16, 6)
    mask = env.action_masks()
    assert mask.any() and np.array_equal(obs["candidates"][:, 5] == 1.0, mask)
    assert obs["agent"][0] == pytest.approx(1.0)
    assert "rmse" in info and "uncertainty" not in info  # the truth only reaches info, never the observation
    if not mask.all():
        bad = int(np.flatnonzero(~mask)[0])
        _, r, term, _, info = env.step(bad)
        assert info["invalid_action"] and r < 0 and not term and info["distance_m"] == 0.0


def test_fixed_closed_loop_episodes_replay():
    env = RadioMappingEnv(_config())
    episode = env.episodes[0]
    _, info = env.reset(seed=0, options={"episode": episode["id"]})
    assert info["scene"] == episode["scene"]
    assert np.allclose(env._sim.position_m, episode["start_m"], atol=1e-6)


def test_bench_env_reports_steps_per_second_and_shares(tmp_path, capsys):
    import json

    from uram_sim.cli import main

    out = tmp_path / "env.json"
    assert (
        main(
            [
                "bench",
                "env",
                "--dataset",
                "fixture",
                "--split",
                "eval",
                "--reconstructor",
                "idw",
                "--steps",
                "4",
                "--json-out",
                str(out),
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    assert {r["mode"] for r in doc["rows"]} == {"mujoco", "kinematic"}
    for r in doc["rows"]:
        assert r["steps"] == 4 and r["steps_per_s"] > 0
        assert sum(r["shares"].values()) == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("name", ["random", "greedy", "lawnmower", "cmaes", "mcts"])
def test_every_planner_flies_an_episode(name):
    from uram_sim.planning.planners import make_planner

    env = RadioMappingEnv(_config(budget_km=0.15))
    planner = make_planner(name)
    planner.reset(0)
    env.reset(seed=2)
    done = False
    while not done:
        _, _, term, trunc, info = env.step(planner.choose(env.planner_input()))
        assert not info.get("invalid_action")
        done = term or trunc
    assert info["distance_m"] <= 150.0 + 1e-6 and not info["crashed"]


def test_a_step_with_no_valid_candidate_ends_the_episode_where_it_is():
    from uram_sim.planning.prm import Candidates

    env = RadioMappingEnv(_config())
    env.reset(seed=4)
    here = env.position_m
    env.candidates = Candidates(np.tile(here, (16, 1)), np.zeros(16, bool))  # nowhere known to be safe
    with pytest.raises(ValueError, match=r"action 16 is not a candidate's index; pick one in 0\.\.15"):
        env.step(16)
    with pytest.raises(ValueError, match="action -1"):
        env.step(-1)  # not the last candidate, as numpy's indexing would have it
    _, reward, term, _, info = env.step(0)
    # the terminal term on what is left unknown, as at the end of the budget: stopping never pays
    assert term and info["stuck"] and reward == pytest.approx(-env.sigma / env.sigma0) and reward < 0
    assert info["distance_m"] == 0.0
    assert np.allclose(env.position_m, here)


def test_an_episode_that_ends_stuck_with_budget_left_is_charged_the_terminal_term(monkeypatch):
    from uram_sim.planning.prm import Candidates

    env = RadioMappingEnv(_config())
    env.reset(seed=4)
    action = int(np.flatnonzero(env.candidates.valid)[0])
    m = len(env.candidates.valid)

    def nowhere_safe() -> None:  # the PRM finds no safe candidate after this step
        env.candidates = Candidates(np.tile(env.position_m, (m, 1)), np.zeros(m, bool))

    monkeypatch.setattr(env, "_new_candidates", nowhere_safe)

    def blocked(here, *_):  # and the way back is not known to be safe either
        return Candidates(np.tile(here, (m, 1)), np.zeros(m, bool))

    monkeypatch.setattr(radio_mapping, "way_back", blocked)
    _, reward, term, _, info = env.step(action)
    assert term and info["stuck"] and env.budget_left_m > 0
    assert reward == pytest.approx(-env.config.reward_beta * env.sigma / env.sigma0)
    assert info["looks_again"] == 1  # it looked once more before giving up
    assert info["ways_back"] == 0  # and the way back was blocked


def test_a_drone_that_finds_no_way_on_is_offered_the_way_back(monkeypatch):
    from uram_sim.planning.prm import Candidates

    env = RadioMappingEnv(_config())
    env.reset(seed=4)
    came_from = env.position_m
    action = int(np.flatnonzero(env.candidates.valid)[0])
    m = len(env.candidates.valid)

    def nowhere_safe() -> None:  # the PRM finds no safe candidate after this step
        env.candidates = Candidates(np.tile(env.position_m, (m, 1)), np.zeros(m, bool))

    monkeypatch.setattr(env, "_new_candidates", nowhere_safe)
    _, _, term, _, info = env.step(action)
    assert not term and not info["stuck"] and info["looks_again"] == 1 and info["ways_back"] == 1
    assert env.candidates.valid.tolist() == [True] + [False] * (m - 1)
    assert np.array_equal(env.candidates.points_m[0], came_from)
    _, _, _, _, info = env.step(0)
    assert np.linalg.norm(env.position_m - came_from) < 0.5 and info["distance_m"] > 0


def test_a_drone_that_runs_out_of_candidates_looks_again_before_it_gives_up(monkeypatch):
    from uram_sim.mapping.occupancy import OccupancyMap

    env = RadioMappingEnv(_config())
    env.reset(seed=4)
    action = int(np.flatnonzero(env.candidates.valid)[0])
    fuse = env._fuse

    def forget_the_flight(frames):  # the step's own frames are lost: the drone knows no free space
        monkeypatch.setattr(env, "_fuse", fuse)
        env.occupancy = OccupancyMap(env.occupancy.grid)

    monkeypatch.setattr(env, "_fuse", forget_the_flight)
    _, _, term, _, info = env.step(action)
    # the frame taken where it stopped shows it a way on
    assert info["looks_again"] == 1 and not info["stuck"] and not term
    assert env.candidates.valid.any() and env.occupancy.counts()["free"] > 0
