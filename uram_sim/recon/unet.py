"""The Bayesian UNet of paper §III: MC dropout everywhere, a mean head and a log-variance head.

Four encoder stages (max-pool → conv → ReLU → MC dropout) and four decoder stages
(interpolation → conv → ReLU → MC dropout) with skip connections. The altitude layers
are channels: the input stacks the layers' radio observations and their masks with the
height map and its mask, the outputs are one mean and one log-variance per layer.
Dropout stays on at inference (MC dropout); ``S`` passes run as one batch.

Beyond the paper, a fixed front end (:class:`SparseFill`) adds normalised-convolution
fills of the sparse samples at a few scales. A 3 × 3 conv over a map where 2 % of the
cells are observed mostly sees nothing; without the fills the network first has to learn
to spread the samples, and with a few hundred training maps it did not beat inverse-
distance weighting (0.081 vs 0.066 RMSE on non-clipped test cells at 2 % i.i.d.); with
them, the same training gave 0.074 against 0.086 over all valid test cells. Stages may
also stack more than one conv (``convs_per_stage``).
"""

from __future__ import annotations

import functools
import math
import os
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from uram_sim.recon.belief import HEIGHT_SCALE_M
from uram_sim.recon.free_space import FreeSpaceConfig, FreeSpaceMaps, free_space_maps, locate_transmitter

LOGVAR_RANGE = (-12.0, 2.0)  # σ² of a normalised value: from ~6e-6 to ~7


@dataclass(frozen=True)
class UNetConfig:
    """Architecture settings.

    Attributes:
        layers: Altitude layers (input has ``2·layers + 2`` channels, output ``layers`` each head).
        width: Channels of the first stage; stage k has ``width · multipliers[k]``. Width 12
            would be faster but trained far worse: on the same 22 scenes its training NLL was
            still 0.6 after 20 epochs, against 0.0 at width 16.
        multipliers: Channel multipliers of the stem and the four encoder stages. The second
            stage (25 × 25 cells) has as many channels as the stem: with twice as many (the
            multipliers 1, 2, 4, 8, 8 of the weights shipped until session 17) an S = 10 update
            took a quarter longer, and scored 0.0627 against 0.0619 at 2 % i.i.d. and 0.0850
            against 0.0868 on 1 km flights on 60 test fields, and 0.0006–0.0011 better in
            closed loop (175 episodes per cell).
        dropout: MC dropout rate.
        fill_sigmas: Scales [cells] of the :class:`SparseFill` front end (empty: the paper's
            plain inputs). A kriged map per layer as a further input (separable Matérn-5/2,
            length scales picked per map by marginal likelihood, as good as the fitted GP on
            its own) did not help: after 60 epochs on 68 scenes it scored 0.0936 RMSE at 2 %
            i.i.d. on 12 test fields against 0.0767 for this configuration (200 epochs), and
            its uncertainty ranked errors far worse (Spearman 0.18 against 0.60).
        free_space: With settings, the free-space prior (:mod:`uram_sim.recon.free_space`): the
            transmitter is located from the samples; its free-space gain, line of sight and
            knife-edge loss through the observed height map become ``3·layers`` more input
            channels.
        convs_per_stage: 3 × 3 convolutions (each with ReLU) per stage before its dropout; the
            paper's stages have one. Two scored a validation RMSE of 0.0867 against 0.0870 as
            the mean of S = 10 passes (0.0990 against 0.1058 with dropout off) on the same
            1 km flight and 2 % i.i.d. masks, but an S = 10 prediction took 24–28 ms against
            about 20 ms with one (2 threads, with this module's dropout).
        extra_inputs: Channels the caller appends to the observation, after its ``2L + 2``
            (0 for every shipped model). Diagnostics use them to hand the network what no
            observation holds, such as the free-space prior from the true transmitter
            (``scripts/recon_oracle_transmitter.py``).
    """

    layers: int = 4
    width: int = 16
    multipliers: tuple[int, ...] = (1, 1, 2, 8, 8)
    dropout: float = 0.1
    fill_sigmas: tuple[float, ...] = (1.5, 4.0, 10.0)
    convs_per_stage: int = 1
    free_space: FreeSpaceConfig | None = None
    extra_inputs: int = 0

    @classmethod
    def from_doc(cls, doc: dict) -> UNetConfig:
        """From its ``asdict`` form as stored with weights or in ``train_config.json`` (lists
        for tuples). Models saved before an option existed get what they were trained with:
        plain inputs and one conv per stage."""
        doc = {"fill_sigmas": (), "convs_per_stage": 1, **doc}
        doc |= {"multipliers": tuple(doc["multipliers"]), "fill_sigmas": tuple(doc["fill_sigmas"])}
        if doc.get("free_space") is not None:
            prior = {k: tuple(v) if isinstance(v, list) else v for k, v in doc["free_space"].items()}
            doc["free_space"] = FreeSpaceConfig(**prior)
        return cls(**doc)


class SparseFill(nn.Module):
    """Normalised convolution of sparse samples (Knutsson & Westin 1993), per layer and pooled
    over layers, at fixed Gaussian scales.

    For scale σ and samples ``v`` observed where ``m`` = 1: ``fill = G_σ∗(v·m) / G_σ∗m`` and
    ``confidence = G_σ∗m`` (1 for a fully observed neighbourhood). Outside the map counts as
    unobserved, so the confidence falls at the borders. The separable blur runs as two small
    matrix products (``K_h · x · K_wᵀ``), much faster on CPU than wide depthwise convolutions.
    Input radio and masks ``(B, L, H, W)``; output ``(B, 2·(L+1)·len(sigmas), H, W)``.
    """

    def __init__(self, layers: int, sigmas: tuple[float, ...]) -> None:
        super().__init__()
        self.layers = layers
        self.sigmas = tuple(float(s) for s in sigmas)
        self._kernel_cache: dict[tuple[int, torch.dtype, torch.device], torch.Tensor] = {}

    @property
    def out_channels(self) -> int:
        return 2 * (self.layers + 1) * len(self.sigmas)

    def _kernels(self, n: int, like: torch.Tensor) -> torch.Tensor:
        """``(scales, n, n)``: the 1-D Gaussians as Toeplitz matrices, truncated by the map's edges
        (made once per size, type and device: forming them was a quarter of the fills' time)."""
        key = (n, like.dtype, like.device)
        if key not in self._kernel_cache:
            t = torch.arange(n, dtype=like.dtype, device=like.device)
            sigma = torch.tensor(self.sigmas, dtype=like.dtype, device=like.device)[:, None, None]
            g = torch.exp(-0.5 * ((t[:, None] - t[None, :]) / sigma) ** 2)
            self._kernel_cache[key] = g / (sigma * math.sqrt(2 * math.pi))
        return self._kernel_cache[key]

    def forward(self, radio: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        # the last channel pools every layer's samples: a sample at one altitude says much
        # about the cells above and below it where a layer has none of its own
        num = torch.cat([radio * mask, (radio * mask).sum(1, keepdim=True)], dim=1)
        den = torch.cat([mask, mask.sum(1, keepdim=True)], dim=1)
        k_h, k_w = self._kernels(radio.shape[-2], radio), self._kernels(radio.shape[-1], radio)
        both = torch.stack([num, den], dim=2)[:, :, :, None]  # (B, L+1, 2, 1, H, W)
        blurred = k_h @ both @ k_w.transpose(-1, -2)  # (B, L+1, 2, scales, H, W)
        n, d = blurred[:, :, 0], blurred[:, :, 1]
        fill = n / d.clamp_min(1e-4)
        b, _, _, h, w = fill.shape
        # per scale: the fills of every layer and the pooled one, then their confidences
        return torch.stack([fill, d], dim=2).permute(0, 3, 2, 1, 4, 5).reshape(b, -1, h, w)


@dataclass(frozen=True)
class PassGroups:
    """A batch of MC passes cut into consecutive groups, each drawing its dropout masks from a
    generator of its own: run as one batch, the passes get the masks they would get with each
    group run as a batch apart (:meth:`BayesianUNet.predict`).

    Attributes:
        counts: Passes per group, in batch order.
        generators: One generator per group.
    """

    counts: tuple[int, ...]
    generators: tuple[torch.Generator, ...]


def _random_int16(n: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    """``n`` uniform 16-bit integers: four from each 64-bit draw of ``generator``."""
    bits = torch.empty((n + 3) // 4, dtype=torch.int64, device=device)
    # the full 64-bit range: a bare ``random_()`` stops at 2^63 - 1, whose top 16 bits are never negative
    return bits.random_(-(2**63), None, generator=generator).view(torch.int16)[:n]


def _dropout(x: torch.Tensor, p: float, generator: torch.Generator | PassGroups | None = None) -> torch.Tensor:
    """Inverted dropout at rate ``p`` (quantised to 1/65536), several times faster on CPU than
    ``F.dropout``, whose per-element Bernoulli draws were a fifth of an S = 10 prediction.

    Each 64-bit draw of ``generator`` (torch's default one if ``None``) gives four 16-bit
    integers ``b``, laid out in ``x``'s own memory order (channels-last included). With
    :class:`PassGroups`, each group of the batch draws its own from its generator (the batch is
    the outermost axis of both layouts, so a group's cells are one run of memory). A cell is
    kept where ``b`` is at least the threshold; its factor ``clamp(b − threshold + 1, 0, 1) /
    (1 − p)`` is formed in float32 arithmetic, exactly 0 or 1 / (1 − p), because comparing and
    masking 16-bit integers took twice as long.
    """
    if not (x.is_contiguous() or x.is_contiguous(memory_format=torch.channels_last)):
        x = x.contiguous()
    n = x.numel()
    if isinstance(generator, PassGroups):
        if sum(generator.counts) != x.shape[0]:
            raise ValueError(f"pass groups of {generator.counts} passes for a batch of {x.shape[0]}")
        per_pass = n // x.shape[0]
        groups = zip(generator.counts, generator.generators, strict=True)
        bits = torch.cat([_random_int16(count * per_pass, g, x.device) for count, g in groups])
    else:
        bits = _random_int16(n, generator, x.device)
    threshold = round(p * 65536) - 32768
    # float32 whatever ``x`` is: bfloat16 does not hold every 16-bit integer
    factor = bits.to(torch.float32).sub_(threshold - 1).clamp_(0.0, 1.0).mul_(1.0 / (1.0 - p))
    factor = torch.as_strided(factor, x.shape, x.stride())
    # at inference in place: no temporaries
    return (x * factor).to(x.dtype) if torch.is_grad_enabled() else x.mul_(factor)


class MCDropout(nn.Module):
    """Dropout that stays on when ``mc`` is set, whatever the module's train/eval mode."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p
        self.mc = False
        self.generator: torch.Generator | None = None  # None: torch's default generator

    def forward(self, x: torch.Tensor, generator: torch.Generator | PassGroups | None = None) -> torch.Tensor:
        """Dropout of ``x``, its masks from ``generator`` if given, else from the module's own."""
        if self.p <= 0 or not (self.training or self.mc):
            return x
        return _dropout(x, self.p, generator if generator is not None else self.generator)


def _run_block(block: nn.Sequential, x: torch.Tensor, generator: torch.Generator | PassGroups | None) -> torch.Tensor:
    """A stage's layers on ``x``, its dropout drawing from ``generator`` (``None``: the module's own)."""
    for layer in block:
        x = layer(x, generator) if isinstance(layer, MCDropout) else layer(x)
    return x


def _block(c_in: int, c_out: int, p: float, convs: int = 1) -> nn.Sequential:
    parts: list[nn.Module] = []
    for k in range(convs):
        parts += [nn.Conv2d(c_in if k == 0 else c_out, c_out, 3, padding=1), nn.ReLU(inplace=True)]
    return nn.Sequential(*parts, MCDropout(p))


def prior_inputs(prior: FreeSpaceMaps) -> torch.Tensor:
    """The network's input channels ``(…, 3L, H, W)`` from a free-space prior ``(…, L, H, W)``.

    The gain in 10 dB steps about 70 dB of loss and the knife edge in 20 dB steps, so both
    spread over about one unit as the other inputs do (in the normalised unit the free-space
    gain would only move from 0.60 to 0.41 between 10 and 280 m).
    """
    return torch.cat([(prior.gain_db + 70.0) / 10.0, prior.visible, prior.knife_edge_db / 20.0], dim=-3)


class BayesianUNet(nn.Module):
    """Input ``(B, 2L+2 + extra_inputs, H, W)`` → mean ``(B, L, H, W)`` and log-variance ``(B, L, H, W)``."""

    def __init__(self, config: UNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or UNetConfig()
        widths = [cfg.width * m for m in cfg.multipliers]
        self.fill = SparseFill(cfg.layers, cfg.fill_sigmas) if cfg.fill_sigmas else None
        extra = self.fill.out_channels if self.fill is not None else 0
        extra += 3 * cfg.layers if cfg.free_space is not None else 0
        n = cfg.convs_per_stage
        self.stem = _block(2 * cfg.layers + 2 + cfg.extra_inputs + extra, widths[0], cfg.dropout, n)
        self.down = nn.ModuleList(_block(widths[i], widths[i + 1], cfg.dropout, n) for i in range(4))
        self.up = nn.ModuleList(
            _block(widths[i + 1] + widths[i], widths[i], cfg.dropout, n) for i in reversed(range(4))
        )
        self.mean_head = nn.Conv2d(widths[0], cfg.layers, 1)
        self.logvar_head = nn.Conv2d(widths[0], cfg.layers, 1)
        self._schedule_timer = ScheduleTimer()

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._body(self._with_fill(x))

    def _with_fill(self, x: torch.Tensor) -> torch.Tensor:
        """The observation channels and, with the front ends, the free-space prior and the fills."""
        layers = self.config.layers
        radio, mask = x[:, :layers], x[:, layers : 2 * layers]
        parts = [x]
        if self.config.free_space is not None:
            parts.append(prior_inputs(self.free_space_prior(x)))
        if self.fill is not None:
            parts.append(self.fill(radio, mask))
        return torch.cat(parts, dim=1) if len(parts) > 1 else x

    @torch.no_grad()
    def free_space_prior(self, x: torch.Tensor) -> FreeSpaceMaps:
        """Per map of ``x``, the free-space prior ``(B, L, H, W)`` each from the transmitter
        position its samples point to."""
        cfg, layers = self.config.free_space, self.config.layers
        assert cfg is not None
        maps = []
        for b in range(x.shape[0]):
            height = x[b, 2 * layers].float() * HEIGHT_SCALE_M * (x[b, 2 * layers + 1] > 0)
            radio, mask = x[b, :layers].float(), x[b, layers : 2 * layers]
            tx = locate_transmitter(radio, mask, height, cfg)
            maps.append(free_space_maps(tx, height, tuple(radio.shape), cfg))
        return FreeSpaceMaps(*(torch.stack(group).to(x.dtype) for group in zip(*maps, strict=True)))

    def _body(
        self, x: torch.Tensor, passes: int | None = None, generator: torch.Generator | PassGroups | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self._heads(self.features(x, passes, generator))

    def _heads(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance ``(B, L, H, W)`` from the last decoder stage's output."""
        # both 1 × 1 heads as one matrix product over the channels: as convolutions on the
        # channels-last layout they took torch's slow path, 3 % of a prediction
        weight = torch.cat([self.mean_head.weight, self.logvar_head.weight]).flatten(1)
        bias = torch.cat([self.mean_head.bias, self.logvar_head.bias])
        out = F.linear(h.permute(0, 2, 3, 1), weight, bias).permute(0, 3, 1, 2)
        mean, logvar = out.split(self.config.layers, dim=1)
        return torch.sigmoid(mean), logvar.clamp(*LOGVAR_RANGE)  # the normalised unit lives in [0, 1]

    def features(
        self, x: torch.Tensor, passes: int | None = None, generator: torch.Generator | PassGroups | None = None
    ) -> torch.Tensor:
        """The last decoder stage's output ``(B, width, H, W)`` for the full input (fills included).

        With ``passes``, ``x`` is one input ``(1, C, H, W)`` and the output has ``passes``
        stochastic passes over it: the stem's convolutions, which every pass would compute
        alike (its dropout comes after them), run once, and the passes part at its dropout.
        ``generator`` draws the dropout masks (``None``: each dropout module's own).
        """
        if passes is None:
            skips = [_run_block(self.stem, x, generator)]
        else:
            *convs, dropout = self.stem
            shared = nn.Sequential(*convs)(x)
            batch = shared.expand(passes, *shared.shape[1:]).contiguous(memory_format=torch.channels_last)
            skips = [dropout(batch, generator)]
        for stage in self.down:
            skips.append(_run_block(stage, F.max_pool2d(skips[-1], 2, ceil_mode=True), generator))
        h = skips.pop()
        for stage in self.up:
            skip = skips.pop()
            h = F.interpolate(h, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            h = _run_block(stage, torch.cat([h, skip], dim=1), generator)
        return h

    def set_mc(self, on: bool, generator: torch.Generator | None = None) -> None:
        """Keep dropout on at inference (MC dropout), drawing its masks from ``generator``."""
        for m in self.modules():
            if isinstance(m, MCDropout):
                m.mc, m.generator = on, generator

    @torch.no_grad()
    def predict(
        self,
        x: torch.Tensor,
        samples: int = 10,
        bf16: bool = False,
        generator: torch.Generator | None = None,
        schedule: str = "auto",
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """MC-dropout prediction for ``x`` ``(C, H, W)``: mean, epistemic and aleatoric variance ``(L, H, W)``.

        The ``samples`` stochastic passes fall into :data:`PASS_GROUPS` groups, each with its
        own dropout generator seeded from ``generator`` (torch's default generator if
        ``None``), and run in channels-last layout (about half the time of the default layout
        for these small maps on CPU). ``schedule`` says how they run; every schedule gives the
        same masks, and the same prediction (bit for bit on the machines measured):

        - ``"groups"``: each group as a batch of its own. With as many torch threads as
          groups they run side by side, one thread each: on session 15's two-core AVX2 CPU
          that took an S = 10 prediction from 23 to 18 ms, where two threads on one batch of
          ten scaled poorly.
        - ``"batch"``: all passes as one batch on all threads. On session 27's two-core
          AVX-512 CPU that took 0.67–0.75 × the time of ``"groups"`` (12 rounds alternated).
        - ``"auto"``: each of the two on :data:`SCHEDULE_TRIALS` calls, alternately, then the
          one whose median was shorter, per (samples, threads, precision, input shape).

        With ``bf16`` the convolutions run in bfloat16 (see :func:`native_bf16`); the fills, the
        heads' outputs and the reduction over the passes stay in float32.
        """
        if schedule not in PASS_SCHEDULES:
            raise ValueError(f"schedule must be one of {PASS_SCHEDULES}, got {schedule!r}")
        was_training = self.training
        self.eval()
        self.set_mc(True)
        groups = [len(g) for g in torch.arange(samples).tensor_split(min(PASS_GROUPS, samples))]
        seeds = torch.randint(0, 2**62, (len(groups),), generator=generator).tolist()
        threads = torch.get_num_threads()
        key = (samples, threads, bf16, tuple(x.shape))
        chosen = self._schedule_timer.pick(key) if schedule == "auto" else schedule

        def passes(count: int, masks: torch.Generator | PassGroups) -> tuple[torch.Tensor, torch.Tensor]:
            # grad mode and autocast are per thread: set here, where the passes run
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                mean, logvar = self._body(inputs, passes=count, generator=masks)
            return mean.float().contiguous(), logvar.float().contiguous()

        try:
            # the fills and the stem's convolutions are deterministic: computed once, then
            # the passes share them (computing the stem once for both groups, on both
            # threads before they start, was slower: 25–35 against 21–26 ms, alternately)
            inputs = self._with_fill(x.unsqueeze(0)).contiguous(memory_format=torch.channels_last)
            generators = [torch.Generator().manual_seed(seed) for seed in seeds]
            started = time.perf_counter()
            if chosen == "batch":
                outputs = [passes(samples, PassGroups(tuple(groups), tuple(generators)))]
            elif len(groups) > 1 and threads >= len(groups):
                torch.set_num_threads(threads // len(groups))
                outputs = list(_pass_pool().map(passes, groups, generators))
            else:
                outputs = [passes(count, g) for count, g in zip(groups, generators, strict=True)]
            if schedule == "auto":
                self._schedule_timer.record(key, chosen, time.perf_counter() - started)
        finally:
            torch.set_num_threads(threads)
            self.set_mc(False)
            self.train(was_training)
        mean, logvar = (torch.cat(parts) for parts in zip(*outputs, strict=True))
        # torch's ``var`` over the S axis took 2.1 ms of a ~20 ms prediction; this explicit
        # form takes 0.15 ms on the default layout (0.23 ms channels-last)
        average = mean.mean(0)
        return average, (mean - average).square().mean(0), logvar.exp().mean(0)


PASS_GROUPS = 2  # groups of the S passes of :meth:`BayesianUNet.predict`, each with its dropout generator
PASS_SCHEDULES = ("auto", "groups", "batch")  # how :meth:`BayesianUNet.predict` runs them
SCHEDULE_TRIALS = 4  # timed calls of each schedule before ``"auto"`` keeps the faster


class ScheduleTimer:
    """Times the two schedules of :meth:`BayesianUNet.predict` on its first calls and then
    keeps the faster: which is faster depends on the machine (see ``predict``), and both
    give the same prediction, so the choice moves only the time."""

    def __init__(self) -> None:
        self.seconds: dict[tuple, dict[str, list[float]]] = {}

    def pick(self, key: tuple) -> str:
        """The schedule for the next call with ``key``: the less-timed one until each has
        :data:`SCHEDULE_TRIALS` calls, then the one with the shorter median."""
        times = self.seconds.setdefault(key, {"groups": [], "batch": []})
        if min(len(t) for t in times.values()) < SCHEDULE_TRIALS:
            return min(times, key=lambda name: len(times[name]))
        return min(times, key=lambda name: statistics.median(times[name]))

    def record(self, key: tuple, schedule: str, seconds: float) -> None:
        """Note a call's time [s] while the schedules are still being timed."""
        times = self.seconds.setdefault(key, {"groups": [], "batch": []})[schedule]
        if len(times) < SCHEDULE_TRIALS:
            times.append(seconds)


@functools.lru_cache(maxsize=1)
def _pass_pool() -> ThreadPoolExecutor:
    """The threads :meth:`BayesianUNet.predict` runs its pass groups on (torch's kernels let go
    of the interpreter lock, so the groups compute side by side)."""
    return ThreadPoolExecutor(PASS_GROUPS, thread_name_prefix="unet-passes")


# a forked child (a benchmark's worker process) inherits the pool but not its threads
os.register_at_fork(after_in_child=_pass_pool.cache_clear)


def native_bf16() -> bool:
    """True if this CPU multiplies bfloat16 in hardware (AMX tiles or AVX-512 BF16).

    There an S = 10 prediction of the shipped UNet took 15.4 ms against 28.4 ms in float32
    on one thread (11.6 against 19.5 ms on two), and its mean moved by 0.0007 on average
    (0.1 dB; at most 0.003). Elsewhere bfloat16 is emulated and slower than float32.
    """
    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:  # a torch without these probes: assume emulation
        return False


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
