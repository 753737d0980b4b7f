"""Fly one seeded closed-loop episode and write what a person opens: an MP4, a Rerun ``.rrd``,
a JSON summary and a PNG of the final belief (``uram-sim render``, ``uram-sim demo``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from uram_sim.envs.radio_mapping import RadioMappingConfig, RadioMappingEnv
from uram_sim.envs.rollout import EpisodeResult, run_episode
from uram_sim.fileio import atomic_write_bytes, atomic_write_text
from uram_sim.planning.planners import make_planner
from uram_sim.preflight import check_answers_grid, check_planner_reads, empty_observation
from uram_sim.sim.flight import Trajectory
from uram_sim.viz.episode import EpisodeVideoConfig, belief_png, write_episode_video
from uram_sim.viz.recording import write_episode_recording


@dataclass(frozen=True)
class RenderConfig:
    """What to fly and what to write.

    Attributes:
        env: The environment (dataset, split, budget, reconstructor, flight mode, ...).
        planner: Registered planner name (``ppo`` is the trained policy).
        episode: A closed-loop episode id of the manifest (``None``: the split's first one, or a
            drawn episode when the split has none).
        seed: Episode seed when ``episode`` is not given.
        out_dir: Folder of the outputs.
        video: Write ``episode.mp4``; ``recording`` ``episode.rrd``.
        video_config: Frame rate and sizes of the MP4.
    """

    env: RadioMappingConfig = field(default_factory=lambda: RadioMappingConfig(split="eval"))
    planner: str = "ppo"
    episode: str | None = None
    seed: int = 0
    out_dir: str = "render-output"
    video: bool = True
    recording: bool = True
    video_config: EpisodeVideoConfig = field(default_factory=EpisodeVideoConfig)


def render_episode(cfg: RenderConfig, progress: Any = print) -> dict[str, Any]:
    """Fly the episode with its history and write the outputs; returns the summary."""
    env = RadioMappingEnv(cfg.env)
    planner = make_planner(cfg.planner)
    # parts trained for another grid fail in the episode's first step, deep inside torch or SB3
    check_answers_grid(cfg.env.reconstructor, env.reconstructor, empty_observation(env.grid), cfg.env.dataset)
    check_planner_reads(cfg.planner, planner, env.observation_space, cfg.env.dataset, env.grid)
    episode, seed = cfg.episode, cfg.seed
    if episode is None and env.episodes:
        episode, seed = env.episodes[0]["id"], int(env.episodes[0]["seed"])
    elif episode is not None:
        match = next((e for e in env.episodes if e["id"] == episode), None)
        seed = int(match["seed"]) if match is not None else seed
    result: EpisodeResult = run_episode(env, planner, seed=seed, episode=episode, keep_history=True)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    flown = Trajectory.concatenate([h.trajectory for h in result.history])
    final = result.history[-1] if result.history else None
    summary = result.row() | {
        "sigma_reduction": 1.0 - result.sigma / max(result.sigma0, 1e-12),
        "env": {k: v for k, v in vars(cfg.env).items() if isinstance(v, (str, int, float, bool, tuple))},
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1, default=str) + "\n")
    written.append(out / "summary.json")
    if final is not None:
        atomic_write_bytes(
            out / "belief.png", belief_png(env.truth, final.mean, final.uncertainty, env.grid, flown.pos_m[:, :2])
        )
        written.append(out / "belief.png")
        progress(
            f"flew {result.distance_m:.0f} m in {result.steps} steps: RMSE {result.rmse:.4f} ({result.rmse_db:.2f} dB)"
        )
        if cfg.video:
            written.append(
                write_episode_video(
                    env.scene.sim_scene,
                    result,
                    env.truth,
                    env.grid,
                    out / "episode.mp4",
                    cfg.video_config,
                    poster_path=out / "episode.png",
                )
            )
            written.append(out / "episode.png")
        if cfg.recording:
            written.append(write_episode_recording(env.scene.city, result, env.truth, env.grid, out / "episode.rrd"))
    env.close()
    for p in written:
        progress(f"wrote {p}")
    return summary


def demo_config(out_dir: str = "demo-output", seed: int = 0) -> RenderConfig:
    """The demo: the trained policy with the Bayesian UNet on the first test episode of uram-150, B = 1 km."""
    env = RadioMappingConfig(split="eval", budget_km=1.0, reconstructor="bayes_unet", flight_mode="mujoco")
    return replace(RenderConfig(), env=env, planner="ppo", out_dir=out_dir, seed=seed)
