"""Flying one episode with a planner: the loop that every evaluation shares (the policy's
held-out evaluation, the closed-loop benchmark, episode rendering and the demo)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from uram_sim.envs.radio_mapping import RadioMappingEnv
from uram_sim.planning.planners import Planner
from uram_sim.sim.flight import Trajectory


@dataclass
class StepRecord:
    """One decision step as it happened (kept when ``keep_history`` is set).

    Attributes:
        step: Decision step, from 1.
        position_m: Where the drone was when it chose [m] (3,).
        candidates_m: The offered candidates [m] (m, 3); ``valid`` which could be chosen.
        chosen: Index of the chosen candidate.
        trajectory: The path flown in this step (cut at the remaining budget).
        sample_position_m: Scanner sample positions of this step [m] (N, 3).
        sample_gain_db: Their reported path gain [dB] (N,).
        reward: The environment's reward.
        rmse: RMSE of the belief mean after the step (normalised); ``sigma`` Σ after it.
        budget_left_m: Remaining budget after the step [m].
        mean: Belief mean after the step (layers, H, W); ``uncertainty`` its U.
    """

    step: int
    position_m: np.ndarray
    candidates_m: np.ndarray
    valid: np.ndarray
    chosen: int
    trajectory: Trajectory
    sample_position_m: np.ndarray
    sample_gain_db: np.ndarray
    reward: float
    rmse: float
    sigma: float
    budget_left_m: float
    mean: np.ndarray
    uncertainty: np.ndarray


@dataclass
class EpisodeResult:
    """The outcome of one episode.

    Attributes:
        episode: Closed-loop episode id of the manifest (``None`` for a drawn episode).
        scene: Scene id; ``tx`` the transmitter index in its shard.
        seed: The episode seed.
        planner: Planner name; ``reconstructor`` reconstructor name.
        budget_km: Travel budget [km]; ``flight_mode`` how segments were flown.
        rmse: Final RMSE over valid cells of all layers (normalised); ``rmse_db`` in dB.
        sigma: Final Σ (summed uncertainty over valid cells); ``sigma0`` Σ before the first step.
        distance_m: Flown distance [m]; ``steps`` decision steps.
        crashed: The drone hit a building; ``stuck``: no candidate was valid before the budget ran out.
        wall_s: Wall time of the episode [s].
        looks_again: Depth frames taken because the candidates had run out (see the env).
        ways_back: Steps whose one candidate was the point the drone came from (see the env).
        rmse_per_step: RMSE after each decision step, from step 0 (before flying).
        sigma_per_step: Σ after each decision step, from step 0.
        distance_per_step_m: Flown distance after each decision step, from step 0 [m].
        history: Per-step records (empty unless ``keep_history``).
        start_m: Start position [m]; ``start_mean`` and ``start_uncertainty`` the belief before the
            first step (kept with the history).
    """

    episode: str | None
    scene: str
    tx: int
    seed: int
    planner: str
    reconstructor: str
    budget_km: float
    flight_mode: str
    rmse: float
    rmse_db: float
    sigma: float
    sigma0: float
    distance_m: float
    steps: int
    crashed: bool
    stuck: bool
    wall_s: float
    looks_again: int = 0
    ways_back: int = 0
    rmse_per_step: list[float] = field(default_factory=list)
    sigma_per_step: list[float] = field(default_factory=list)
    distance_per_step_m: list[float] = field(default_factory=list)
    history: list[StepRecord] = field(default_factory=list)
    start_m: list[float] = field(default_factory=list)
    start_mean: np.ndarray | None = None
    start_uncertainty: np.ndarray | None = None

    def row(self) -> dict[str, Any]:
        """The result as a JSON-ready dict, without the history."""
        return {k: v for k, v in asdict(self).items() if k not in ("history", "start_mean", "start_uncertainty")}


def run_episode(
    env: RadioMappingEnv,
    planner: Planner,
    *,
    seed: int,
    episode: str | None = None,
    keep_history: bool = False,
) -> EpisodeResult:
    """Fly one episode: reset, then let ``planner`` choose until the episode ends.

    Args:
        env: The environment (its config fixes budget, flight mode and reconstructor).
        planner: Chooses a candidate from ``env.planner_input()`` at every step.
        seed: Seed of the episode (and of the planner).
        episode: A closed-loop episode id of the manifest to replay; ``None`` draws one from the seed.
        keep_history: Keep a :class:`StepRecord` per step (for rendering).
    """
    t0 = time.perf_counter()
    _, info = env.reset(seed=seed, options={"episode": episode} if episode is not None else None)
    planner.reset(seed)
    sigma0 = info["sigma"]
    rmse, sigma, dist = [info["rmse"]], [info["sigma"]], [0.0]
    history: list[StepRecord] = []
    start_m = [float(v) for v in env.position_m]
    start_belief = (env.belief.mean.copy(), env.belief.uncertainty.copy()) if keep_history else (None, None)
    done = stuck = not env.action_masks().any()
    while not done:
        state = env.planner_input()
        action = planner.choose(state)
        _, reward, term, trunc, info = env.step(action)
        if info.get("invalid_action"):
            raise RuntimeError(f"planner {planner.name!r} chose invalid candidate {action}")
        rmse.append(info["rmse"])
        sigma.append(info["sigma"])
        dist.append(info["distance_m"])
        stuck = bool(info.get("stuck", False))
        if keep_history:
            samples = env.samples[-1]
            record = StepRecord(
                step=info["steps"],
                position_m=state.position_m.copy(),
                candidates_m=state.candidates_m.copy(),
                valid=state.valid.copy(),
                chosen=int(action),
                trajectory=env.last_trajectory,
                sample_position_m=samples.position_m.copy(),
                sample_gain_db=samples.gain_db.copy(),
                reward=float(reward),
                rmse=info["rmse"],
                sigma=info["sigma"],
                budget_left_m=info["budget_left_m"],
                mean=env.belief.mean.copy(),
                uncertainty=env.belief.uncertainty.copy(),
            )
            history.append(record)
        done = term or trunc
    cfg = env.config
    return EpisodeResult(
        episode=episode,
        scene=info["scene"],
        tx=int(env.tx),
        seed=seed,
        planner=planner.name,
        reconstructor=cfg.reconstructor,
        budget_km=cfg.budget_km,
        flight_mode=cfg.flight_mode,
        rmse=info["rmse"],
        rmse_db=info["rmse_db"],
        sigma=info["sigma"],
        sigma0=sigma0,
        distance_m=info["distance_m"],
        steps=info["steps"],
        crashed=bool(info["crashed"]),
        stuck=stuck,
        wall_s=time.perf_counter() - t0,
        looks_again=int(info["looks_again"]),
        ways_back=int(info["ways_back"]),
        rmse_per_step=rmse,
        sigma_per_step=sigma,
        distance_per_step_m=dist,
        history=history,
        start_m=start_m,
        start_mean=start_belief[0],
        start_uncertainty=start_belief[1],
    )
