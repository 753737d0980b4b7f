"""The transformer actor–critic as a stable-baselines3 policy (usable by plain ``PPO``).

Invalid candidates get a masked logit inside the network, so PPO never samples them and
needs no maskable variant.
"""

from __future__ import annotations

from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.policies import ActorCriticPolicy

from uram_sim.policy.network import CandidateTransformer, PolicyNetConfig


class CandidatePolicy(ActorCriticPolicy):
    """SB3 ``ActorCriticPolicy`` around :class:`CandidateTransformer`.

    Args:
        net_config: Sizes of the network (``PolicyNetConfig`` fields as a dict).
        Other arguments as for ``ActorCriticPolicy``.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Any,
        net_config: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        # tuples may come back from a saved model's settings as lists
        doc = {k: tuple(v) if isinstance(v, list) else v for k, v in (net_config or {}).items()}
        self.net_config = PolicyNetConfig(**doc)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule: Any) -> None:
        channels = self.observation_space["uncertainty"].shape[0]
        self.net = CandidateTransformer(channels, self.net_config)
        self.net.cnn.to(memory_format=torch.channels_last)  # about 2× faster convolutions on CPU
        self.action_dist = CategoricalDistribution(self.action_space.n)
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _run(self, obs: dict[str, torch.Tensor]) -> tuple[CategoricalDistribution, torch.Tensor]:
        maps = obs["uncertainty"].float().contiguous(memory_format=torch.channels_last)
        logits, value = self.net(maps, obs["agent"].float(), obs["candidates"].float())
        return self.action_dist.proba_distribution(action_logits=logits), value

    def forward(self, obs: dict[str, torch.Tensor], deterministic: bool = False):
        dist, value = self._run(obs)
        actions = dist.get_actions(deterministic=deterministic)
        return actions, value[:, None], dist.log_prob(actions)

    def evaluate_actions(self, obs: dict[str, torch.Tensor], actions: torch.Tensor):
        dist, value = self._run(obs)
        return value[:, None], dist.log_prob(actions.flatten()), dist.entropy()

    def get_distribution(self, obs: dict[str, torch.Tensor]) -> CategoricalDistribution:
        return self._run(obs)[0]

    def predict_values(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self._run(obs)[1][:, None]

    def _predict(self, observation: dict[str, torch.Tensor], deterministic: bool = False) -> torch.Tensor:
        return self._run(observation)[0].get_actions(deterministic=deterministic)
