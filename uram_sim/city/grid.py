"""The grid every raster of the project lives on.

Coordinates are local ENU metres (x east, y north, z up). A grid's cell ``(row, col)``
covers ``x ∈ [x0 + col·cell, x0 + (col+1)·cell)`` and ``y ∈ [y0 + row·cell, y0 + (row+1)·cell)``:
row 0 is the southern edge, so arrays are plotted with ``origin="lower"``.
"""

from __future__ import annotations

import itertools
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
        heights = self.layer_heights_m
        increasing = all(b > a for a, b in itertools.pairwise(heights))
        if not heights or not all(math.isfinite(h) for h in heights) or not increasing:
            # the layers are interpolated between in this order: unsorted, they would swap values
            raise ValueError(
                f"GridSpec.layer_heights_m must be one or more finite altitudes in increasing order [m], "
                f"got {heights!r}"
            )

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

    def interpolate(self, values: np.ndarray, points_m: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        """Trilinear interpolation of ``values`` ``(layers, H, W)`` at ``points_m`` ``(N, 3)``.

        Values live at cell centres on the layers; points outside the layer range use the
        nearest layer, points beyond the outer cell centres the outer cells. Cells where
        ``valid`` is False (inside buildings) are left out of the weights where a valid
        neighbour exists.
        """
        pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
        vals = np.asarray(values, dtype=np.float64)
        ok = np.ones(vals.shape, bool) if valid is None else np.asarray(valid, bool)
        rows, cols = self.shape
        heights = np.asarray(self.layer_heights_m, dtype=float)
        n_layers = len(heights)
        fx = np.clip((pts[:, 0] - self.origin_m[0]) / self.cell_m - 0.5, 0, cols - 1)
        fy = np.clip((pts[:, 1] - self.origin_m[1]) / self.cell_m - 0.5, 0, rows - 1)
        fz = np.interp(pts[:, 2], heights, np.arange(n_layers)) if n_layers > 1 else np.zeros(len(pts))
        ix0 = np.minimum(np.floor(fx).astype(int), max(cols - 2, 0))
        iy0 = np.minimum(np.floor(fy).astype(int), max(rows - 2, 0))
        iz0 = np.minimum(np.floor(fz).astype(int), max(n_layers - 2, 0))
        tx, ty, tz = fx - ix0, fy - iy0, fz - iz0
        num, den, num_all = np.zeros(len(pts)), np.zeros(len(pts)), np.zeros(len(pts))
        for dz, wz in ((0, 1 - tz), (1, tz)):
            iz = np.minimum(iz0 + dz, n_layers - 1)
            for dy, wy in ((0, 1 - ty), (1, ty)):
                iy = np.minimum(iy0 + dy, rows - 1)
                for dx, wx in ((0, 1 - tx), (1, tx)):
                    ix = np.minimum(ix0 + dx, cols - 1)
                    w = wz * wy * wx
                    v = vals[iz, iy, ix]
                    m = ok[iz, iy, ix]
                    num += np.where(m, w * v, 0.0)
                    den += np.where(m, w, 0.0)
                    num_all += w * v
        return np.where(den > 1e-9, num / np.maximum(den, 1e-12), num_all)
