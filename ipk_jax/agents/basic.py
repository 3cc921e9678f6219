"""The basic controller as an algorithm of the trainer: it acts by the prior's rule and learns
nothing, so it runs through the same jitted, vmapped loop as the learners (same budget, same logs)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ipk_jax.agents.base import Knobs
from ipk_jax.priors.basic import basic_action


@dataclasses.dataclass(frozen=True)
class BasicAlgo:
    table: tuple  # the calibrated 4x2 prior, as nested tuples
    obs_size: int
    action_size: int

    def init(self, key: jax.Array, knobs: Knobs | None = None):
        return {"table": jnp.asarray(np.asarray(self.table, np.float32))}

    def knobs(self) -> Knobs:
        return Knobs()

    def act(self, state, obs, key, env_steps):
        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(basic_action, in_axes=(None, 0, 0))(state["table"], obs, keys), {}

    def eval_act(self, state, obs, key):
        return self.act(state, obs, key, 0)[0]

    def observe(self, state, transition, key, env_steps):
        return state, {"updated": jnp.float32(0.0)}
