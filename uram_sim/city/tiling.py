"""Cutting a large city into square scene tiles (the paper's scenes are 200 m × 200 m)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import shapely
from shapely.geometry import Polygon, box

from uram_sim.city.model import Building, City, footprint_pieces


@dataclass(frozen=True)
class TilingConfig:
    """Settings of :func:`tile_city`.

    Attributes:
        tile_m: Edge length of a square tile [m].
        stride_m: Distance between tile origins [m]; ``None`` = ``tile_m`` (no overlap).
        min_built_fraction: Tiles whose footprints cover less of the tile are dropped.
        min_buildings: Tiles with fewer buildings are dropped.
        min_piece_area_m2: Pieces of buildings smaller than this after clipping are dropped [m²].
    """

    tile_m: float = 200.0
    stride_m: float | None = None
    min_built_fraction: float = 0.05
    min_buildings: int = 3
    min_piece_area_m2: float = 4.0

    def __post_init__(self) -> None:
        if not self.tile_m > 0:
            raise ValueError(f"tile_m must be a positive length [m], got {self.tile_m!r}")
        if self.stride_m is not None and not self.stride_m > 0:
            raise ValueError(f"stride_m must be a positive length [m], got {self.stride_m!r}")
        if not 0 <= self.min_built_fraction < 1:
            raise ValueError(f"min_built_fraction must be in [0, 1), got {self.min_built_fraction!r}")


@dataclass(frozen=True)
class TilingResult:
    """Tiles kept and how many were looked at."""

    tiles: tuple[City, ...]
    candidates: int
    dropped_sparse: int

    def line(self, source: str) -> str:
        """One summary line."""
        return (
            f"{source}: {len(self.tiles)} tiles kept of {self.candidates} full tiles ({self.dropped_sparse} too sparse)"
        )


def clip_buildings(
    buildings: tuple[Building, ...], window: Polygon, offset_m: tuple[float, float], min_piece_area_m2: float
) -> list[Building]:
    """Buildings cut to ``window`` and shifted by ``-offset_m``; split pieces get ``#k`` ids."""
    shapely.prepare(window)
    out = []
    dx, dy = offset_m
    for b in buildings:
        if not window.intersects(b.footprint):
            continue
        clipped = b.footprint if window.contains(b.footprint) else b.footprint.intersection(window)
        pieces = footprint_pieces(shapely.affinity.translate(clipped, -dx, -dy), min_piece_area_m2)
        for k, piece in enumerate(pieces):
            out.append(
                Building(
                    id=b.id if len(pieces) == 1 else f"{b.id}#{k}",
                    footprint=piece,
                    height_m=b.height_m,
                    min_height_m=b.min_height_m,
                    tags=b.tags,
                )
            )
    return out


def tile_city(city: City, config: TilingConfig | None = None) -> TilingResult:
    """Cut ``city`` into full tiles over its extent, each with its origin at its SW corner.

    Tiles are named ``<city>_r<row>_c<col>`` (row 0 south); their metadata records the
    parent city and the tile's offset in the parent's frame.
    """
    cfg = config or TilingConfig()
    stride = cfg.stride_m or cfg.tile_m
    x_min, y_min, x_max, y_max = city.extent_m
    cols = max(0, math.floor((x_max - x_min - cfg.tile_m) / stride + 1e-9) + 1)
    rows = max(0, math.floor((y_max - y_min - cfg.tile_m) / stride + 1e-9) + 1)
    tree = shapely.STRtree([b.footprint for b in city.buildings])
    tiles, dropped = [], 0
    for r in range(rows):
        for c in range(cols):
            ox, oy = x_min + c * stride, y_min + r * stride
            window = box(ox, oy, ox + cfg.tile_m, oy + cfg.tile_m)
            near = tuple(city.buildings[i] for i in sorted(tree.query(window)))
            pieces = clip_buildings(near, window, (ox, oy), cfg.min_piece_area_m2)
            built = sum(p.area_m2 for p in pieces) / cfg.tile_m**2
            if built < cfg.min_built_fraction or len(pieces) < cfg.min_buildings:
                dropped += 1
                continue
            tiles.append(
                city.with_buildings(
                    pieces,
                    name=f"{city.name}_r{r:02d}_c{c:02d}",
                    extent_m=(0.0, 0.0, cfg.tile_m, cfg.tile_m),
                    metadata=dict(city.metadata)
                    | {
                        "parent_city": city.name,
                        "tile_offset_m": [ox, oy],
                        "tile_m": cfg.tile_m,
                        "tile_row_col": [r, c],
                    },
                )
            )
    return TilingResult(tuple(tiles), rows * cols, dropped)
