"""Rasterising scanner samples onto the field's grid: per-layer observation grids.

Each sample goes to the cell below it on its nearest layer (if within
``layer_tolerance_m`` of it); a cell's observation is the mean of its samples in dB and
its count says how many there were, so an unobserved cell (count 0) is never confused
with a measured value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.radio.scanner import Measurements


@dataclass(frozen=True)
class ObservationGrid:
    """Rasterised measurements.

    Attributes:
        mean_db: ``(layers, H, W)`` mean measured path gain per cell [dB]; NaN where unobserved.
        count: ``(layers, H, W)`` samples per cell.
        grid: The grid.
    """

    mean_db: np.ndarray
    count: np.ndarray
    grid: GridSpec

    @property
    def observed(self) -> np.ndarray:
        return self.count > 0


def rasterize_measurements(
    measurements: Measurements, grid: GridSpec, layer_tolerance_m: float = 5.0
) -> ObservationGrid:
    """Per-layer mean [dB] and counts of the samples on ``grid``; samples farther than
    ``layer_tolerance_m`` from every layer, or outside the grid, are left out."""
    n_layers = len(grid.layer_heights_m)
    total = np.zeros((n_layers, *grid.shape))
    count = np.zeros((n_layers, *grid.shape), dtype=np.int32)
    if len(measurements):
        p = measurements.position_m
        heights = np.asarray(grid.layer_heights_m)
        layer = np.argmin(np.abs(p[:, 2:3] - heights[None, :]), axis=1)
        near = np.abs(p[:, 2] - heights[layer]) <= layer_tolerance_m
        col = np.floor((p[:, 0] - grid.origin_m[0]) / grid.cell_m).astype(int)
        row = np.floor((p[:, 1] - grid.origin_m[1]) / grid.cell_m).astype(int)
        keep = near & (row >= 0) & (row < grid.shape[0]) & (col >= 0) & (col < grid.shape[1])
        idx = (layer[keep], row[keep], col[keep])
        np.add.at(total, idx, measurements.gain_db[keep])
        np.add.at(count, idx, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return ObservationGrid(mean.astype(np.float32), count, grid)
