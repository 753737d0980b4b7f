"""The trained PPO policy as a planner, so the closed-loop benchmark, rendering and the demo
fly it through the same :class:`~uram_sim.planning.planners.Planner` interface as the
non-learned baselines."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uram_sim.fileio import load_saved
from uram_sim.planning.planners import PlannerInput, register_planner, valid_choices

DEFAULT_POLICY = Path(__file__).resolve().parents[2] / "agents" / "ppo_transformer" / "model.zip"


def load_policy(path: str | Path) -> Any:
    """A stable-baselines3 PPO model written by ``uram-sim train policy`` (CPU)."""
    from stable_baselines3 import PPO

    # the saved model names this class only by pickle; importing it here, not leaving it to
    # the unpickler, puts the network's code in the planner's code digest (a change to the
    # network's forward pass must stale the closed-loop rows it flew)
    from uram_sim.policy.sb3_policy import CandidatePolicy

    return load_saved(
        path,
        lambda p: PPO.load(p, device="cpu", custom_objects={"policy_class": CandidatePolicy}),
        what="trained policy",
        fix="train one with `uram-sim train policy` (it writes agents/ppo_transformer/model.zip)",
    )


@register_planner("ppo", weights_arg="path")
@dataclass
class PolicyPlanner:
    """The transformer PPO policy (paper §IV) reading the environment's observation.

    Attributes:
        path: A ``model.zip`` (or ``checkpoint.zip``) from ``uram-sim train policy``.
        deterministic: Take the most likely candidate (evaluation) rather than sample one.
        model: An already loaded PPO model (then ``path`` is not read), e.g. during training.
    """

    path: str | Path = DEFAULT_POLICY
    deterministic: bool = True
    model: Any = field(default=None, repr=False)
    name: str = "ppo"

    def __post_init__(self) -> None:
        if self.model is None:
            self.model = load_policy(self.path)

    def reset(self, seed: int) -> None:
        pass

    def choose(self, state: PlannerInput) -> int:
        valid = valid_choices(state)
        if state.observation is None:
            raise ValueError("the policy needs the environment's observation; pass RadioMappingEnv.planner_input()")
        action, _ = self.model.predict(state.observation, deterministic=self.deterministic)
        a = int(np.asarray(action).reshape(-1)[0])
        if a not in valid:  # the network masks invalid logits, so this is a bug, not a choice
            raise RuntimeError(f"the policy chose invalid candidate {a}; valid ones: {valid.tolist()}")
        return a
