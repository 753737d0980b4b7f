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


def _prior(obs: Observation) -> Belief:
    shape = obs.radio.shape
    return Belief(
        np.full(shape, PRIOR_MEAN, np.float32), np.full(shape, PRIOR_VAR, np.float32), np.zeros(shape, np.float32)
    )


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
            return _prior(observation)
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


@register_reconstructor("gp")
@dataclass
class GPReconstructor:
    """An exact Gaussian process with an ARD Matérn-5/2 kernel, fitted to each episode.

    Hyperparameters (length scales in x, y, z, signal variance, noise, constant mean)
    maximise the marginal likelihood of the episode's samples (Adam, ``fit_steps`` steps).
    The belief's epistemic variance is the latent posterior variance, its aleatoric
    variance the fitted noise.

    Attributes:
        fit_steps: Optimiser steps per episode.
        learning_rate: Adam step size.
        max_points: Observed cells beyond this are subsampled (exact GPs scale as N³).
        seed: Seed of the subsampling.
    """

    fit_steps: int = 80
    learning_rate: float = 0.1
    max_points: int = 3000
    seed: int = 0
    name: str = "gp"

    def reconstruct(self, observation: Observation) -> Belief:
        import gpytorch
        import torch

        pts, values, _ = observation.samples()
        if len(values) < 2:
            return _prior(observation)
        if len(values) > self.max_points:
            keep = np.random.default_rng(self.seed).choice(len(values), self.max_points, replace=False)
            pts, values = pts[keep], values[keep]
        scale = 100.0  # metres per input unit keeps the length-scale prior sensible
        x = torch.as_tensor(pts / scale, dtype=torch.float64)
        y = torch.as_tensor(values, dtype=torch.float64)
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=gpytorch.constraints.GreaterThan(1e-6)
        ).double()
        model = _ExactGP(x, y, likelihood).double()
        model.mean_module.constant.data.fill_(float(y.mean()))
        model.covar_module.outputscale = min(max(float(y.var()), 2e-4), 0.9)
        model.train()
        likelihood.train()
        opt = torch.optim.Adam(model.parameters(), lr=self.learning_rate)
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
        with gpytorch.settings.cholesky_jitter(1e-6):
            for _ in range(self.fit_steps):
                opt.zero_grad()
                loss = -mll(model(x), y)
                loss.backward()
                opt.step()
            model.eval()
            likelihood.eval()
            targets = torch.as_tensor(cell_points(observation) / scale, dtype=torch.float64)
            with torch.no_grad():
                post = model(targets)
                mean, var = post.mean.numpy(), post.variance.clamp_min(0).numpy()
        shape = observation.radio.shape
        noise = float(likelihood.noise.item())
        return Belief(
            mean.reshape(shape).astype(np.float32),
            var.reshape(shape).astype(np.float32),
            np.full(shape, noise, np.float32),
        )


def _ExactGP(x, y, likelihood):
    import gpytorch

    class ExactGP(gpytorch.models.ExactGP):
        def __init__(self) -> None:
            super().__init__(x, y, likelihood)
            self.mean_module = gpytorch.means.ConstantMean()
            # bounds keep the fit physical: length scales 4 m to 500 m, a signal that is not all noise
            matern = gpytorch.kernels.MaternKernel(
                nu=2.5, ard_num_dims=3, lengthscale_constraint=gpytorch.constraints.Interval(0.04, 5.0)
            )
            self.covar_module = gpytorch.kernels.ScaleKernel(
                matern, outputscale_constraint=gpytorch.constraints.Interval(1e-4, 1.0)
            )
            self.covar_module.base_kernel.lengthscale = 0.3  # 30 m

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    return ExactGP()
