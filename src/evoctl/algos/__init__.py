"""Learning algorithms: PPO (high level) and its building blocks."""
