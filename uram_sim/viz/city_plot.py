"""Top-down picture of a city: height map, footprints and cuboid boxes."""

from __future__ import annotations

import io
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import PatchCollection
from matplotlib.patches import Polygon as PolygonPatch

from uram_sim.city.cuboids import CuboidCity, cuboid_city
from uram_sim.city.grid import GridSpec
from uram_sim.city.model import City
from uram_sim.city.raster import rasterize_city
from uram_sim.fileio import atomic_write_bytes


def plot_city_png(
    city: City,
    path: str | os.PathLike[str],
    cell_m: float | None = None,
    cuboids: CuboidCity | None = None,
    dpi: int = 120,
) -> Path:
    """Write a top-down PNG of ``city`` to ``path`` (atomically).

    The background is the height map rasterised from the cuboid boxes; black outlines
    are the footprints, red dashed outlines the boxes.

    Args:
        city: The city.
        path: Output PNG.
        cell_m: Raster cell size [m]; ``None`` picks about 400 cells along the longer side.
        cuboids: Precomputed cuboid approximation; computed if ``None``.
        dpi: Resolution of the figure.
    """
    cuboids = cuboids or cuboid_city(city)
    longest = max(city.size_m)
    cell = cell_m or max(0.5, longest / 400)
    grid = GridSpec.covering(city.extent_m, cell_m=cell)
    raster = rasterize_city(cuboids.boxes, grid, supersample=2)
    fig, ax = plt.subplots(figsize=(7.5, 6.0 * city.size_m[1] / max(city.size_m[0], 1e-9)))
    x0, y0, x1, y1 = grid.extent_m
    heights = np.ma.masked_where(raster.height_m <= 0, raster.height_m)
    image = ax.imshow(heights, origin="lower", extent=(x0, x1, y0, y1), cmap="viridis", interpolation="nearest")
    ax.set_facecolor("#e8e8e8")
    footprints = [PolygonPatch(np.asarray(b.footprint.exterior.coords), closed=True) for b in city.buildings]
    ax.add_collection(PatchCollection(footprints, facecolor="none", edgecolor="black", linewidth=0.6))
    boxes = [PolygonPatch(np.asarray(b.polygon.exterior.coords), closed=True) for b in cuboids.boxes]
    ax.add_collection(PatchCollection(boxes, facecolor="none", edgecolor="red", linewidth=0.5, linestyle="--"))
    cx0, cy0, cx1, cy1 = city.extent_m
    ax.set_xlim(cx0, cx1)
    ax.set_ylim(cy0, cy1)
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title(
        f"{city.name}: {len(city.buildings)} buildings, {len(cuboids.boxes)} boxes, "
        f"box IoU mean {cuboids.mean_iou:.3f}",
        fontsize=10,
    )
    fig.colorbar(image, ax=ax, label="building height [m]", shrink=0.8)
    if city.attribution:
        ax.annotate(city.attribution, xy=(0, -0.1), xycoords="axes fraction", fontsize=6, color="#555555", va="top")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
    return Path(path)
