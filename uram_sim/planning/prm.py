"""The dynamic probabilistic roadmap of paper §IV-A: candidate waypoints around the drone.

At each decision step ``m`` candidates are drawn uniformly in the ball of radius R around
the drone, inside the altitude band and the scene, and each is accepted only if the
straight segment to it passes the occupancy check with the safety margin (known-free
space only; near the drone without the margin, so that it can leave an obstacle it has
just discovered). Draws are retried a bounded number of times; rows that could not be filled
are marked invalid, never silently replaced.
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
    """

    candidates: int = 16
    radius_m: float = 50.0
    altitude_band_m: tuple[float, float] = (10.0, 40.0)
    margin_m: float = 1.5
    min_distance_m: float = 5.0
    tries_per_candidate: int = 20
    edge_margin_m: float = 2.0
    escape_m: float = 4.0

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
    pts = pos + d * r[:, None]
    x0, y0, x1, y1 = extent_m
    e = cfg.edge_margin_m
    lo, hi = cfg.altitude_band_m
    inside = (
        (pts[:, 0] > x0 + e)
        & (pts[:, 0] < x1 - e)
        & (pts[:, 1] > y0 + e)
        & (pts[:, 1] < y1 - e)
        & (pts[:, 2] >= lo)
        & (pts[:, 2] <= hi)
        & (r >= cfg.min_distance_m)
    )
    pts = pts[inside]
    ok = (
        occupancy.segments_are_free(np.broadcast_to(pos, pts.shape), pts, cfg.margin_m, cfg.escape_m)
        if len(pts)
        else np.zeros(0, bool)
    )
    accepted = pts[ok][: cfg.candidates]
    points = np.tile(pos, (cfg.candidates, 1))
    points[: len(accepted)] = accepted
    valid = np.zeros(cfg.candidates, bool)
    valid[: len(accepted)] = True
    return Candidates(points, valid)
