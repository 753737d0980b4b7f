"""Session 33's experiment: GP-DKL whose kernel holds the plain GP's as a special case.

The shipped GP-DKL conditions on the samples under its pretrained deep kernel; the plain GP
fits an ARD Matérn-5/2 to each episode under a hyperprior. This variant mixes the two:

    k(a, b) = s² · [(1 − w) · Matérn(x, y, z; ℓ) + w · ρ(a, b)] + σ²_level + σ²_noise · δ

with ρ the pretrained deep kernel's correlation (its kernel over its signal variance), and
ℓ, s², σ²_noise and w fitted to each episode by MAP: ℓ, s² and the noise under the plain
GP's hyperprior (:class:`~uram_sim.recon.baselines.GPHyperprior`), w logit-normal about 0.5
with spread 1; the map's mean level is integrated out under the GP's prior. At
w = 0 it is the plain GP. The fit runs as the GP's does (80 Adam steps at 0.1, float64); the
shipped reconstructor then conditions on the samples under the fitted kernel.

The offline benchmark scores it beside the shipped GP-DKL and the GP on the same masks
(``paired.csv``: each reconstructor minus the others). The numbers are in
``agents/gp_dkl/card.md``.

    .venv/bin/python scripts/gp_dkl_base_kernel.py --max-maps 60 --out-dir runs/dkl-base
"""

from __future__ import annotations

import math

import gpytorch
import torch

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.baselines import GPHyperprior
from uram_sim.recon.gp_dkl import DEFAULT_MODEL, DeepKernel, GPDKLReconstructor
from uram_sim.recon.registry import register_reconstructor

# the coordinates' units in the kernel's inputs [m] (:func:`uram_sim.recon.gp_dkl._inputs`)
INPUT_UNIT_M = torch.tensor([200.0, 200.0, 50.0], dtype=torch.float64)


class MixedKernel(torch.nn.Module):
    """s² · [(1 − w) · Matérn(x, y, z) + w · ρ] on the deep kernel's input rows, ρ being ``deep``
    over its signal variance; the Matérn is a :class:`DeepKernel` on the coordinates alone at
    unit variance. ``log_outputscale`` and ``noise`` as :class:`DeepKernel`'s, so the shipped
    reconstructor conditions under it unchanged."""

    def __init__(self, deep: DeepKernel, hp: GPHyperprior) -> None:
        super().__init__()
        self.deep = deep
        self.base = DeepKernel(0).double()
        with torch.no_grad():
            self.base.log_lengthscale.copy_(
                torch.log(torch.tensor(hp.lengthscale_m, dtype=torch.float64) / INPUT_UNIT_M)
            )
        self.base.log_outputscale.requires_grad_(False).zero_()
        self.log_outputscale = torch.nn.Parameter(torch.tensor(math.log(hp.outputscale), dtype=torch.float64))
        self.log_noise = torch.nn.Parameter(torch.tensor(math.log(hp.noise), dtype=torch.float64))
        self.logit_w = torch.nn.Parameter(torch.tensor(0.0, dtype=torch.float64))

    @property
    def noise(self) -> torch.Tensor:
        return self.log_noise.exp() + 1e-6

    def lengthscale_m(self) -> torch.Tensor:
        return self.base.log_lengthscale.exp() * INPUT_UNIT_M

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        w = torch.sigmoid(self.logit_w)
        rho = self.deep(a, b) / self.deep.log_outputscale.exp()
        return self.log_outputscale.exp() * ((1 - w) * self.base(a[:, -3:], b[:, -3:]) + w * rho)


def _log_normal(median: float | tuple[float, ...], log_std: float | tuple[float, ...]) -> gpytorch.priors.Prior:
    as64 = lambda v: torch.as_tensor(v, dtype=torch.float64)  # noqa: E731
    return gpytorch.priors.LogNormalPrior(torch.log(as64(median)), as64(log_std))


@register_reconstructor("gp_dkl_base")
class BaseKernelDKLReconstructor(GPDKLReconstructor):
    """The shipped GP-DKL conditioning under :class:`MixedKernel`, fitted to each episode by MAP
    (module docstring); the map's mean level is the plain GP's prior.

    Args:
        fit_steps: Adam steps of the per-episode fit.
        learning_rate: Their step size.
        w_log_std: Spread of the weight's logit-normal prior (about 0.5).
    """

    name = "gp_dkl_base"

    def __init__(self, fit_steps: int = 80, learning_rate: float = 0.1, w_log_std: float = 1.0) -> None:
        super().__init__(DEFAULT_MODEL)  # no refit of the deep kernel: the fit below replaces it
        self.hp = hp = GPHyperprior()
        self.model.mean_prior = (hp.mean_level, hp.mean_level_var)
        self.mixed_fit_steps, self.mixed_learning_rate, self.w_log_std = fit_steps, learning_rate, w_log_std
        self._kernel.requires_grad_(False)
        self.priors = (
            _log_normal(hp.lengthscale_m, hp.lengthscale_log_std),
            _log_normal(hp.outputscale, hp.outputscale_log_std),
            _log_normal(hp.noise, hp.noise_log_std),
        )
        self.last_fit: dict[str, float] = {}

    def _episode_kernel(self, train_x: torch.Tensor, y: torch.Tensor) -> MixedKernel:
        kernel = MixedKernel(self._kernel, self.hp)
        params = [kernel.base.log_lengthscale, kernel.log_outputscale, kernel.log_noise, kernel.logit_w]
        opt = torch.optim.Adam(params, lr=self.mixed_learning_rate)
        level, level_var = self.model.mean_prior
        residual = (y - level)[:, None]
        eye = torch.eye(len(y), dtype=torch.float64)
        ls_prior, signal_prior, noise_prior = self.priors
        with torch.enable_grad():
            for _ in range(self.mixed_fit_steps):
                chol = torch.linalg.cholesky(kernel(train_x, train_x) + level_var + kernel.noise * eye)
                alpha = torch.cholesky_solve(residual, chol)
                log_p = -0.5 * (residual * alpha).sum() - torch.log(torch.diagonal(chol)).sum()
                log_prior = (
                    ls_prior.log_prob(kernel.lengthscale_m()).sum()
                    + signal_prior.log_prob(kernel.log_outputscale.exp())
                    + noise_prior.log_prob(kernel.noise)
                    - 0.5 * (kernel.logit_w / self.w_log_std) ** 2
                )
                loss = -(log_p + log_prior) / len(y)
                opt.zero_grad()
                loss.backward()
                opt.step()
        self.last_fit = {"w": float(torch.sigmoid(kernel.logit_w)), "outputscale": float(kernel.log_outputscale.exp())}
        return kernel


def main() -> None:
    args = headline_experiment_parser(__doc__.split("\n\n")[0]).parse_args()
    cfg = OfflineBenchConfig.headline(args.dataset, ("gp_dkl_base", "gp_dkl", "gp"), args.max_maps)
    run_and_report(cfg, args.out_dir)


if __name__ == "__main__":
    main()
