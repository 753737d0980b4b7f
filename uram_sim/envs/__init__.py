"""The gymnasium face of uram-sim: ``gymnasium.make("uram_sim/RadioMapping-v0")``."""

import gymnasium as gym

from uram_sim.envs.radio_mapping import RadioMappingConfig, RadioMappingEnv

if "uram_sim/RadioMapping-v0" not in gym.registry:
    gym.register(id="uram_sim/RadioMapping-v0", entry_point="uram_sim.envs.radio_mapping:RadioMappingEnv")

__all__ = ["RadioMappingConfig", "RadioMappingEnv"]
