"""Measure the plain GP's hyperprior (:class:`uram_sim.recon.baselines.GPHyperprior`) on a dataset.

Fits the GP by marginal likelihood alone (no prior) to ``--maps`` random maps of the
training split, each from ``--keep`` of its valid cells drawn i.i.d. with the offline
benchmark's scanner noise, and reports the log-normal spread of the fitted length scales,
signal variance and noise, and the mean and variance of the maps' mean levels. At 5 % of
the cells the fits are well determined, so the spread is the maps' own. The defaults of
``GPHyperprior`` are this script's output on ``uram-150``:

    .venv/bin/python scripts/gp_hyperprior.py --out-dir docs/bench/recon-gp-hyperprior/prior

Writes ``fits.csv`` (one row per map) and ``summary.md`` (the ``GPHyperprior`` it implies), atomically.
"""

from __future__ import annotations

import argparse

import numpy as np

from uram_sim.bench.recon_offline import OfflineBenchConfig
from uram_sim.fileio import write_table_report
from uram_sim.recon.baselines import fit_gp, gp_hyperparameters
from uram_sim.recon.belief import Observation
from uram_sim.recon.masks import iid_radio_mask, scanner_readings
from uram_sim.recon.train import load_maps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="uram-150")
    ap.add_argument("--maps", type=int, default=60, help="training maps fitted")
    ap.add_argument("--keep", type=float, default=0.05, help="share of each map's valid cells sampled")
    ap.add_argument("--steps", type=int, default=150, help="optimiser steps per fit")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out-dir", required=True)
    args = ap.parse_args()
    if not 0 < args.keep <= 0.3:
        raise SystemExit(f"--keep {args.keep}: give a share in (0, 0.3]; an exact GP on more cells is slow")

    maps, grid = load_maps(args.dataset, splits=("train",))
    rng = np.random.default_rng(args.seed)
    picked = rng.choice(len(maps.target), min(args.maps, len(maps.target)), replace=False)
    rows = []
    for done, i in enumerate(picked, start=1):
        truth, valid = maps.target[i], maps.valid[i]
        readings = scanner_readings(truth, OfflineBenchConfig().noise_db, rng, None)
        mask = iid_radio_mask(valid, args.keep, rng)
        obs = Observation(
            grid, np.where(mask, readings, 0).astype(np.float32), mask.astype(np.int32), maps.height[i], valid.any(0)
        )
        pts, values, _ = obs.samples()
        fitted = gp_hyperparameters(fit_gp(pts, values, None, args.steps, 0.1))
        rows.append({"map": int(i), "samples": len(values), "mean_level": float(truth[valid].mean())} | fitted)
        print(f"map {done}/{len(picked)}", flush=True)

    def spread(key: str) -> tuple[float, float]:
        logs = np.log([r[key] for r in rows])
        return float(np.exp(np.median(logs))), float(logs.std())

    ls = [spread(f"lengthscale_{a}_m") for a in "xyz"]
    outputscale, noise = spread("outputscale"), spread("noise")
    levels = np.array([r["mean_level"] for r in rows])
    lines = [
        f"# The GP's hyperprior on `{args.dataset}` ({len(rows)} training maps, {args.keep:.0%} of the cells i.i.d.)",
        "",
        "| hyperparameter | median | log-normal spread (std of the log) |",
        "|---|---|---|",
        *(f"| length scale {a} [m] | {m:.1f} | {s:.2f} |" for a, (m, s) in zip("xyz", ls, strict=True)),
        f"| signal variance | {outputscale[0]:.4g} | {outputscale[1]:.2f} |",
        f"| noise variance | {noise[0]:.3g} | {noise[1]:.2f} |",
        "",
        f"Maps' mean level: mean {levels.mean():.3f}, variance {levels.var():.4f}.",
        "",
        "```python",
        "GPHyperprior(",
        f"    lengthscale_m=({ls[0][0]:.1f}, {ls[1][0]:.1f}, {ls[2][0]:.1f}),",
        f"    lengthscale_log_std=({ls[0][1]:.2f}, {ls[1][1]:.2f}, {ls[2][1]:.2f}),",
        f"    outputscale={outputscale[0]:.4g}, outputscale_log_std={outputscale[1]:.2f},",
        f"    noise={noise[0]:.3g}, noise_log_std={noise[1]:.2f},",
        f"    mean_level={levels.mean():.3f}, mean_level_var={levels.var():.4f},",
        ")",
        "```",
    ]
    write_table_report(args.out_dir, "fits.csv", rows, lines)


if __name__ == "__main__":
    main()
