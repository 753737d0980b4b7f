"""Height-map fusion: the city's height as far as the drone's camera has seen it.

Each depth frame is back-projected to world points; top-surface hits (roofs and ground)
set the height of the grid cell they fall in (the highest top seen there), and mark it
observed. A nadir camera at altitude z sees a square of side ``2·z·tan(ψ/2)``, so the
observed area grows with altitude (paper §II-A). Wall hits do not mark a cell observed:
they only bound its height from below.
"""

from __future__ import annotations

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.mapping.surfaces import FrameSurfaces, frame_surfaces
from uram_sim.sim.camera import DepthFrame


class HeightMapFusion:
    """Fuses depth frames into a height map on ``grid``.

    Attributes:
        grid: The grid.
        height_m: ``(H, W)`` highest top surface seen in each cell [m]; 0 where unobserved.
        observed: ``(H, W)`` True where a top surface was seen.
        wall_min_height_m: ``(H, W)`` highest wall hit in each cell [m] (a lower bound of
            its height); −inf where none.
    """

    def __init__(self, grid: GridSpec) -> None:
        self.grid = grid
        self._top = np.full(grid.shape, -np.inf)
        self.wall_min_height_m = np.full(grid.shape, -np.inf)

    @property
    def observed(self) -> np.ndarray:
        return np.isfinite(self._top)

    @property
    def height_m(self) -> np.ndarray:
        return np.where(self.observed, np.maximum(self._top, 0.0), 0.0).astype(np.float32)

    def _cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x0, y0 = self.grid.origin_m
        rows, cols = self.grid.shape
        c = np.floor((points[:, 0] - x0) / self.grid.cell_m).astype(np.int64)
        r = np.floor((points[:, 1] - y0) / self.grid.cell_m).astype(np.int64)
        inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        return r[inside], c[inside], points[inside, 2]

    def fuse(self, frame: DepthFrame | FrameSurfaces) -> None:
        """Add one frame (or its precomputed :class:`FrameSurfaces`)."""
        surf = frame if isinstance(frame, FrameSurfaces) else frame_surfaces(frame)
        tops = surf.points_m[surf.top]
        walls = surf.points_m[surf.hit & ~surf.top]
        r, c, z = self._cells(tops)
        np.maximum.at(self._top, (r, c), z)
        r, c, z = self._cells(walls)
        np.maximum.at(self.wall_min_height_m, (r, c), z)

    def fuse_all(self, frames: list[DepthFrame]) -> None:
        """Add several frames."""
        for f in frames:
            self.fuse(f)
