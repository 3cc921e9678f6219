"""A linear stand-in for the robot with the simulator's interface (reset / step / step_autoreset,
config.task_length): trainer and evaluation tests compile in seconds instead of minutes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# image motion per unit action, motors 0/2 move l, 1/3 move w (the simulator's prior table)
TABLE = ((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))
RESPONSE = jnp.array([[0.0, 3.0], [-3.0, 0.0], [0.0, 6.0], [-6.0, 0.0]])


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    task_length: int = 12
    view: float = 30.0  # the episode ends where |w| or |l| reaches this
    distance_weight: float = 0.0  # the reward's weight of |h| (the simulator's Mode II: 0.5)
    finish: float = -1.0  # the route is completed (episode ends) where |w| and |l| are within this


@struct.dataclass
class ToyState:
    obs: jax.Array
    t: jax.Array
    key: jax.Array
    distance_weight: jax.Array


class ToyEnv:
    """obs [w, l, h, acc1..4]; the image moves by RESPONSE^T a; reward is the reduction of |w| + |l|;
    the episode ends when the target leaves the view (|w| or |l| >= config.view)."""

    obs_size, action_size = 7, 4

    def __init__(self, config: ToyConfig = ToyConfig()):
        self.config = config

    def reset(self, key):
        wl_key, key = jax.random.split(key)
        wl = jax.random.uniform(wl_key, (2,), minval=-15.0, maxval=15.0)
        h = jax.random.uniform(jax.random.fold_in(wl_key, 1), (1,), minval=-5.0, maxval=5.0)
        return ToyState(
            obs=jnp.concatenate([wl, h, jnp.zeros(4)]),
            t=jnp.int32(0),
            key=key,
            distance_weight=jnp.float32(self.config.distance_weight),
        )

    def step(self, state, action):
        action = jnp.clip(action, -1.0, 1.0)
        wl = state.obs[:2] + action @ RESPONSE
        obs = jnp.concatenate([wl, state.obs[2:3], jnp.clip(state.obs[3:] + 0.1 * action, -1.5, 1.5)])
        reward = jnp.sum(jnp.abs(state.obs[:2]) - jnp.abs(wl)) - state.distance_weight * jnp.abs(state.obs[2])
        lost = jnp.any(jnp.abs(wl) >= self.config.view)
        finished = ~lost & jnp.all(jnp.abs(wl) <= self.config.finish)
        terminated = lost | finished
        t = state.t + 1
        truncated = (t >= self.config.task_length) & ~terminated
        # the toy's target never moves: nothing is centred, nothing moves on (the simulator's info keys)
        no = jnp.zeros((), bool)
        info = {"centred": no, "moved_on": no, "waypoint": jnp.int32(0), "finished": finished, "lost": lost}
        return state.replace(obs=obs, t=t), obs, reward, terminated, truncated, info

    def step_autoreset(self, state, action):
        state, obs, reward, terminated, truncated, info = self.step(state, action)
        fresh = self.reset(state.key).replace(distance_weight=state.distance_weight)
        state = jax.tree.map(lambda new, old: jnp.where(terminated | truncated, new, old), fresh, state)
        return state, state.obs, reward, terminated, truncated, dict(info, final_obs=obs)


def assert_batched_epochs_equal_separate_runs(batched, vepoch, singles, epoch, epochs=2):
    """`epochs` batched epochs from `batched` give, run by run, the metrics of separate epochs from
    `singles`. Returns the last batched state and metrics."""
    for _ in range(epochs):
        batched, bm = vepoch(batched)
        outs = [epoch(s) for s in singles]
        singles = [o[0] for o in outs]
        for i, (_, sm) in enumerate(outs):
            for name, value in sm.items():
                np.testing.assert_allclose(
                    np.asarray(bm[name])[i], np.asarray(value), rtol=2e-3, atol=2e-3, err_msg=name
                )
    return batched, bm


def run_epochs(runner, run, epochs: int, seed: int, resume: bool = False, progress: bool = False):
    """`ipk_jax.experiment.run` of `runner` into the run directory `run` through its `RunSink`, as a
    training run goes (without a command or a prior to record)."""
    from ipk_jax.experiment import Experiment
    from ipk_jax.experiment import run as run_experiment
    from ipk_jax.sink import RunSink

    return run_experiment(Experiment("test", runner, epochs, seed, resume=resume), RunSink(run, progress=progress))
