"""SAC (Haarnoja et al. 2018): its equations (equations.py) and the agent built on them (agent.py)."""
