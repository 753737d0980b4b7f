"""Non-learned planners: random, greedy and lawnmower (CMA-ES and MCTS follow).

A planner picks one of the step's candidates; every planner sees the same
:class:`PlannerInput` the learned policy sees (candidates, their validity, the belief,
the drone's position and the remaining budget) and never chooses an invalid row.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.sim.flight import boustrophedon


@dataclass(frozen=True)
class PlannerInput:
    """What a planner knows at a decision step.

    Attributes:
        position_m: Drone position [m] (3,).
        candidates_m: ``(m, 3)`` candidate waypoints [m].
        valid: ``(m,)`` which candidates may be chosen.
        mean: ``(layers, H, W)`` belief mean (normalised).
        uncertainty: ``(layers, H, W)`` belief uncertainty U.
        grid: The belief's grid.
        budget_left_m: Remaining travel budget [m].
        occupancy: The drone's OccupancyMap (planners that look ahead draw candidates from it).
        prm_radius_m: The PRM's kinematic radius [m].
        altitude_band_m: The PRM's altitude band [m].
    """

    position_m: np.ndarray
    candidates_m: np.ndarray
    valid: np.ndarray
    mean: np.ndarray
    uncertainty: np.ndarray
    grid: GridSpec
    budget_left_m: float
    occupancy: Any = None
    prm_radius_m: float = 50.0
    altitude_band_m: tuple[float, float] = (10.0, 40.0)


class Planner(Protocol):
    name: str

    def reset(self, seed: int) -> None: ...

    def choose(self, state: PlannerInput) -> int: ...


def _check(state: PlannerInput) -> np.ndarray:
    idx = np.flatnonzero(state.valid)
    if idx.size == 0:
        raise ValueError("no valid candidate to choose from; the environment must end the episode instead")
    return idx


@dataclass
class RandomPlanner:
    """A uniformly random valid candidate."""

    name: str = "random"
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def choose(self, state: PlannerInput) -> int:
        return int(self.rng.choice(_check(state)))


def segment_uncertainty(state: PlannerInput, samples: int = 8) -> np.ndarray:
    """Mean uncertainty along each candidate's segment (sampled at ``samples`` points)."""
    t = (np.arange(samples) + 1) / samples
    pts = state.position_m + (state.candidates_m - state.position_m)[:, None, :] * t[None, :, None]
    u = state.grid.interpolate(state.uncertainty, pts.reshape(-1, 3))
    return u.reshape(len(state.candidates_m), samples).mean(axis=1)


@dataclass
class GreedyPlanner:
    """The candidate with the most uncertainty per metre of flight along its segment."""

    name: str = "greedy"

    def reset(self, seed: int) -> None:
        pass

    def choose(self, state: PlannerInput) -> int:
        idx = _check(state)
        dist = np.linalg.norm(state.candidates_m[idx] - state.position_m, axis=1)
        score = segment_uncertainty(state)[idx] / np.maximum(dist, 1.0)
        return int(idx[int(np.argmax(score))])


@dataclass
class LawnmowerPlanner:
    """Boustrophedon lanes at a fixed altitude, made obstacle-aware by taking the valid
    candidate nearest the next lane point.

    Attributes:
        spacing_m: Distance between lanes [m] (about the camera footprint at the altitude).
        altitude_m: Lane altitude [m].
        reach_m: A lane point counts as reached within this distance [m].
    """

    spacing_m: float = 40.0
    altitude_m: float = 20.0
    reach_m: float = 10.0
    name: str = "lawnmower"
    _lane: list[np.ndarray] = field(default_factory=list)
    _next: int = 0

    def reset(self, seed: int) -> None:
        self._lane, self._next = [], 0

    def _build(self, grid: GridSpec, start: np.ndarray) -> None:
        route = boustrophedon(grid.extent_m, self.altitude_m, self.spacing_m, margin_m=self.spacing_m / 2)
        pts = [np.array(p) for p in route]
        # start with the lane end nearest the drone, then follow the pattern
        first = int(np.argmin([np.linalg.norm(p[:2] - start[:2]) for p in pts]))
        self._lane = pts[first:] + pts[:first][::-1]

    def choose(self, state: PlannerInput) -> int:
        idx = _check(state)
        if not self._lane:
            self._build(state.grid, state.position_m)
        while self._next < len(self._lane) and np.linalg.norm(self._lane[self._next] - state.position_m) < self.reach_m:
            self._next += 1
        goal = self._lane[min(self._next, len(self._lane) - 1)]
        d = np.linalg.norm(state.candidates_m[idx] - goal, axis=1)
        return int(idx[int(np.argmin(d))])


PLANNERS = {"random": RandomPlanner, "greedy": GreedyPlanner, "lawnmower": LawnmowerPlanner}


def make_planner(name: str, **kwargs: object) -> Planner:
    """A planner by name (``random``, ``greedy``, ``lawnmower``, ``cmaes``, ``mcts``)."""
    if name in ("cmaes", "mcts"):
        from uram_sim.planning.search import CMAESPlanner, MCTSPlanner

        return (CMAESPlanner if name == "cmaes" else MCTSPlanner)(**kwargs)  # type: ignore[arg-type]
    if name not in PLANNERS:
        raise KeyError(f"no planner named {name!r}; available: {', '.join(sorted([*PLANNERS, 'cmaes', 'mcts']))}")
    return PLANNERS[name](**kwargs)  # type: ignore[arg-type]


__all__ = [
    "PLANNERS",
    "GreedyPlanner",
    "LawnmowerPlanner",
    "PlannerInput",
    "RandomPlanner",
    "make_planner",
    "segment_uncertainty",
]
