"""3D occupancy: voxels unknown / free / occupied, fused from depth frames.

Four rules, each safe on its own:

1. **Ray carving.** The space a depth ray crossed before its hit is free; the voxel of the
   hit is occupied. A ray with no return within range frees its whole length.
2. **Columns under tops.** Cities here are 2.5D (extruded footprints): where a top surface
   (roof or ground, see :mod:`uram_sim.mapping.surfaces`) was seen at height h, the
   column is solid below h and free above it, unless a wall was hit in that column higher
   than h. A wall hit says nothing about what is above it: a building taller than the
   drone shows the nadir camera walls, not roofs, and the space above a wall hit stays
   unknown.
3. **Occupied wins.** Evidence of an obstacle is never overwritten by evidence of free
   space, so a voxel that holds both a roof edge and ground is occupied.
4. **Where the drone has been is free.** The voxels its centre passed through are free
   evidence (:meth:`OccupancyMap.mark_visited`). A nadir camera does not see the space
   around itself, and rule 2 withdraws a column's free space when a wall is seen in it, so
   without this a drone could stand in a voxel its map calls unknown and find no way out,
   not even back the way it came.

A segment is flyable only if every voxel within the safety margin of every point along it
is known free (unknown counts as blocked).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from uram_sim.mapping.surfaces import FrameSurfaces, frame_surfaces
from uram_sim.sim.camera import DepthFrame

UNKNOWN, FREE, OCCUPIED = np.uint8(0), np.uint8(1), np.uint8(2)


@dataclass(frozen=True)
class VoxelGrid:
    """A box of cubic voxels.

    Attributes:
        origin_m: ``(x, y, z)`` of the grid's lower corner [m].
        voxel_m: Voxel edge [m].
        shape: ``(nx, ny, nz)`` voxel counts.
    """

    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    voxel_m: float = 2.0
    shape: tuple[int, int, int] = (100, 100, 60)

    def __post_init__(self) -> None:
        if not self.voxel_m > 0 or min(self.shape) < 1:
            raise ValueError(f"VoxelGrid needs voxel_m > 0 and a positive shape, got {self.voxel_m!r}, {self.shape!r}")

    @classmethod
    def covering(cls, extent_m: tuple[float, float, float, float], ceiling_m: float, voxel_m: float = 2.0) -> VoxelGrid:
        """The grid over a city extent from the ground up to ``ceiling_m`` [m]."""
        x0, y0, x1, y1 = extent_m
        shape = (
            math.ceil((x1 - x0) / voxel_m),
            math.ceil((y1 - y0) / voxel_m),
            math.ceil(ceiling_m / voxel_m),
        )
        return cls((float(x0), float(y0), 0.0), float(voxel_m), shape)

    def index(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Voxel indices ``(N, 3)`` of points ``(N, 3)`` and a mask of those inside the grid."""
        idx = np.floor((points_m - np.asarray(self.origin_m)) / self.voxel_m).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)
        return idx, inside


class OccupancyMap:
    """Voxel occupancy fused from depth frames (see the module docstring).

    Args:
        grid: The voxel grid.
        carve_stride: Carve free space along every ``carve_stride``-th pixel ray in each
            image direction (hits are always all used).
        wall_gate_m: A column is freed above its highest top only if no non-top hit in it
            is higher than that top by more than this [m] (such a hit is a wall of a
            building whose top was not seen).
    """

    def __init__(self, grid: VoxelGrid, carve_stride: int = 2, wall_gate_m: float = 0.2) -> None:
        self.grid = grid
        self.carve_stride = max(1, int(carve_stride))
        self.wall_gate_m = wall_gate_m
        self._evidence = np.zeros(grid.shape, dtype=np.uint8)  # rule 1: carved FREE, hit OCCUPIED
        self._col_top_m = np.full(grid.shape[:2], -np.inf)  # rule 2: highest top seen per column
        self._col_wall_m = np.full(grid.shape[:2], -np.inf)  # highest non-top hit per column
        self._state: np.ndarray | None = None
        self._safe_cache: dict[int, np.ndarray] = {}

    @property
    def state(self) -> np.ndarray:
        """``(nx, ny, nz)`` uint8: UNKNOWN, FREE or OCCUPIED."""
        if self._state is None:
            self._state = self._combine()
        return self._state

    def _combine(self) -> np.ndarray:
        g = self.grid
        state = self._evidence.copy()
        known = np.isfinite(self._col_top_m)
        ix, iy = np.nonzero(known)
        top = self._col_top_m[ix, iy]
        # z index of the voxel holding each column's top
        kz = np.floor((np.maximum(top, g.origin_m[2]) - g.origin_m[2]) / g.voxel_m).astype(np.int64)
        z = np.arange(g.shape[2])[None, :]
        below = z <= kz[:, None]
        solid = below & (top[:, None] > g.origin_m[2] + self.wall_gate_m)
        clear = self._col_wall_m[ix, iy] <= top + self.wall_gate_m
        above = ~below & clear[:, None]
        sub = state[ix, iy]  # (K, nz)
        sub[above & (sub != OCCUPIED)] = FREE
        sub[solid] = OCCUPIED
        state[ix, iy] = sub
        return state

    def fuse(self, frame: DepthFrame | FrameSurfaces, range_m: float | None = None) -> None:
        """Add one depth frame.

        Args:
            frame: The frame or its :class:`FrameSurfaces`.
            range_m: Length freed along rays without a return [m]; ``None`` frees nothing for them.
        """
        surf = frame if isinstance(frame, FrameSurfaces) else frame_surfaces(frame)
        g, evidence = self.grid, self._evidence
        # 1. ray carving (subsampled rays), stopping short of the hit voxel
        s = self.carve_stride
        pts = surf.points_m[::s, ::s].reshape(-1, 3)
        hit = surf.hit[::s, ::s].reshape(-1)
        delta = pts - surf.camera_m
        length = np.linalg.norm(delta, axis=1)
        if range_m is not None and not hit.all():
            # rays without a return: free up to the range along the pixel's direction
            missing = ~hit
            delta[missing] = surf.rays_m[::s, ::s].reshape(-1, 3)[missing] * range_m
            length[missing] = np.linalg.norm(delta[missing], axis=1)
            hit = hit | missing
        delta, length = delta[hit], length[hit]
        step = 0.5 * g.voxel_m
        # samples every half voxel along each ray, stopping short of its hit voxel; only the
        # samples each ray needs are made (rays differ a lot in length)
        counts = np.maximum(0, np.ceil((length - 0.75 * g.voxel_m) / step - 0.5)).astype(np.int64)
        if counts.sum():
            ray = np.repeat(np.arange(len(counts)), counts)
            k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
            frac = ((k + 0.5) * step / length[ray])[:, None]
            samples = surf.camera_m + delta[ray] * frac
            idx, inside = g.index(samples)
            idx = idx[inside]
            # repeated voxels are harmless here (each gets the same value), and sorting them
            # out with ``np.unique`` took a sixth of a frame's fusion
            flat = np.ravel_multi_index((idx[:, 0], idx[:, 1], idx[:, 2]), g.shape)
            free_flat = evidence.reshape(-1)
            free_flat[flat[free_flat[flat] != OCCUPIED]] = FREE
        # hits are occupied; ground hits sit at z = 0 up to rounding, inside the grid's floor
        floor = g.origin_m[2] + 1e-6
        hits = surf.points_m[surf.hit]
        hits[:, 2] = np.maximum(hits[:, 2], floor)
        idx, inside = g.index(hits)
        idx = idx[inside]
        evidence[idx[:, 0], idx[:, 1], idx[:, 2]] = OCCUPIED
        # 2. per column: the highest top, and the highest hit that is not a top
        for mask, target in ((surf.top, self._col_top_m), (surf.hit & ~surf.top, self._col_wall_m)):
            pts = surf.points_m[mask]
            idx, inside = g.index(np.column_stack([pts[:, :2], np.full(len(pts), floor)]))
            idx, pts = idx[inside], pts[inside]
            np.maximum.at(target, (idx[:, 0], idx[:, 1]), pts[:, 2])
        self._state = None
        self._safe_cache.clear()

    def mark_visited(self, path_m: np.ndarray) -> None:
        """Rule 4: the voxels a path ``(N, 3)`` [m] passes through (its points and points every
        half voxel of arc length along it) are free, unless an obstacle was seen in them (rule 3)."""
        path = np.asarray(path_m, float).reshape(-1, 3)
        if len(path) > 1:
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
            s = np.arange(0.0, arc[-1], 0.5 * self.grid.voxel_m)
            between = np.column_stack([np.interp(s, arc, path[:, k]) for k in range(3)])
            path = np.concatenate([path, between])
        idx, inside = self.grid.index(path)
        idx = idx[inside]
        evidence = self._evidence
        idx = idx[evidence[idx[:, 0], idx[:, 1], idx[:, 2]] != OCCUPIED]
        evidence[idx[:, 0], idx[:, 1], idx[:, 2]] = FREE
        self._state = None
        self._safe_cache.clear()

    def fuse_all(self, frames: list[DepthFrame], range_m: float | None = None) -> None:
        """Add several frames."""
        for f in frames:
            self.fuse(f, range_m)

    def safe_voxels(self, margin_m: float) -> np.ndarray:
        """Voxels whose whole neighbourhood within ``margin_m`` (Chebyshev, rounded up to
        whole voxels) is known free: a point in one is at least ``margin_m`` from anything
        not known free."""
        r = max(0, math.ceil(margin_m / self.grid.voxel_m - 1e-9))
        if r not in self._safe_cache:
            blocked = self.state != FREE
            if r > 0:
                blocked = ndimage.binary_dilation(blocked, structure=np.ones((2 * r + 1,) * 3, dtype=bool))
            self._safe_cache[r] = ~blocked
        return self._safe_cache[r]

    def segment_is_free(self, start_m: np.ndarray, end_m: np.ndarray, margin_m: float = 1.5) -> bool:
        """True if the straight segment keeps ``margin_m`` from everything not known free."""
        return bool(
            self.segments_are_free(np.asarray(start_m, float)[None], np.asarray(end_m, float)[None], margin_m)[0]
        )

    def segments_are_free(
        self, starts_m: np.ndarray, ends_m: np.ndarray, margin_m: float = 1.5, escape_m: float = 0.0
    ) -> np.ndarray:
        """Vectorised :meth:`segment_is_free` for ``(N, 3)`` starts and ends; returns ``(N,)`` bools.

        Args:
            starts_m, ends_m: Segment ends [m].
            margin_m: Clearance from everything not known free [m].
            escape_m: Within this distance of its start a segment only needs known-free voxels,
                not the margin [m]. A drone that finds itself near an obstacle it had not seen
                can then still fly away from it; it can never fly into it.
        """
        safe = self.safe_voxels(margin_m)
        free = self.state == FREE
        starts, ends = np.asarray(starts_m, float), np.asarray(ends_m, float)
        length = np.linalg.norm(ends - starts, axis=1)
        n = max(2, int(np.ceil(length.max(initial=0.0) / (0.5 * self.grid.voxel_m))) + 1)
        frac = np.linspace(0.0, 1.0, n)
        samples = starts[:, None, :] + (ends - starts)[:, None, :] * frac[None, :, None]
        near_start = (length[:, None] * frac[None, :] <= escape_m).reshape(-1)
        idx, inside = self.grid.index(samples.reshape(-1, 3))
        ok = inside.copy()
        ii = idx[inside]
        ok[inside] = np.where(
            near_start[inside], free[ii[:, 0], ii[:, 1], ii[:, 2]], safe[ii[:, 0], ii[:, 1], ii[:, 2]]
        )
        return ok.reshape(len(starts), n).all(axis=1)

    def counts(self) -> dict[str, int]:
        """Voxel counts per state."""
        return {
            "unknown": int((self.state == UNKNOWN).sum()),
            "free": int((self.state == FREE).sum()),
            "occupied": int((self.state == OCCUPIED).sum()),
        }
