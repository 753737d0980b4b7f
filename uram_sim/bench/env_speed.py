"""Decision steps per second of the environment and where each step's time goes.

One run per flight mode on the same scenes and seeds: steps/s, and the shares of the step
spent flying (physics and control), capturing depth frames, sampling the scanner, fusing
frames into the height map and occupancy, updating the belief, and drawing candidates.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from uram_sim.envs.radio_mapping import RadioMappingConfig, RadioMappingEnv


def run_env_benchmark(config: RadioMappingConfig, steps: int = 40, seed: int = 0, threads: int = 1) -> dict[str, Any]:
    """Measure ``steps`` decision steps per flight mode (random valid actions) on ``threads``
    torch threads (1: the one-core figure PPO's parallel environments each get)."""
    import torch

    torch.set_num_threads(threads)
    rows = []
    for mode in ("mujoco", "kinematic"):
        env = RadioMappingEnv(replace(config, flight_mode=mode))
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        for k in env.timings:
            env.timings[k] = 0.0
        done, n, t0 = False, 0, time.perf_counter()
        episodes = 1
        while n < steps:
            if done:
                env.reset(seed=seed + episodes)
                episodes += 1
            mask = env.action_masks()
            _, _, term, trunc, _ = env.step(int(rng.choice(np.flatnonzero(mask))))
            done, n = term or trunc, n + 1
        wall = time.perf_counter() - t0
        total = sum(env.timings.values())
        rows.append(
            {
                "mode": mode,
                "steps": n,
                "episodes": episodes,
                "seconds": round(wall, 3),
                "steps_per_s": round(n / wall, 2),
                "shares": {k: round(v / max(total, 1e-12), 3) for k, v in env.timings.items()},
            }
        )
        env.close()
    return {
        "dataset": config.dataset,
        "split": config.split,
        "reconstructor": config.reconstructor,
        "torch_threads": threads,
        "camera": {"resolution": list(config.camera.resolution), "min_move_m": config.camera.min_move_m},
        "rows": rows,
    }


def env_benchmark_markdown(result: dict[str, Any]) -> str:
    keys = list(result["rows"][0]["shares"])
    lines = [
        f"Reconstructor {result['reconstructor']}, dataset {result['dataset']} ({result['split']}), "
        f"{result['torch_threads']} torch thread(s).",
        "",
        "| mode | steps/s | " + " | ".join(keys) + " |",
        "|---|---|" + "---|" * len(keys),
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['mode']} | {r['steps_per_s']} | " + " | ".join(f"{100 * r['shares'][k]:.0f} %" for k in keys) + " |"
        )
    return "\n".join(lines)
