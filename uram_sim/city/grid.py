"""The grid every raster of the project lives on.

Coordinates are local ENU metres (x east, y north, z up). A grid's cell ``(row, col)``
covers ``x ∈ [x0 + col·cell, x0 + (col+1)·cell)`` and ``y ∈ [y0 + row·cell, y0 + (row+1)·cell)``:
row 0 is the southern edge, so arrays are plotted with ``origin="lower"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GridSpec:
    """A horizontal grid of square cells with a stack of altitude layers.

    Attributes:
        origin_m: ``(x0, y0)`` of the grid's south-west corner [m].
        cell_m: Cell edge length [m].
        shape: ``(rows, cols)`` = ``(H, W)``; rows run north, columns east.
        layer_heights_m: Altitudes of the reconstruction layers [m].
    """

    origin_m: tuple[float, float] = (0.0, 0.0)
    cell_m: float = 4.0
    shape: tuple[int, int] = (50, 50)
    layer_heights_m: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cell_m) and self.cell_m > 0):
            raise ValueError(f"GridSpec.cell_m must be a positive number of metres, got {self.cell_m!r}")
        rows, cols = self.shape
        if int(rows) != rows or int(cols) != cols or rows < 1 or cols < 1:
            raise ValueError(f"GridSpec.shape must be two positive integers (rows, cols), got {self.shape!r}")
        if not all(math.isfinite(v) for v in self.origin_m):
            raise ValueError(f"GridSpec.origin_m must be finite, got {self.origin_m!r}")

    @classmethod
    def covering(
        cls,
        extent_m: tuple[float, float, float, float],
        cell_m: float = 4.0,
        layer_heights_m: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0),
    ) -> GridSpec:
        """The grid of ``cell_m`` cells that covers ``extent_m = (x_min, y_min, x_max, y_max)``."""
        x_min, y_min, x_max, y_max = extent_m
        cols = max(1, math.ceil((x_max - x_min) / cell_m - 1e-9))
        rows = max(1, math.ceil((y_max - y_min) / cell_m - 1e-9))
        return cls((float(x_min), float(y_min)), float(cell_m), (rows, cols), tuple(layer_heights_m))

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """``(x_min, y_min, x_max, y_max)`` of the grid [m]."""
        x0, y0 = self.origin_m
        rows, cols = self.shape
        return (x0, y0, x0 + cols * self.cell_m, y0 + rows * self.cell_m)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` [m] of every cell centre, each of shape ``(H, W)``."""
        x0, y0 = self.origin_m
        rows, cols = self.shape
        xs = x0 + (np.arange(cols) + 0.5) * self.cell_m
        ys = y0 + (np.arange(rows) + 0.5) * self.cell_m
        x, y = np.meshgrid(xs, ys)
        return x, y
