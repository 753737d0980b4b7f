"""Spectrum Surveying (Shrestha, Romero & Chepuri, 2023): the baseline the paper compares with.

As in the authors' reference implementation (their ``SkipConvNnArch20``): two separate
fully convolutional branches with the same shape, one for the mean and one for the
standard deviation, each an encoder of stride-1 convolutions and 2× max-pooling and a
decoder of 2× up-sampling and convolutions, leaky-ReLU activations, **no skip
connections**; the σ branch sees the input and the predicted mean; σ = exp(·). The input
per layer is the sampled map and a combined mask (1 sampled, 0 unsampled, −1 a known
building). The authors' deployed loss is a weighted squared error for μ and
``(|y − μ| − σ)²`` for σ (weights ``sample_scaling`` on sampled cells, ``1 −
sample_scaling`` elsewhere, 0 in buildings), trained in stages of α (0: μ only, 1: σ
only); ``loss="nll"`` trains both branches with the Gaussian NLL instead. Widths are
scaled to this CPU (128…1024 channels in the reference; ``width`` … ``8·width`` here).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from uram_sim.recon.belief import HEIGHT_SCALE_M, Belief, Observation
from uram_sim.recon.masks import log_uniform
from uram_sim.recon.registry import register_reconstructor
from uram_sim.recon.storage import load_torch, load_training_checkpoint, save_torch, training_checkpoint

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "agents" / "spectrum_surveying" / "model.pt"
SAMPLINGS = ("curriculum", "per_batch")


@dataclass(frozen=True)
class SSConfig:
    """Architecture and training settings.

    Attributes:
        layers: Altitude layers (channels).
        width: Channels of the first stage (the reference uses 128).
        loss: ``"reference"`` (the authors' staged loss) or ``"nll"``.
        sample_scaling: Weight of sampled cells in the reference loss.
        stages: ``(α, epochs)`` per training stage for the reference loss.
        learning_rate: Adam step size. 1e-3 (the UNet's) made the joint stage spike (loss
            0.02 → 9.4 after the warm-up) on a 12-scene check; 3e-4 trained smoothly.
        batch_size: Maps per minibatch.
        max_grad_norm: Gradients are clipped to this norm. Without it a run on uram-150
            diverged at the start of the μ-only stage (loss 0.05 → 1162, and a collapsed
            network after it): a fresh Adam state's first steps are full-size.
        sampling: How the share of observed cells is set for a minibatch: ``"per_batch"``
            draws it for each minibatch, log-uniformly over the UNet trainer's range (2–20 %),
            as the authors' datasets mix measurement counts in every stage;
            ``"curriculum"`` follows the UNet's masking-ratio curriculum (20 % → 2 % over all
            stages, so the σ-only stage sees only the sparse end). Trained on the curriculum,
            the network got worse past about 5 % of the cells observed (the card).
    """

    layers: int = 4
    width: int = 24
    loss: str = "reference"
    sample_scaling: float = 0.7
    stages: tuple[tuple[float, int], ...] = ((0.5, 20), (0.0, 10), (1.0, 10))
    learning_rate: float = 3e-4
    batch_size: int = 64
    max_grad_norm: float = 1.0
    sampling: str = "per_batch"

    def __post_init__(self) -> None:
        if self.sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {SAMPLINGS}, got {self.sampling!r}")


class SameConv2d(nn.Conv2d):
    """A stride-1 convolution whose output has the input's size, also for even kernels: the
    extra row and column of padding go after, as Keras' and torch's ``"same"`` put them.
    Padding explicitly avoids torch's warning and copy for ``padding="same"`` with even kernels.
    """

    def __init__(self, c_in: int, c_out: int, k: int) -> None:
        super().__init__(c_in, c_out, k)
        self._pad = ((k - 1) // 2, k // 2) * 2  # (left, right, top, bottom)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(F.pad(x, self._pad))


def _branch(c_in: int, w: int) -> tuple[nn.ModuleDict, list, list]:
    def conv(a: int, b: int, k: int) -> nn.Conv2d:
        return SameConv2d(a, b, k)

    enc = [
        conv(c_in, w, 4),
        conv(w, w, 3),
        conv(w, w, 3),
        "pool",
        conv(w, 2 * w, 4),
        conv(2 * w, 2 * w, 4),
        conv(2 * w, 2 * w, 4),
        "pool",
        conv(2 * w, 4 * w, 4),
        conv(4 * w, 4 * w, 4),
        conv(4 * w, 4 * w, 4),
        "pool",
        conv(4 * w, 8 * w, 4),
    ]
    dec = [
        conv(8 * w, 8 * w, 4),
        "up",
        conv(8 * w, 4 * w, 4),
        conv(4 * w, 4 * w, 4),
        conv(4 * w, 4 * w, 4),
        "up",
        conv(4 * w, 2 * w, 4),
        conv(2 * w, 2 * w, 4),
        conv(2 * w, 2 * w, 4),
        "up",
        conv(2 * w, w, 4),
        conv(w, w, 4),
        conv(w, w, 4),
    ]
    return (
        nn.ModuleDict(
            {"enc": nn.ModuleList(m for m in enc if m != "pool"), "dec": nn.ModuleList(m for m in dec if m != "up")}
        ),
        enc,
        dec,
    )


class SpectrumSurveyingNet(nn.Module):
    """``(B, 2L, H, W)`` → mean ``(B, L, H, W)`` and standard deviation ``(B, L, H, W)``."""

    def __init__(self, config: SSConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or SSConfig()
        w, L = cfg.width, cfg.layers
        self.mean_branch, self._enc_plan, self._dec_plan = _branch(2 * L, w)
        self.std_branch, _, _ = _branch(3 * L, w)
        self.mean_out = SameConv2d(w, L, 4)
        self.std_out = SameConv2d(w, L, 4)
        # He initialisation for the leaky ReLU (the reference's Keras layers use Glorot). With
        # torch's default (or Glorot) each of the 26 stacked convolutions shrinks the signal's
        # variance by about half, so at initialisation the output did not depend on the input
        # (spread across inputs 2e-9) and training settled on one constant map for every input.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, a=0.2, nonlinearity="leaky_relu")
                nn.init.zeros_(m.bias)
        # the heads start near a plausible answer: a mid-range mean and σ ≈ 0.1, with small
        # input-dependent parts, so the first steps do not chase an output of size one
        for head, bias in ((self.mean_out, 0.5), (self.std_out, math.log(0.1))):
            head.weight.data.mul_(0.1)
            nn.init.constant_(head.bias, bias)

    def _run(self, branch: nn.ModuleDict, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        sizes = []
        convs = iter(branch["enc"])
        for step in self._enc_plan:
            if step == "pool":
                sizes.append(x.shape[-2:])
                x = F.max_pool2d(x, 2, ceil_mode=True)
            else:
                x = F.leaky_relu(next(convs)(x), 0.2)
        convs = iter(branch["dec"])
        for step in self._dec_plan:
            if step == "up":
                x = F.interpolate(x, size=sizes.pop(), mode="nearest")
            else:
                x = F.leaky_relu(next(convs)(x), 0.2)
        assert x.shape[-2:] == size
        return x

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.mean_out(self._run(self.mean_branch, x))
        raw = self.std_out(self._run(self.std_branch, torch.cat([x, mean], dim=1)))
        # σ = exp(·) as in the reference, with a floor added rather than clamped: a clamp has
        # zero gradient below it, and a run on uram-150 left every σ stuck at e^−8
        std = torch.exp(raw.clamp(max=2.0)) + 1e-4
        return mean, std


def ss_inputs(x_ours: torch.Tensor, height_layers: torch.Tensor) -> torch.Tensor:
    """Our network input (radio, radio mask, height/100, height mask) → the reference's
    (sampled map, combined mask with −1 where a building is known at the layer's height)."""
    L = height_layers.numel()
    radio, mask = x_ours[:, :L], x_ours[:, L : 2 * L]
    height, seen = x_ours[:, 2 * L : 2 * L + 1] * HEIGHT_SCALE_M, x_ours[:, 2 * L + 1 : 2 * L + 2]
    building = (seen > 0) & (height >= height_layers.view(1, L, 1, 1))
    return torch.cat([radio, mask - building.float()], dim=1)


def reference_loss(
    mean: torch.Tensor,
    std: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    valid: torch.Tensor,
    alpha: float,
    sample_scaling: float,
) -> torch.Tensor:
    w = torch.where(mask > 0, sample_scaling, 1 - sample_scaling) * valid
    norm = w.sum().clamp_min(1)
    loss_mean = (w * (target - mean) ** 2).sum() / norm
    loss_sigma = (w * ((target - mean).abs().detach() - std) ** 2).sum() / norm
    return alpha * loss_sigma + (1 - alpha) * loss_mean


def train_spectrum_surveying(
    maps: Any,
    grid: Any,
    config: SSConfig | None = None,
    train_cfg: Any = None,
    seed: int = 0,
    progress: bool = False,
    out_dir: str | Path | None = None,
    resume: bool = True,
    val_fraction: float = 0.0,
) -> tuple[SpectrumSurveyingNet, list[dict[str, float]]]:
    """Train on the maps with the same masks as the Bayesian UNet (``train_cfg``: a TrainConfig).

    With ``val_fraction`` > 0 that share of the scenes is held out, and every epoch's log
    row gets the validation RMSE of the mean at the offline benchmark's headline settings
    (as the UNet's training reports it). With ``out_dir``, ``checkpoint.pt``, ``log.csv`` and
    its TensorBoard mirror (``tensorboard/``) are written there atomically after every epoch,
    and ``resume`` continues from the
    checkpoint (which must be of the same settings).
    """
    from uram_sim.recon.train import TrainConfig, curriculum_keep, make_inputs, split_validation
    from uram_sim.recon.unet import gaussian_nll
    from uram_sim.training_log import write_training_log

    cfg = config or SSConfig(layers=maps.target.shape[1])
    tcfg = train_cfg or TrainConfig()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    train, val = split_validation(maps, val_fraction, seed)
    net = SpectrumSurveyingNet(cfg)
    heights = torch.tensor(grid.layer_heights_m, dtype=torch.float32)
    stages = cfg.stages if cfg.loss == "reference" else ((0.5, sum(e for _, e in cfg.stages)),)
    total_epochs = sum(e for _, e in stages)
    branches = {
        "mean": list(net.mean_branch.parameters()) + list(net.mean_out.parameters()),
        "std": list(net.std_branch.parameters()) + list(net.std_out.parameters()),
    }
    # one Adam for every stage: a fresh optimiser at a stage's start takes full-size steps
    # on every weight at once, which blew the μ-only stage up (loss 0.12 → 65) on uram-150
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate)
    settings = {"config": asdict(cfg), "seed": seed, "val_fraction": val_fraction, "maps": len(maps.target)}
    ckpt_path = Path(out_dir) / "checkpoint.pt" if out_dir is not None else None
    log: list[dict[str, float]] = []
    if ckpt_path is not None and resume and ckpt_path.is_file():
        ckpt = load_training_checkpoint(ckpt_path, settings)
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        rng, log = ckpt["rng"], ckpt["log"]
    steps_per_epoch = math.ceil(len(train.target) / cfg.batch_size)
    epoch = 0
    for alpha, epochs in stages:
        # α = 0 trains μ only, α = 1 σ only (the reference's stages); frozen weights get no step
        frozen = branches["std"] if alpha == 0 else branches["mean"] if alpha == 1 else []
        params = branches["mean"] if alpha == 0 else branches["std"] if alpha == 1 else list(net.parameters())
        for stage_epoch in range(epochs):
            if epoch < len(log):  # done before the checkpoint
                epoch += 1
                continue
            epoch_keep = curriculum_keep(tcfg.mask_ratio, epoch, total_epochs)
            order = rng.permutation(len(train.target))
            losses = []
            net.train()
            for b in range(steps_per_epoch):
                # a one-epoch linear warm-up of the step size at every stage's start
                warm = min(1.0, (stage_epoch * steps_per_epoch + b + 1) / steps_per_epoch)
                for group in opt.param_groups:
                    group["lr"] = cfg.learning_rate * warm
                idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
                keep = epoch_keep
                if cfg.sampling == "per_batch":  # log-uniform between the curriculum's two ends
                    sparse, dense = 1 - tcfg.mask_ratio[1], 1 - tcfg.mask_ratio[0]
                    keep = log_uniform(sparse, dense, rng)
                x, target, valid = make_inputs(train, idx, keep, tcfg, grid, rng, augment=tcfg.augment)
                xs = ss_inputs(x, heights)
                mean, std = net(xs)
                if cfg.loss == "reference":
                    loss = reference_loss(
                        mean, std, target, x[:, cfg.layers : 2 * cfg.layers], valid, alpha, cfg.sample_scaling
                    )
                else:
                    loss = gaussian_nll(mean, 2 * torch.log(std), target, valid)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                for p in frozen:
                    p.grad = None  # Adam skips a parameter without a gradient
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                opt.step()
                losses.append(loss.item())
            epoch += 1
            row = {"epoch": epoch, "alpha": alpha, "loss": float(np.mean(losses))}
            if len(val.target):
                row["val_rmse"] = _validation_rmse(net, val, tcfg, grid, heights)
            log.append(row)
            if ckpt_path is not None:
                ckpt_path.parent.mkdir(parents=True, exist_ok=True)
                write_training_log(ckpt_path.parent, log)
                save_torch(
                    training_checkpoint(settings, model=net.state_dict(), optimizer=opt.state_dict(), rng=rng, log=log),
                    ckpt_path,
                )
            if progress:
                extra = f", validation RMSE {row['val_rmse']:.4f}" if "val_rmse" in row else ""
                print(f"spectrum surveying epoch {epoch}/{total_epochs} (α={alpha}): loss {row['loss']:.5f}{extra}")
    net.eval()
    return net, log


@torch.no_grad()
def _validation_rmse(net: SpectrumSurveyingNet, val: Any, tcfg: Any, grid: Any, heights: torch.Tensor) -> float:
    """RMSE of the mean on the UNet trainer's validation minibatch."""
    from uram_sim.recon.train import masked_rmse, validation_inputs

    net.eval()
    x, target, valid = validation_inputs(val, tcfg, grid)
    mean, _ = net(ss_inputs(x, heights))
    return masked_rmse(mean.clamp(0, 1), target, valid)


def save_spectrum_surveying(net: SpectrumSurveyingNet, path: str | Path, stats: dict[str, Any] | None = None) -> None:
    save_torch({"state_dict": net.state_dict(), "config": asdict(net.config), "stats": stats or {}}, path)


@register_reconstructor("spectrum_surveying", weights_arg="model_path")
class SpectrumSurveyingReconstructor:
    """The trained Spectrum Surveying network: one deterministic pass, variance σ²."""

    name = "spectrum_surveying"

    def __init__(self, model_path: str | Path = DEFAULT_MODEL) -> None:
        record = load_torch(
            model_path,
            what="trained Spectrum Surveying model",
            fix="train it with `uram-sim train spectrum-surveying`",
        )
        c = record["config"]
        self.net = SpectrumSurveyingNet(SSConfig(**{**c, "stages": tuple(tuple(s) for s in c["stages"])}))
        self.net.load_state_dict(record["state_dict"])
        self.net.eval()

    @torch.no_grad()
    def reconstruct(self, observation: Observation) -> Belief:
        heights = torch.tensor(observation.grid.layer_heights_m, dtype=torch.float32)
        x = ss_inputs(torch.from_numpy(observation.network_input())[None], heights)
        mean, std = self.net(x)
        m = mean[0].clamp(0, 1).numpy().astype(np.float32)
        return Belief(m, (std[0] ** 2).numpy().astype(np.float32), np.zeros_like(m))
