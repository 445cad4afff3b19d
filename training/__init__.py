"""Low-fidelity simulator, subtask environments, PPO training, rollout estimation and the compositional loop."""
