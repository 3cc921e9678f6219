"""Running a policy on the simulated robot, episode by episode, from the host.

Used by the basic controller's main job and by evaluation; training loops run inside jit instead.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ipk_jax.envs import ContinuumEnv, EnvState

Policy = Callable[[jax.Array, jax.Array], jax.Array]  # (obs, key) -> action


@dataclasses.dataclass
class EpisodeStats:
    episode: int
    episode_return: float
    task_length: int
    waypoints: int
    outcome: str  # "truncated", "lost", "finished", "nonfinite" or "stopped" (max_steps)


class EnvRunner:
    """Runs episodes on the host with the env's shared jitted step and a jitted policy
    (kept apart so that the expensive env step compiles once for every host loop)."""

    def __init__(self, env: ContinuumEnv, policy: Policy, jit: bool = True):
        self.env = env
        # jit=False: `policy` is jitted already with its parameters as arguments (closing over
        # them here would bake a trained agent's buffers into the program as constants).
        self.policy = jax.jit(policy) if jit else policy

    def episode(self, key: jax.Array, index: int = 0, on_step: Callable[[], None] | None = None,
                watch: Callable[[EnvState, float], None] | None = None, max_steps: int | None = None) -> EpisodeStats:
        """One episode; `watch(state, reward)` sees every step's new state, `max_steps` cuts the
        episode short (outcome "stopped")."""
        reset_key, key = jax.random.split(key)
        state = self.env.jit_reset(reset_key)
        total, steps = 0.0, 0
        while True:
            key, sub = jax.random.split(key)
            action = self.policy(state.obs, sub)
            state, _, reward, terminated, truncated, info = self.env.jit_step(state, action)
            total += float(reward)
            steps += 1
            if on_step is not None:
                on_step()
            if watch is not None:
                watch(state, float(reward))
            if bool(terminated) or bool(truncated) or steps == max_steps:
                break
        if steps == max_steps and not (bool(terminated) or bool(truncated)):
            outcome = "stopped"
        elif bool(info["nonfinite"]):
            outcome = "nonfinite"
        elif bool(info["finished"]):
            outcome = "finished"
        elif bool(info["lost"]):
            outcome = "lost"
        else:
            outcome = "truncated"
        return EpisodeStats(index, total, steps, int(state.waypoint), outcome)


def calibration_fns(env: ContinuumEnv, key: jax.Array):
    """Host callables `reset() -> obs` and `step(action) -> obs` for calibrating the prior on the
    simulator. The target is held at the route's start (under the resting tip) instead of moving on
    when centred, so the image moves only because the robot does."""
    hold_target = jax.jit(lambda state: env.set_waypoint(state, 0))
    holder = {}

    def do_reset():
        holder["state"] = env.jit_reset(key)
        return np.asarray(holder["state"].obs)

    def do_step(action):
        state, *_ = env.jit_step(holder["state"], jnp.asarray(action, jnp.float32))
        holder["state"] = hold_target(state)
        return np.asarray(holder["state"].obs)

    return do_reset, do_step
