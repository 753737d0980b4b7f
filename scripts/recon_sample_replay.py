"""Replay closed-loop episodes' samples prefix by prefix: how a reconstructor's RMSE changes
with the radio samples alone, the height map held fixed.

Each episode is flown once in MuJoCo (the manifest's evaluation episodes, first transmitter
of each scene, the given planner and budget; the planner sees IDW's belief, so the flight
does not depend on the reconstructors scored). Its samples are then rasterised after 1/8,
2/8, … of the decision steps and given, with the episode's final height map (or the true
one, ``--true-heights``), to every reconstructor. A reconstructor whose RMSE rises as the
same flight goes on is hurt by the samples themselves, not by the geometry the drone
gathered or by a planner reacting to its belief.

Writes ``replay.csv`` (one row per episode, share of the steps and reconstructor) and
``README.md`` (the means), atomically.

    MUJOCO_GL=egl .venv/bin/python scripts/recon_sample_replay.py --planner random --budget-km 4 \\
        --episodes 4 --out-dir docs/bench/recon-sample-replay/random-4km
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from uram_sim.bench.closed_loop import ClosedLoopConfig, episode_list
from uram_sim.city.cuboids import cuboid_city
from uram_sim.city.raster import rasterize_city
from uram_sim.envs.radio_mapping import RadioMappingConfig, RadioMappingEnv
from uram_sim.envs.rollout import run_episode
from uram_sim.fileio import atomic_write_csv, atomic_write_text
from uram_sim.mapping.measurements import Measurements, rasterize_measurements
from uram_sim.planning.planners import make_planner
from uram_sim.recon.belief import Observation
from uram_sim.recon.registry import make_reconstructor

STEP_SHARES = np.linspace(0.125, 1.0, 8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--planner", default="random")
    parser.add_argument("--budget-km", type=float, default=4.0)
    parser.add_argument("--episodes", type=int, default=4, help="the first this many scenes' first episodes")
    parser.add_argument("--reconstructors", default="spectrum_surveying,bayes_unet")
    parser.add_argument("--true-heights", action="store_true", help="give the true height map instead")
    parser.add_argument("--out-dir", required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    names = args.reconstructors.split(",")
    recs = {n: make_reconstructor(n) for n in names}
    env = RadioMappingEnv(
        RadioMappingConfig(dataset=args.dataset, split="eval", budget_km=args.budget_km, reconstructor="idw")
    )
    planner = make_planner(args.planner)
    rows = []
    for ep in episode_list(ClosedLoopConfig(dataset=args.dataset, tx_per_scene=1))[: args.episodes]:
        run_episode(env, planner, seed=int(ep["seed"]), episode=ep["id"])
        truth, valid, final = env.truth, env.scene.valid, env.observation
        if args.true_heights:
            # the height map the training maps and the offline benchmark's full geometry use
            height = rasterize_city(cuboid_city(env.scene.city).boxes, env.grid).height_m.astype(np.float32)
            seen = np.ones(env.grid.shape, bool)
        else:
            height, seen = final.height_m, final.height_observed
        steps = len(env.samples)  # the start's sample, then one batch per decision step
        for share in STEP_SHARES:
            upto = max(1, round(share * steps))
            grid_obs = rasterize_measurements(Measurements.concatenate(env.samples[:upto]), env.grid)
            obs = Observation.from_gain_db(env.grid, grid_obs.mean_db, grid_obs.count, height, seen)
            for name, rec in recs.items():
                err = (rec.reconstruct(obs).mean - truth)[valid]
                rows.append(
                    {
                        "episode": ep["id"],
                        "step_share": float(share),
                        "observed_cells": int((grid_obs.count > 0).sum()),
                        "reconstructor": name,
                        "rmse": float(np.sqrt(np.mean(err**2))),
                    }
                )
        print(f"{ep['id']}: {steps - 1} steps replayed", flush=True)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_csv(out / "replay.csv", rows)
    atomic_write_text(out / "README.md", report(rows, args, names))


def report(rows: list[dict], args: argparse.Namespace, names: list[str]) -> str:
    by = defaultdict(list)
    cells = defaultdict(list)
    for r in rows:
        by[(r["reconstructor"], r["step_share"])].append(r["rmse"])
        cells[r["step_share"]].append(r["observed_cells"])
    episodes = len({r["episode"] for r in rows})
    heights = "the true height map" if args.true_heights else "the episode's final height map"
    lines = [
        f"# Samples replayed: {args.planner}, {args.budget_km:g} km, {episodes} episodes, {heights}",
        "",
        "Mean RMSE (normalised) over the episodes after the first share of the decision steps.",
        "",
        "| share of steps | observed cells | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for share in STEP_SHARES:
        vals = " | ".join(f"{np.mean(by[(n, float(share))]):.4f}" for n in names)
        lines.append(f"| {share:.3f} | {np.mean(cells[float(share)]):.0f} | {vals} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
