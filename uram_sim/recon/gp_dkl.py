"""GP-DKL: deep kernel learning (Wilson et al., 2016) with a feature extractor pretrained on
the training scenes, and an exact GP conditioned on each episode's samples.

The kernel is a Matérn-5/2 on ``[φ(cell), x, y, z]``: φ is a small CNN over the visible
height map (and its mask) sampled at the cell, so two cells are alike when their
surroundings are; the raw coordinates keep the smooth distance decay. Pretraining
maximises the GP marginal likelihood of random subsets of cells of training maps (the
feature extractor, the kernel and the noise are shared across maps; the constant mean
is each map's sample mean). Pretraining also keeps the mean and the variance of the
training maps' mean levels: at inference a map's constant mean is unknown, Gaussian with
those moments, and integrated out, so the posterior variance carries it. The episode's
observed cells then condition the GP under the pretrained kernel (optionally refitted to
them first, ``fit_steps``).

The shipped GP-DKL (``gp_dkl``) is a deep ensemble of such GPs: a weights file holds several
members pretrained alike from different seeds, and the belief is the equal mixture of their
posteriors (:class:`GPDKLEnsembleReconstructor`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from uram_sim.recon.baselines import prior_belief
from uram_sim.recon.belief import HEIGHT_SCALE_M, Belief, Observation
from uram_sim.recon.exact_gp import condition
from uram_sim.recon.registry import register_reconstructor
from uram_sim.recon.storage import load_torch, save_torch

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "agents" / "gp_dkl" / "model.pt"


@dataclass(frozen=True)
class DKLConfig:
    """Settings of GP-DKL.

    Attributes:
        features: Size of φ.
        width: Channels of the feature CNN.
        cells_per_map: Cells drawn per map per pretraining step.
        maps_per_step: Maps whose marginal likelihoods each pretraining step averages.
        steps: Pretraining steps.
        learning_rate: Adam step size.
        seed: Seed of the cell draws and the initialisation.

    Until session 34 each step took one map at a step size of 0.01. That gradient is so noisy
    that φ's spread over a map swung between 0.002 and 0.5 during a run, and the weights
    shipped then ended with the CNN's tanh saturated on every cell: φ was one constant and the
    kernel a Matérn on the coordinates alone. Eight maps per step at 0.003 end with φ alive.
    """

    features: int = 4
    width: int = 16
    cells_per_map: int = 400
    maps_per_step: int = 8
    steps: int = 600
    learning_rate: float = 0.003
    seed: int = 0


class FeatureCNN(nn.Module):
    """Height map and its mask ``(B, 2, H, W)`` → per-cell features ``(B, F, H, W)`` in [−1, 1]."""

    def __init__(self, features: int, width: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(2, width, 5, padding=2),
            nn.ReLU(),
            nn.Conv2d(width, width, 5, padding=4, dilation=2),
            nn.ReLU(),
            nn.Conv2d(width, width, 5, padding=8, dilation=4),
            nn.ReLU(),
            nn.Conv2d(width, features, 1),
            nn.Tanh(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class DeepKernel(nn.Module):
    """k(a, b) = s² · Matérn-5/2(‖(a − b) / ℓ‖) on ``[φ, x, y, z]`` inputs, plus a noise variance."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.log_lengthscale = nn.Parameter(torch.zeros(features + 3) + math.log(0.5))
        self.log_outputscale = nn.Parameter(torch.tensor(math.log(0.02)))
        self.log_noise = nn.Parameter(torch.tensor(math.log(1e-3)))

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ls = self.log_lengthscale.exp()
        d = torch.cdist(a / ls, b / ls).clamp_min(1e-9)
        r = math.sqrt(5.0) * d
        return self.log_outputscale.exp() * (1 + r + r * r / 3) * torch.exp(-r)

    @property
    def noise(self) -> torch.Tensor:
        return self.log_noise.exp() + 1e-6


def _inputs(
    feature_map: torch.Tensor,
    layer: torch.Tensor,
    row: torch.Tensor,
    col: torch.Tensor,
    heights: torch.Tensor,
    cell_m: float,
    shape: tuple[int, int],
) -> torch.Tensor:
    """``[φ, x/200 m, y/200 m, z/50 m]`` of cells (``feature_map`` is ``(F, H, W)``)."""
    phi = feature_map[:, row, col].T
    x = (col.to(phi.dtype) + 0.5) * cell_m / 200.0
    y = (row.to(phi.dtype) + 0.5) * cell_m / 200.0
    z = heights[layer] / 50.0
    return torch.cat([phi, x[:, None], y[:, None], z[:, None]], dim=1)


class GPDKL(nn.Module):
    """Feature CNN + deep kernel (the GP itself: :func:`gp_posterior`, :func:`gp_log_marginal`)."""

    def __init__(self, config: DKLConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or DKLConfig()
        self.cnn = FeatureCNN(cfg.features, cfg.width)
        self.kernel = DeepKernel(cfg.features)
        # mean and variance of a map's mean level over the training maps (set by pretraining)
        self.mean_prior: tuple[float, float] | None = None

    def features(self, height_m: np.ndarray, height_observed: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(np.stack([height_m / HEIGHT_SCALE_M, height_observed.astype(np.float32)])[None]).float()
        return self.cnn(x)[0]


def gp_posterior(
    kernel: DeepKernel,
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    test_x: torch.Tensor,
    mean: torch.Tensor | float,
    mean_var: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact GP posterior mean and latent variance at ``test_x`` under ``kernel``, with a
    constant mean ``mean`` known to within a Gaussian of variance ``mean_var`` (integrated
    out: a constant ``mean_var`` added to the kernel; 0: known exactly)."""
    k_tt = kernel(train_x, train_x) + mean_var + kernel.noise * torch.eye(len(train_x), dtype=train_x.dtype)
    shift, post_var = condition(
        k_tt, kernel(train_x, test_x) + mean_var, kernel.log_outputscale.exp() + mean_var, train_y - mean
    )
    return mean + shift, post_var


def gp_log_marginal(kernel: DeepKernel, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """log p(y | x) of the zero-mean GP on the centred ``y`` under ``kernel``."""
    k = kernel(x, x) + kernel.noise * torch.eye(len(x), dtype=x.dtype)
    chol = torch.linalg.cholesky(k)
    r = (y - y.mean())[:, None]
    alpha = torch.cholesky_solve(r, chol)
    return -0.5 * (r * alpha).sum() - torch.log(torch.diagonal(chol)).sum() - 0.5 * len(x) * math.log(2 * math.pi)


def pretrain_gp_dkl(
    maps: Any, grid: Any, config: DKLConfig | None = None, progress: bool = False, model: GPDKL | None = None
) -> GPDKL:
    """Fit the feature CNN, length scales, signal and noise variance on training maps.

    Each step averages the marginal likelihood of ``cells_per_map`` random cells over
    ``maps_per_step`` random maps, each with its own random share of the height map visible.
    ``model`` (a :class:`GPDKL` or a variant of it) is pretrained in place of a fresh one."""
    cfg = config or DKLConfig()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = model if model is not None else GPDKL(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    heights = torch.tensor(grid.layer_heights_m, dtype=torch.float32)
    for step in range(cfg.steps):
        loss = torch.zeros(())
        for i in rng.integers(len(maps.target), size=cfg.maps_per_step):
            geo = rng.random(grid.shape) < rng.uniform(0, 1)  # what the camera saw, cell by cell
            phi = model.features(np.where(geo, maps.height[i], 0.0), geo)
            layer, row, col = np.nonzero(maps.valid[i])
            pick = rng.choice(len(layer), size=min(cfg.cells_per_map, len(layer)), replace=False)
            lt, rt, ct = (torch.from_numpy(a[pick]) for a in (layer, row, col))
            x = _inputs(phi, lt, rt, ct, heights, grid.cell_m, grid.shape)
            y = torch.from_numpy(maps.target[i][layer[pick], row[pick], col[pick]]).float()
            loss = loss - gp_log_marginal(model.kernel, x, y) / len(y) / cfg.maps_per_step
        opt.zero_grad()
        loss.backward()
        opt.step()
        if progress and step % 100 == 0:
            print(f"gp-dkl pretraining step {step}: -log p / n = {loss.item():.4f}")
    levels = np.array([t[v].mean() for t, v in zip(maps.target, maps.valid, strict=True)])
    model.mean_prior = (float(levels.mean()), float(levels.var()))
    return model


def pretrain_gp_dkl_ensemble(
    maps: Any, grid: Any, config: DKLConfig | None = None, members: int = 5, progress: bool = False
) -> list[GPDKL]:
    """``members`` GP-DKLs pretrained as :func:`pretrain_gp_dkl`, member k from seed
    ``config.seed + k`` (so member 0 is the single model of the same config)."""
    cfg = config or DKLConfig()
    if members < 1:
        raise ValueError(f"an ensemble of {members} members: give at least 1")
    models = []
    for k in range(members):
        if progress:
            print(f"gp-dkl member {k + 1}/{members} (seed {cfg.seed + k})")
        models.append(pretrain_gp_dkl(maps, grid, replace(cfg, seed=cfg.seed + k), progress))
    return models


def feature_spread(model: GPDKL, heights_m: np.ndarray) -> float:
    """φ's standard deviation over the cells of each ``(N, H, W)`` height map (all of it
    visible), averaged over maps and features: 0 when the CNN's tanh is saturated everywhere and
    the kernel sees the coordinates alone (features lie in [−1, 1])."""
    with torch.no_grad():
        spreads = [float(model.features(h, np.ones(h.shape, bool)).std(dim=(1, 2)).mean()) for h in heights_m]
    return float(np.mean(spreads))


def save_gp_dkl(models: GPDKL | Sequence[GPDKL], path: str | Path, stats: dict[str, Any] | None = None) -> None:
    """Write one GP-DKL or an ensemble of them (atomically) as a weights file of ``gp_dkl``."""
    members = [models] if isinstance(models, GPDKL) else list(models)
    entries = [{"state_dict": m.state_dict(), "config": asdict(m.config), "mean_prior": m.mean_prior} for m in members]
    save_torch({"members": entries, "stats": stats or {}}, path)


def gp_dkl_members(path: str | Path) -> list[dict[str, Any]]:
    """The members' records of a weights file (``state_dict``, ``config``, ``mean_prior``); a
    file written before session 35 holds one model at its top level and reads as one member."""
    record = load_torch(path, what="pretrained GP-DKL", fix="pretrain it with `uram-sim train gp-dkl`")
    if not isinstance(record, dict) or not ("members" in record or "state_dict" in record):
        raise ValueError(f"{path} holds no GP-DKL weights; pretrain them with `uram-sim train gp-dkl`")
    return record.get("members", [record])


class GPDKLReconstructor:
    """One GP-DKL (a member of a weights file) conditioned on the episode's observed cells.

    The pretrained kernel conditions on the samples as it is, and the map's constant mean is
    integrated out under the training maps' prior (:class:`GPDKL`'s ``mean_prior``). Until
    session 13 the kernel's length scales, signal and noise were refitted to each episode's
    samples by marginal likelihood, with the samples' mean as the constant mean, as the
    plain GP fitted its own. Along a flight that made it far too sure: its first samples are a
    metre apart and alike, the fit drove the signal variance down, and from three samples
    the 90 % interval covered 56 % of the cells (86–88 % now, and the RMSE is lower).
    A single sample conditions it (since session 14), and with none it answers with its own
    prior (the level's mean; the kernel's signal variance plus the level's), not a uniform one.

    Args:
        model_path: A ``model.pt`` written by :func:`save_gp_dkl`.
        max_points: Observed cells beyond this are subsampled.
        fit_steps: Per-episode refitting steps of the kernel hyperparameters by marginal
            likelihood, the constant mean then taken as the samples' mean (0: as pretrained,
            the mean integrated out).
        learning_rate: Adam step size of the refit.
        member: Which of the file's members (0: the first, the only one of a single model).
        record: That member's record of :func:`gp_dkl_members`, already read (``model_path``
            then only names the file in errors): an ensemble reads its file once.
    """

    name = "gp_dkl_member"

    def __init__(
        self,
        model_path: str | Path = DEFAULT_MODEL,
        max_points: int = 3000,
        fit_steps: int = 0,
        learning_rate: float = 0.05,
        member: int = 0,
        record: dict[str, Any] | None = None,
    ) -> None:
        if record is None:
            members = gp_dkl_members(model_path)
            if not 0 <= member < len(members):
                raise ValueError(f"{model_path} holds {len(members)} GP-DKL members: member {member} is not among them")
            record = members[member]
        self.model = GPDKL(DKLConfig(**record["config"]))
        self.model.load_state_dict(record["state_dict"])
        self.model.mean_prior = record.get("mean_prior")
        self.model.eval()
        if fit_steps <= 0 and self.model.mean_prior is None:
            raise ValueError(
                f"{model_path}: pretrained before GP-DKL kept the training maps' mean level; pretrain it again "
                "with `uram-sim train gp-dkl`, or pass fit_steps > 0 to refit each episode as before"
            )
        self.max_points = max_points
        self.fit_steps = fit_steps
        self.learning_rate = learning_rate
        # the pretrained kernel in float64, made once: without a refit every update uses it as is
        self._kernel = copy.deepcopy(self.model.kernel).double()

    def _episode_kernel(self, train_x: torch.Tensor, y: torch.Tensor) -> DeepKernel:
        if self.fit_steps <= 0:
            return self._kernel
        kernel = copy.deepcopy(self._kernel)
        opt = torch.optim.Adam(kernel.parameters(), lr=self.learning_rate)
        with torch.enable_grad():
            for _ in range(self.fit_steps):
                loss = -gp_log_marginal(kernel, train_x, y) / len(y)
                opt.zero_grad()
                loss.backward()
                opt.step()
        return kernel

    @torch.no_grad()
    def reconstruct(self, observation: Observation) -> Belief:
        g = observation.grid
        heights = torch.tensor(g.layer_heights_m, dtype=torch.float32)
        phi = self.model.features(observation.height_m, observation.height_observed)
        shape = observation.radio.shape
        layer, row, col = np.nonzero(observation.radio_observed)
        if self.fit_steps > 0 and len(layer) < 2:
            return prior_belief(observation)  # a likelihood refit needs two samples
        if len(layer) == 0:
            level, level_var = self.model.mean_prior
            signal, noise = float(self._kernel.log_outputscale.exp()), float(self._kernel.noise)
            return prior_belief(observation, level, signal + level_var, noise)
        if len(layer) > self.max_points:
            keep = np.random.default_rng(0).choice(len(layer), self.max_points, replace=False)
            layer, row, col = layer[keep], row[keep], col[keep]
        y = torch.from_numpy(observation.radio[layer, row, col]).float()
        train_x = _inputs(phi, *(torch.from_numpy(a) for a in (layer, row, col)), heights, g.cell_m, g.shape)
        all_l, all_r, all_c = (torch.from_numpy(a.ravel()) for a in np.indices(shape))
        test_x = _inputs(phi, all_l, all_r, all_c, heights, g.cell_m, g.shape)
        train_x, y = train_x.double(), y.double()
        kernel = self._episode_kernel(train_x, y)
        if self.fit_steps > 0:
            mean, var = gp_posterior(kernel, train_x, y, test_x.double(), y.mean())
        else:
            level, level_var = self.model.mean_prior
            mean, var = gp_posterior(kernel, train_x, y, test_x.double(), level, level_var)
        noise = float(kernel.noise)
        return Belief(
            mean.numpy().reshape(shape).astype(np.float32),
            var.numpy().reshape(shape).astype(np.float32),
            np.full(shape, noise, np.float32),
        )


def mix_beliefs(beliefs: Sequence[Belief], weights: Sequence[float] | None = None) -> Belief:
    """The belief of a mixture of ``beliefs`` (equal weights unless given; they sum to 1).

    Its mean is the weighted mean; its aleatoric variance the weighted noise; its epistemic
    variance the weighted second moment of the members' latent values less the mean's square,
    so the members' disagreement counts as model uncertainty. The members' η must agree.
    (Here rather than in :mod:`~uram_sim.recon.belief`, which every reconstructor's code digest
    covers: the closed-loop stores of the others stay valid.)"""
    w = np.full(len(beliefs), 1 / len(beliefs)) if weights is None else np.asarray(weights, np.float64)
    etas = {b.eta for b in beliefs}
    if len(etas) != 1:
        raise ValueError(f"a mixture of beliefs with different η {sorted(etas)} has no single U = e + η·a")
    mean = sum(wi * b.mean.astype(np.float64) for wi, b in zip(w, beliefs, strict=True))
    second = sum(wi * (b.epistemic_var + b.mean.astype(np.float64) ** 2) for wi, b in zip(w, beliefs, strict=True))
    aleatoric = sum(wi * b.aleatoric_var.astype(np.float64) for wi, b in zip(w, beliefs, strict=True))
    return Belief(
        mean.astype(np.float32),
        np.maximum(second - mean**2, 1e-8).astype(np.float32),
        aleatoric.astype(np.float32),
        etas.pop(),
    )


@register_reconstructor("gp_dkl", weights_arg="model_path")
class GPDKLEnsembleReconstructor:
    """GP-DKL as shipped: the equal mixture of the posteriors of every member of a weights file
    (a deep ensemble, each member a :class:`GPDKLReconstructor` conditioned on the same samples).

    The members are pretrained alike from different seeds, and their features differ: on the 60
    fields of ``docs/bench/recon-fields-60/`` five single members scored 0.0573–0.0582 at 2 %
    i.i.d. (the plain GP 0.0576) and their mixture 0.0568 (``agents/gp_dkl/card.md``). Their
    disagreement enters the epistemic variance (:func:`mix_beliefs`). Keyword arguments go to
    every member.
    """

    name = "gp_dkl"

    def __init__(self, model_path: str | Path = DEFAULT_MODEL, **member_settings: Any) -> None:
        self.members = [
            GPDKLReconstructor(model_path, record=record, **member_settings) for record in gp_dkl_members(model_path)
        ]

    def reconstruct(self, observation: Observation) -> Belief:
        beliefs = [m.reconstruct(observation) for m in self.members]
        return beliefs[0] if len(beliefs) == 1 else mix_beliefs(beliefs)
