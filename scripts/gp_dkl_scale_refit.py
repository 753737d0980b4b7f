"""Session 34's experiment: GP-DKL with its signal variance (and noise) fitted to each episode.

The plain GP's per-episode fit lets a map's dynamic range set its signal variance; the shipped
GP-DKL keeps the one pretraining found across the training maps. This variant keeps the deep
kernel's shape (the feature CNN and every length scale) and fits only its scale to each
episode by MAP, the map's mean level integrated out as in the shipped reconstructor:

- ``gp_dkl_signal``: the signal variance s²;
- ``gp_dkl_scale``: s² and the noise variance.

Each has a log-normal prior centred on its pretrained value, with the plain GP's hyperprior
spreads (:class:`~uram_sim.recon.baselines.GPHyperprior`: 0.70 for s², 1.0 for the noise),
fitted as the GP's (80 Adam steps at 0.1, float64). Along a flight the likelihood alone drove
the signal variance to its floor (session 13); the prior holds it.

The offline benchmark scores both beside the shipped GP-DKL and the GP on the same masks
(``paired.csv``). The numbers are in ``agents/gp_dkl/card.md``.

    .venv/bin/python scripts/gp_dkl_scale_refit.py --max-maps 60 --out-dir runs/dkl-scale
"""

from __future__ import annotations

import copy
import functools

import torch

from uram_sim.bench.recon_offline import OfflineBenchConfig, headline_experiment_parser, run_and_report
from uram_sim.recon.baselines import GPHyperprior
from uram_sim.recon.gp_dkl import DeepKernel, GPDKLReconstructor
from uram_sim.recon.registry import register_reconstructor

# the parameters each variant fits: (DeepKernel attribute, log-normal spread of its prior)
VARIANTS = {
    "signal": (("log_outputscale", GPHyperprior.outputscale_log_std),),
    "scale": (("log_outputscale", GPHyperprior.outputscale_log_std), ("log_noise", GPHyperprior.noise_log_std)),
}


class ScaleRefitDKLReconstructor(GPDKLReconstructor):
    """The shipped GP-DKL with the parameters of ``VARIANTS[variant]`` fitted to each episode by
    MAP under log-normal priors about their pretrained values (module docstring)."""

    def __init__(self, variant: str, fit_steps: int = 80, learning_rate: float = 0.1) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"variant {variant!r}: choose one of {tuple(VARIANTS)}")
        super().__init__()  # fit_steps 0: the mean level stays integrated out
        self.name = f"gp_dkl_{variant}"
        self.fitted = VARIANTS[variant]
        self.scale_fit_steps, self.scale_learning_rate = fit_steps, learning_rate
        self.last_fit: dict[str, float] = {}

    def _episode_kernel(self, train_x: torch.Tensor, y: torch.Tensor) -> DeepKernel:
        kernel = copy.deepcopy(self._kernel)
        kernel.requires_grad_(False)
        params = [getattr(kernel, name).requires_grad_(True) for name, _ in self.fitted]
        centres = [p.detach().clone() for p in params]
        spreads = [spread for _, spread in self.fitted]
        opt = torch.optim.Adam(params, lr=self.scale_learning_rate)
        level, level_var = self.model.mean_prior
        residual = (y - level)[:, None]
        eye = torch.eye(len(y), dtype=torch.float64)
        with torch.enable_grad():
            for _ in range(self.scale_fit_steps):
                chol = torch.linalg.cholesky(kernel(train_x, train_x) + level_var + kernel.noise * eye)
                alpha = torch.cholesky_solve(residual, chol)
                log_p = -0.5 * (residual * alpha).sum() - torch.log(torch.diagonal(chol)).sum()
                # log-normal in the variance: Gaussian in its log, the parameter itself
                log_prior = sum(
                    -0.5 * ((p - c) / spread) ** 2 for p, c, spread in zip(params, centres, spreads, strict=True)
                )
                loss = -(log_p + log_prior) / len(y)
                opt.zero_grad()
                loss.backward()
                opt.step()
        # the fitted variances (normalised units²), by name: "outputscale", "noise"
        self.last_fit = {name.removeprefix("log_"): float(getattr(kernel, name).exp()) for name, _ in self.fitted}
        return kernel.requires_grad_(False)


for _variant in VARIANTS:
    register_reconstructor(f"gp_dkl_{_variant}")(functools.partial(ScaleRefitDKLReconstructor, _variant))


def main() -> None:
    args = headline_experiment_parser(__doc__.split("\n\n")[0]).parse_args()
    names = (*(f"gp_dkl_{v}" for v in VARIANTS), "gp_dkl", "gp")
    cfg = OfflineBenchConfig.headline(args.dataset, names, args.max_maps)
    run_and_report(cfg, args.out_dir)


if __name__ == "__main__":
    main()
