"""Height map and building mask of a city on any :class:`GridSpec`.

Each cell is tested at its centre; cells that a footprint edge crosses are
supersampled (``supersample``² points), so coverage fractions are exact to
``1/supersample²`` where it matters and cheap elsewhere.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from uram_sim.city.cuboids import Box
from uram_sim.city.grid import GridSpec
from uram_sim.city.model import Building, City


@dataclass(frozen=True)
class CityRaster:
    """A city rasterised on a grid (arrays of shape ``grid.shape``, row 0 south).

    Attributes:
        grid: The grid.
        height_m: Roof height of the building that covers the cell [m]: the highest one
            among the samples of the cell that hit a building; 0 where the mask is False.
        coverage: Fraction of the cell's area inside footprints, in [0, 1].
        mask: ``coverage >= 0.5``: the cell is a building cell.
    """

    grid: GridSpec
    height_m: np.ndarray
    coverage: np.ndarray
    mask: np.ndarray


def _prisms(source: City | Iterable[Building] | Iterable[Box]) -> list[tuple[Polygon, float]]:
    items = source.buildings if isinstance(source, City) else source
    out = []
    for item in items:
        if isinstance(item, Box):
            out.append((item.polygon, item.z_max_m))
        else:
            out.append((item.footprint, item.height_m))
    return out


def rasterize_city(
    source: City | Iterable[Building] | Iterable[Box], grid: GridSpec, supersample: int = 4
) -> CityRaster:
    """Rasterise footprints (or the cuboid boxes) onto ``grid``.

    Args:
        source: A city, its buildings, or its cuboid boxes (what physics and radio see).
        grid: Target grid.
        supersample: Samples per cell edge in cells that a footprint edge crosses.

    Returns:
        The :class:`CityRaster`.
    """
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    rows, cols = grid.shape
    s = supersample
    cell = grid.cell_m
    x0, y0 = grid.origin_m
    hits = np.zeros((rows, cols, s, s), dtype=np.float32)  # top height per sample (0 = none)
    offsets = (np.arange(s) + 0.5) / s
    for poly, top in _prisms(source):
        bx0, by0, bx1, by1 = poly.bounds
        c0, c1 = max(0, math.floor((bx0 - x0) / cell)), min(cols, math.ceil((bx1 - x0) / cell))
        r0, r1 = max(0, math.floor((by0 - y0) / cell)), min(rows, math.ceil((by1 - y0) / cell))
        if c0 >= c1 or r0 >= r1:
            continue
        shapely.prepare(poly)
        cc, rr = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
        # cells within half a diagonal of an edge get all samples; others only the centre
        cx, cy = x0 + (cc + 0.5) * cell, y0 + (rr + 0.5) * cell
        near_edge = shapely.dwithin(poly.boundary, shapely.points(cx, cy), cell * math.sqrt(0.5))
        centre_in = shapely.contains_xy(poly, cx, cy)
        block = hits[r0:r1, c0:c1]
        whole = centre_in & ~near_edge
        block[whole] = np.maximum(block[whole], top)
        er, ec = np.nonzero(near_edge)
        if er.size:
            sx = x0 + (cc[er, ec][:, None, None] + offsets[None, None, :]) * cell
            sy = y0 + (rr[er, ec][:, None, None] + offsets[None, :, None]) * cell
            sx, sy = np.broadcast_arrays(sx, sy)
            inside = shapely.contains_xy(poly, sx, sy)
            sub = block[er, ec]
            block[er, ec] = np.where(inside, np.maximum(sub, top), sub)
    inside = hits > 0
    coverage = inside.reshape(rows, cols, -1).mean(axis=2)
    mask = coverage >= 0.5
    height = np.where(mask, hits.reshape(rows, cols, -1).max(axis=2), 0.0).astype(np.float32)
    return CityRaster(grid=grid, height_m=height, coverage=coverage.astype(np.float32), mask=mask)
