"""The host loop: any algorithm on an environment stepped in Python (gymnasium now, the real
robot later), with the same jitted act and observe functions as the simulator trainer."""
from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class HostState:
    agent: Any
    key: jax.Array
    env_steps: jax.Array  # int32
    epoch: jax.Array  # int32


def make_gym_env(env_id: str, seed: int) -> gymnasium.Env:
    """A gymnasium env with a flat Box observation and a Box action space (checked up front)."""
    try:
        env = gymnasium.make(env_id)
    except gymnasium.error.Error as err:
        raise ValueError(f"--env {env_id!r}: not a registered gymnasium id ({err})") from None
    for name, space in (("observation", env.observation_space), ("action", env.action_space)):
        if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"--env {env_id!r}: the {name} space must be a 1-D Box, got {space}")
    if not np.all(np.isfinite(env.action_space.low)) or not np.all(np.isfinite(env.action_space.high)):
        raise ValueError(f"--env {env_id!r}: the action space must be bounded")
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def to_env_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Algorithms act in [-1, 1]; an env's Box may have other bounds."""
    return low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (high - low)


def init_state(algo: Any, key: jax.Array) -> HostState:
    """A fresh host-loop state (what a gym run's checkpoints hold)."""
    agent_key, key = jax.random.split(key)
    return HostState(agent=algo.init(agent_key), key=key, env_steps=jnp.int32(0), epoch=jnp.int32(0))


@dataclasses.dataclass
class HostTrainer:
    """Epochs of `steps_per_epoch` env steps; each step calls the jitted act and observe."""

    env: gymnasium.Env
    algo: Any
    steps_per_epoch: int
    eval_episodes: int
    seed: int

    def __post_init__(self):
        self._act = jax.jit(self.algo.act)
        self._observe = jax.jit(self.algo.observe)
        self._eval_act = jax.jit(self.algo.eval_act)
        self._low = self.env.action_space.low.astype(np.float32)
        self._high = self.env.action_space.high.astype(np.float32)
        self._obs = None

    def to_env_action(self, action: np.ndarray) -> np.ndarray:
        return to_env_action(action, self._low, self._high)

    def init(self, key: jax.Array) -> HostState:
        return init_state(self.algo, key)

    def epoch(self, state: HostState) -> tuple[HostState, dict]:
        agent, key, env_steps = state.agent, state.key, int(state.env_steps)
        if self._obs is None:  # a fresh (or resumed) run starts a new episode
            self._obs, _ = self.env.reset(seed=self.seed + int(state.epoch))
            self._ep_return, self._ep_length = 0.0, 0
        returns, lengths, updates = [], [], []
        for _ in range(self.steps_per_epoch):
            key, act_key, learn_key = jax.random.split(key, 3)
            obs = jnp.asarray(self._obs, jnp.float32)[None]
            action, extras = self._act(agent, obs, act_key, env_steps)
            action = np.asarray(action)[0]
            next_obs, reward, terminated, truncated, _ = self.env.step(self.to_env_action(action))
            env_steps += 1
            transition = {
                "obs": obs,
                "action": jnp.asarray(action)[None],
                "reward": jnp.asarray([reward], jnp.float32),
                "next_obs": jnp.asarray(next_obs, jnp.float32)[None],
                "done": jnp.asarray([float(terminated)], jnp.float32),
                "extras": extras,
            }
            agent, metrics = self._observe(agent, transition, learn_key, env_steps)
            updates.append(metrics)
            self._ep_return += float(reward)
            self._ep_length += 1
            self._obs = next_obs
            if terminated or truncated:
                returns.append(self._ep_return)
                lengths.append(self._ep_length)
                self._obs, _ = self.env.reset()
                self._ep_return, self._ep_length = 0.0, 0
        state = HostState(agent=agent, key=key, env_steps=jnp.int32(env_steps), epoch=state.epoch + 1)
        metrics = {
            "epoch": int(state.epoch),
            "env_steps": env_steps,
            "episodes": len(returns),
            "train_return": float(np.mean(returns)) if returns else float("nan"),
            "train_task_length": float(np.mean(lengths)) if lengths else float("nan"),
        }
        stacked = jax.device_get(jax.tree.map(lambda *xs: np.stack(xs), *updates))
        updated = stacked.pop("updated")
        metrics["update_steps"] = float(updated.sum())
        for name, values in stacked.items():
            metrics[name] = float((values * updated).sum() / updated.sum()) if updated.sum() else float("nan")
        if hasattr(self.algo, "summary"):
            metrics.update(jax.device_get(self.algo.summary(agent)))
        return state, metrics

    def evaluate(self, state: HostState, key: jax.Array) -> dict:
        """Deterministic episodes on a separate copy of the env."""
        env = gymnasium.make(self.env.spec.id)
        seed = int(jax.random.randint(key, (), 0, 2**30))
        returns, lengths = [], []
        for i in range(self.eval_episodes):
            obs, _ = env.reset(seed=seed + i)
            total, steps, done = 0.0, 0, False
            episode_key = jax.random.fold_in(key, i)
            while not done:
                step_key = jax.random.fold_in(episode_key, steps)
                action = np.asarray(self._eval_act(state.agent, jnp.asarray(obs, jnp.float32)[None], step_key))[0]
                obs, reward, terminated, truncated, _ = env.step(self.to_env_action(action))
                total += float(reward)
                steps += 1
                done = terminated or truncated
            returns.append(total)
            lengths.append(steps)
        env.close()
        return {"eval_return": float(np.mean(returns)), "eval_return_std": float(np.std(returns)),
                "eval_task_length": float(np.mean(lengths))}
