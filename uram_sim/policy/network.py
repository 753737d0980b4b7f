"""The transformer actor–critic of paper §IV-C.

- Global context: a 3-layer CNN (3×3, 32/64/64 channels, ReLU, max-pool) on the
  uncertainty map and an MLP on the agent vector, fused into ``z_ctx``.
- Candidates: Fourier features (L bands) of each candidate's absolute coordinates and of
  its displacement from the drone, with its [P̄, U], through a fusion MLP into a token.
- Beyond the paper, optionally (``lookahead``): what lies beyond each candidate. The
  uncertainty map, averaged over the layers and smoothed over a few windows, is read at
  points past the candidate along the drone's heading to it, and those readings join the
  candidate's token. The global context's max-pool keeps how uncertain the map is, not
  where, and the candidates' own [P̄, U] are read within the PRM's radius R, so without them
  the policy cannot steer toward uncertainty farther away than its next waypoint.
- ``z_ctx`` is projected and added to every token; a Transformer encoder (no positional
  encoding, so the network is permutation-equivariant in the candidates) refines them; a
  shared head gives one logit per candidate, invalid candidates masked out; the critic
  reads the masked mean of the tokens with ``z_ctx``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

MASKED_LOGIT = -1e8


@dataclass(frozen=True)
class PolicyNetConfig:
    """Sizes of the actor–critic.

    Attributes:
        fourier_bands: L, frequency bands per coordinate.
        d_model: Token width.
        heads: Attention heads.
        layers: Transformer encoder layers.
        context: Width of ``z_ctx``.
        lookahead: Distances past each candidate, along the heading from the drone to it, where
            its token reads the smoothed uncertainty map, as fractions of the area's width and
            depth (empty: the paper's network, whose tokens see only the candidate).
        lookahead_windows: Windows [cells] of the box filters that smooth the map for those
            readings (one reading per window and distance).
    """

    fourier_bands: int = 6
    d_model: int = 64
    heads: int = 4
    layers: int = 2
    context: int = 128
    lookahead: tuple[float, ...] = ()
    lookahead_windows: tuple[int, ...] = (5, 15)

    def __post_init__(self) -> None:
        if any(not d >= 0 for d in self.lookahead):
            raise ValueError(f"lookahead distances must be non-negative fractions of the area, got {self.lookahead!r}")
        if self.lookahead and (not self.lookahead_windows or any(w < 1 or w % 2 == 0 for w in self.lookahead_windows)):
            raise ValueError(
                f"lookahead_windows must be odd positive cell counts, got {self.lookahead_windows!r} (e.g. (5, 15))"
            )

    @property
    def lookahead_features(self) -> int:
        """Readings per candidate token beyond the paper's."""
        return len(self.lookahead) * len(self.lookahead_windows) if self.lookahead else 0


def fourier_features(u: torch.Tensor, bands: int) -> torch.Tensor:
    """ξ(u) for ℓ = 1..L (paper Eq. Fourier): sin(2^((ℓ−1)/2) π u) for odd ℓ, cos(2^((ℓ−2)/2) π u)
    for even ℓ, element-wise, concatenated: frequencies π, π, 2π, 2π, 4π, ..."""
    out = []
    for ell in range(1, bands + 1):
        freq = 2.0 ** ((ell - 1) // 2) * math.pi
        out.append(torch.sin(freq * u) if ell % 2 else torch.cos(freq * u))
    return torch.cat(out, dim=-1)


class CandidateTransformer(nn.Module):
    """``(uncertainty (B, C, H, W), agent (B, 4), candidates (B, m, 6))`` → logits ``(B, m)``, value ``(B,)``."""

    def __init__(self, map_channels: int, config: PolicyNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or PolicyNetConfig()
        self.cnn = nn.Sequential(
            nn.Conv2d(map_channels, 32, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2, ceil_mode=True),
            nn.Conv2d(32, 64, 3, padding=1),
            nn.ReLU(),
            nn.MaxPool2d(2, ceil_mode=True),
            nn.Conv2d(64, 64, 3, padding=1),
            nn.ReLU(),
            nn.AdaptiveMaxPool2d(1),
            nn.Flatten(),
        )
        self.agent_mlp = nn.Sequential(nn.Linear(4, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU())
        self.context = nn.Sequential(nn.Linear(64 + 64, cfg.context), nn.ReLU())
        # the lookahead readings come last, so a paper network's weights seed this one (train.warm_start)
        token_in = 2 * 3 * cfg.fourier_bands + 2 + cfg.lookahead_features
        self.token_mlp = nn.Sequential(nn.Linear(token_in, cfg.d_model), nn.ReLU(), nn.Linear(cfg.d_model, cfg.d_model))
        self.ctx_proj = nn.Linear(cfg.context, cfg.d_model)
        layer = nn.TransformerEncoderLayer(
            cfg.d_model, cfg.heads, dim_feedforward=2 * cfg.d_model, dropout=0.0, batch_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.head = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_model), nn.ReLU(), nn.Linear(cfg.d_model, 1))
        self.critic = nn.Sequential(nn.Linear(cfg.d_model + cfg.context, 128), nn.ReLU(), nn.Linear(128, 1))

    def forward(
        self, uncertainty: torch.Tensor, agent: torch.Tensor, candidates: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        log_u = torch.log1p(uncertainty)
        z_ctx = self.context(torch.cat([self.cnn(log_u), self.agent_mlp(agent)], dim=-1))
        xyz, attrs, valid = candidates[..., :3], candidates[..., 3:5], candidates[..., 5] > 0.5
        rel = xyz - agent[:, None, 1:4]
        bands = self.config.fourier_bands
        parts = [fourier_features(xyz, bands), fourier_features(rel, bands), attrs]
        if self.config.lookahead:
            parts.append(self._lookahead(log_u, xyz, rel))
        tokens = self.token_mlp(torch.cat(parts, dim=-1))
        tokens = tokens + self.ctx_proj(z_ctx)[:, None, :]
        # invalid candidates are hidden from attention too (a row with none valid attends to all)
        pad = ~valid & valid.any(dim=1, keepdim=True)
        tokens = self.encoder(tokens, src_key_padding_mask=pad)
        logits = self.head(tokens).squeeze(-1).masked_fill(~valid, MASKED_LOGIT)
        w = valid.float() / valid.float().sum(dim=1, keepdim=True).clamp_min(1.0)
        pooled = (tokens * w[..., None]).sum(dim=1)
        value = self.critic(torch.cat([pooled, z_ctx], dim=-1)).squeeze(-1)
        return logits, value

    def _lookahead(self, log_u: torch.Tensor, xyz: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        """``(B, m, lookahead_features)``: the smoothed log-uncertainty past each candidate.

        Positions are normalised by the area (x / width, y / depth, as the environment's), so
        they map onto the map's columns and rows directly; readings off the map are 0 (there is
        nothing to learn out there)."""
        cfg = self.config
        u = log_u.float().mean(dim=1, keepdim=True)
        maps = torch.cat(
            [F.avg_pool2d(u, w, stride=1, padding=w // 2, count_include_pad=False) for w in cfg.lookahead_windows],
            dim=1,
        )
        heading = rel[..., :2] / rel[..., :2].norm(dim=-1, keepdim=True).clamp_min(1e-6)
        ahead = torch.as_tensor(cfg.lookahead, dtype=xyz.dtype, device=xyz.device)
        points = xyz[..., None, :2] + heading[..., None, :] * ahead[:, None]  # (B, m, K, 2)
        readings = F.grid_sample(maps, 2.0 * points - 1.0, align_corners=False, padding_mode="zeros")
        return readings.permute(0, 2, 1, 3).flatten(2)  # (B, m, windows · K)
