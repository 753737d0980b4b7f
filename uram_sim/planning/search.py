"""Planners that search ahead on a belief surrogate: CMA-ES (receding horizon) and MCTS (UCT).

The surrogate predicts how much of the summed uncertainty Σ a path would remove without
running the reconstructor: every measurement point ``p`` along the path (every
``spacing_m``) multiplies each cell's uncertainty by ``1 − κ · exp(−‖c − p‖² / 2ℓ²)``, so
cells on and near the path become known and far cells keep their uncertainty.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from uram_sim.city.grid import GridSpec
from uram_sim.planning.planners import PlannerInput, register_planner, valid_choices
from uram_sim.planning.prm import PRMConfig, sample_candidates


@dataclass(frozen=True)
class Surrogate:
    """Uncertainty-reduction surrogate.

    Attributes:
        length_m: ℓ, reach of one measurement [m].
        strength: κ, share of a cell's uncertainty one nearby measurement removes.
        spacing_m: Distance between modelled measurements along a path [m].
    """

    length_m: float = 8.0
    strength: float = 0.8
    spacing_m: float = 4.0

    def apply(self, uncertainty: np.ndarray, grid: GridSpec, path: np.ndarray) -> np.ndarray:
        """The flat uncertainty (layers · H · W, as ``uncertainty`` flattened) after measuring
        along ``path`` ``(K, 3)`` (waypoints, straight between) on ``grid``.

        A measurement reaches the cells within ``3ℓ`` of it along every axis, a box of the
        grid, and its Gaussian is separable in x, y and z, so each one multiplies a box of
        the uncertainty by an outer product: about 15× faster than testing every cell
        (CMA-ES evaluates a few hundred paths per decision).
        """
        u = np.array(uncertainty, dtype=float).reshape(len(grid.layer_heights_m), *grid.shape)
        x, y = grid.cell_centers()
        xs, ys = x[0], y[:, 0]
        zs = np.asarray(grid.layer_heights_m, dtype=float)
        reach, two_l2 = 3 * self.length_m, 2 * self.length_m**2
        for px, py, pz in _densify(path, self.spacing_m):
            layers = np.flatnonzero(np.abs(zs - pz) < reach)
            cols = np.flatnonzero(np.abs(xs - px) < reach)
            rows = np.flatnonzero(np.abs(ys - py) < reach)
            if not (len(layers) and len(cols) and len(rows)):
                continue
            r, c = slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)
            gz = np.exp(-((zs[layers] - pz) ** 2) / two_l2)
            gy = np.exp(-((ys[r] - py) ** 2) / two_l2)
            gx = np.exp(-((xs[c] - px) ** 2) / two_l2)
            u[layers, r, c] *= 1 - self.strength * (gz[:, None, None] * gy[None, :, None] * gx[None, None, :])
        return u.reshape(-1)


def _densify(path: np.ndarray, spacing: float) -> np.ndarray:
    pts = [path[0]]
    for a, b in itertools.pairwise(path):
        n = max(1, math.ceil(np.linalg.norm(b - a) / spacing))
        pts.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.asarray(pts)


def _path_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


@register_planner("cmaes")
@dataclass
class CMAESPlanner:
    """CMA-ES over a short horizon of waypoints on the current belief, receding horizon.

    The search variable is ``horizon`` displacements of at most ``radius_m`` each; the
    objective is the surrogate's reduction of Σ per the path flown, with paths cut at the
    remaining budget and penalised outside the altitude band and the scene. The first
    optimised waypoint is matched to the nearest valid candidate (the PRM's candidates
    are the only ones known to be safe).

    Attributes:
        horizon: Waypoints per plan.
        radius_m: Largest step of one waypoint [m].
        iterations: CMA-ES generations per decision.
        popsize: Population size.
        altitude_band_m: Allowed altitudes [m].
        surrogate: The belief surrogate.
        seed: Seed of CMA-ES.
    """

    horizon: int = 3
    radius_m: float = 50.0
    iterations: int = 20
    popsize: int = 12
    altitude_band_m: tuple[float, float] = (10.0, 40.0)
    surrogate: Surrogate = field(default_factory=Surrogate)
    seed: int = 0
    name: str = "cmaes"

    def reset(self, seed: int) -> None:
        self.seed = seed

    def choose(self, state: PlannerInput) -> int:
        import cma

        idx = valid_choices(state)
        u0 = state.uncertainty.reshape(-1)
        total = u0.sum()
        x0, y0, x1, y1 = state.grid.extent_m
        lo, hi = self.altitude_band_m

        def path_of(v: np.ndarray) -> np.ndarray:
            steps = np.tanh(v.reshape(self.horizon, 3)) * self.radius_m
            path = np.vstack([state.position_m, state.position_m + np.cumsum(steps, axis=0)])
            return _cut_path(path, state.budget_left_m)

        def cost(v: np.ndarray) -> float:
            path = path_of(np.asarray(v))
            out = (np.clip(path[:, 0], x0, x1) - path[:, 0]) ** 2 + (np.clip(path[:, 1], y0, y1) - path[:, 1]) ** 2
            out += (np.clip(path[:, 2], lo, hi) - path[:, 2]) ** 2
            gain = (total - self.surrogate.apply(u0, state.grid, path).sum()) / max(total, 1e-12)
            return float(-gain / max(_path_length(path), 1.0) * 100 + 1e-3 * out.sum())

        es = cma.CMAEvolutionStrategy(
            np.zeros(3 * self.horizon),
            0.5,
            {"popsize": self.popsize, "seed": self.seed + 1, "verbose": -9, "maxiter": self.iterations},
        )
        es.optimize(cost)
        first = path_of(es.result.xbest)[1]
        d = np.linalg.norm(state.candidates_m[idx] - first, axis=1)
        return int(idx[int(np.argmin(d))])


def _cut_path(path: np.ndarray, budget: float) -> np.ndarray:
    out, left = [path[0]], budget
    for a, b in itertools.pairwise(path):
        seg = float(np.linalg.norm(b - a))
        if seg >= left:
            out.append(a + (b - a) * (left / max(seg, 1e-12)))
            break
        out.append(b)
        left -= seg
    return np.asarray(out)


@dataclass
class _Node:
    position: np.ndarray
    uncertainty: np.ndarray
    budget: float
    children: list[tuple[np.ndarray, _Node | None]] = field(default_factory=list)
    visits: int = 0
    value: float = 0.0
    edge_reward: float = 0.0  # surrogate reduction of Σ on the edge into this node


@register_planner("mcts")
@dataclass
class MCTSPlanner:
    """UCT over the candidate graph with belief-surrogate rollouts.

    The root's children are the step's valid candidates; deeper nodes get candidates from
    the same PRM on the current occupancy (what is known now; nothing new is observed in
    the search). A node's reward is the surrogate's relative reduction of Σ on the edge
    leading to it; rollouts pick random candidates to ``depth``.

    Attributes:
        iterations: Simulations per decision.
        depth: Tree plus rollout depth [edges].
        exploration: UCT constant.
        candidates: Candidates per expanded node.
        surrogate: The belief surrogate.
    """

    iterations: int = 60
    depth: int = 3
    exploration: float = 0.5
    candidates: int = 6
    surrogate: Surrogate = field(default_factory=Surrogate)
    seed: int = 0
    name: str = "mcts"
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def choose(self, state: PlannerInput) -> int:
        idx = valid_choices(state)
        if len(idx) == 1 or state.occupancy is None:
            return int(idx[0]) if len(idx) == 1 else int(self.rng.choice(idx))
        u0 = state.uncertainty.reshape(-1)
        total0 = max(float(u0.sum()), 1e-12)
        root = _Node(state.position_m, u0, state.budget_left_m, [(state.candidates_m[i], None) for i in idx])
        prm = PRMConfig(candidates=self.candidates, radius_m=state.prm_radius_m, altitude_band_m=state.altitude_band_m)

        def edge(node: _Node, target: np.ndarray) -> tuple[_Node, float]:
            path = _cut_path(np.vstack([node.position, target]), node.budget)
            u = self.surrogate.apply(node.uncertainty, state.grid, path)
            child = _Node(path[-1], u, node.budget - _path_length(path))
            return child, float(node.uncertainty.sum() - u.sum()) / total0

        for _ in range(self.iterations):
            node, trail, ret = root, [], 0.0
            for _ in range(self.depth):
                if node.budget <= 1e-6 or not node.children:
                    break
                unvisited = [k for k, (_, c) in enumerate(node.children) if c is None]
                if unvisited:
                    k = int(self.rng.choice(unvisited))
                    child, r = edge(node, node.children[k][0])
                    cands = sample_candidates(child.position, state.occupancy, state.grid.extent_m, prm, self.rng)
                    child.children = [(p, None) for p in cands.points_m[cands.valid]]
                    node.children[k] = (node.children[k][0], child)
                    child.edge_reward = r
                else:
                    log_n = math.log(node.visits + 1)

                    def ucb(c: _Node, log_n: float = log_n) -> float:
                        return c.value / c.visits + self.exploration * math.sqrt(log_n / c.visits)

                    k = max(range(len(node.children)), key=lambda j: ucb(node.children[j][1]))  # type: ignore[arg-type]
                    child = node.children[k][1]
                    r = child.edge_reward  # type: ignore[union-attr]
                trail.append(child)
                ret += r
                node = child
            for n in [root, *trail]:
                n.visits += 1
            # returns are credited to each node from its own edge on
            acc = ret
            for n in trail:
                n.value += acc
                acc -= n.edge_reward
        best = max(
            range(len(root.children)),
            key=lambda j: root.children[j][1].visits if root.children[j][1] is not None else -1,
        )
        return int(idx[best])
