"""The learned planner: the transformer actor–critic and its PPO training."""
