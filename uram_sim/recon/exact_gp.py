"""Exact Gaussian conditioning, shared by the GP baselines (:mod:`~uram_sim.recon.baselines`'s
GP, :mod:`~uram_sim.recon.gp_dkl`).

Only the marginal variance of each target is formed, never the targets' joint covariance: a
grid of 10,000 cells would otherwise cost a 10,000 × 10,000 matrix per update.
"""

from __future__ import annotations

import torch


def condition(
    k_train: torch.Tensor, k_cross: torch.Tensor, prior_var: torch.Tensor | float, residual: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior of a GP at targets given noisy samples.

    Args:
        k_train: ``(N, N)`` prior covariance of the samples, noise included.
        k_cross: ``(N, M)`` prior covariance between the samples and the targets.
        prior_var: The targets' prior variance (a stationary kernel's: one number).
        residual: ``(N,)`` samples minus their prior mean.

    Returns:
        The ``(M,)`` posterior mean minus the prior mean, and the ``(M,)`` latent posterior variance.
    """
    chol = torch.linalg.cholesky(k_train)
    alpha = torch.cholesky_solve(residual[:, None], chol)
    v = torch.linalg.solve_triangular(chol, k_cross, upper=False)
    return (k_cross.T @ alpha)[:, 0], (prior_var - (v * v).sum(0)).clamp_min(1e-8)
