"""The Bayesian UNet of paper §III: MC dropout everywhere, a mean head and a log-variance head.

Four encoder stages (max-pool → conv → ReLU → MC dropout) and four decoder stages
(interpolation → conv → ReLU → MC dropout) with skip connections. The altitude layers
are channels: the input stacks the layers' radio observations and their masks with the
height map and its mask, the outputs are one mean and one log-variance per layer.
Dropout stays on at inference (MC dropout); ``S`` passes run as one batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

LOGVAR_RANGE = (-12.0, 2.0)  # σ² of a normalised value: from ~6e-6 to ~7


@dataclass(frozen=True)
class UNetConfig:
    """Architecture settings.

    Attributes:
        layers: Altitude layers (input has ``2·layers + 2`` channels, output ``layers`` each head).
        width: Channels of the first stage; stage k has ``width · multipliers[k]``.
        multipliers: Channel multipliers of the stem and the four encoder stages.
        dropout: MC dropout rate.
    """

    layers: int = 4
    width: int = 16
    multipliers: tuple[int, ...] = (1, 2, 4, 8, 8)
    dropout: float = 0.1


class MCDropout(nn.Module):
    """Dropout that stays on when ``mc`` is set, whatever the module's train/eval mode."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p
        self.mc = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.dropout(x, self.p, training=self.training or self.mc)


def _block(c_in: int, c_out: int, p: float) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(inplace=True), MCDropout(p))


class BayesianUNet(nn.Module):
    """Input ``(B, 2L+2, H, W)`` → mean ``(B, L, H, W)`` and log-variance ``(B, L, H, W)``."""

    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or UNetConfig()
        widths = [cfg.width * m for m in cfg.multipliers]
        self.stem = _block(2 * cfg.layers + 2, widths[0], cfg.dropout)
        self.down = nn.ModuleList(_block(widths[i], widths[i + 1], cfg.dropout) for i in range(4))
        self.up = nn.ModuleList(_block(widths[i + 1] + widths[i], widths[i], cfg.dropout) for i in reversed(range(4)))
        self.mean_head = nn.Conv2d(widths[0], cfg.layers, 1)
        self.logvar_head = nn.Conv2d(widths[0], cfg.layers, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        skips = [self.stem(x)]
        for stage in self.down:
            skips.append(stage(F.max_pool2d(skips[-1], 2, ceil_mode=True)))
        h = skips.pop()
        for stage in self.up:
            skip = skips.pop()
            h = F.interpolate(h, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            h = stage(torch.cat([h, skip], dim=1))
        mean = torch.sigmoid(self.mean_head(h))  # the normalised unit lives in [0, 1]
        logvar = self.logvar_head(h).clamp(*LOGVAR_RANGE)
        return mean, logvar

    def set_mc(self, on: bool) -> None:
        """Keep dropout on at inference (MC dropout)."""
        for m in self.modules():
            if isinstance(m, MCDropout):
                m.mc = on

    @torch.no_grad()
    def predict(self, x: torch.Tensor, samples: int = 10) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """MC-dropout prediction for ``x`` ``(C, H, W)``: mean, epistemic and aleatoric variance ``(L, H, W)``.

        The ``samples`` stochastic passes run as one batch, in channels-last layout (about half
        the time of the default layout for these small maps on CPU).
        """
        was_training = self.training
        self.eval()
        self.set_mc(True)
        try:
            batch = x.unsqueeze(0).expand(samples, *x.shape).contiguous(memory_format=torch.channels_last)
            mean, logvar = self(batch)
        finally:
            self.set_mc(False)
            self.train(was_training)
        return mean.mean(0), mean.var(0, unbiased=False), logvar.exp().mean(0)


def gaussian_nll(
    mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, beta: float = 0.0
) -> torch.Tensor:
    """Heteroscedastic Gaussian NLL (paper Eq. nll) averaged over valid cells.

    With ``beta`` > 0 each cell's term is weighted by its predicted variance to the power
    ``beta`` (not differentiated): the β-NLL of Seitzer et al. (ICLR 2022). Plain NLL
    scales the mean's gradient by 1/σ², so cells the network is unsure about barely teach
    the mean; β = 0.5 undoes half of that while the variance is still fitted by likelihood.
    """
    nll = 0.5 * ((target - mean) ** 2 * torch.exp(-logvar) + logvar + 1.8378770664093453)  # log 2π
    if beta > 0:
        nll = nll * torch.exp(beta * logvar).detach()
    return (nll * valid).sum() / valid.sum().clamp_min(1)
