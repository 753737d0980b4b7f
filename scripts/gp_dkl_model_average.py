"""Session 34's experiment: GP-DKL averaged with the plain GP per episode.

The shipped GP-DKL and the plain GP are two Gaussian-process hypotheses about a map: the
pretrained deep kernel, and an ARD Matérn-5/2 fitted to the episode under its hyperprior.
This variant answers with their mixture, weighted per episode:

- ``avg``: fixed weights ½ and ½ (what the two models' errors allow at best without a choice);
- ``loo``: pseudo-Bayesian model averaging (Yao et al. 2018) by each model's leave-one-out
  log predictive density of the episode's samples, in closed form from the samples'
  covariance (Rasmussen & Williams 2006, §5.4.2): weight ∝ exp(Σᵢ log p(yᵢ | y₋ᵢ));
- ``evidence``: Bayesian model averaging by the marginal likelihood of the samples (the GP's
  at its MAP hyperparameters, so it is flattered by its fit).

The mixture's mean is the weighted mean; its epistemic variance is the weighted second moment
minus the square of the mean, its aleatoric variance the weighted noise. The offline benchmark
scores the three beside the shipped GP-DKL and the GP on the same masks (``paired.csv``).
The numbers are in ``agents/gp_dkl/card.md``.

    .venv/bin/python scripts/gp_dkl_model_average.py --max-maps 60 --out-dir runs/dkl-average
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.baselines import GPReconstructor, fit_gp
from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.gp_dkl import GPDKLReconstructor, _inputs, mix_beliefs
from uram_sim.recon.registry import register_reconstructor

MODES = ("avg", "loo", "evidence")


def log_densities(k_train: torch.Tensor, residual: torch.Tensor) -> tuple[float, float]:
    """The samples' log marginal likelihood and their summed leave-one-out log predictive density
    under a GP prior of covariance ``k_train`` (noise included) about the prior mean."""
    chol = torch.linalg.cholesky(k_train)
    alpha = torch.cholesky_solve(residual[:, None], chol)[:, 0]
    k_inv_diag = torch.cholesky_inverse(chol).diagonal()
    log_2pi = float(np.log(2 * np.pi))
    evidence = -0.5 * residual @ alpha - torch.log(chol.diagonal()).sum() - 0.5 * len(residual) * log_2pi
    # y_i given the others: mean y_i − α_i / [K⁻¹]_ii, variance 1 / [K⁻¹]_ii
    loo = 0.5 * torch.log(k_inv_diag) - 0.5 * alpha**2 / k_inv_diag - 0.5 * log_2pi
    return float(evidence), float(loo.sum())


class AveragedGPReconstructor:
    """The mixture of the shipped GP-DKL's and the plain GP's beliefs (module docstring)."""

    def __init__(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"mode {mode!r}: choose one of {MODES}")
        self.mode, self.name = mode, f"gp_avg_{mode}"
        self.dkl, self.gp = GPDKLReconstructor(), GPReconstructor()
        self.last_weight_dkl = float("nan")

    def _gp_scores(self, observation: Observation) -> tuple[float, float]:
        pts, values, _ = observation.samples()
        model = fit_gp(pts, values, self.gp.hyperprior, self.gp.fit_steps, self.gp.learning_rate)
        x, y = model.train_inputs[0], model.train_targets
        with torch.no_grad():
            noise = model.likelihood.noise.squeeze()
            k = model.covar_module(x).to_dense() + noise * torch.eye(len(x), dtype=x.dtype)
            return log_densities(k, y - model.mean_module.constant)

    @torch.no_grad()
    def _dkl_scores(self, observation: Observation) -> tuple[float, float]:
        g, dkl = observation.grid, self.dkl
        heights = torch.tensor(g.layer_heights_m, dtype=torch.float32)
        phi = dkl.model.features(observation.height_m, observation.height_observed)
        layer, row, col = np.nonzero(observation.radio_observed)
        y = torch.from_numpy(observation.radio[layer, row, col]).double()
        x = _inputs(phi, *(torch.from_numpy(a) for a in (layer, row, col)), heights, g.cell_m, g.shape).double()
        level, level_var = dkl.model.mean_prior
        k = dkl._kernel(x, x) + level_var + dkl._kernel.noise * torch.eye(len(x), dtype=x.dtype)
        return log_densities(k, y - level)

    def reconstruct(self, observation: Observation) -> Belief:
        beliefs = self.dkl.reconstruct(observation), self.gp.reconstruct(observation)
        n = int(observation.radio_observed.sum())
        if self.mode == "avg" or n < 2 or n > self.dkl.max_points:
            weight_dkl = 0.5
        else:
            pick = 0 if self.mode == "evidence" else 1
            dkl_score, gp_score = self._dkl_scores(observation)[pick], self._gp_scores(observation)[pick]
            weight_dkl = float(1 / (1 + np.exp(np.clip(gp_score - dkl_score, -50, 50))))
        self.last_weight_dkl = weight_dkl
        return mix_beliefs(beliefs, (weight_dkl, 1 - weight_dkl))


for _mode in MODES:
    register_reconstructor(f"gp_avg_{_mode}")(functools.partial(AveragedGPReconstructor, _mode))


def main() -> None:
    parser = headline_experiment_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, of {MODES}")
    args = parser.parse_args()
    names = (*(f"gp_avg_{m}" for m in args.modes.split(",")), "gp_dkl", "gp")
    cfg = OfflineBenchConfig.headline(args.dataset, names, args.max_maps)
    run_and_report(cfg, args.out_dir)


if __name__ == "__main__":
    main()
