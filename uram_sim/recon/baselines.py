"""Classic reconstructors: inverse-distance weighting and a Gaussian process.

Both see only the radio samples (cell centres of the observed cells with their values),
not the buildings, and both speak the :class:`~uram_sim.recon.registry.Reconstructor`
protocol. Distances are 3D in metres; layers are as far apart as their heights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.registry import register_reconstructor

PRIOR_MEAN = 0.5
PRIOR_VAR = 1.0 / 12.0  # a uniform value on [0, 1]


def cell_points(obs: Observation) -> np.ndarray:
    """``(layers·H·W, 3)`` cell-centre positions [m] of every grid cell, in the belief's ravel order."""
    g = obs.grid
    x, y = g.cell_centers()
    layers = len(g.layer_heights_m)
    z = np.broadcast_to(np.asarray(g.layer_heights_m)[:, None, None], (layers, *g.shape))
    return np.column_stack(
        [np.broadcast_to(x, (layers, *g.shape)).ravel(), np.broadcast_to(y, (layers, *g.shape)).ravel(), z.ravel()]
    )


def prior_belief(obs: Observation, mean: float = PRIOR_MEAN, var: float = PRIOR_VAR, noise: float = 0.0) -> Belief:
    """The same belief in every cell: what a reconstructor says before it has samples to go on
    (by default a uniform value on [0, 1])."""
    shape = obs.radio.shape
    return Belief(np.full(shape, mean, np.float32), np.full(shape, var, np.float32), np.full(shape, noise, np.float32))


@register_reconstructor("idw")
@dataclass
class IDWReconstructor:
    """Inverse-distance weighting of the observed cells.

    The uncertainty is a heuristic, not a posterior: the weighted spread of the
    neighbours' values plus the prior variance scaled by ``1 − exp(−d / length_m)``, with
    ``d`` the distance to the nearest sample.

    Attributes:
        power: Distance exponent.
        neighbours: Nearest samples used per cell.
        length_m: Distance over which the uncertainty returns to the prior [m].
    """

    power: float = 2.0
    neighbours: int = 16
    length_m: float = 20.0
    name: str = "idw"

    def reconstruct(self, observation: Observation) -> Belief:
        from scipy.spatial import cKDTree

        pts, values, _ = observation.samples()
        if len(values) == 0:
            return prior_belief(observation)
        targets = cell_points(observation)
        k = min(self.neighbours, len(values))
        dist, idx = cKDTree(pts).query(targets, k=k)
        dist, idx = dist.reshape(len(targets), k), idx.reshape(len(targets), k)
        w = 1.0 / np.maximum(dist, 1e-3) ** self.power
        w /= w.sum(axis=1, keepdims=True)
        v = values[idx]
        mean = (w * v).sum(axis=1)
        spread = (w * (v - mean[:, None]) ** 2).sum(axis=1)
        epistemic = spread + PRIOR_VAR * (1 - np.exp(-dist[:, 0] / self.length_m))
        shape = observation.radio.shape
        return Belief(
            mean.reshape(shape).astype(np.float32),
            epistemic.reshape(shape).astype(np.float32),
            np.zeros(shape, np.float32),
        )


@dataclass(frozen=True)
class GPHyperprior:
    """Log-normal priors on the GP's hyperparameters and a Gaussian prior on a map's mean level.

    The defaults are the spread of the maximum-likelihood fits to 60 maps of ``uram-150``'s
    training split, each from 5 % of its cells, i.i.d., with 2 dB scanner noise, and of
    those maps' mean levels (``scripts/gp_hyperprior.py`` measures them on any dataset).
    The fits are well determined at that density, so the spread is the maps' own. From a
    flight's first few samples, a metre apart and alike, the likelihood alone drives the
    signal variance to its floor and the GP becomes sure of cells it has no sample near.

    Attributes:
        lengthscale_m: Median length scales in x, y, z [m].
        lengthscale_log_std: Their log-normal spread.
        outputscale: Median signal variance (normalised units²).
        outputscale_log_std: Its log-normal spread.
        noise: Median noise variance (normalised units²; the scanner's 2 dB is 1.8e-4, the rest
            is the truth's own Monte Carlo noise and structure below the cell size).
        noise_log_std: Its log-normal spread.
        mean_level: Mean of a map's mean level (normalised).
        mean_level_var: Its variance across maps; the constant mean is integrated out under it.
    """

    lengthscale_m: tuple[float, float, float] = (40.8, 40.0, 14.8)
    lengthscale_log_std: tuple[float, float, float] = (0.38, 0.43, 0.48)
    outputscale: float = 0.0194
    outputscale_log_std: float = 0.70
    noise: float = 1.16e-3
    noise_log_std: float = 1.0
    mean_level: float = 0.379
    mean_level_var: float = 0.0076


@register_reconstructor("gp")
@dataclass
class GPReconstructor:
    """An exact Gaussian process with an ARD Matérn-5/2 kernel, fitted to each episode.

    Hyperparameters (length scales in x, y, z, signal variance, noise) are fitted to the
    episode's samples (Adam, ``fit_steps`` steps): by their posterior under ``hyperprior``
    (MAP), with the constant mean integrated out under its prior, or, with
    ``hyperprior=None``, by the marginal likelihood alone with the constant mean fitted too
    (the GP before session 14). The belief's epistemic variance is the latent posterior
    variance (the mean level's uncertainty included), its aleatoric variance the fitted noise.

    Attributes:
        fit_steps: Optimiser steps per episode.
        learning_rate: Adam step size.
        max_points: Observed cells beyond this are subsampled (exact GPs scale as N³).
        seed: Seed of the subsampling.
        hyperprior: Priors of the fit; ``None`` fits by likelihood alone.
    """

    fit_steps: int = 80
    learning_rate: float = 0.1
    max_points: int = 3000
    seed: int = 0
    hyperprior: GPHyperprior | None = GPHyperprior()
    name: str = "gp"

    def reconstruct(self, observation: Observation) -> Belief:
        import torch

        from uram_sim.recon.exact_gp import condition

        pts, values, _ = observation.samples()
        hp = self.hyperprior
        if hp is None and len(values) < 2:
            return prior_belief(observation)  # a likelihood fit needs two samples
        if len(values) == 0:
            return prior_belief(observation, hp.mean_level, hp.outputscale + hp.mean_level_var, hp.noise)
        if len(values) > self.max_points:
            keep = np.random.default_rng(self.seed).choice(len(values), self.max_points, replace=False)
            pts, values = pts[keep], values[keep]
        model = fit_gp(pts, values, self.hyperprior, self.fit_steps, self.learning_rate)
        x, y = model.train_inputs[0], model.train_targets
        targets = torch.as_tensor(cell_points(observation) / GP_INPUT_SCALE_M, dtype=torch.float64)
        with torch.no_grad():
            noise = model.likelihood.noise.squeeze()
            k_train = model.covar_module(x).to_dense() + noise * torch.eye(len(x), dtype=x.dtype)
            k_cross = model.covar_module(x, targets).to_dense()
            prior_var = model.covar_module(x[:1], diag=True)[0]  # stationary: the same at every cell
            level = model.mean_module.constant
            shift, var = condition(k_train, k_cross, prior_var, y - level)
            mean, var = (level + shift).numpy(), var.numpy()
        shape = observation.radio.shape
        noise = float(noise)
        return Belief(
            mean.reshape(shape).astype(np.float32),
            var.reshape(shape).astype(np.float32),
            np.full(shape, noise, np.float32),
        )


def fit_gp(pts_m: np.ndarray, values: np.ndarray, hyperprior: GPHyperprior | None, steps: int, learning_rate: float):
    """The exact GP of :class:`GPReconstructor` fitted to samples at ``pts_m`` [m] (a gpytorch
    ``ExactGP`` in float64, its likelihood at ``.likelihood``, inputs in units of
    :data:`GP_INPUT_SCALE_M`), by the exact marginal likelihood (Cholesky) at any sample count."""
    import gpytorch
    import torch

    x = torch.as_tensor(pts_m / GP_INPUT_SCALE_M, dtype=torch.float64)
    y = torch.as_tensor(values, dtype=torch.float64)
    model = _ExactGP(x, y, hyperprior).double()
    model.train()
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=learning_rate)
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    # past its max_cholesky_size (800 points) gpytorch estimates the likelihood by conjugate
    # gradients and random probe vectors: a fit of a 4 km flight's ~1,000 cells then moved with
    # torch's seed, and its RMSE was up to 0.018 (0.023 for `gp_ml`) worse than the exact fit's
    with gpytorch.settings.cholesky_jitter(1e-6), gpytorch.settings.max_cholesky_size(len(x)):
        for _ in range(steps):
            opt.zero_grad()
            loss = -mll(model(x), y)
            loss.backward()
            opt.step()
    model.eval()
    return model


def gp_hyperparameters(model) -> dict[str, float]:
    """A fitted :func:`fit_gp` model's length scales [m], signal and noise variance and constant mean."""
    ls = model.signal.base_kernel.lengthscale.detach().numpy()[0] * GP_INPUT_SCALE_M
    return {
        "lengthscale_x_m": float(ls[0]),
        "lengthscale_y_m": float(ls[1]),
        "lengthscale_z_m": float(ls[2]),
        "outputscale": float(model.signal.outputscale.detach()),
        "noise": float(model.likelihood.noise.detach()),
        "mean": float(model.mean_module.constant.detach()),
    }


GP_INPUT_SCALE_M = 100.0  # metres per GP input unit: keeps the optimiser's steps a sensible size


def _ExactGP(x, y, hyperprior: GPHyperprior | None):
    import gpytorch
    import torch

    def log_normal(median, log_std):
        return gpytorch.priors.LogNormalPrior(
            torch.log(torch.as_tensor(median, dtype=torch.float64)), torch.as_tensor(log_std, dtype=torch.float64)
        )

    hp = hyperprior
    likelihood = gpytorch.likelihoods.GaussianLikelihood(
        noise_constraint=gpytorch.constraints.GreaterThan(1e-6),
        noise_prior=log_normal(hp.noise, hp.noise_log_std) if hp else None,
    ).double()

    class ExactGP(gpytorch.models.ExactGP):
        def __init__(self) -> None:
            super().__init__(x, y, likelihood)
            self.mean_module = gpytorch.means.ConstantMean()
            # bounds keep the fit physical: length scales 4 m to 500 m, a signal that is not all noise
            matern = gpytorch.kernels.MaternKernel(
                nu=2.5,
                ard_num_dims=3,
                lengthscale_constraint=gpytorch.constraints.Interval(0.04, 5.0),
                lengthscale_prior=log_normal([v / GP_INPUT_SCALE_M for v in hp.lengthscale_m], hp.lengthscale_log_std)
                if hp
                else None,
            )
            self.signal = gpytorch.kernels.ScaleKernel(
                matern,
                outputscale_constraint=gpytorch.constraints.Interval(1e-4, 1.0),
                outputscale_prior=log_normal(hp.outputscale, hp.outputscale_log_std) if hp else None,
            )
            if hp:
                matern.lengthscale = torch.tensor(hp.lengthscale_m) / GP_INPUT_SCALE_M
                self.signal.outputscale = hp.outputscale
                # the mean level, Gaussian under its prior, integrated out: a constant added to the kernel
                self.mean_module.constant = hp.mean_level
                self.mean_module.raw_constant.requires_grad_(False)
                level = gpytorch.kernels.ConstantKernel()
                level.constant = torch.tensor(hp.mean_level_var)
                level.raw_constant.requires_grad_(False)
                self.covar_module = self.signal + level
            else:
                matern.lengthscale = 0.3  # 30 m
                self.mean_module.constant = float(y.mean())
                self.signal.outputscale = min(max(float(y.var()), 2e-4), 0.9)
                self.covar_module = self.signal

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    return ExactGP()


@register_reconstructor("gp_ml")
def likelihood_fitted_gp(**kwargs) -> GPReconstructor:
    """The GP fitted by marginal likelihood alone, without the hyperprior (the GP before
    session 14, and the paper's): a reference for what the hyperprior changes."""
    return GPReconstructor(**({"hyperprior": None} | kwargs), name="gp_ml")
