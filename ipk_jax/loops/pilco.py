"""PILCO's episodes on the host, for the learner of `ipk_jax.agents.pilco.agent`.

Two drivers expose ``runner(eval_episodes)``, an ``ipk_jax.loops.epochs.EpochRunner``:

* :class:`SimPilco`, the simulated continuum robot. The GP state is the observation without the
  quantities the task does not need: Mode I (tracking) ``[w, l, acc_1..acc_4]`` (h is neither in
  the reward nor the cost), Mode II (distance) the whole ``[w, l, h, acc_1..acc_4]``. The
  accumulated actions stay in the state because they are the robot's shape (what makes the image
  motion Markov in the robot); the target's motion along its route is not observed and is noise
  to the model. Cost: saturating on ``(w, l)`` with width ``cost_width`` (and ``h`` with
  ``cost_width_h`` in Mode II), target 0. Start states: the env's reset distribution (``jit_reset``).
* :class:`GymPilco`, a gymnasium env with Box spaces. The GP state is the observation (for
  Pendulum-v1 ``[cos θ, sin θ, θdot]``, so no angle wrapping and no sin/cos augmentation is
  needed: the cost on the upright pose is saturating in ``(cos θ - 1, sin θ)``, i.e. in the
  squared distance of the pendulum tip from upright, ``2 - 2 cos θ``). Start states: resets of a
  separate copy of the env (PILCO assumes p(x0) known; resets cost no env steps). Presets give
  the cost and action repeat of known envs; others need ``cost_target`` and ``cost_weights``.

Logged per epoch: epoch, env_steps, episodes, train_return, train_task_length (the real episode;
the mean of the random episodes in iteration 0), and the model/policy diagnostics ``gp_nll``
(per row, normalised units), ``expected_cost_before``/``_after`` (the objective before and after
the policy improvement), ``restarts_won`` (how many of the ``policy_restarts`` fresh controllers
beat the warm-started one), ``real_cost`` (the real episode's saturating cost averaged over its first
``horizon`` PILCO steps, the quantity ``expected_cost_after`` predicts), ``model_rows``,
``gp_sparse`` (1 when the model is FITC, 0 for the exact GP), ``fit_seconds``,
``optimise_seconds`` (compiles included the first time). All metrics are numbers (the run loop
casts every one to float).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ipk_jax.agents.pilco.agent import GYM_PRESETS, Episode, PilcoAlgoConfig, PilcoLearner, PilcoState
from ipk_jax.agents.pilco.equations import PilcoConfig
from ipk_jax.loops.epochs import EpochRunner
from ipk_jax.loops.host import make_gym_env, run_episode, seed_of, to_env_action


class _PilcoDriver:
    """The iteration logic and the episodes (on `run_episode`) shared by the simulator and the
    gymnasium drivers. Subclasses provide `reset`, `step` (and `state_of` where the GP state is not
    the whole observation), `sample_starts(key, n) -> (n, Ds)`, `episode_length` (env steps),
    `action_repeat` and `learner`."""

    learner: PilcoLearner
    episode_length: int

    def reset(self, key: jax.Array, count: bool) -> np.ndarray:  # pragma: no cover
        """Start an episode (on the env whose steps count, or on the evaluation copy); its first observation."""
        raise NotImplementedError

    def step(self, u: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:  # pragma: no cover
        """One env step of the running episode: (obs, reward, terminated, truncated, info)."""
        raise NotImplementedError

    def state_of(self, obs: np.ndarray) -> np.ndarray:
        """The GP state of an observation."""
        return np.asarray(obs, np.float64)

    def run_episode(self, policy, key: jax.Array, count: bool = True) -> Episode:
        """One `run_episode` of `policy` (None: uniform actions), each PILCO action held for
        `action_repeat` env steps; a last action cut short by the episode's end (not a termination)
        gives no model row."""
        reset_key, act_key = jax.random.split(key)
        return self.episode(policy, reset_key, count, np.random.default_rng(seed_of(act_key)))

    def episode(self, policy, reset_key: jax.Array, count: bool, rng: np.random.Generator, on_info=None) -> Episode:
        """`run_episode` from `self.reset(reset_key, count)`; `on_info(info)` sees every env step's info."""
        xs, us, xns = [], [], []
        x = u = ends_hold = None  # the PILCO step's state and action; whether the next env step is its last

        def act(obs, t):
            nonlocal x, u, ends_hold
            if t % self.action_repeat == 0:
                x = self.state_of(obs)
                u = self._act(policy, x, rng)
            ends_hold = t % self.action_repeat == self.action_repeat - 1
            return u

        def step(action):
            obs, reward, terminated, truncated, info = self.step(action)
            if on_info is not None:
                on_info(info)
            if ends_hold or terminated:  # a fully held action, or one the env ended: a model row
                xs.append(x)
                us.append(u)
                xns.append(self.state_of(obs))
            return obs, reward, terminated, truncated, info

        total, steps, _, _ = run_episode(lambda: self.reset(reset_key, count), step, act, self.episode_length)
        ds, du = self.learner.state_dim, self.learner.action_dim
        return Episode(
            x=np.asarray(xs, np.float64).reshape(-1, ds),
            u=np.asarray(us, np.float64).reshape(-1, du),
            x_next=np.asarray(xns, np.float64).reshape(-1, ds),
            episode_return=total,
            env_steps=steps,
        )

    def sample_starts(self, key: jax.Array, n: int) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def init(self, key: jax.Array) -> PilcoState:
        return self.learner.init(key)

    def epoch(self, state: PilcoState) -> tuple[PilcoState, dict]:
        key, episode_key, improve_key, start_key, policy_key = jax.random.split(state.key, 5)
        metrics: dict[str, Any] = {}
        if int(state.epoch) == 0:
            episodes = []
            for i in range(self.algo_config.initial_episodes):
                ep = self.run_episode(None, jax.random.fold_in(episode_key, i))
                state = self.learner.add(state, ep)
                episodes.append(ep)
            state = self.learner.reinit_policy(state, policy_key)
            returns = [ep.episode_return for ep in episodes]
            lengths = [ep.env_steps for ep in episodes]
            real = [self.learner.real_cost(ep.x_next) for ep in episodes]
            metrics.update(update_steps=0.0, real_cost=float(np.mean(real)))
        else:
            starts = self.sample_starts(start_key, self.learner.config.start_samples)
            state, fit_metrics = self.learner.improve(state, improve_key, starts)
            metrics.update(fit_metrics, update_steps=1.0)
            ep = self.run_episode(state.policy, episode_key)
            state = self.learner.add(state, ep)
            returns, lengths = [ep.episode_return], [ep.env_steps]
            metrics["real_cost"] = self.learner.real_cost(ep.x_next)
        state = state.replace(key=key, epoch=state.epoch + 1)
        metrics.update(
            epoch=int(state.epoch),
            env_steps=int(state.env_steps),
            episodes=len(returns),
            train_return=float(np.mean(returns)),
            train_task_length=float(np.mean(lengths)),
        )
        return state, metrics

    def evaluate(self, state: PilcoState, key: jax.Array) -> dict:
        """`eval_episodes` episodes of the current policy (not stored, not counted)."""
        eps = [
            self.run_episode(state.policy, jax.random.fold_in(key, i), count=False) for i in range(self.eval_episodes)
        ]
        returns = [ep.episode_return for ep in eps]
        return {
            "eval_return": float(np.mean(returns)),
            "eval_return_std": float(np.std(returns)),
            "eval_task_length": float(np.mean([ep.env_steps for ep in eps])),
        }

    def runner(self, eval_episodes: int = 0):
        """The object `ipk_jax.experiment.run` drives: one epoch = one PILCO iteration."""
        self.eval_episodes = eval_episodes
        return EpochRunner(
            init=self.init,
            epoch=self.epoch,
            evaluate=self.evaluate if eval_episodes else None,
            epoch_of=lambda s: int(s.epoch),
            steps_per_epoch=self.episode_length,
            loss_names=("gp_nll", "expected_cost_after"),
            params_of=lambda s: (s.gp, s.policy),
            env_steps_of=lambda s: int(s.env_steps),
        )

    def _act(self, policy, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if policy is None:
            return rng.uniform(-1.0, 1.0, self.learner.action_dim).astype(np.float32)
        return np.asarray(self.learner.act(policy, jnp.asarray(x, jnp.float32)), np.float32)


# ------------------------------------------------------------------------------------ simulator
def sim_state_dims(mode: str) -> tuple[int, ...]:
    """Observation entries the GP state keeps: [w, l, acc] in Mode I, [w, l, h, acc] in Mode II."""
    return (0, 1, 3, 4, 5, 6) if mode == "tracking" else (0, 1, 2, 3, 4, 5, 6)


class SimPilco(_PilcoDriver):
    """PILCO on the simulated continuum robot (`ipk_jax.envs.ContinuumEnv`), stepped through the
    env's own jitted reset and step."""

    def __init__(self, env, config: PilcoConfig = PilcoConfig(), algo_config: PilcoAlgoConfig = PilcoAlgoConfig()):
        self.env = env
        self.config = config
        self.algo_config = algo_config
        mode = env.config.mode
        self.dims = np.asarray(sim_state_dims(mode))
        target = np.zeros(len(self.dims))
        weights = np.zeros(len(self.dims))
        weights[:2] = 1.0 / algo_config.cost_width**2
        if mode == "distance":
            weights[2] = 1.0 / algo_config.cost_width_h**2
        self.action_repeat = algo_config.action_repeat or 1
        self.episode_length = algo_config.episode_steps or env.config.task_length
        self.learner = PilcoLearner(config, len(self.dims), env.action_size, algo_config.capacity, target, weights)
        self.eval_episodes = 0

    def sample_starts(self, key: jax.Array, n: int) -> np.ndarray:
        keys = jax.random.split(key, n)
        return np.stack([np.asarray(self.env.jit_reset(k).obs)[self.dims] for k in keys]).astype(np.float64)

    def reset(self, key: jax.Array, count: bool) -> np.ndarray:
        self._env_state = self.env.jit_reset(key)
        return np.asarray(self._env_state.obs)

    def step(self, u: np.ndarray):
        self._env_state, obs, reward, terminated, truncated, info = self.env.jit_step(self._env_state, jnp.asarray(u))
        return np.asarray(obs), reward, bool(terminated), bool(truncated), info

    def state_of(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, np.float64)[self.dims]

    def evaluate(self, state: PilcoState, key: jax.Array) -> dict:
        """The jitted trainers' deterministic evaluation (`ipk_jax.loops.sim.Trainer.evaluate`):
        episode i starts from `jit_reset` of the i-th of `split(split(key)[0], eval_episodes)`, so
        the routes after an epoch are the other variants' of the same seed, and the same columns
        (completion, lost and time-out rates, waypoints centred, every episode's return)."""
        starts = jax.random.split(jax.random.split(key)[0], self.eval_episodes)
        rows = []
        for reset_key in starts:
            tally = {"waypoints": 0, "finished": False, "lost": False}

            def on_info(info, tally=tally):
                finished = bool(info["finished"])
                tally["waypoints"] += int(bool(info["centred"])) + finished
                tally["finished"] |= finished
                tally["lost"] |= (bool(info["lost"]) or bool(info["nonfinite"])) and not finished

            ep = self.episode(state.policy, reset_key, False, np.random.default_rng(0), on_info)
            rows.append((ep.episode_return, ep.env_steps, tally["waypoints"], tally["finished"], tally["lost"]))
        ret, length, waypoints, completed, lost = (np.asarray(c, np.float64) for c in zip(*rows))
        return {
            "eval_return": float(ret.mean()),
            "eval_return_std": float(ret.std()),
            "eval_task_length": float(length.mean()),
            "eval_waypoints": float(waypoints.mean()),
            "eval_completion_rate": float(completed.mean()),
            "eval_lost_rate": float(lost.mean()),
            "eval_timeout_rate": float(1.0 - completed.mean() - lost.mean()),
            "eval_episode_returns": ret,
        }


# ------------------------------------------------------------------------------------ gymnasium
class GymPilco(_PilcoDriver):
    """PILCO on a gymnasium env with a flat Box observation (the GP state) and a bounded Box action
    (PILCO acts in [-1, 1], mapped linearly onto the env's bounds)."""

    def __init__(
        self,
        env_id: str,
        config: PilcoConfig = PilcoConfig(),
        algo_config: PilcoAlgoConfig = PilcoAlgoConfig(),
        seed: int = 0,
    ):
        self.env_id = env_id
        self.env = make_gym_env(env_id, seed)
        self.start_env = make_gym_env(env_id, seed + 1)
        self.eval_env = make_gym_env(env_id, seed + 2)
        self.config = config
        self.algo_config = algo_config
        preset = GYM_PRESETS.get(env_id)
        if algo_config.cost_target is not None:
            target, weights = algo_config.cost_target, algo_config.cost_weights
        elif preset is not None:
            target, weights = preset.cost_target, preset.cost_weights
        else:
            raise ValueError(
                f"pilco_algo.cost_target and pilco_algo.cost_weights must be given for {env_id!r} "
                f"(presets exist for {sorted(GYM_PRESETS)})"
            )
        ds = self.env.observation_space.shape[0]
        if len(target) != ds:
            raise ValueError(f"pilco_algo.cost_target has {len(target)} entries; {env_id} observations have {ds}")
        self.action_repeat = algo_config.action_repeat or (preset.action_repeat if preset else 1)
        limit = self.env.spec.max_episode_steps if self.env.spec is not None else None
        self.episode_length = algo_config.episode_steps or limit or 1000
        self._low = self.env.action_space.low.astype(np.float64)
        self._high = self.env.action_space.high.astype(np.float64)
        self.learner = PilcoLearner(config, ds, self.env.action_space.shape[0], algo_config.capacity, target, weights)
        self.eval_episodes = 0

    def to_env_action(self, u: np.ndarray) -> np.ndarray:
        return to_env_action(u, self._low, self._high).astype(self.env.action_space.dtype)

    def sample_starts(self, key: jax.Array, n: int) -> np.ndarray:
        seed = seed_of(key)
        return np.stack([self.start_env.reset(seed=seed + i)[0] for i in range(n)]).astype(np.float64)

    def reset(self, key: jax.Array, count: bool) -> np.ndarray:
        self._running = self.env if count else self.eval_env
        return self._running.reset(seed=seed_of(key))[0]

    def step(self, u: np.ndarray):
        return self._running.step(self.to_env_action(u))


def per_epoch(iterations: list[dict], steps_per_epoch: int, epochs: int) -> list[dict]:
    """PILCO's per-iteration log as the trainers' fixed-length epochs, for comparisons at the same
    env-step budget: the episodes that ended within epoch e's `steps_per_epoch` env steps give its
    row (episodes, mean train_return and train_task_length weighted by episodes; NaN where none
    ended). Episodes that ended past `epochs * steps_per_epoch` are left out."""
    rows = []
    for e in range(1, epochs + 1):
        low, high = (e - 1) * steps_per_epoch, e * steps_per_epoch
        inside = [r for r in iterations if low < r["env_steps"] <= high]
        n = sum(r["episodes"] for r in inside)
        mean = (lambda k: sum(r[k] * r["episodes"] for r in inside) / n) if n else (lambda k: float("nan"))
        rows.append(
            {
                "epoch": e,
                "env_steps": high,
                "episodes": n,
                "train_return": mean("train_return"),
                "train_task_length": mean("train_task_length"),
            }
        )
    return rows


def sim_runner(
    env, config: PilcoConfig = PilcoConfig(), algo_config: PilcoAlgoConfig = PilcoAlgoConfig(), eval_episodes: int = 0
):
    """EpochRunner for `train sim --algo pilco`."""
    return SimPilco(env, config, algo_config).runner(eval_episodes)


def gym_runner(
    env_id: str,
    config: PilcoConfig = PilcoConfig(),
    algo_config: PilcoAlgoConfig = PilcoAlgoConfig(),
    seed: int = 0,
    eval_episodes: int = 0,
):
    """EpochRunner for `train gym --env ENV --algo pilco`."""
    return GymPilco(env_id, config, algo_config, seed).runner(eval_episodes)
