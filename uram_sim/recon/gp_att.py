"""GP-ATT: an attentive neural process (Kim et al., ICLR 2019) over the radio samples alone.

The paper's GP-ATT is "an attention based Gaussian Process baseline" that cannot fuse
building information. A neural process is the learned counterpart of a GP: a distribution
over functions, conditioned on a context set. Attention lets each target weigh the samples
that matter to it instead of one pooled summary. Here:

- the **context** is the episode's observed cells, each a position and a value;
- the **targets** are all the cells of the grid;
- a **deterministic path**: self-attention over the context, then cross-attention from each
  target's position to it, with weights that fall with distance, and each head's nearness
  of the context (:class:`LaplaceAttention`);
- a **latent path**: a global Gaussian ``z`` from the mean of the context's encodings (the
  neural process's own; self-attention there over context and targets together made a
  training step three times slower), for what the samples leave open about the whole field;
- a **decoder** maps (target position, attended context, nearness, ``z``) to a mean and a
  variance.

Positions enter as Fourier features of the cell centre (metric: the map's extent spans
[−1, 1] on every axis). The belief's epistemic variance is the spread of the decoder's mean
over ``samples`` draws of ``z``; its aleatoric variance is the decoder's mean variance.
Training maximises the likelihood of the training maps' cells under that same mixture over
draws of ``z`` given the context (``ATTConfig.objective``); under the neural process's
evidence lower bound, whose ``z`` has seen the targets, GP-ATT came out too sure of itself
from a few samples. The masks are the UNet trainer's (i.i.d. and flight-shaped, 2 dB noise,
half censored at the scanner's floor), with the share of observed cells drawn for each
minibatch, from a single cell up (``ATTConfig.sparse_share``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from uram_sim.recon.belief import Belief, Observation
from uram_sim.recon.masks import log_uniform
from uram_sim.recon.registry import register_reconstructor
from uram_sim.recon.storage import load_torch, save_torch

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "agents" / "gp_att" / "model.pt"
LOGVAR_RANGE = (-12.0, 0.0)  # values live in [0, 1]: a variance above 1 says nothing more
OBJECTIVES = ("ml", "elbo")  # the training losses: objective_ml and objective_elbo


@dataclass(frozen=True)
class ATTConfig:
    """Settings of GP-ATT.

    Attributes:
        dim: Width of every token and hidden layer.
        heads: Attention heads.
        self_attention_layers: Self-attention blocks over the context (deterministic path).
        latent: Size of ``z``.
        frequencies: Fourier frequencies of the positions (multiples of π).
        max_context: At most this many observed cells enter (evenly subsampled beyond).
        targets_per_map: Cells scored per training map.
        keep_range: Share of the valid cells observed in training, drawn log-uniformly per
            minibatch (flight-shaped masks observe between 0.2 % and that share).
        sparse_share: Share of the minibatches whose observed share is drawn log-uniformly
            from ``sparse_range`` instead: a closed-loop episode starts from one sample.
        sparse_range: The observed share of those minibatches (1e-4: one cell of a map).
        batch_size: Maps per training step.
        steps: Training steps.
        learning_rate: Adam's initial step; cosine annealing to 0.
        objective: ``"ml"``: the predictive's likelihood, with ``z`` drawn from its prior given
            the context alone (Foong et al., NeurIPS 2020), as at inference; ``"elbo"``: the
            evidence lower bound, with ``z`` drawn from its posterior given the targets too.
            Under the ELBO the decoder learnt to trust a ``z`` that had seen the targets, and
            from one sample GP-ATT was far too sure.
        ml_samples: Draws of ``z`` per map under ``"ml"``.
        seed: Seed of the masks, the draws of ``z`` and the initialisation.
    """

    dim: int = 64
    heads: int = 4
    self_attention_layers: int = 2
    latent: int = 32
    frequencies: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0, 16.0)
    max_context: int = 1024
    targets_per_map: int = 512
    keep_range: tuple[float, float] = (0.005, 0.05)
    sparse_share: float = 0.25
    sparse_range: tuple[float, float] = (1e-4, 0.005)
    batch_size: int = 16
    steps: int = 5000
    learning_rate: float = 5e-4
    objective: str = "ml"
    ml_samples: int = 8
    seed: int = 0

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"ATTConfig.objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.ml_samples < 1:
            raise ValueError(f"ATTConfig.ml_samples must be at least 1, got {self.ml_samples}")


def _mlp(n_in: int, dim: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, n_out))


class AttentiveNP(nn.Module):
    """Context ``(B, N, 3)`` positions in [−1, 1] with values ``(B, N)`` (``pad`` True where
    padded) and targets ``(B, T, 3)`` → mean and log-variance ``(B, T)``."""

    def __init__(self, config: ATTConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or ATTConfig()
        self.register_buffer("freq", torch.tensor(cfg.frequencies) * math.pi, persistent=False)
        pos = 3 + 6 * len(cfg.frequencies)
        self.context_in = _mlp(pos + 1, cfg.dim, cfg.dim)
        self.latent_in = _mlp(pos + 1, cfg.dim, cfg.dim)
        layer = dict(d_model=cfg.dim, nhead=cfg.heads, dim_feedforward=2 * cfg.dim, dropout=0.0, batch_first=True)
        blocks = range(cfg.self_attention_layers)
        self.deterministic = nn.ModuleList(nn.TransformerEncoderLayer(**layer) for _ in blocks)
        self.latent_out = nn.Linear(cfg.dim, 2 * cfg.latent)
        self.cross = LaplaceAttention(cfg.dim, cfg.heads)
        self.decoder = _mlp(pos + cfg.dim + cfg.heads + cfg.latent, cfg.dim, 2)

    def encode_position(self, p: torch.Tensor) -> torch.Tensor:
        angles = p[..., None] * self.freq  # (…, 3, K)
        return torch.cat([p, angles.sin().flatten(-2), angles.cos().flatten(-2)], dim=-1)

    def latent(self, pos: torch.Tensor, values: torch.Tensor, pad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and standard deviation of ``z`` given a (padded) set of points."""
        h = self.latent_in(torch.cat([pos, values[..., None]], -1))
        keep = (~pad).float()[..., None]
        pooled = (h * keep).sum(1) / keep.sum(1).clamp_min(1.0)
        mu, raw = self.latent_out(pooled).chunk(2, dim=-1)
        return mu, 0.01 + 0.99 * torch.sigmoid(raw)

    def attend(
        self, pos: torch.Tensor, values: torch.Tensor, pad: torch.Tensor, target_pos: torch.Tensor
    ) -> torch.Tensor:
        """The deterministic path: each target's attention-weighted view of the context and how
        near that context is, ``(B, T, dim + heads)`` (``pos`` and ``target_pos`` are encoded
        positions; their first three entries are x, y, z)."""
        xyz, target_xyz = pos[..., :3], target_pos[..., :3]
        h = self.context_in(torch.cat([pos, values[..., None]], -1))
        for block in self.deterministic:
            h = block(h, src_key_padding_mask=pad)
        view, nearness = self.cross(target_xyz, xyz, h, pad)
        return torch.cat([view, nearness], -1)

    def decode(self, target_pos: torch.Tensor, r: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = z[:, None].expand(-1, target_pos.shape[1], -1)
        mean, logvar = self.decoder(torch.cat([target_pos, r, z], -1)).unbind(-1)
        return torch.sigmoid(mean), logvar.clamp(*LOGVAR_RANGE)


class LaplaceAttention(nn.Module):
    """Cross-attention whose weights fall with distance: per head ``h``, target ``t`` weighs
    context point ``c`` by ``softmax_c(−‖x_t − x_c‖ / ℓ_h)`` (Kim et al.'s Laplace attention,
    one learned length scale per head, started from 2 to 50 % of the map). Dot-product
    attention on learned position features spread its weight over the whole map here: after
    5000 steps its error did not fall with more samples (0.115 from 0.5 to 5 % of the cells).

    Beside the attended values it returns each head's **nearness** of the context,
    ``logsumexp_c(−‖x_t − x_c‖ / ℓ_h)`` (a soft minimum of the distance, growing with the
    samples close by), scaled by 1/10. The softmax's weights sum to one wherever the samples
    are, so without it a target 300 m from the only sample looked to the decoder like one next
    to it, and GP-ATT grew surer as it extrapolated: in closed loop, which starts from one
    sample, its Σ often rose over an episode."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.log_length = nn.Parameter(torch.linspace(math.log(0.04), math.log(1.0), heads))
        self.value, self.out = nn.Linear(dim, dim), nn.Linear(dim, dim)

    def forward(
        self, target_xyz: torch.Tensor, xyz: torch.Tensor, h: torch.Tensor, pad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, t, n = target_xyz.shape[0], target_xyz.shape[1], xyz.shape[1]
        distance = torch.cdist(target_xyz, xyz)  # (B, T, N)
        logits = -distance[:, None] / self.log_length.exp()[None, :, None, None]  # (B, heads, T, N)
        logits = logits.masked_fill(pad[:, None, None], float("-inf"))
        total = torch.logsumexp(logits, dim=-1, keepdim=True)  # (B, heads, T, 1)
        weights = torch.exp(logits - total)
        v = self.value(h).reshape(b, n, self.heads, -1).transpose(1, 2)  # (B, heads, N, dim / heads)
        view = self.out((weights @ v).transpose(1, 2).reshape(b, t, -1))
        return view, total[..., 0].transpose(1, 2).clamp(-50.0, 10.0) / 10.0


def cell_positions(shape: tuple[int, int, int], cell_m: float, layer_heights_m: tuple[float, ...]) -> np.ndarray:
    """``(L, H, W, 3)`` cell centres, all three coordinates in one scale: the map's extent
    maps to [−1, 1], so distances are metric, as the plain GP's are."""
    _, rows, cols = shape
    extent = max(rows, cols) * cell_m
    z = np.asarray(layer_heights_m, np.float32) / extent
    y, x = ((np.arange(n, dtype=np.float32) + 0.5) * cell_m / extent for n in (rows, cols))
    grid = np.stack(np.broadcast_arrays(x[None, None, :], y[None, :, None], z[:, None, None]), axis=-1)
    return (2.0 * grid - 1.0).astype(np.float32)


def context_set(
    cells: torch.Tensor, observed: np.ndarray, values: np.ndarray, limit: int
) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(N, 3)`` and values ``(N,)`` of the observed cells (``observed`` and
    ``values`` over the grid), at most ``limit`` of them, evenly spread beyond."""
    idx = np.flatnonzero(observed.ravel())
    if len(idx) > limit:
        idx = idx[np.rint(np.linspace(0, len(idx) - 1, limit)).astype(int)]
    return cells.reshape(-1, 3)[idx].numpy(), values.ravel()[idx]


def _padded(sets: list[tuple[np.ndarray, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stack variable-size (positions, values) sets; ``pad`` is True on the filler."""
    n = max(1, max(len(v) for _, v in sets))
    pos = np.zeros((len(sets), n, sets[0][0].shape[-1]), np.float32)
    val = np.zeros((len(sets), n), np.float32)
    pad = np.ones((len(sets), n), bool)
    for b, (p, v) in enumerate(sets):
        # an empty set keeps one zero point, as attention over nothing has no answer
        pos[b, : len(v)], val[b, : len(v)], pad[b, : max(1, len(v))] = p, v, False
    return torch.from_numpy(pos), torch.from_numpy(val), torch.from_numpy(pad)


def train_gp_att(
    maps: Any, grid: Any, config: ATTConfig | None = None, train_cfg: Any = None, progress: bool = False
) -> tuple[AttentiveNP, list[dict[str, float]]]:
    """Train GP-ATT on ``maps`` (a :class:`~uram_sim.recon.train.MapSet`); returns the model
    and a log row per hundred steps."""
    from uram_sim.recon.train import TrainConfig, make_inputs

    cfg = config or ATTConfig()
    train_cfg = train_cfg or TrainConfig()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = AttentiveNP(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    layers = maps.target.shape[1]
    cells = torch.from_numpy(cell_positions(maps.target.shape[1:], grid.cell_m, tuple(grid.layer_heights_m)))
    log, losses, t0 = [], [], time.perf_counter()
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = 0.5 * cfg.learning_rate * (1 + math.cos(math.pi * step / cfg.steps))
        share_range = cfg.sparse_range if rng.random() < cfg.sparse_share else cfg.keep_range
        keep = log_uniform(*share_range, rng)
        idx = rng.integers(len(maps.target), size=cfg.batch_size)
        x, target, valid = make_inputs(maps, idx, keep, train_cfg, grid, rng, augment=True)
        context, targets = [], []
        for b in range(len(idx)):
            context.append(
                context_set(cells, x[b, layers : 2 * layers].numpy(), x[b, :layers].numpy(), cfg.max_context)
            )
            where = np.flatnonzero(valid[b].numpy().ravel())
            pick = rng.choice(where, size=min(cfg.targets_per_map, len(where)), replace=False)
            targets.append((cells.reshape(-1, 3)[pick].numpy(), target[b].numpy().ravel()[pick]))
        c_pos, c_val, c_pad = _padded(context)
        t_pos, t_val, t_pad = _padded(targets)
        ce, te = model.encode_position(c_pos), model.encode_position(t_pos)
        batch = TrainingBatch(ce, c_val, c_pad, te, t_val, model.attend(ce, c_val, c_pad, te), (~t_pad).float())
        loss = (objective_ml if cfg.objective == "ml" else objective_elbo)(model, cfg, batch)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
        if (step + 1) % 100 == 0 or step + 1 == cfg.steps:
            row = {"step": step + 1, "loss": float(np.mean(losses)), "seconds": round(time.perf_counter() - t0, 1)}
            log.append(row)
            losses = []
            if progress:
                print(f"gp-att step {row['step']}: loss {row['loss']:.4f} ({row['seconds']} s)", flush=True)
    return model.eval(), log


def _nll(t_val: torch.Tensor, mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    return 0.5 * ((t_val - mean) ** 2 * torch.exp(-logvar) + logvar + math.log(2 * math.pi))


class TrainingBatch(NamedTuple):
    """One training step's maps, padded: encoded context positions ``ce`` ``(B, N, ·)``, their
    values and padding; encoded target positions ``te`` ``(B, T, ·)`` and values; the
    deterministic path's view ``r`` of the context from each target; ``scored`` (1 on real
    targets, 0 on padding)."""

    ce: torch.Tensor
    c_val: torch.Tensor
    c_pad: torch.Tensor
    te: torch.Tensor
    t_val: torch.Tensor
    r: torch.Tensor
    scored: torch.Tensor


def objective_ml(model: AttentiveNP, cfg: ATTConfig, batch: TrainingBatch) -> torch.Tensor:
    """Negative log-likelihood of the scored cells under the predictive, a mixture over
    ``ml_samples`` draws of ``z`` from its prior given the context, per scored cell."""
    k, (b, t) = cfg.ml_samples, batch.te.shape[:2]
    prior_mu, prior_sd = model.latent(batch.ce, batch.c_val, batch.c_pad)
    z = prior_mu[:, None] + prior_sd[:, None] * torch.randn((b, k, prior_mu.shape[-1]))
    # the draws of a map side by side: (B·K, T)
    mean, logvar = model.decode(batch.te.repeat_interleave(k, 0), batch.r.repeat_interleave(k, 0), z.reshape(b * k, -1))
    nll = _nll(batch.t_val.repeat_interleave(k, 0), mean, logvar).reshape(b, k, t)
    joint = (nll * batch.scored[:, None]).sum(-1)
    # log of the mean over draws of each map's joint likelihood of its targets
    log_likelihood = torch.logsumexp(-joint, dim=1) - math.log(k)
    return (-log_likelihood / batch.scored.sum(1)).mean()


def objective_elbo(model: AttentiveNP, cfg: ATTConfig, batch: TrainingBatch) -> torch.Tensor:
    """The negative evidence lower bound per scored cell: the NLL under ``z`` from its
    posterior given context and targets, plus the KL divergence to its prior given the
    context alone (the neural process's own objective)."""
    prior_mu, prior_sd = model.latent(batch.ce, batch.c_val, batch.c_pad)
    post_mu, post_sd = model.latent(
        torch.cat([batch.ce, batch.te], 1),
        torch.cat([batch.c_val, batch.t_val], 1),
        torch.cat([batch.c_pad, batch.scored == 0], 1),
    )
    z = post_mu + post_sd * torch.randn_like(post_sd)
    mean, logvar = model.decode(batch.te, batch.r, z)
    kl = torch.distributions.kl_divergence(
        torch.distributions.Normal(post_mu, post_sd), torch.distributions.Normal(prior_mu, prior_sd)
    ).sum(-1)
    return (((_nll(batch.t_val, mean, logvar) * batch.scored).sum(1) + kl) / batch.scored.sum(1)).mean()


def save_gp_att(model: AttentiveNP, path: str | Path, stats: dict[str, Any] | None = None) -> None:
    save_torch({"state_dict": model.state_dict(), "config": asdict(model.config), "stats": stats or {}}, path)


@register_reconstructor("gp_att", weights_arg="model_path")
class GPATTReconstructor:
    """GP-ATT conditioned on the episode's observed cells; it does not see the buildings.

    Args:
        model_path: A ``model.pt`` written by :func:`save_gp_att`.
        samples: Draws of the latent ``z``.
        seed: Seed of those draws (each call draws afresh from the same seed, so the same
            observation gives the same belief).
    """

    name = "gp_att"

    def __init__(self, model_path: str | Path = DEFAULT_MODEL, samples: int = 10, seed: int = 0) -> None:
        record = load_torch(model_path, what="trained GP-ATT", fix="train it with `uram-sim train gp-att`")
        doc = {k: tuple(v) if isinstance(v, list) else v for k, v in record["config"].items()}
        doc.setdefault("objective", "elbo")  # weights saved before it was recorded were trained so
        self.model = AttentiveNP(ATTConfig(**doc)).eval()
        try:
            self.model.load_state_dict(record["state_dict"])
        except RuntimeError as error:
            raise ValueError(
                f"{model_path}: weights of an earlier GP-ATT network do not fit this one; "
                "train it again with `uram-sim train gp-att`"
            ) from error
        self.samples, self.seed = samples, seed
        # per grid: the cell positions, and their encodings as targets (the same every update)
        self._cells: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    @torch.no_grad()
    def reconstruct(self, observation: Observation) -> Belief:
        g, shape = observation.grid, observation.radio.shape
        key = (shape, g.cell_m, tuple(g.layer_heights_m))
        if key not in self._cells:
            positions = torch.from_numpy(cell_positions(shape, g.cell_m, tuple(g.layer_heights_m)).reshape(-1, 3))
            self._cells[key] = positions, self.model.encode_position(positions[None])
        cells, te = self._cells[key]
        context = context_set(cells, observation.radio_observed, observation.radio, self.model.config.max_context)
        c_pos, c_val, c_pad = _padded([context])
        ce = self.model.encode_position(c_pos)
        r = self.model.attend(ce, c_val, c_pad, te)
        mu, sd = self.model.latent(ce, c_val, c_pad)
        generator = torch.Generator().manual_seed(self.seed)
        z = mu + sd * torch.randn((self.samples, mu.shape[-1]), generator=generator)
        mean, logvar = self.model.decode(te.expand(self.samples, -1, -1), r.expand(self.samples, -1, -1), z)
        average = mean.mean(0)
        return Belief(
            average.reshape(shape).numpy(),
            (mean - average).square().mean(0).reshape(shape).numpy(),
            logvar.exp().mean(0).reshape(shape).numpy(),
        )
