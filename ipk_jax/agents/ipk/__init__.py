"""IPK-MBPO, the paper's method: its equations (equations.py) and the agent (agent.py)."""
