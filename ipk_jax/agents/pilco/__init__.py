"""PILCO (Deisenroth & Rasmussen 2011): GP dynamics (gp.py), moment matching and the policy (equations.py), the learner (agent.py)."""
