"""Non-learned planners: random, greedy, lawnmower, and the batch uncertainty tour of the
field-test analogue (CMA-ES and MCTS are in :mod:`uram_sim.planning.search`; the learned
policy registers itself as ``ppo`` from :mod:`uram_sim.policy.planner`).

A planner picks one of the step's candidates; every planner sees the same
:class:`PlannerInput` the learned policy sees (candidates, their validity, the belief,
the drone's position and the remaining budget) and never chooses an invalid row.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.registry import Registry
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
        observation: The environment's observation of this step (what a learned policy reads).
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
    observation: dict[str, np.ndarray] | None = None


class Planner(Protocol):
    name: str

    def reset(self, seed: int) -> None: ...

    def choose(self, state: PlannerInput) -> int: ...


def valid_choices(state: PlannerInput) -> np.ndarray:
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
        return int(self.rng.choice(valid_choices(state)))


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
        idx = valid_choices(state)
        dist = np.linalg.norm(state.candidates_m[idx] - state.position_m, axis=1)
        score = segment_uncertainty(state)[idx] / np.maximum(dist, 1.0)
        return int(idx[int(np.argmax(score))])


@dataclass
class RoutePlanner:
    """Base of the planners that plan a fixed route once per episode (at their first decision)
    and then follow it through the PRM: skip the route points within ``reach_m`` of the drone,
    then take the valid candidate nearest the next one. Subclasses define ``reach_m`` and
    implement ``plan_route``."""

    _route: list[np.ndarray] = field(default_factory=list, init=False, repr=False)
    _next: int = field(default=0, init=False, repr=False)

    def reset(self, seed: int) -> None:
        self._route, self._next = [], 0

    def plan_route(self, state: PlannerInput) -> list[np.ndarray]:
        raise NotImplementedError

    def choose(self, state: PlannerInput) -> int:
        idx = valid_choices(state)
        if not self._route:
            self._route, self._next = self.plan_route(state) or [state.position_m.copy()], 0
        route = self._route
        reach_m: float = self.reach_m  # type: ignore[attr-defined]
        while self._next < len(route) - 1 and np.linalg.norm(route[self._next] - state.position_m) < reach_m:
            self._next += 1
        d = np.linalg.norm(state.candidates_m[idx] - route[self._next], axis=1)
        return int(idx[int(np.argmin(d))])


@dataclass
class LawnmowerPlanner(RoutePlanner):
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

    def plan_route(self, state: PlannerInput) -> list[np.ndarray]:
        route = boustrophedon(state.grid.extent_m, self.altitude_m, self.spacing_m, margin_m=self.spacing_m / 2)
        pts = [np.array(p) for p in route]
        # start with the lane end nearest the drone, then follow the pattern
        first = int(np.argmin([np.linalg.norm(p[:2] - state.position_m[:2]) for p in pts]))
        return pts[first:] + pts[:first][::-1]


def uncertainty_regions(state: PlannerInput, regions: int, separation_m: float) -> np.ndarray:
    """Centres of the ``regions`` most uncertain places inside the altitude band, at least
    ``separation_m`` apart (greedy non-maximum suppression over grid cells) [m] (K, 3)."""
    grid = state.grid
    x, y = grid.cell_centers()
    lo, hi = state.altitude_band_m
    picks: list[np.ndarray] = []
    cells = []
    for k, z in enumerate(grid.layer_heights_m):
        if lo <= z <= hi:
            u = state.uncertainty[k]
            cells.append(np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z), u.ravel()]))
    if not cells:
        return np.zeros((0, 3))
    pool = np.vstack(cells)
    pool = pool[np.argsort(-pool[:, 3], kind="stable")]
    for row in pool:
        p = row[:3]
        if all(np.linalg.norm(p[:2] - q[:2]) >= separation_m for q in picks):
            picks.append(p)
            if len(picks) == regions:
                break
    return np.asarray(picks)


@dataclass
class UncertaintyTourPlanner(RoutePlanner):
    """One batch refinement trajectory (paper §VI-D): at its first decision it picks the
    ``regions`` most uncertain places of the current belief, orders them nearest-first from
    the drone, and then visits them without replanning (through the PRM's candidates).

    Attributes:
        regions: High-uncertainty places to visit.
        separation_m: Least distance between two of them [m].
        reach_m: A place counts as visited within this distance [m].
    """

    regions: int = 5
    separation_m: float = 40.0
    reach_m: float = 10.0
    name: str = "uncertainty_tour"

    def plan_route(self, state: PlannerInput) -> list[np.ndarray]:
        left = list(uncertainty_regions(state, self.regions, self.separation_m))
        here, tour = state.position_m, []
        while left:  # nearest-neighbour ordering
            here = left.pop(int(np.argmin([np.linalg.norm(p - here) for p in left])))
            tour.append(here)
        return tour


@dataclass
class PhasedPlanner:
    """``first`` for the first ``first_m`` metres of the episode, then ``then``.

    The field-test analogue flies the same initial samples (a seeded ``first`` planner) before
    comparing two refinements of the same length.
    """

    first: Planner
    then: Planner
    first_m: float = 200.0
    name: str = "phased"
    _budget0: float | None = None

    def reset(self, seed: int) -> None:
        self._budget0 = None
        self.first.reset(seed)
        self.then.reset(seed)

    def choose(self, state: PlannerInput) -> int:
        if self._budget0 is None:
            self._budget0 = state.budget_left_m
        flown = self._budget0 - state.budget_left_m
        return (self.first if flown < self.first_m else self.then).choose(state)


def field_test_planner(refinement: str, initial_m: float = 200.0) -> PhasedPlanner:
    """The field-test analogue's planner: ``initial_m`` of random flight (the initial samples),
    then ``refinement`` (``uncertainty_tour`` or ``lawnmower``)."""
    then = UncertaintyTourPlanner() if refinement == "uncertainty_tour" else make_planner(refinement)
    name = "field_tour" if refinement == "uncertainty_tour" else f"field_{refinement}"
    return PhasedPlanner(RandomPlanner(), then, initial_m, name=name)


def _load_builtins() -> None:
    # Importing the modules registers them. Lazy, so that cma and stable-baselines3 load only
    # when used; the learned policy is a plugin of this registry, not a dependency of planning.
    from uram_sim.planning import search  # noqa: F401
    from uram_sim.policy import planner  # noqa: F401


PLANNERS = Registry("planner", _load_builtins)
PLANNERS.register("random")(RandomPlanner)
PLANNERS.register("greedy")(GreedyPlanner)
PLANNERS.register("lawnmower")(LawnmowerPlanner)
PLANNERS.register("uncertainty_tour")(UncertaintyTourPlanner)
PLANNERS.register("field_tour")(lambda **kw: field_test_planner("uncertainty_tour", **kw))
PLANNERS.register("field_lawnmower")(lambda **kw: field_test_planner("lawnmower", **kw))


def register_planner(name: str, weights_arg: str | None = None) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Class decorator (or decorator of a factory) that registers a planner under ``name``;
    ``weights_arg`` names its argument holding a trained weights file (``path`` for the
    policy; see :meth:`~uram_sim.registry.Registry.register`)."""
    return PLANNERS.register(name, weights_arg)


def available_planners() -> list[str]:
    """Names of the registered planners."""
    return PLANNERS.available()


def make_planner(spec: str, **kwargs: Any) -> Planner:
    """A planner by name (``random``, ``greedy``, ``lawnmower``, ``cmaes``, ``mcts``, ``ppo``,
    ``uncertainty_tour``, the field-test pair, or one registered with :func:`register_planner`),
    or ``ppo@path`` for the policy with other weights (``path=path``).

    Raises:
        KeyError: no such name; the message lists the registered ones.
        ValueError: ``name@path`` for a planner without weights.
    """
    return PLANNERS.make(spec, **kwargs)


__all__ = [
    "PLANNERS",
    "GreedyPlanner",
    "LawnmowerPlanner",
    "PlannerInput",
    "RandomPlanner",
    "available_planners",
    "make_planner",
    "register_planner",
    "segment_uncertainty",
]
