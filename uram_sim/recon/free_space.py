"""The free-space prior: where the transmitter is, judged from the samples, and what free
space and line of sight predict from there.

On the uram-150 evaluation split 63 % of the valid cells see their transmitter past the
buildings, and there the ray-traced gain is the free-space gain within 1.7 dB RMS
(0.012 in the normalised unit; the rest is mostly the ground reflection). A small network
trained on a thousand maps does not learn this ray geometry from sparse samples; it is
cheap to compute once the transmitter's position is known. The position is not part of
an observation, so it is estimated from the samples:

- every sample is taken to be either in line of sight, with a gain near the free-space
  gain (Gaussian, ``los_sigma_db``), or shadowed, with any lower gain (uniform over
  ``shadow_span_db`` below it); a candidate position scores the log-likelihood of all
  samples under this mixture;
- candidates sit on a coarse lattice over the map and a set of heights (never inside an
  observed building), the best are refined on a finer lattice, and the finalists are
  scored again with each sample's line of sight through the observed height map deciding
  how likely it is to be in line of sight.

Positions are metres in the map's own frame: the south-west corner of the grid at the
ground is the origin, cell ``(row, col)`` of a layer at height ``h`` has its centre at
``((col + ½)·cell, (row + ½)·cell, h)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from uram_sim.radio.field import CLIP_DB

SPEED_OF_LIGHT_M_S = 299_792_458.0


@dataclass(frozen=True)
class FreeSpaceConfig:
    """Settings of the free-space prior.

    Attributes:
        cell_m: Grid cell edge [m].
        layer_heights_m: Height of each layer [m].
        frequency_hz: Carrier frequency [Hz].
        candidate_heights_m: Heights a transmitter is searched at [m] (street lamps to masts
            on tall roofs).
        coarse_stride: Cells between candidate positions of the first search.
        max_samples: At most this many samples (evenly spread over the observed cells) enter
            the search, which bounds its cost on long flights.
        los_sigma_db: Spread of a line-of-sight sample's gain about the free-space gain [dB]
            (scanner noise, ground reflection, the search's own lattice).
        shadow_span_db: Range below the free-space gain a shadowed sample's gain may take [dB].
        los_prior: Chance that a sample is in line of sight: unknown, judged by the height
            map's line of sight, and blocked in it.
        finalists: Candidates scored with the height map's line of sight.
        march_steps: Points along a ray checked against the height map.
    """

    cell_m: float = 4.0
    layer_heights_m: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0)
    frequency_hz: float = 2.4e9
    candidate_heights_m: tuple[float, ...] = (2.0, 5.0, 9.0, 14.0, 20.0, 27.0, 35.0, 45.0)
    coarse_stride: int = 4
    max_samples: int = 256
    los_sigma_db: float = 3.0
    shadow_span_db: float = 90.0
    los_prior: tuple[float, float, float] = (0.5, 0.9, 0.1)
    finalists: int = 16
    march_steps: int = 64


def free_space_gain_db(distance_m: torch.Tensor, frequency_hz: float) -> torch.Tensor:
    """Friis free-space gain between isotropic antennas [dB] (distances below 1 m count as 1 m)."""
    wavelength = SPEED_OF_LIGHT_M_S / frequency_hz
    return -20.0 * torch.log10(4.0 * math.pi * distance_m.clamp_min(1.0) / wavelength)


def _sample_log_likelihood(
    gain_db: torch.Tensor, distance_m: torch.Tensor, p_los: torch.Tensor | float, cfg: FreeSpaceConfig
) -> torch.Tensor:
    """Log-likelihood of each sample's gain for each candidate: ``(K, N)`` from distances ``(K, N)``."""
    residual = gain_db - free_space_gain_db(distance_m, cfg.frequency_hz)  # > 0: more than free space
    sigma = cfg.los_sigma_db
    los = torch.exp(-0.5 * (residual / sigma) ** 2) * (1.0 / (sigma * math.sqrt(2 * math.pi)))
    # shadowed: anything below free space, nothing above it beyond the same Gaussian tail
    shadow = torch.exp(-0.5 * (residual.clamp_min(0.0) / sigma) ** 2) * (1.0 / cfg.shadow_span_db)
    # in the linear domain (logaddexp took a third of the search); the floor bounds what one
    # wild sample can cost a candidate
    return torch.log((p_los * los + (1.0 - p_los) * shadow).clamp_min(1e-30))


def line_of_sight(
    height_m: torch.Tensor, source_m: torch.Tensor, points_m: torch.Tensor, cfg: FreeSpaceConfig
) -> torch.Tensor:
    """Whether each straight path from a source to a point clears the height map.

    Args:
        height_m: ``(H, W)`` building height of each cell [m] (0: ground, or not observed).
        source_m: ``(K, 3)`` sources.
        points_m: ``(N, 3)`` points.

    Returns:
        ``(K, N)`` True where no cell along the path is higher than the path there.
    """
    t = torch.linspace(0.0, 1.0, cfg.march_steps + 2, dtype=points_m.dtype)[1:-1]
    src, dst = source_m[:, None, None, :], points_m[None, :, None, :]

    def along(k: int) -> torch.Tensor:  # (K, N, T): coordinate k of the points along each path
        return torch.addcmul(src[..., k], dst[..., k] - src[..., k], t)

    return ~(_height_at(height_m, along(0), along(1), cfg.cell_m) > along(2)).any(-1)


def _height_at(height_m: torch.Tensor, x_m: torch.Tensor, y_m: torch.Tensor, cell_m: float) -> torch.Tensor:
    """Height [m] of the cells under the points ``(x, y)``, clamped to the map's edge cells."""
    rows, cols = height_m.shape
    # truncation instead of floor: a negative coordinate clamps to the first cell either way
    c = (x_m * (1.0 / cell_m)).long().clamp_(0, cols - 1)
    r = (y_m * (1.0 / cell_m)).long().clamp_(0, rows - 1)
    return height_m.reshape(-1)[r * cols + c]  # one flat gather: faster than two index tensors


def _cell_points(shape: tuple[int, int, int], cfg: FreeSpaceConfig, dtype: torch.dtype) -> torch.Tensor:
    """``(L, H, W, 3)`` centre of every cell of every layer."""
    layers, rows, cols = shape
    z = torch.tensor(cfg.layer_heights_m, dtype=dtype)
    if len(z) != layers:
        raise ValueError(f"FreeSpaceConfig.layer_heights_m has {len(z)} layers, the map has {layers}")
    y = (torch.arange(rows, dtype=dtype) + 0.5) * cfg.cell_m
    x = (torch.arange(cols, dtype=dtype) + 0.5) * cfg.cell_m
    zz, yy, xx = torch.meshgrid(z, y, x, indexing="ij")
    return torch.stack([xx, yy, zz], dim=-1)


def locate_transmitter(
    radio: torch.Tensor, mask: torch.Tensor, height_m: torch.Tensor, cfg: FreeSpaceConfig
) -> torch.Tensor:
    """The transmitter position most likely under the samples of one map.

    Args:
        radio: ``(L, H, W)`` observed values in the normalised unit (0 where unobserved).
        mask: ``(L, H, W)`` observed cells (nonzero).
        height_m: ``(H, W)`` observed building heights [m] (0 where not observed).

    Returns:
        ``(3,)`` position [m] in the map's frame; the map's centre at 10 m with no samples.
    """
    dtype = torch.float32
    _, rows, cols = radio.shape
    points = _cell_points(radio.shape, cfg, dtype)
    observed = mask > 0
    if not bool(observed.any()):
        return torch.tensor([cols * cfg.cell_m / 2, rows * cfg.cell_m / 2, 10.0], dtype=dtype)
    p = points[observed]
    g = radio[observed].to(dtype) * CLIP_DB - CLIP_DB
    if len(p) > cfg.max_samples:
        keep = torch.linspace(0, len(p) - 1, cfg.max_samples).round().long()
        p, g = p[keep], g[keep]
    heights = height_m.to(dtype)

    def score(cands: torch.Tensor, p_los: torch.Tensor | float) -> torch.Tensor:
        return _sample_log_likelihood(g[None], torch.cdist(cands, p), p_los, cfg).sum(-1)

    s = cfg.coarse_stride
    ys = (torch.arange(s // 2, rows, s, dtype=dtype) + 0.5) * cfg.cell_m
    xs = (torch.arange(s // 2, cols, s, dtype=dtype) + 0.5) * cfg.cell_m
    zs = torch.tensor(cfg.candidate_heights_m, dtype=dtype)
    coarse = torch.cartesian_prod(xs, ys, zs)
    coarse = coarse[_above_buildings(coarse, heights, cfg)]
    best = coarse[score(coarse, cfg.los_prior[0]).topk(min(8, len(coarse))).indices]
    # ±a third of the coarse spacing around each of the best, in five steps per axis
    around = torch.arange(-2, 3, dtype=dtype) * (cfg.cell_m * s / 6)
    offsets = torch.cartesian_prod(around, around, torch.arange(-2, 3, dtype=dtype) * 1.5)
    fine = (best[:, None] + offsets[None]).reshape(-1, 3)
    fine = fine[_above_buildings(fine, heights, cfg) & (fine[:, 2] > 0.5)]
    finalists = fine[score(fine, cfg.los_prior[0]).topk(min(cfg.finalists, len(fine))).indices]
    visible = line_of_sight(heights, finalists, p, cfg)
    p_los = torch.where(visible, cfg.los_prior[1], cfg.los_prior[2])
    return finalists[score(finalists, p_los).argmax()]


def _above_buildings(cands: torch.Tensor, height_m: torch.Tensor, cfg: FreeSpaceConfig) -> torch.Tensor:
    rows, cols = height_m.shape
    inside = (
        (cands[:, 0] >= 0)
        & (cands[:, 0] <= cols * cfg.cell_m)
        & (cands[:, 1] >= 0)
        & (cands[:, 1] <= rows * cfg.cell_m)
    )
    return inside & (cands[:, 2] > _height_at(height_m, cands[:, 0], cands[:, 1], cfg.cell_m) + 0.5)


class FreeSpaceMaps(NamedTuple):
    """What the prior predicts on every cell ``(L, H, W)`` from one transmitter position.

    Attributes:
        gain_db: Free-space gain [dB].
        visible: 1 where the straight path clears the height map, else 0.
        knife_edge_db: Loss of the most obstructing building edge on the straight path, as a
            single knife edge (ITU-R P.526) [dB]; 0 with clearance.
    """

    gain_db: torch.Tensor
    visible: torch.Tensor
    knife_edge_db: torch.Tensor


def knife_edge_loss_db(nu: torch.Tensor) -> torch.Tensor:
    """Single knife-edge diffraction loss J(ν) [dB] of ITU-R P.526 (0 for ν ≤ −0.78)."""
    loss = 6.9 + 20.0 * torch.log10(torch.sqrt((nu - 0.1) ** 2 + 1.0) + nu - 0.1)
    return torch.where(nu > -0.78, loss, torch.zeros((), dtype=nu.dtype))


def free_space_maps(
    tx_m: torch.Tensor, height_m: torch.Tensor, shape: tuple[int, int, int], cfg: FreeSpaceConfig
) -> FreeSpaceMaps:
    """Free-space gain, line of sight and knife-edge loss of every cell seen from ``tx_m``."""
    layers = shape[0]
    points = _cell_points(shape, cfg, torch.float32)
    distance = (points - tx_m).norm(dim=-1).clamp_min(1.0)
    gain = free_space_gain_db(distance, cfg.frequency_hz)
    # the layers share each cell's horizontal path: march the height map once per cell and
    # compare the one profile with each layer's straight line
    t = torch.linspace(0.0, 1.0, cfg.march_steps + 2)[1:-1]
    ground = points[0].reshape(-1, 3)
    x = torch.addcmul(tx_m[0], ground[:, :1] - tx_m[0], t)
    y = torch.addcmul(tx_m[1], ground[:, 1:2] - tx_m[1], t)
    profile = _height_at(height_m.float(), x, y, cfg.cell_m)  # (H·W, T)
    z = torch.tensor(cfg.layer_heights_m)[:, None, None]
    line = torch.addcmul(tx_m[2], z - tx_m[2], t)  # (L, 1, T)
    # Fresnel–Kirchhoff ν of each point of the path as an edge, with d1 = t·d, d2 = (1 − t)·d:
    # ν = excess·√(2 / (λ·d·t·(1 − t))); the factor of t is applied before the maximum over
    # the path, the one of d after it (it is the same along a path)
    wavelength = SPEED_OF_LIGHT_M_S / cfg.frequency_hz
    along = torch.rsqrt(t * (1 - t) * (wavelength / 2.0))
    worst = ((profile[None] - line) * along).amax(-1)  # (L, H·W); > 0: a building cuts the path
    visible = worst <= 0
    nu = worst * torch.rsqrt(distance.reshape(layers, -1))
    return FreeSpaceMaps(gain, visible.reshape(shape).float(), knife_edge_loss_db(nu).reshape(shape))
