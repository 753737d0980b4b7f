"""PPO training of the transformer policy (paper Algorithm 3), readable top to bottom.

The environments draw episodes from the dataset's RL subset (10 test-split scenes × 10
transmitters, paper §VI-C), or from the reconstructors' training scenes (``env.split =
"train"``), never from the evaluation scenes, with the Stage I reconstructor frozen; parallel
environments run in subprocesses. Every ``eval_every`` steps the policy flies held-out
episodes of another split (by default the evaluation scenes' closed-loop episodes), and the
mean final RMSE and Σ go to ``eval.csv``; training progress goes to ``progress.csv`` and
``learning_curve.png``.
Checkpoints are written atomically; ``resume=True`` continues from the last one.
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from uram_sim.envs.radio_mapping import RadioMappingConfig, RadioMappingEnv
from uram_sim.envs.rollout import run_episode
from uram_sim.fileio import atomic_write_bytes, atomic_write_text, load_saved
from uram_sim.policy.network import PolicyNetConfig
from uram_sim.policy.planner import PolicyPlanner, load_policy
from uram_sim.settings import changed_settings
from uram_sim.training_log import write_training_log


@dataclass(frozen=True)
class PPOConfig:
    """Settings of ``uram-sim train policy`` (the paper's RL hyperparameters as defaults).

    Attributes:
        env: The environment (its split is the training split).
        eval_split: Split of the held-out evaluation episodes (its fixed closed-loop episodes, or
            seeded draws where it has none).
        eval_episodes: Held-out episodes per evaluation.
        out_dir: Where the agent goes.
        total_steps: Environment steps to train for.
        n_envs: Parallel environments (subprocesses when more than one).
        learning_rate: Adam step size.
        gamma: Discount factor.
        gae_lambda: GAE λ.
        clip_range: PPO clip ε.
        vf_coef: c1, value-loss weight.
        ent_coef: c2, entropy weight.
        max_grad_norm: Gradient clipping.
        batch_size: Minibatch size.
        n_epochs: Epochs per update.
        n_steps: Rollout length per update (over all environments).
        eval_every: Steps between evaluations.
        seed: Seed of everything.
        net: Sizes of the actor–critic (``lookahead`` gives its tokens what lies past each
            candidate).
        init_from: A trained policy (``model.zip``) whose weights seed a fresh run
            (:func:`warm_start`); a run that resumes from its checkpoint ignores it.
    """

    env: RadioMappingConfig = field(default_factory=RadioMappingConfig)
    eval_split: str = "eval"
    eval_episodes: int = 10
    out_dir: str = "agents/ppo_transformer"
    total_steps: int = 200_000
    n_envs: int = 2
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.97
    clip_range: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.01
    max_grad_norm: float = 0.5
    batch_size: int = 128
    n_epochs: int = 4
    n_steps: int = 1024
    eval_every: int = 10_000
    seed: int = 0
    net: PolicyNetConfig = field(default_factory=PolicyNetConfig)
    init_from: str | None = None

    def __post_init__(self) -> None:
        if self.env.split == "eval":
            raise ValueError(
                "env.split is 'eval', the scenes the closed-loop benchmark scores on; "
                "train on 'rl' (the paper's RL subset) or 'train' (--split)"
            )
        if self.eval_split == self.env.split:
            raise ValueError(
                f"eval_split {self.eval_split!r} is the training split, so the evaluation would not be held out; "
                "pick another split (--eval-split)"
            )
        for name in ("n_envs", "eval_every", "eval_episodes", "n_steps", "batch_size", "n_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)!r}")
        if self.init_from is not None and not Path(self.init_from).is_file():
            raise FileNotFoundError(
                f"init_from {self.init_from!r} is not a file; pass a model.zip written by `uram-sim train policy`"
            )


def _make_env(cfg: RadioMappingConfig, seed: int, threads: int | None = None):
    def make() -> RadioMappingEnv:
        from stable_baselines3.common.monitor import Monitor

        if threads is not None:  # an environment subprocess: one core each
            import torch

            torch.set_num_threads(threads)

        env = Monitor(RadioMappingEnv(cfg))
        env.reset(seed=seed)
        return env

    return make


def evaluate_policy(model: Any, cfg: RadioMappingConfig, episodes: list[dict[str, Any]]) -> dict[str, float]:
    """Mean final RMSE, Σ and crash share of ``model`` on fixed closed-loop episodes."""
    env = RadioMappingEnv(cfg)
    planner = PolicyPlanner(model=model)
    results = [run_episode(env, planner, seed=ep["seed"], episode=ep["id"]) for ep in episodes]
    env.close()
    rmse = [r.rmse for r in results]
    return {
        "eval_rmse": float(np.mean(rmse)),
        "eval_rmse_std": float(np.std(rmse)),
        "eval_sigma": float(np.mean([r.sigma for r in results])),
        "eval_crash_share": sum(r.crashed for r in results) / max(1, len(results)),
    }


def train_policy(cfg: PPOConfig, resume: bool = True) -> dict[str, Any]:
    """Train (or continue) the PPO policy; returns the last evaluation."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from uram_sim.policy.sb3_policy import CandidatePolicy

    # the learner's updates run while the environment processes wait, so they get every core
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # the held-out environment is made here first, so a bad dataset or reconstructor is told in
    # this process, not as a broken pipe from the environment subprocesses
    eval_cfg = replace(cfg.env, split=cfg.eval_split)
    held_out = RadioMappingEnv(eval_cfg).episodes[: cfg.eval_episodes]
    factories = [_make_env(cfg.env, cfg.seed + i, 1 if cfg.n_envs > 1 else None) for i in range(cfg.n_envs)]
    venv = SubprocVecEnv(factories) if cfg.n_envs > 1 else DummyVecEnv(factories)
    if not held_out:  # a split without fixed closed-loop episodes: seeded draws, the same every time
        held_out = [{"id": None, "seed": 10_000 + i} for i in range(cfg.eval_episodes)]
    ckpt = out / "checkpoint.zip"
    ppo_kwargs = {
        "learning_rate": cfg.learning_rate,
        "gamma": cfg.gamma,
        "gae_lambda": cfg.gae_lambda,
        "clip_range": cfg.clip_range,
        "vf_coef": cfg.vf_coef,
        "ent_coef": cfg.ent_coef,
        "max_grad_norm": cfg.max_grad_norm,
        "batch_size": cfg.batch_size,
        "n_epochs": cfg.n_epochs,
        "n_steps": max(1, cfg.n_steps // cfg.n_envs),
        "seed": cfg.seed,
        "device": "cpu",
        "verbose": 1,  # a table per rollout: the training's progress
        "policy_kwargs": {"net_config": asdict(cfg.net)},
    }
    resumed = resume and ckpt.is_file()
    if resumed:
        # the checkpoint's weights, optimiser state and step count under this run's settings:
        # without the overrides PPO.load brings back the saved hyperparameters, and a resumed
        # run with another learning rate or rollout length would ignore them
        settings = {k: v for k, v in ppo_kwargs.items() if k not in ("seed", "device", "verbose", "policy_kwargs")}
        model = load_saved(
            ckpt,
            lambda path: PPO.load(path, env=venv, device="cpu", custom_objects=settings),
            what="training checkpoint",
            fix="start the training afresh (--restart) or use another --out-dir",
        )
        if model.policy.net_config != cfg.net:
            venv.close()
            raise ValueError(
                f"{ckpt} holds another network ({model.policy.net_config}) than this run's ({cfg.net}); "
                "resume it with its own settings (--lookahead), or start afresh (--restart, --init-from)"
            )
    else:
        model = PPO(CandidatePolicy, venv, **ppo_kwargs)
        if cfg.init_from is not None:
            warm_start(model.policy, cfg.init_from)
    write_train_config(out / "train_config.json", asdict(cfg), resumed)
    # a resumed run keeps the logs up to its checkpoint; a fresh one starts them again
    evals = [r for r in _read_csv(out / "eval.csv") if resumed and r["step"] <= model.num_timesteps]
    progress = [r for r in _read_csv(out / "progress.csv") if resumed and r["step"] <= model.num_timesteps]

    class Periodic(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    progress.append(
                        {
                            "step": self.num_timesteps,
                            "episode_return": info["episode"]["r"],
                            "final_rmse": info.get("rmse"),
                            "final_sigma": info.get("sigma"),
                        }
                    )
            if (
                self.num_timesteps // cfg.eval_every
                > (self.num_timesteps - self.training_env.num_envs) // cfg.eval_every
            ):
                evals.append({"step": self.num_timesteps, **evaluate_policy(self.model, eval_cfg, held_out)})
                _save(self.model, out, evals, progress)
            return True

    remaining = max(0, cfg.total_steps - model.num_timesteps)
    if remaining:
        model.learn(total_timesteps=remaining, callback=Periodic(), reset_num_timesteps=False)
    evals.append({"step": model.num_timesteps, **evaluate_policy(model, eval_cfg, held_out)})
    _save(model, out, evals, progress, final=True)
    venv.close()
    return evals[-1]


def warm_start(policy: Any, source: str | Path) -> None:
    """Seed ``policy``'s weights from the trained policy at ``source``.

    Weights of equal shape are copied. A layer that reads more inputs than the source's (the
    token MLP's first layer, when ``lookahead`` appends its readings to the token's inputs)
    gets the source's weights on the inputs they share and zeros on the new ones, so the
    seeded network starts out computing exactly what the source did.

    Raises:
        ValueError: the two networks differ otherwise (other sizes, other layers).
    """
    import torch

    before = load_policy(source).policy.state_dict()
    after = policy.state_dict()
    if set(before) != set(after):
        raise ValueError(
            f"{source}: its network's layers differ from this run's ({sorted(set(before) ^ set(after))}); "
            "warm starts only add lookahead inputs to the same sizes"
        )
    seeded = {}
    for name, value in after.items():
        old = before[name]
        if old.shape == value.shape:
            seeded[name] = old
        elif value.ndim == 2 and old.shape[0] == value.shape[0] and old.shape[1] < value.shape[1]:
            seeded[name] = torch.cat([old, old.new_zeros(old.shape[0], value.shape[1] - old.shape[1])], dim=1)
        else:
            raise ValueError(
                f"{source}: layer {name} has shape {tuple(old.shape)}, this run's {tuple(value.shape)}; "
                "warm starts only add lookahead inputs to the same sizes"
            )
    policy.load_state_dict(seeded)


def write_train_config(path: Path, doc: dict[str, Any], resumed: bool) -> None:
    """Write the run's settings to ``path``. A run resumed under other settings than the
    checkpoint's (fine-tuning at another budget, say) keeps the earlier ones under ``earlier``,
    oldest first, so the file still tells every setting the weights were trained under."""
    doc = json.loads(json.dumps(doc, default=str))
    earlier: list[dict[str, Any]] = []
    if resumed and path.is_file():
        before = json.loads(path.read_text(encoding="utf-8"))
        earlier = before.pop("earlier", [])
        # how far a run goes and where it is written do not change what it trains
        changed = changed_settings(before, doc, ignored=("total_steps", "out_dir"))
        if changed:
            print(f"train policy: resuming {path.parent}/ with other {', '.join(changed)} than its checkpoint's")
            earlier.append(before)
    atomic_write_text(path, json.dumps(doc | ({"earlier": earlier} if earlier else {}), indent=1) + "\n")


def _save(
    model: Any, out: Path, evals: list[dict[str, Any]], progress: list[dict[str, Any]], final: bool = False
) -> None:
    buffer = io.BytesIO()
    model.save(buffer)
    atomic_write_bytes(out / "checkpoint.zip", buffer.getvalue())
    if final:  # the shipped policy (what `make_planner("ppo")` loads)
        atomic_write_bytes(out / "model.zip", buffer.getvalue())
    write_training_log(out, evals, "eval.csv", step_key="step")
    write_training_log(out, progress, "progress.csv", step_key="step")
    _plot(out / "learning_curve.png", evals, progress)


def _read_csv(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [{k: float(v) if v not in ("", "None") else None for k, v in r.items()} for r in csv.DictReader(f)]


def _plot(path: Path, evals: list[dict[str, Any]], progress: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")  # labels clear of the other axes
    if progress:
        a.plot([r["step"] for r in progress], [r["episode_return"] for r in progress], ".", alpha=0.4)
    a.set_xlabel("environment steps")
    a.set_ylabel("training episode return")
    if evals:
        b.plot([r["step"] for r in evals], [r["eval_rmse"] for r in evals], "o-")
    b.set_xlabel("environment steps")
    b.set_ylabel("held-out final RMSE (normalised)")
    for ax in (a, b):
        ax.grid(alpha=0.3)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
