"""Statistics that say whether a set of scene tiles looks like a real city."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uram_sim.city.cuboids import cuboid_city
from uram_sim.city.model import City


@dataclass(frozen=True)
class TileSetStats:
    """Statistics of a set of tiles.

    Attributes:
        label: What the tiles are (file, source).
        tiles: Number of tiles.
        buildings_per_tile: Mean number of buildings per tile.
        built_fraction: Mean fraction of tile area covered by footprints.
        height_median_m: Median building height over all tiles [m].
        height_p90_m: 90th percentile of building height [m].
        cuboid_mean_iou: Mean plan IoU of the cuboid boxes against the footprints.
        cuboid_worst_iou: Worst plan IoU of the cuboid boxes.
    """

    label: str
    tiles: int
    buildings_per_tile: float
    built_fraction: float
    height_median_m: float
    height_p90_m: float
    cuboid_mean_iou: float
    cuboid_worst_iou: float


def tile_set_stats(label: str, tiles: Sequence[City], with_cuboids: bool = True) -> TileSetStats:
    """Statistics of ``tiles`` (each a scene-sized :class:`City`)."""
    heights = np.array([b.height_m for t in tiles for b in t.buildings], dtype=float)
    counts = [len(t.buildings) for t in tiles]
    built = [sum(b.area_m2 for b in t.buildings) / t.area_m2 for t in tiles]
    ious: list[float] = []
    if with_cuboids:
        for t in tiles:
            ious.extend(cuboid_city(t).iou_by_building.values())
    nan = math.nan
    return TileSetStats(
        label=label,
        tiles=len(tiles),
        buildings_per_tile=float(np.mean(counts)) if counts else nan,
        built_fraction=float(np.mean(built)) if built else nan,
        height_median_m=float(np.median(heights)) if heights.size else nan,
        height_p90_m=float(np.percentile(heights, 90)) if heights.size else nan,
        cuboid_mean_iou=float(np.mean(ious)) if ious else nan,
        cuboid_worst_iou=float(np.min(ious)) if ious else nan,
    )


STATS_COLUMNS = (
    "source",
    "tiles",
    "bldg/tile",
    "built frac",
    "h median [m]",
    "h p90 [m]",
    "box IoU mean",
    "box IoU worst",
)


def stats_table(rows: Sequence[TileSetStats]) -> str:
    """A Markdown table of ``rows``, one line per tile set."""
    lines = ["| " + " | ".join(STATS_COLUMNS) + " |", "|" + "---|" * len(STATS_COLUMNS)]
    for s in rows:
        cells = [
            s.label,
            str(s.tiles),
            f"{s.buildings_per_tile:.1f}",
            f"{s.built_fraction:.3f}",
            f"{s.height_median_m:.1f}",
            f"{s.height_p90_m:.1f}",
            f"{s.cuboid_mean_iou:.3f}",
            f"{s.cuboid_worst_iou:.3f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
