"""Training on the simulated robot, end to end in JAX.

One epoch is a `lax.scan` over env steps: act in a batch of MJX envs, store the transitions and
learn (the algorithm's `observe`, e.g. G SAC updates). `init(key)` and `epoch(state)` are pure, so
`jax.vmap` runs several seeds or hyperparameters at once; the host loops over epochs for logging,
evaluation and checkpoints.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ipk_jax.envs import ContinuumEnv, EnvState


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Length and shape of a training run."""

    epochs: int = 10
    """Training epochs."""
    steps_per_epoch: int = 1000
    """Env steps per epoch, over all parallel envs."""
    num_envs: int = 1
    """Parallel simulated robots (steps_per_epoch must be a multiple)."""
    eval_episodes: int = 4
    """Deterministic evaluation episodes after each epoch (0: none)."""

    def __post_init__(self):
        for name in ("epochs", "steps_per_epoch", "num_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_episodes < 0:
            raise ValueError(f"train.eval_episodes must be >= 0, got {self.eval_episodes}")
        if self.steps_per_epoch % self.num_envs:
            raise ValueError(
                f"train.steps_per_epoch={self.steps_per_epoch} must be a multiple of train.num_envs={self.num_envs}"
            )


@struct.dataclass
class TrainState:
    agent: Any
    env_state: EnvState  # batched over num_envs
    key: jax.Array
    env_steps: jax.Array  # int32, all envs together
    epoch: jax.Array  # int32, epochs completed
    episode_return: jax.Array  # (num_envs,) return of the running episodes
    episode_length: jax.Array  # (num_envs,) int32


@dataclasses.dataclass(frozen=True)
class Trainer:
    env: ContinuumEnv
    algo: Any
    config: TrainConfig

    def init(self, key: jax.Array, hparams: Any = None) -> TrainState:
        """A fresh run. `hparams` are the algorithm's traced hyperparameters (e.g. IPK's D0 and
        ζ), which a sweep vmaps over; None takes the config's values."""
        agent_key, env_key, key = jax.random.split(key, 3)
        n = self.config.num_envs
        agent = self.algo.init(agent_key) if hparams is None else self.algo.init(agent_key, hparams)
        return TrainState(
            agent=agent,
            env_state=jax.vmap(self.env.reset)(jax.random.split(env_key, n)),
            key=key,
            env_steps=jnp.int32(0),
            epoch=jnp.int32(0),
            episode_return=jnp.zeros(n),
            episode_length=jnp.zeros(n, jnp.int32),
        )

    def _env_step(self, ts: TrainState, _):
        key, act_key, learn_key = jax.random.split(ts.key, 3)
        obs = ts.env_state.obs
        action, extras = self.algo.act(ts.agent, obs, act_key, ts.env_steps)
        env_state, _, reward, terminated, truncated, info = jax.vmap(self.env.step_autoreset)(ts.env_state, action)
        transition = {
            "obs": obs,
            "action": action,
            "reward": reward,
            "next_obs": info["final_obs"],
            "done": terminated.astype(jnp.float32),
            "moved_on": info["centred"].astype(jnp.float32),  # the target jumped to its next waypoint
            "extras": extras,
        }
        env_steps = ts.env_steps + self.config.num_envs
        agent, metrics = self.algo.observe(ts.agent, transition, learn_key, env_steps)
        done = terminated | truncated
        episode_return = ts.episode_return + reward
        episode_length = ts.episode_length + 1
        out = {
            "done": done,
            "return": jnp.where(done, episode_return, 0.0),
            "length": jnp.where(done, episode_length, 0),
            "reward": reward,
            "waypoints": jnp.where(done, info["waypoint"], 0),
            "agent": metrics,
        }
        ts = ts.replace(
            agent=agent,
            env_state=env_state,
            key=key,
            env_steps=env_steps,
            episode_return=jnp.where(done, 0.0, episode_return),
            episode_length=jnp.where(done, 0, episode_length),
        )
        return ts, out

    def epoch(self, ts: TrainState) -> tuple[TrainState, dict]:
        """One epoch of `steps_per_epoch` env steps; returns the new state and epoch metrics."""
        length = self.config.steps_per_epoch // self.config.num_envs
        ts, out = jax.lax.scan(self._env_step, ts, None, length=length)
        episodes = jnp.sum(out["done"])
        safe = jnp.maximum(episodes, 1)
        nan = jnp.float32(jnp.nan)
        metrics = {
            "epoch": ts.epoch + 1,
            "env_steps": ts.env_steps,
            "episodes": episodes,
            "train_return": jnp.where(episodes > 0, jnp.sum(out["return"]) / safe, nan),
            "train_task_length": jnp.where(episodes > 0, jnp.sum(out["length"]) / safe, nan),
            "train_waypoints": jnp.where(episodes > 0, jnp.sum(out["waypoints"]) / safe, nan),
            "mean_reward": jnp.mean(out["reward"]),
        }
        agent = out["agent"]
        updated = agent.pop("updated")
        n_updated = jnp.sum(updated)
        metrics["update_steps"] = n_updated
        for name, values in agent.items():
            metrics[name] = jnp.where(n_updated > 0, jnp.sum(values * updated) / jnp.maximum(n_updated, 1), nan)
        if hasattr(self.algo, "summary"):  # state-like figures (model loss, elites, ...)
            metrics.update(self.algo.summary(ts.agent))
        return ts.replace(epoch=ts.epoch + 1), metrics

    def batched_epoch(self, ts: TrainState) -> tuple[TrainState, dict]:
        """`epoch` over a leading batch of runs (seeds, sweep points) that step in lockstep.

        A plain `jax.vmap(epoch)` batches the step counter too, and under `vmap` a `lax.cond` on a
        batched predicate becomes a select that runs both branches: model training, rollouts and
        the accuracy estimate would then run at every env step of every run. All runs of a batch
        share `env_steps` and `epoch` (same schedule), so they are passed unbatched; conditions on
        the step count stay real branches. Results equal a plain vmap's.
        """
        def one(run: TrainState, env_steps, epoch):
            return self.epoch(run.replace(env_steps=env_steps, epoch=epoch))

        return jax.vmap(one, in_axes=(0, None, None))(ts, ts.env_steps[0], ts.epoch[0])

    def evaluate(self, ts: TrainState, key: jax.Array) -> dict:
        """Deterministic policy on `eval_episodes` fresh envs, one full episode each."""
        n = self.config.eval_episodes
        states = jax.vmap(self.env.reset)(jax.random.split(key, n))

        def body(carry, _):
            states, alive, ret, length, waypoints = carry
            action = self.algo.eval_act(ts.agent, states.obs)
            states, _, reward, terminated, truncated, info = jax.vmap(self.env.step)(states, action)
            ret = ret + jnp.where(alive, reward, 0.0)
            length = length + alive
            waypoints = jnp.where(alive, info["waypoint"], waypoints)
            alive = alive & ~(terminated | truncated)
            return (states, alive, ret, length, waypoints), None

        init = (states, jnp.ones(n, bool), jnp.zeros(n), jnp.zeros(n, jnp.int32), jnp.zeros(n, jnp.int32))
        (_, _, ret, length, waypoints), _ = jax.lax.scan(body, init, None, length=self.env.config.task_length)
        return {
            "eval_return": jnp.mean(ret),
            "eval_return_std": jnp.std(ret),
            "eval_task_length": jnp.mean(length),
            "eval_waypoints": jnp.mean(waypoints),
        }
