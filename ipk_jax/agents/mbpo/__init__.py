"""MBPO (Janner et al. 2019): model rollouts (model_rollout.py) and the agent (agent.py)."""
