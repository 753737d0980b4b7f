"""The transformer actor–critic: equivariance, masking, and a PPO smoke run."""

import json

import numpy as np
import pytest
import torch

from uram_sim.policy.network import CandidateTransformer, fourier_features


def _batch(b=3, m=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    cands = torch.rand(b, m, 6, generator=g)
    cands[..., 5] = (torch.rand(b, m, generator=g) > 0.3).float()
    cands[:, 0, 5] = 1.0
    return torch.rand(b, 4, 12, 12, generator=g), torch.rand(b, 4, generator=g), cands


def test_permutation_equivariance_and_masking():
    torch.manual_seed(0)
    net = CandidateTransformer(4).eval()
    u, agent, cands = _batch()
    logits, value = net(u, agent, cands)
    perm = torch.randperm(cands.shape[1])
    logits_p, value_p = net(u, agent, cands[:, perm])
    assert torch.allclose(logits_p, logits[:, perm], atol=1e-4)
    assert torch.allclose(value_p, value, atol=1e-4)
    invalid = cands[..., 5] < 0.5
    assert (logits[invalid] < -1e7).all() and (logits[~invalid] > -1e7).all()
    probs = torch.softmax(logits, dim=1)
    assert torch.allclose(probs[invalid], torch.zeros_like(probs[invalid]))


def test_fourier_features_follow_the_paper():
    u = torch.tensor([[0.25, 0.5, 1.0]])
    f = fourier_features(u, 4)  # bands: sin(πu), cos(πu), sin(2πu), cos(2πu)
    assert f.shape == (1, 12)
    assert torch.allclose(f[0, :3], torch.sin(torch.pi * u[0]))
    assert torch.allclose(f[0, 3:6], torch.cos(torch.pi * u[0]))
    assert torch.allclose(f[0, 6:9], torch.sin(2 * torch.pi * u[0]))
    assert torch.allclose(f[0, 9:12], torch.cos(2 * torch.pi * u[0]))


@pytest.mark.slow
def test_ppo_runs_with_the_policy_on_the_env():
    from stable_baselines3 import PPO

    from uram_sim.envs import RadioMappingConfig, RadioMappingEnv
    from uram_sim.policy.sb3_policy import CandidatePolicy

    env = RadioMappingEnv(
        RadioMappingConfig(dataset="fixture", split="rl", budget_km=0.2, reconstructor="idw", flight_mode="kinematic")
    )
    model = PPO(
        CandidatePolicy,
        env,
        n_steps=16,
        batch_size=8,
        n_epochs=1,
        learning_rate=3e-4,
        gamma=0.99,
        gae_lambda=0.97,
        clip_range=0.2,
        vf_coef=0.5,
        ent_coef=0.01,
        max_grad_norm=0.5,
        seed=0,
        device="cpu",
    )
    model.learn(total_timesteps=32)
    obs, _ = env.reset(seed=1)
    for _ in range(5):
        action, _ = model.predict(obs, deterministic=False)
        assert env.action_masks()[int(action)]
        obs, _, term, trunc, _ = env.step(int(action))
        if term or trunc:
            obs, _ = env.reset()
    assert np.isfinite(model.logger.name_to_value.get("train/value_loss", 0.0))


def test_ppo_config_refuses_training_on_the_scored_or_evaluation_scenes():
    from uram_sim.envs import RadioMappingConfig
    from uram_sim.policy.train import PPOConfig

    with pytest.raises(ValueError, match="closed-loop benchmark scores on"):
        PPOConfig(env=RadioMappingConfig(split="eval"), eval_split="rl")
    with pytest.raises(ValueError, match="would not be held out"):
        PPOConfig(env=RadioMappingConfig(split="train"), eval_split="train")
    assert PPOConfig(env=RadioMappingConfig(split="train"), eval_split="rl").env.split == "train"


@pytest.mark.slow
def test_train_policy_writes_the_agent_and_resumes(tmp_path):
    from uram_sim.envs import RadioMappingConfig
    from uram_sim.policy.train import PPOConfig, train_policy

    env = RadioMappingConfig(dataset="fixture", split="rl", budget_km=0.1, reconstructor="idw", flight_mode="kinematic")
    cfg = PPOConfig(
        env=env,
        out_dir=str(tmp_path / "agent"),
        total_steps=16,
        n_envs=1,
        n_steps=16,
        batch_size=8,
        n_epochs=1,
        eval_every=8,
        eval_episodes=1,
    )
    result = train_policy(cfg)
    assert {"eval_rmse", "eval_sigma", "eval_crash_share"} <= set(result)
    out = tmp_path / "agent"
    written = {p.name for p in out.iterdir()}
    assert {"checkpoint.zip", "model.zip", "eval.csv", "progress.csv", "learning_curve.png"} <= written
    assert {"train_config.json", "tensorboard"} <= written
    # the shipped policy flies through the planner interface, like every baseline
    from uram_sim.envs import RadioMappingEnv
    from uram_sim.envs.rollout import run_episode
    from uram_sim.planning.planners import make_planner

    flown = run_episode(RadioMappingEnv(env), make_planner("ppo", path=out / "model.zip"), seed=3)
    assert flown.planner == "ppo" and 0 < flown.distance_m <= 100.0 + 1e-6
    # a copy cut short (the shipped file, a download that stopped) names itself and the fix
    model = (out / "model.zip").read_bytes()
    (tmp_path / "torn.zip").write_bytes(model[: len(model) // 2])
    with pytest.raises(ValueError, match=r"torn.zip cannot be read as a trained policy .*uram-sim train policy"):
        make_planner("ppo", path=tmp_path / "torn.zip")
    rows_before = len((out / "eval.csv").read_text().splitlines())
    train_policy(replace_steps(cfg, 32))
    assert len((out / "eval.csv").read_text().splitlines()) > rows_before
    assert "earlier" not in json.loads((out / "train_config.json").read_text())  # the same run, continued
    # resumed under other settings (fine-tuning): they apply, and the earlier ones are kept
    from dataclasses import replace

    from stable_baselines3 import PPO

    train_policy(replace(cfg, total_steps=48, learning_rate=1e-5, env=replace(env, budget_km=0.12)))
    assert PPO.load(out / "checkpoint.zip", device="cpu").learning_rate == 1e-5
    checkpoint = (out / "checkpoint.zip").read_bytes()
    (out / "checkpoint.zip").write_bytes(checkpoint[: len(checkpoint) // 2])
    with pytest.raises(ValueError, match=r"checkpoint.zip cannot be read as a training checkpoint .*--restart"):
        train_policy(replace(cfg, total_steps=64))
    (out / "checkpoint.zip").write_bytes(checkpoint)
    doc = json.loads((out / "train_config.json").read_text())
    assert doc["learning_rate"] == 1e-5 and doc["env"]["budget_km"] == 0.12
    assert [(e["learning_rate"], e["env"]["budget_km"]) for e in doc["earlier"]] == [(3e-4, 0.1)]
    # a checkpoint of another network is not resumed under this one's settings
    from uram_sim.policy.network import PolicyNetConfig

    with pytest.raises(ValueError, match="holds another network"):
        train_policy(replace(cfg, total_steps=64, net=PolicyNetConfig(lookahead=(0.1,))))


def replace_steps(cfg, steps):
    from dataclasses import replace

    return replace(cfg, total_steps=steps)


def test_lookahead_reads_the_uncertainty_past_each_candidate():
    from uram_sim.policy.network import PolicyNetConfig

    net = CandidateTransformer(4, PolicyNetConfig(lookahead=(0.0, 0.2, 0.4), lookahead_windows=(1, 5)))
    u = torch.zeros(1, 4, 50, 50)
    u[:, :, 20:30, 45:50] = 5.0  # an uncertain patch at the east edge (columns are x), rows 20-30 (y)
    agent = torch.tensor([[1.0, 0.5, 0.5, 0.5]])
    # two candidates 0.1 from the drone: one heading east toward the patch, one west away from it
    xyz = torch.tensor([[[0.6, 0.5, 0.5], [0.4, 0.5, 0.5]]])
    readings = net._lookahead(torch.log1p(u), xyz, xyz - agent[:, None, 1:4])
    assert readings.shape == (1, 2, 6)
    east, west = readings[0, 0].reshape(2, 3), readings[0, 1].reshape(2, 3)
    # unsmoothed (window 1): nothing at the candidate or 0.2 past it, the patch 0.4 past it (x = 1.0)
    assert torch.allclose(east[0, :2], torch.zeros(2)) and east[0, 2] > 0.5
    assert torch.allclose(west, torch.zeros_like(west))  # off the map and away from the patch
    with pytest.raises(ValueError, match="odd positive"):
        PolicyNetConfig(lookahead=(0.1,), lookahead_windows=(4,))


def test_warm_start_adds_lookahead_inputs_without_changing_the_policy():
    from stable_baselines3 import PPO

    from uram_sim.policy.planner import DEFAULT_POLICY
    from uram_sim.policy.sb3_policy import CandidatePolicy
    from uram_sim.policy.train import warm_start

    source = PPO.load(DEFAULT_POLICY, device="cpu").policy
    seeded = CandidatePolicy(
        source.observation_space,
        source.action_space,
        lambda _: 1e-4,
        net_config={"lookahead": (0.0, 0.1, 0.3), "lookahead_windows": (5, 15)},
    )
    warm_start(seeded, DEFAULT_POLICY)
    m = source.observation_space["candidates"].shape[0]
    u, agent, cands = _batch(b=4, m=m)
    u = torch.nn.functional.interpolate(u, size=source.observation_space["uncertainty"].shape[1:]) * 3.0
    with torch.no_grad():
        before, after = source.net(u, agent, cands), seeded.net(u, agent, cands)
    assert torch.allclose(before[0], after[0], atol=1e-5) and torch.allclose(before[1], after[1], atol=1e-5)
    # and it learns from them: the new inputs get gradients
    seeded.net(u, agent, cands)[0].masked_fill(cands[..., 5] < 0.5, 0.0).sum().backward()
    first = seeded.net.token_mlp[0].weight
    assert first.grad[:, -6:].abs().sum() > 0
    other = CandidatePolicy(
        source.observation_space, source.action_space, lambda _: 1e-4, net_config={"d_model": 32, "heads": 4}
    )
    with pytest.raises(ValueError, match="warm starts only add lookahead inputs"):
        warm_start(other, DEFAULT_POLICY)
