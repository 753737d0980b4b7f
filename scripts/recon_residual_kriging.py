"""Session 6's experiment: condition the Bayesian UNet's belief on its own samples.

The UNet is taken as a Gaussian-process prior with its mean and the covariance
``a·√(U(x)·U(x'))·Matérn-5/2(|x − x'| / ℓ)`` (U its uncertainty), and conditioned on the
observed cells with the scanner noise. Printed per (mask, a, ℓ): RMSE (root of the mean
squared per-field RMSE), 90 % coverage, Spearman and seconds per update, beside the UNet
alone and, with ``--gp``, the plain GP on the same masks and two ways of combining it with
the UNet (session 13): a GP fitted per episode by likelihood alone (``gp_ml``: the plain
GP's hyperprior is for radio maps, not for residuals) to the residuals of the samples to
the UNet's mean, added to that mean; and the average of the UNet's and the GP's means. The
numbers are in ``agents/bayes_unet/card.md``; none was adopted.

    .venv/bin/python scripts/recon_residual_kriging.py --fields 12 --gp
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch

from uram_sim.bench.recon_offline import belief_metrics, benchmark_fields
from uram_sim.radio.field import CLIP_DB
from uram_sim.recon.baselines import cell_points
from uram_sim.recon.belief import Observation
from uram_sim.recon.masks import iid_radio_mask, trajectory_radio_mask
from uram_sim.recon.registry import make_reconstructor
from uram_sim.recon.train import load_maps


def matern52(d: np.ndarray, length_m: float) -> np.ndarray:
    r = np.sqrt(5.0) * d / length_m
    return (1 + r + r * r / 3) * np.exp(-r)


def condition(obs: Observation, mean: np.ndarray, unc: np.ndarray, a: float, length_m: float, noise: float):
    """Posterior mean and variance of the UNet prior given the observed cells."""
    points = cell_points(obs)
    idx = np.flatnonzero(obs.radio_observed.ravel())
    m, su = mean.ravel(), np.sqrt(unc.ravel())
    po = points[idx]
    k_oo = a * su[idx, None] * su[None, idx] * matern52(np.linalg.norm(po[:, None] - po[None], axis=-1), length_m)
    k_ao = a * su[:, None] * su[None, idx] * matern52(np.linalg.norm(points[:, None] - po[None], axis=-1), length_m)
    chol = np.linalg.cholesky(k_oo + noise * np.eye(len(idx)))
    alpha = np.linalg.solve(chol.T, np.linalg.solve(chol, obs.radio.ravel()[idx] - m[idx]))
    v = np.linalg.solve(chol, k_ao.T)
    post_var = np.maximum(a * unc.ravel() - (v * v).sum(0), 1e-8)
    return (m + k_ao @ alpha).reshape(mean.shape), post_var.reshape(mean.shape)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="uram-150")
    parser.add_argument("--split", default="eval")
    parser.add_argument("--fields", type=int, default=12, help="test fields, spread over the scenes")
    parser.add_argument("--noise-db", type=float, default=2.0)
    parser.add_argument("--gp", action="store_true", help="also the plain GP on the same masks")
    parser.add_argument(
        "--unet", default="bayes_unet", help="the UNet's registry spec (bayes_unet@PATH: other weights)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    maps, grid = load_maps(args.dataset, splits=(args.split,))
    unet = make_reconstructor(f"bayes_unet@{args.unet}" if args.unet else "bayes_unet")
    gp = make_reconstructor("gp") if args.gp else None
    # residuals have no mean level of their own: the GP's hyperprior is for radio maps
    residual_gp = make_reconstructor("gp_ml") if args.gp else None
    noise = (args.noise_db / CLIP_DB) ** 2
    settings = [(a, length) for a in (0.5, 1.0, 2.0) for length in (8.0, 16.0, 32.0)]
    rng = np.random.default_rng(0)
    results: dict[tuple, list[dict]] = {}
    for i in benchmark_fields(len(maps.target), args.fields):
        truth, valid, height = maps.target[i], maps.valid[i], maps.height[i]
        for kind in ("iid 2 %", "flight 1 km"):
            if kind.startswith("iid"):
                mask = iid_radio_mask(valid, 0.02, rng)
            else:
                mask = trajectory_radio_mask(valid, grid, 1.0, rng, max_length_m=1000.0)
            values = np.clip(truth + rng.normal(0, args.noise_db / CLIP_DB, truth.shape), 0, 1)
            obs = Observation(
                grid,
                np.where(mask, values, 0).astype(np.float32),
                mask.astype(np.int32),
                height,
                np.ones(grid.shape, bool),
            )
            belief = unet.reconstruct(obs)
            results.setdefault((kind, "unet"), []).append(belief_metrics(belief.mean, belief.uncertainty, truth, valid))
            if gp is not None:
                g = gp.reconstruct(obs)
                results.setdefault((kind, "gp"), []).append(belief_metrics(g.mean, g.uncertainty, truth, valid))
                residuals = replace(obs, radio=np.where(mask, obs.radio - belief.mean, 0).astype(np.float32))
                t0 = time.perf_counter()
                r = residual_gp.reconstruct(residuals)
                row = belief_metrics(belief.mean + r.mean, r.uncertainty, truth, valid)
                results.setdefault((kind, "UNet + GP fitted to its residuals"), []).append(
                    row | {"seconds": time.perf_counter() - t0}
                )
                average = belief_metrics(0.5 * (belief.mean + g.mean), g.uncertainty, truth, valid)
                results.setdefault((kind, "mean of UNet and GP (GP's variance)"), []).append(average)
            for a, length in settings:
                t0 = time.perf_counter()
                mu, var = condition(obs, belief.mean, belief.uncertainty, a, length, noise)
                row = belief_metrics(mu, var + noise, truth, valid) | {"seconds": time.perf_counter() - t0}
                results.setdefault((kind, f"a={a:g} l={length:g} m"), []).append(row)
    print("| mask | variant | RMSE | cov 90 | Spearman | s per update |\n|---|---|---|---|---|---|")
    for (kind, variant), rows in results.items():
        rmse = np.sqrt(np.mean([r["rmse"] ** 2 for r in rows]))
        print(
            f"| {kind} | {variant} | {rmse:.4f} | {np.mean([r['coverage90'] for r in rows]):.3f} | "
            f"{np.mean([r['spearman'] for r in rows]):.2f} | {np.mean([r.get('seconds', 0) for r in rows]):.3f} |"
        )


if __name__ == "__main__":
    main()
