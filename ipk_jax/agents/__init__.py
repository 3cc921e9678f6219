"""RL agents (pure functions over explicit state): networks and SAC."""
