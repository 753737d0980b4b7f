"""Session 33's experiment: GP-DKL whose kernel holds the plain GP's as a special case.

The shipped GP-DKL conditions on the samples under its pretrained deep kernel; the plain GP
fits an ARD Matérn-5/2 to each episode under a hyperprior. This variant mixes the two:

    k(a, b) = s² · [(1 − w) · Matérn(x, y, z; ℓ) + w · ρ(a, b)] + σ²_level + σ²_noise · δ

with ρ the pretrained deep kernel's correlation (its kernel over its signal variance), and
ℓ, s², σ²_noise and w fitted to each episode by MAP: ℓ, s² and the noise under the plain
GP's hyperprior (:class:`~uram_sim.recon.baselines.GPHyperprior`), w logit-normal about 0.5
with spread 1; the map's mean level is integrated out under the GP's prior. At
w = 0 it is the plain GP. The fit runs as the GP's does (80 Adam steps at 0.1, float64).

The offline benchmark scores it beside the shipped GP-DKL and the GP on the same masks
(``paired.csv``: each reconstructor minus the others). The numbers are in
``agents/gp_dkl/card.md``.

    .venv/bin/python scripts/gp_dkl_base_kernel.py --max-maps 60 --out-dir runs/dkl-base
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.baselines import GPHyperprior, prior_belief
from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.exact_gp import condition
from uram_sim.recon.gp_dkl import DEFAULT_MODEL, GPDKLReconstructor, _inputs
from uram_sim.recon.registry import register_reconstructor

# _inputs' coordinate units [m]: x and y over 200 m, z over 50 m
INPUT_UNIT_M = torch.tensor([200.0, 200.0, 50.0], dtype=torch.float64)
LENGTHSCALE_BOUNDS_M = (4.0, 500.0)  # the plain GP's
OUTPUTSCALE_BOUNDS = (1e-4, 1.0)


def matern52(a_m: torch.Tensor, b_m: torch.Tensor, lengthscale_m: torch.Tensor) -> torch.Tensor:
    """Unit-variance ARD Matérn-5/2 between points in metres."""
    r = math.sqrt(5.0) * torch.cdist(a_m / lengthscale_m, b_m / lengthscale_m).clamp_min(1e-12)
    return (1 + r + r * r / 3) * torch.exp(-r)


def log_normal_log_prob(value: torch.Tensor, median: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log density of a log-normal at ``value`` (as gpytorch's ``LogNormalPrior``)."""
    z = (torch.log(value) - torch.log(median)) / log_std
    return (-0.5 * z * z - torch.log(log_std) - 0.5 * math.log(2 * math.pi) - torch.log(value)).sum()


class MixedKernel(torch.nn.Module):
    """s² · [(1 − w) · Matérn(x, y, z) + w · ρ] on :func:`_inputs` rows; ρ is ``deep`` over its signal."""

    def __init__(self, deep: torch.nn.Module, hp: GPHyperprior) -> None:
        super().__init__()
        self.deep = deep
        self.log_lengthscale_m = torch.nn.Parameter(torch.log(torch.tensor(hp.lengthscale_m, dtype=torch.float64)))
        self.log_outputscale = torch.nn.Parameter(torch.tensor(math.log(hp.outputscale), dtype=torch.float64))
        self.log_noise = torch.nn.Parameter(torch.tensor(math.log(hp.noise), dtype=torch.float64))
        self.logit_w = torch.nn.Parameter(torch.tensor(0.0, dtype=torch.float64))

    def lengthscale_m(self) -> torch.Tensor:
        return self.log_lengthscale_m.exp().clamp(*LENGTHSCALE_BOUNDS_M)

    def outputscale(self) -> torch.Tensor:
        return self.log_outputscale.exp().clamp(*OUTPUTSCALE_BOUNDS)

    def noise(self) -> torch.Tensor:
        return self.log_noise.exp() + 1e-6

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        w = torch.sigmoid(self.logit_w)
        base = matern52(a[:, -3:] * INPUT_UNIT_M, b[:, -3:] * INPUT_UNIT_M, self.lengthscale_m())
        rho = self.deep(a, b) / self.deep.log_outputscale.exp()
        return self.outputscale() * ((1 - w) * base + w * rho)


@register_reconstructor("gp_dkl_base")
class BaseKernelDKLReconstructor(GPDKLReconstructor):
    """GP-DKL with :class:`MixedKernel`, fitted to each episode by MAP (module docstring).

    Args:
        fit_steps: Adam steps of the per-episode fit.
        learning_rate: Their step size.
        w_log_std: Spread of the weight's logit-normal prior (about 0.5).
    """

    name = "gp_dkl_base"

    def __init__(self, fit_steps: int = 80, learning_rate: float = 0.1, w_log_std: float = 1.0) -> None:
        super().__init__(DEFAULT_MODEL)
        self.hp = GPHyperprior()
        self.base_fit_steps, self.base_learning_rate, self.w_log_std = fit_steps, learning_rate, w_log_std
        for p in self._kernel.parameters():
            p.requires_grad_(False)
        self.last_fit: dict[str, float] = {}

    def _fit(self, x: torch.Tensor, y: torch.Tensor) -> MixedKernel:
        hp = self.hp
        kernel = MixedKernel(self._kernel, hp)
        params = [kernel.log_lengthscale_m, kernel.log_outputscale, kernel.log_noise, kernel.logit_w]
        opt = torch.optim.Adam(params, lr=self.base_learning_rate)
        f64 = torch.float64
        ls_median = torch.tensor(hp.lengthscale_m, dtype=f64)
        ls_std = torch.tensor(hp.lengthscale_log_std, dtype=f64)
        residual = (y - hp.mean_level)[:, None]
        eye = torch.eye(len(x), dtype=f64)
        with torch.enable_grad():
            for _ in range(self.base_fit_steps):
                k = kernel(x, x) + hp.mean_level_var + kernel.noise() * eye
                chol = torch.linalg.cholesky(k)
                alpha = torch.cholesky_solve(residual, chol)
                log_p = -0.5 * (residual * alpha).sum() - torch.log(torch.diagonal(chol)).sum()
                log_prior = (
                    log_normal_log_prob(kernel.lengthscale_m(), ls_median, ls_std)
                    + log_normal_log_prob(
                        kernel.outputscale(),
                        torch.tensor(hp.outputscale, dtype=f64),
                        torch.tensor(hp.outputscale_log_std, dtype=f64),
                    )
                    + log_normal_log_prob(
                        kernel.noise(), torch.tensor(hp.noise, dtype=f64), torch.tensor(hp.noise_log_std, dtype=f64)
                    )
                    - 0.5 * (kernel.logit_w / self.w_log_std) ** 2
                )
                loss = -(log_p + log_prior) / len(y)
                opt.zero_grad()
                loss.backward()
                opt.step()
        self.last_fit = {"w": float(torch.sigmoid(kernel.logit_w)), "outputscale": float(kernel.outputscale())}
        return kernel

    @torch.no_grad()
    def reconstruct(self, observation: Observation) -> Belief:
        hp = self.hp
        g = observation.grid
        layer, row, col = np.nonzero(observation.radio_observed)
        if len(layer) == 0:
            return prior_belief(observation, hp.mean_level, hp.outputscale + hp.mean_level_var, hp.noise)
        if len(layer) > self.max_points:
            keep = np.random.default_rng(0).choice(len(layer), self.max_points, replace=False)
            layer, row, col = layer[keep], row[keep], col[keep]
        heights = torch.tensor(g.layer_heights_m, dtype=torch.float32)
        phi = self.model.features(observation.height_m, observation.height_observed)
        shape = observation.radio.shape
        y = torch.from_numpy(observation.radio[layer, row, col]).double()
        x = _inputs(phi, *(torch.from_numpy(a) for a in (layer, row, col)), heights, g.cell_m, g.shape).double()
        all_cells = (torch.from_numpy(a.ravel()) for a in np.indices(shape))
        test_x = _inputs(phi, *all_cells, heights, g.cell_m, g.shape).double()
        kernel = self._fit(x, y)
        noise = kernel.noise()
        k_train = kernel(x, x) + hp.mean_level_var + noise * torch.eye(len(x), dtype=torch.float64)
        shift, var = condition(
            k_train, kernel(x, test_x) + hp.mean_level_var, kernel.outputscale() + hp.mean_level_var, y - hp.mean_level
        )
        return Belief(
            (hp.mean_level + shift).numpy().reshape(shape).astype(np.float32),
            var.numpy().reshape(shape).astype(np.float32),
            np.full(shape, float(noise), np.float32),
        )


def main() -> None:
    args = headline_experiment_parser(__doc__.split("\n\n")[0]).parse_args()
    cfg = OfflineBenchConfig.headline(args.dataset, ("gp_dkl_base", "gp_dkl", "gp"), args.max_maps)
    run_and_report(cfg, Path(args.out_dir))


if __name__ == "__main__":
    main()
