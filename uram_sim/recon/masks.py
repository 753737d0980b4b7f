"""Training masks: what a drone would have observed (paper §III-A, plus flight-shaped masks).

- **Sparse radio masks**, i.i.d. Bernoulli(p_r) over the valid cells of every layer.
- **Trajectory masks** (beyond the paper): online measurements come along flight paths, not
  i.i.d. cells, so a mask can also be a random polyline flown through the scene at 10 Hz
  and 10 m/s, long enough to observe about the same number of cells.
- **Block-wise geometric masks**: the height map split into s × s patches, each kept with
  probability p_g (p_g itself drawn from a range, as viewpoints and occlusion vary).
- **Scanner readings** of the observed cells: the value with the scanner's Gaussian noise
  and, optionally, censored at its sensitivity floor (:func:`scanner_readings`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.radio.field import CLIP_DB, normalize_gain_db


def log_uniform(low: float, high: float, rng: np.random.Generator) -> float:
    """A share drawn log-uniformly from [``low``, ``high``]: as many draws per decade."""
    return math.exp(rng.uniform(math.log(low), math.log(high)))


def iid_radio_mask(valid: np.ndarray, keep: float, rng: np.random.Generator) -> np.ndarray:
    """Bernoulli(``keep``) over the valid cells ``(layers, H, W)``."""
    return valid & (rng.random(valid.shape) < keep)


def flight_path(
    grid: GridSpec,
    rng: np.random.Generator,
    step_m: float = 1.0,
    segment_m: tuple[float, float] = (20.0, 80.0),
    max_length_m: float = 20_000.0,
    height_m: np.ndarray | None = None,
    clearance_m: float = 2.0,
    tries_per_leg: int = 50,
) -> Iterator[np.ndarray]:
    """A random flight over the scene, one straight leg at a time: each leg's samples ``(n, 3)``
    [m], from its start to its end, every ``step_m`` or less (10 Hz at 10 m/s).

    The legs are ``segment_m`` long in the plane, between random points of the scene at random
    altitudes between the lowest and highest layer. The flight ends when the caller stops or
    after exactly ``max_length_m``: its last leg is cut there. With ``height_m``, the scene's
    height map ``(H, W)`` [m], it keeps out of the buildings as a drone must: its start and
    each leg are drawn again (up to ``tries_per_leg`` times) until every sample is at least
    ``clearance_m`` above the top of its cell, and a flight that finds no such leg ends where
    it is. Draws from ``rng`` leg by leg, as the legs are asked for.

    Raises:
        ValueError: ``height_m`` leaves no start point clear of the buildings.
    """
    x0, y0, x1, y1 = grid.extent_m
    low, high = float(min(grid.layer_heights_m)), float(max(grid.layer_heights_m))

    def clear(pts: np.ndarray) -> bool:
        if height_m is None:
            return True
        row, col = _cells_below(pts, grid)
        return bool(np.all(pts[:, 2] >= height_m[row, col] + clearance_m))

    for _ in range(tries_per_leg):
        p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(low, high)])
        if clear(p[None]):
            break
    else:
        raise ValueError(
            f"no start clear of the buildings in {tries_per_leg} draws: the height map stands "
            f"within clearance_m={clearance_m} of the top layer ({high} m) almost everywhere"
        )
    flown = 0.0
    while flown < max_length_m:
        for _ in range(tries_per_leg):
            heading = rng.uniform(0, 2 * math.pi)
            length = rng.uniform(*segment_m)
            q = p + length * np.array([math.cos(heading), math.sin(heading), 0.0])
            q[0], q[1] = np.clip(q[0], x0 + 1e-3, x1 - 1e-3), np.clip(q[1], y0 + 1e-3, y1 - 1e-3)
            q[2] = rng.uniform(low, high)
            leg_m = float(np.linalg.norm(q - p))
            if leg_m > max_length_m - flown:  # the last leg ends at the flight's length
                q = p + (q - p) * ((max_length_m - flown) / leg_m)
                leg_m = max_length_m - flown
            pts = p + (q - p) * np.linspace(0, 1, max(2, math.ceil(leg_m / step_m) + 1))[:, None]
            if clear(pts):
                break
        else:
            return  # boxed in: no leg from here keeps clear of the buildings
        flown += leg_m
        p = q
        yield pts


def flight_legs(
    valid: np.ndarray,
    grid: GridSpec,
    rng: np.random.Generator,
    layer_tolerance_m: float = 5.0,
    **flight: Any,
) -> Iterator[np.ndarray]:
    """The cells a random flight (:func:`flight_path`, with ``flight`` its settings) observes,
    one straight leg at a time, in the order flown: each sample marks the cell below it on its
    nearest layer (within ``layer_tolerance_m``), and samples outside the valid cells (inside
    buildings) are dropped. Each leg yields its cells ``(n, 3)`` as (layer, row, col), repeats
    included."""
    heights = np.asarray(grid.layer_heights_m)
    for pts in flight_path(grid, rng, **flight):
        layer = np.argmin(np.abs(pts[:, 2:3] - heights[None]), axis=1)
        near = np.abs(pts[:, 2] - heights[layer]) <= layer_tolerance_m
        row, col = _cells_below(pts, grid)
        cells = np.stack([layer[near], row[near], col[near]], axis=1)
        yield cells[valid[cells[:, 0], cells[:, 1], cells[:, 2]]]


def _cells_below(pts: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of the cell under each point ``(n, 3)`` [m]."""
    x0, y0 = grid.extent_m[:2]
    col = np.clip(((pts[:, 0] - x0) / grid.cell_m).astype(int), 0, grid.shape[1] - 1)
    row = np.clip(((pts[:, 1] - y0) / grid.cell_m).astype(int), 0, grid.shape[0] - 1)
    return row, col


def flight_prefix_masks(
    valid: np.ndarray, grid: GridSpec, rng: np.random.Generator, counts: tuple[int, ...]
) -> list[np.ndarray]:
    """Masks of one random flight's (:func:`flight_legs`) first ``n`` distinct valid cells, for
    each ``n`` in ``counts``: what a closed-loop episode has observed after its first metres."""
    order: dict[tuple[int, int, int], None] = {}
    for leg in flight_legs(valid, grid, rng):
        order.update(dict.fromkeys(map(tuple, leg.tolist())))
        if len(order) >= max(counts):
            break
    visited = list(order)
    masks = []
    for n in counts:
        mask = np.zeros(valid.shape, bool)
        if n:
            mask[tuple(np.array(visited[:n]).T)] = True
        masks.append(mask)
    return masks


def trajectory_radio_mask(
    valid: np.ndarray,
    grid: GridSpec,
    keep: float,
    rng: np.random.Generator,
    max_length_m: float = 20_000.0,
    **flight: Any,
) -> np.ndarray:
    """Cells a random flight (:func:`flight_legs`, with ``flight`` its other settings)
    observes, until about ``keep`` of the valid cells are seen or it has flown
    ``max_length_m``."""
    mask = np.zeros(valid.shape, bool)
    target = max(1, round(keep * valid.sum()))
    for cells in flight_legs(valid, grid, rng, max_length_m=max_length_m, **flight):
        mask[cells[:, 0], cells[:, 1], cells[:, 2]] = True
        if mask.sum() >= target:
            break
    return mask


def block_geometry_mask(shape: tuple[int, int], patch: int, keep: float, rng: np.random.Generator) -> np.ndarray:
    """``(H, W)``: ``patch`` × ``patch`` blocks each kept with probability ``keep``."""
    rows, cols = math.ceil(shape[0] / patch), math.ceil(shape[1] / patch)
    blocks = rng.random((rows, cols)) < keep
    return np.kron(blocks, np.ones((patch, patch), bool))[: shape[0], : shape[1]]


def scanner_readings(
    truth: np.ndarray, noise_db: float, rng: np.random.Generator, floor_gain_db: float | None = None
) -> np.ndarray:
    """What the spectrum scanner reads at every cell of a normalised map ``truth``.

    Gaussian noise of ``noise_db`` [dB], clipped to the normalised range; with
    ``floor_gain_db``, readings weaker than that path gain [dB] are reported at it, as
    :class:`uram_sim.radio.scanner.SpectrumScanner` reports them at its sensitivity (−120 dBm
    at the datasets' 0 dBm transmit power: −120 dB, 0.2 normalised). About a tenth of the
    valid cells of ``uram-150`` (a quarter at 10 m) lie below it, all of the no-ray cells among
    them. The noise is drawn for every cell, so the random stream does not depend on the floor.
    """
    values = np.clip(truth + rng.normal(0, noise_db / CLIP_DB, truth.shape), 0, 1)
    if floor_gain_db is not None:
        values = np.maximum(values, normalize_gain_db(np.float64(floor_gain_db)))
    return values
