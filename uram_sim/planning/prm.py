"""The dynamic probabilistic roadmap of paper §IV-A: candidate waypoints around the drone.

At each decision step ``m`` candidates are drawn uniformly in the ball of radius R around
the drone, inside the altitude band and the scene, and each is accepted only if the
straight segment to it passes the occupancy check with the safety margin (known-free
space only; near the drone without the margin, so that it can leave an obstacle it has
just discovered). Draws are retried a bounded number of times.

A nadir camera knows little free space around the drone, so the uniform draws can all miss
it. Rows they leave unfilled are then drawn among the known-safe voxels in the ball (a
uniform point inside a voxel whose whole margin is known free), checked the same way. Rows
that still cannot be filled are marked invalid, never silently replaced.

Where nothing passes at all, :func:`way_back` offers the point the drone has just come
from. The segment it flew there passed the check from that end, where the escape rule let
it leave without the margin; checked from the drone's end alone, that part of it fails.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uram_sim.mapping.occupancy import OccupancyMap


@dataclass(frozen=True)
class PRMConfig:
    """Settings of the candidate sampler.

    Attributes:
        candidates: m, candidates per step.
        radius_m: R, the kinematic radius [m].
        altitude_band_m: Candidates' altitude range [m].
        margin_m: Safety margin of the segment check [m].
        min_distance_m: Candidates nearer than this to the drone are rejected [m].
        tries_per_candidate: Draws per candidate before a row is left invalid.
        edge_margin_m: Least distance to the scene's edge [m].
        escape_m: Near the drone (within this distance) a segment needs known-free voxels but
            not the margin, so a drone that finds itself near a newly seen obstacle can leave [m].
        fill_from_safe_voxels: Fill the rows the uniform draws leave empty with points drawn
            among the known-safe voxels in the ball (see the module docstring).
    """

    candidates: int = 16
    radius_m: float = 50.0
    altitude_band_m: tuple[float, float] = (10.0, 40.0)
    margin_m: float = 1.5
    min_distance_m: float = 5.0
    tries_per_candidate: int = 20
    edge_margin_m: float = 2.0
    escape_m: float = 4.0
    fill_from_safe_voxels: bool = True

    def __post_init__(self) -> None:
        if self.candidates < 1 or not self.radius_m > self.min_distance_m:
            raise ValueError(
                f"need candidates >= 1 and radius_m > min_distance_m, got {self.candidates}, "
                f"{self.radius_m}, {self.min_distance_m}"
            )
        if self.altitude_band_m[0] >= self.altitude_band_m[1]:
            raise ValueError(f"altitude_band_m must be (low, high) with low < high, got {self.altitude_band_m}")


@dataclass(frozen=True)
class Candidates:
    """``points_m`` ``(m, 3)`` and ``valid`` ``(m,)``; invalid rows hold the drone's position."""

    points_m: np.ndarray
    valid: np.ndarray


def sample_candidates(
    position_m: np.ndarray,
    occupancy: OccupancyMap,
    extent_m: tuple[float, float, float, float],
    config: PRMConfig,
    rng: np.random.Generator,
) -> Candidates:
    """Draw the step's candidates (see the module docstring)."""
    cfg = config
    pos = np.asarray(position_m, dtype=float)
    n_draw = cfg.candidates * cfg.tries_per_candidate
    d = rng.normal(size=(n_draw, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = cfg.radius_m * rng.random(n_draw) ** (1 / 3)  # uniform in the ball
    accepted = _flyable(pos, pos + d * r[:, None], occupancy, extent_m, cfg)[: cfg.candidates]
    if len(accepted) < cfg.candidates and cfg.fill_from_safe_voxels:
        fill = _flyable(pos, _safe_points(pos, occupancy, cfg, rng), occupancy, extent_m, cfg)
        accepted = np.concatenate([accepted, fill[: cfg.candidates - len(accepted)]])
    return _candidate_rows(pos, accepted, cfg.candidates)


def _candidate_rows(pos: np.ndarray, accepted: np.ndarray, rows: int) -> Candidates:
    """``rows`` candidates: the ``accepted`` points ``(k, 3)`` first, valid; the drone's
    position ``pos`` in the rest, invalid."""
    points = np.tile(pos, (rows, 1))
    points[: len(accepted)] = accepted
    valid = np.zeros(rows, bool)
    valid[: len(accepted)] = True
    return Candidates(points, valid)


def _flyable(
    pos: np.ndarray,
    pts: np.ndarray,
    occupancy: OccupancyMap,
    extent_m: tuple[float, float, float, float],
    cfg: PRMConfig,
) -> np.ndarray:
    """The points (in their order) inside the ball, the band and the scene whose segment from
    ``pos`` passes the occupancy check."""
    x0, y0, x1, y1 = extent_m
    e = cfg.edge_margin_m
    lo, hi = cfg.altitude_band_m
    r = np.linalg.norm(pts - pos, axis=1)
    pts = pts[
        (pts[:, 0] > x0 + e)
        & (pts[:, 0] < x1 - e)
        & (pts[:, 1] > y0 + e)
        & (pts[:, 1] < y1 - e)
        & (pts[:, 2] >= lo)
        & (pts[:, 2] <= hi)
        & (r >= cfg.min_distance_m)
        & (r <= cfg.radius_m)
    ]
    if not len(pts):
        return pts
    return pts[occupancy.segments_are_free(np.broadcast_to(pos, pts.shape), pts, cfg.margin_m, cfg.escape_m)]


def _safe_points(pos: np.ndarray, occupancy: OccupancyMap, cfg: PRMConfig, rng: np.random.Generator) -> np.ndarray:
    """Up to ``candidates × tries_per_candidate`` points ``(N, 3)``, each uniform inside a
    different known-safe voxel near the ball and the band, the voxels in random order."""
    grid = occupancy.grid
    origin, v = np.asarray(grid.origin_m), grid.voxel_m
    lo = np.clip(np.floor((pos - cfg.radius_m - origin) / v).astype(int), 0, None)
    hi = np.minimum(np.ceil((pos + cfg.radius_m - origin) / v).astype(int) + 1, grid.shape)
    safe = occupancy.safe_voxels(cfg.margin_m)[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    idx = np.argwhere(safe) + lo
    centre_m = origin + (idx + 0.5) * v
    band_lo, band_hi = cfg.altitude_band_m
    idx = idx[
        (np.linalg.norm(centre_m - pos, axis=1) <= cfg.radius_m + v)
        & (centre_m[:, 2] >= band_lo - v)
        & (centre_m[:, 2] <= band_hi + v)
    ]
    idx = idx[rng.permutation(len(idx))[: cfg.candidates * cfg.tries_per_candidate]]
    return origin + (idx + rng.random(idx.shape)) * v


def way_back(position_m: np.ndarray, came_from_m: np.ndarray, occupancy: OccupancyMap, config: PRMConfig) -> Candidates:
    """The point the drone came from as row 0 of ``config.candidates`` rows, valid when the
    segment back passes the check with the escape rule from both ends: each half is checked
    from its own end, as the forward check treated the far end (see the module docstring).
    The other rows are invalid and hold the drone's position."""
    cfg = config
    pos, back = np.asarray(position_m, float), np.asarray(came_from_m, float)
    mid = 0.5 * (pos + back)
    halves_free = occupancy.segments_are_free(np.stack([pos, back]), np.stack([mid, mid]), cfg.margin_m, cfg.escape_m)
    way_is_open = halves_free.all() and np.linalg.norm(back - pos) > 0.0
    return _candidate_rows(pos, back[None] if way_is_open else np.empty((0, 3)), cfg.candidates)
