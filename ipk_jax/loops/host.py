"""Envs stepped from Python: the host trainer (any algorithm on a gymnasium env, with the same
jitted act and observe functions as the simulator trainer), the one episode loop (`run_episode`:
gymnasium episodes, episodes of a fixed policy on the simulator such as the basic controller's
runs, PILCO's episodes), and the prior's calibration on the simulator."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ipk_jax.agents.base import Transition, learner_metrics, stack
from ipk_jax.envs import ContinuumEnv, EnvState
from ipk_jax.stops import stop_point


@struct.dataclass
class HostState:
    agent: Any
    key: jax.Array
    env_steps: jax.Array  # int32
    epoch: jax.Array  # int32


def register_own_ids(env_id: str) -> None:
    """Register the package's own gymnasium ids (ipk_jax/...) before `env_id` is made: gymnasium
    only knows them once ipk_jax.envs.gym_env is imported."""
    if env_id.split("/", 1)[0] == "ipk_jax":
        import ipk_jax.envs.gym_env  # noqa: F401  (registers the ids)


def make_gym_env(env_id: str, seed: int) -> gymnasium.Env:
    """A gymnasium env with a flat Box observation and a Box action space (checked up front)."""
    register_own_ids(env_id)
    try:
        env = gymnasium.make(env_id)
    except gymnasium.error.Error as err:
        raise ValueError(f"--env {env_id!r}: not a registered gymnasium id ({err})") from None
    except (ImportError, AttributeError) as err:  # a registered id whose module or entry point is missing
        raise ValueError(f"--env {env_id!r}: cannot be made ({type(err).__name__}: {err})") from None
    for name, space in (("observation", env.observation_space), ("action", env.action_space)):
        if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"--env {env_id!r}: the {name} space must be a 1-D Box, got {space}")
    if not np.all(np.isfinite(env.action_space.low)) or not np.all(np.isfinite(env.action_space.high)):
        raise ValueError(f"--env {env_id!r}: the action space must be bounded")
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def seed_of(key: jax.Array) -> int:
    """A gymnasium / numpy seed drawn from a JAX key."""
    return int(jax.random.randint(key, (), 0, 2**31 - 1))


def to_env_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """An algorithm's action in [-1, 1] mapped onto a Box with bounds `low`, `high`."""
    return low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (high - low)


def init_state(algo: Any, key: jax.Array) -> HostState:
    """A fresh host-loop state (what a gym run's checkpoints hold)."""
    agent_key, key = jax.random.split(key)
    return HostState(agent=algo.init(agent_key), key=key, env_steps=jnp.int32(0), epoch=jnp.int32(0))


class JittedAlgo:
    """An algorithm's act, observe and eval_act, each jitted once, for envs stepped from the host."""

    def __init__(self, algo):
        self.algo = algo
        self.act = jax.jit(algo.act)
        self.observe = jax.jit(algo.observe)
        self.eval_act = jax.jit(algo.eval_act)

    def act_step(self, agent, key: jax.Array, env_steps: int, obs: np.ndarray, env_step):
        """Acting without learning: act on `obs` and apply the action (in [-1, 1]) with
        `env_step(action) -> (next_obs, reward, terminated[, moved_on])` (`moved_on`: the target
        jumped to its next waypoint after the step's reward). An exception in `env_step` leaves
        the caller's state as it was. Returns (key, env_steps, transition, learn_key, next_obs,
        reward, terminated): `observe(agent, transition, learn_key, env_steps)` is what learns
        from the step (`step` at once; the robot's learner thread later)."""
        key, act_key, learn_key = jax.random.split(key, 3)
        obs = jnp.asarray(obs, jnp.float32)[None]
        action, extras = self.act(agent, obs, act_key, env_steps)
        action = np.clip(np.asarray(action)[0], -1.0, 1.0)
        next_obs, reward, terminated, *moved_on = env_step(action)
        transition = Transition(
            obs=obs,
            action=jnp.asarray(action, jnp.float32)[None],
            reward=jnp.asarray([reward], jnp.float32),
            next_obs=jnp.asarray(next_obs, jnp.float32)[None],
            done=jnp.asarray([float(terminated)], jnp.float32),
            extras=extras,
            moved_on=jnp.asarray([float(moved_on[0])], jnp.float32) if moved_on else None,
        )
        return key, env_steps + 1, transition, learn_key, next_obs, reward, terminated

    def step(self, agent, key: jax.Array, env_steps: int, obs: np.ndarray, env_step):
        """The one acting step of every host loop (gymnasium, the robot): `act_step`, then the
        transition handed to `observe`. Returns (agent, key, env_steps, metrics, next_obs, reward,
        terminated)."""
        key, env_steps, transition, learn_key, next_obs, reward, terminated = self.act_step(
            agent, key, env_steps, obs, env_step
        )
        agent, metrics = self.observe(agent, transition, learn_key, env_steps)
        return agent, key, env_steps, metrics, next_obs, reward, terminated


@dataclasses.dataclass
class HostTrainer:
    """Epochs of `steps_per_epoch` env steps of a gymnasium env, each one `JittedAlgo.step`."""

    env: gymnasium.Env
    algo: Any
    steps_per_epoch: int
    eval_episodes: int
    seed: int

    def __post_init__(self):
        self.jitted = JittedAlgo(self.algo)
        self._low = self.env.action_space.low.astype(np.float32)
        self._high = self.env.action_space.high.astype(np.float32)
        self._obs = None

    def to_env_action(self, action: np.ndarray) -> np.ndarray:
        """Algorithms act in [-1, 1]; the env's Box may have other bounds."""
        return to_env_action(action, self._low, self._high)

    def init(self, key: jax.Array) -> HostState:
        return init_state(self.algo, key)

    def _env_step(self, action: np.ndarray):
        next_obs, reward, terminated, truncated, _ = self.env.step(self.to_env_action(action))
        self._truncated = truncated
        return next_obs, reward, terminated

    def _new_episode(self, key: jax.Array) -> jax.Array:
        """Reset the env with a seed split off the run's key (which the checkpoints hold), so that
        every episode is the same whether the run was resumed before it or not; returns the key."""
        key, episode_key = jax.random.split(key)
        self._obs, _ = self.env.reset(seed=seed_of(episode_key))
        self._ep_return, self._ep_length = 0.0, 0
        return key

    def epoch(self, state: HostState) -> tuple[HostState, dict]:
        agent, key, env_steps = state.agent, state.key, int(state.env_steps)
        returns, lengths, updates = [], [], []
        for _ in range(self.steps_per_epoch):
            stop_point()  # a stop signal ends the epoch under way here (it is dropped)
            if self._obs is None:  # an episode's first step (of a fresh or resumed run, or after one ended)
                key = self._new_episode(key)
            agent, key, env_steps, metrics, next_obs, reward, terminated = self.jitted.step(
                agent, key, env_steps, self._obs, self._env_step
            )
            updates.append(metrics)
            self._ep_return += float(reward)
            self._ep_length += 1
            self._obs = next_obs
            if terminated or self._truncated:
                returns.append(self._ep_return)
                lengths.append(self._ep_length)
                self._obs = None  # reset at the next step: one ending an epoch is reset in the next one
        state = HostState(agent=agent, key=key, env_steps=jnp.int32(env_steps), epoch=state.epoch + 1)
        metrics = {
            "epoch": int(state.epoch),
            "env_steps": env_steps,
            "episodes": len(returns),
            "train_return": float(np.mean(returns)) if returns else float("nan"),
            "train_task_length": float(np.mean(lengths)) if lengths else float("nan"),
        }
        metrics.update(jax.device_get(learner_metrics(stack(updates))))
        if hasattr(self.algo, "summary"):
            metrics.update(jax.device_get(self.algo.summary(agent)))
        return state, metrics

    def evaluate(self, state: HostState, key: jax.Array) -> dict:
        """Deterministic episodes on a separate copy of the env."""
        env = gymnasium.make(self.env.spec.id)
        seed = int(jax.random.randint(key, (), 0, 2**30))
        returns, lengths = [], []
        for i in range(self.eval_episodes):
            episode_key = jax.random.fold_in(key, i)

            def act(obs, step):
                action = self.jitted.eval_act(
                    state.agent, jnp.asarray(obs, jnp.float32)[None], jax.random.fold_in(episode_key, step)
                )
                return self.to_env_action(np.asarray(action)[0])

            total, steps, _ = gym_episode(env, act, seed + i)
            returns.append(total)
            lengths.append(steps)
        env.close()
        return {
            "eval_return": float(np.mean(returns)),
            "eval_return_std": float(np.std(returns)),
            "eval_task_length": float(np.mean(lengths)),
        }


def run_episode(
    reset: Callable[[], Any],
    step: Callable[[Any], tuple],
    act: Callable[[Any, int], Any],
    max_steps: int | None = None,
    on_step: Callable[[int, float, float], None] | None = None,
):
    """The one episode loop of every env stepped from the host, so that episodes end and count
    alike everywhere: `reset() -> obs`, then `act(obs, step) -> action` and `step(action) ->
    (obs, reward, terminated, truncated, info)` (gymnasium's order) until the episode ends or
    `max_steps` steps are done (None: no limit); `on_step(steps, reward, return so far)` after every
    step. Returns (return, steps, outcome: "terminated", "truncated" or "stopped", the last info)."""
    obs, total, steps, outcome, info = reset(), 0.0, 0, "stopped", None
    while outcome == "stopped" and steps != max_steps:
        obs, reward, terminated, truncated, info = step(act(obs, steps))
        total += float(reward)
        steps += 1
        outcome = "terminated" if terminated else "truncated" if truncated else outcome
        if on_step is not None:
            on_step(steps, float(reward), total)
    return total, steps, outcome, info


def gym_episode(
    env: gymnasium.Env,
    act: Callable[[np.ndarray, int], np.ndarray],
    seed: int,
    max_steps: int | None = None,
    on_step: Callable[[int, float, float], None] | None = None,
):
    """`run_episode` of `act(obs, step) -> env action` on a gymnasium env reset with `seed`.
    Returns (return, steps, outcome)."""
    return run_episode(lambda: env.reset(seed=seed)[0], env.step, act, max_steps, on_step)[:3]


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

    def episode(
        self,
        key: jax.Array,
        index: int = 0,
        on_step: Callable[[], None] | None = None,
        watch: Callable[[EnvState, float], None] | None = None,
        max_steps: int | None = None,
    ) -> EpisodeStats:
        """One `run_episode`; the policy's key is split off anew before every action.
        `watch(state, reward)` sees every step's new state, `max_steps` cuts the episode short
        (outcome "stopped"); an ended episode's outcome is the env's reason for it."""
        reset_key, key = jax.random.split(key)
        state = None

        def reset():
            nonlocal state
            state = self.env.jit_reset(reset_key)
            return state.obs

        def act(obs, _):
            nonlocal key
            key, sub = jax.random.split(key)
            return self.policy(obs, sub)

        def step(action):
            nonlocal state
            state, _, reward, terminated, truncated, info = self.env.jit_step(state, action)
            return state.obs, reward, terminated, truncated, info

        def seen(steps, reward, total):
            if on_step is not None:
                on_step()
            if watch is not None:
                watch(state, reward)

        total, steps, outcome, info = run_episode(reset, step, act, max_steps, seen)
        if outcome != "stopped":
            outcome = next((name for name in ("nonfinite", "finished", "lost") if bool(info[name])), "truncated")
        return EpisodeStats(index, total, steps, int(state.reached), outcome)


def calibration_fns(env: ContinuumEnv, key: jax.Array):
    """Host callables `reset() -> obs` and `step(action) -> obs` for calibrating the prior on the
    simulator. They step the env's model in MuJoCo C with the env's control (set-point, tendon
    targets, substeps), which MJX's step follows to 1e-5 on the tip, so calibrating compiles no
    MJX step: the training run's programs are the only MJX programs it builds. The target stays
    at the start of the route of `key` (under the resting tip) instead of moving on when centred,
    so the image moves only because the robot does. Only obs[:2] (w, l) are read: h is 0."""
    import mujoco

    m = env.robot.mj_model
    d = mujoco.MjData(m)
    route = env.jit_reset(key).route
    image = jax.jit(lambda qpos: env.observe_at(qpos, route[0], 0.0))  # the env's own camera model
    setpoint = jnp.zeros(env.action_size)

    def observe():
        seen = image(jnp.asarray(d.qpos, jnp.float32))
        return np.array([float(seen.w), float(seen.l), 0.0, *np.asarray(setpoint)], np.float32)

    def do_reset():
        nonlocal setpoint
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        setpoint = jnp.zeros(env.action_size)
        return observe()

    def do_step(action):
        nonlocal setpoint
        setpoint, ctrl = env.control(setpoint, action)  # the env's own motor law
        d.ctrl[:] = np.asarray(ctrl)
        for _ in range(env.config.substeps):
            mujoco.mj_step(m, d)
        return observe()

    return do_reset, do_step


def simulator_prior(cmd, env: ContinuumEnv, key: jax.Array):
    """The prior a simulator run (`cmd`: a SimCommand) acts on, as a `ipk_jax.rundir.Prior`: read
    back on resume or from --prior.table, else calibrated on `env` with `key`. Writes nothing (the
    run's sink records it)."""
    from ipk_jax.priors import calibrate
    from ipk_jax.rundir import find_prior

    def measure():
        return calibrate(
            *calibration_fns(env, key),
            drive_steps=cmd.prior.drive_steps,
            magnitude=cmd.prior.magnitude,
            threshold=cmd.prior.threshold,
        )

    return find_prior(cmd.prior, measure, resume=cmd.resume, progress=cmd.run.progress)
