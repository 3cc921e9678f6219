"""The PILCO loop (Deisenroth & Rasmussen 2011) as host-side code around jitted pieces.

Iteration 0 runs ``initial_episodes`` episodes of uniformly random actions. Every later iteration
(one "epoch" of the run loop) fits the GP dynamics model to all data, improves the policy on the
analytic expected cost, and runs ONE real episode with it. The model fit, the posterior and the
policy optimisation are one jitted function per GP method (exact / FITC), run in float64 inside
``jax.enable_x64(True)`` (``pilco.precision``); the run state is float32 and fixed-shape (data in
fixed-capacity ring arrays plus a count, GP hyperparameters, policy parameters, key, counters), so
it checkpoints and resumes exactly. Episodes are stepped on the host: the simulator through its
shared ``env.jit_reset`` / ``env.jit_step`` (no new env program is compiled), gymnasium envs in
Python. A PILCO step may hold its action for ``action_repeat`` env steps; all env steps count.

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

import dataclasses
import functools
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ipk_jax.agents.pilco import gp as gp_lib
from ipk_jax.agents.pilco import equations as pilco_lib
from ipk_jax.agents.pilco.equations import PilcoConfig


@dataclasses.dataclass(frozen=True)
class GymPreset:
    """Cost and timing of a known gymnasium env for PILCO."""

    cost_target: tuple[float, ...]
    cost_weights: tuple[float, ...]
    action_repeat: int = 1


# Pendulum-v1: obs [cos θ, sin θ, θdot]; cost width 1 on the tip's distance from upright (length 1);
# PILCO's pendulum runs at 0.1 s per step, Pendulum-v1 at 0.05 s: hold each action 2 env steps.
GYM_PRESETS: dict[str, GymPreset] = {
    "Pendulum-v1": GymPreset(cost_target=(1.0, 0.0, 0.0), cost_weights=(1.0, 1.0, 0.0), action_repeat=2),
}


@dataclasses.dataclass(frozen=True)
class PilcoAlgoConfig:
    """PILCO's loop around the learner: data, episodes and the cost."""

    initial_episodes: int = 1
    """Episodes of uniformly random actions before the first policy (iteration 0)."""
    capacity: int = 6000
    """Transitions kept (a ring: the oldest are overwritten)."""
    action_repeat: int | None = None
    """Env steps each PILCO action is held for (the model's time step); None: the env preset's, else 1."""
    episode_steps: int | None = None
    """Env steps of a real episode; None: the env's (task_length, or the gym env's time limit)."""
    cost_width: float = 10.0
    """Simulator: width of the saturating cost in w and l (observation units; out of view at 30)."""
    cost_width_h: float = 10.0
    """Simulator, Mode II: width of the saturating cost in h."""
    cost_target: tuple[float, ...] | None = None
    """Gym: target state of the saturating cost; None: the env preset's."""
    cost_weights: tuple[float, ...] | None = None
    """Gym: diagonal of W in the saturating cost (1/width² per state dim, 0 = not costed); None: preset."""

    def __post_init__(self):
        if self.initial_episodes < 1:
            raise ValueError(f"pilco_algo.initial_episodes must be >= 1, got {self.initial_episodes}")
        if self.capacity < 2:
            raise ValueError(f"pilco_algo.capacity must be >= 2, got {self.capacity}")
        for name in ("action_repeat", "episode_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"pilco_algo.{name} must be >= 1 or None, got {value}")
        for name in ("cost_width", "cost_width_h"):
            if not getattr(self, name) > 0:
                raise ValueError(f"pilco_algo.{name} must be > 0, got {getattr(self, name)}")
        if (self.cost_target is None) != (self.cost_weights is None):
            raise ValueError("pilco_algo.cost_target and pilco_algo.cost_weights must be given together")
        if self.cost_target is not None:
            if len(self.cost_target) != len(self.cost_weights):
                raise ValueError(
                    f"pilco_algo.cost_weights has {len(self.cost_weights)} entries, pilco_algo.cost_target "
                    f"{len(self.cost_target)}"
                )
            if any(w < 0 for w in self.cost_weights) or not any(w > 0 for w in self.cost_weights):
                raise ValueError(f"pilco_algo.cost_weights must be >= 0 with one > 0, got {self.cost_weights}")


@struct.dataclass
class PilcoState:
    """Everything a PILCO run carries between iterations (fixed shapes: checkpointable)."""

    x: jax.Array  # (capacity, Ds) states
    u: jax.Array  # (capacity, U) actions in [-1, 1]
    dx: jax.Array  # (capacity, Ds) next state - state
    count: jax.Array  # int32, transitions ever stored (row count % capacity is written next)
    gp: gp_lib.GPParams
    policy: Any  # pilco_lib.RBFPolicy | pilco_lib.LinearPolicy
    key: jax.Array
    epoch: jax.Array  # int32, iterations done (0 = nothing yet, 1 = the random episodes)
    env_steps: jax.Array  # int32
    episodes: jax.Array  # int32


@dataclasses.dataclass
class Episode:
    """One real episode, in PILCO steps."""

    x: np.ndarray  # (n, Ds)
    u: np.ndarray  # (n, U)
    x_next: np.ndarray  # (n, Ds)
    episode_return: float
    env_steps: int


def _cast(tree, dtype):
    return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree)


class PilcoLearner:
    """The environment-independent part: data, model fit, policy improvement, acting."""

    def __init__(self, config: PilcoConfig, state_dim: int, action_dim: int, capacity: int, target, weights):
        self.config = config
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.capacity = capacity
        self.target = np.asarray(target, np.float64)
        self.weights = np.asarray(weights, np.float64)
        if self.target.shape != (state_dim,) or self.weights.shape != (state_dim,):
            raise ValueError(f"the cost needs {state_dim} target and weight entries (one per state dim), got "
                             f"{self.target.shape[0]} and {self.weights.shape[0]}")
        self._fit: dict[str, Callable] = {}
        self._optimise_fn = None
        self.act = jax.jit(pilco_lib.policy_action)
        gp_lib.limit_blas_threads(1)

    @property
    def input_dim(self) -> int:
        return self.state_dim + self.action_dim

    def init(self, key: jax.Array) -> PilcoState:
        gp_key, policy_key, key = jax.random.split(key, 3)
        ds, du = self.state_dim, self.action_dim
        placeholder = jax.random.normal(policy_key, (max(self.config.num_basis, 2), ds))  # replaced after iteration 0
        return PilcoState(
            x=jnp.zeros((self.capacity, ds), jnp.float32),
            u=jnp.zeros((self.capacity, du), jnp.float32),
            dx=jnp.zeros((self.capacity, ds), jnp.float32),
            count=jnp.int32(0),
            gp=gp_lib.init_params(gp_key, self.input_dim, ds, self.config.gp.num_inducing),
            policy=_cast(pilco_lib.init_policy(self.config, policy_key, placeholder, du), jnp.float32),
            key=key,
            epoch=jnp.int32(0),
            env_steps=jnp.int32(0),
            episodes=jnp.int32(0),
        )

    def add(self, state: PilcoState, episode: Episode) -> PilcoState:
        """Store an episode's transitions in the ring and count its env steps."""
        n = episode.x.shape[0]
        rows = (int(state.count) + np.arange(n)) % self.capacity
        arrays = {name: np.array(getattr(state, name)) for name in ("x", "u", "dx")}
        arrays["x"][rows] = episode.x
        arrays["u"][rows] = episode.u
        arrays["dx"][rows] = episode.x_next - episode.x
        return state.replace(
            **{k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()},
            count=jnp.int32(int(state.count) + n),
            env_steps=jnp.int32(int(state.env_steps) + episode.env_steps),
            episodes=state.episodes + 1,
        )

    def valid(self, state: PilcoState) -> int:
        return min(int(state.count), self.capacity)

    def reinit_policy(self, state: PilcoState, key: jax.Array) -> PilcoState:
        """A fresh policy whose RBF centres are random states of the data (PILCO initialises them
        from the start distribution; the data cover where the system goes)."""
        states = np.asarray(state.x)[: self.valid(state)]
        policy = pilco_lib.init_policy(self.config, key, jnp.asarray(states), self.action_dim)
        return state.replace(policy=_cast(policy, jnp.float32))

    def _fit_fn(self, method: str) -> Callable:
        """Jitted GP fit + posterior for a method (retraced per row bucket, see `model_rows`)."""
        if method not in self._fit:
            gp_cfg = self.config.gp

            def fit(gp_params, x, y, mask, key):
                gp_params, norm, info = gp_lib.fit(gp_params, x, y, mask, key, method, gp_cfg)
                model = gp_lib.posterior(gp_params, norm, info["x"], info["y"], info["mask"], method, gp_cfg)
                return gp_params, model, {"gp_nll": info["nll"], "gp_nll_start": info["nll_start"]}

            self._fit[method] = jax.jit(fit)
        return self._fit[method]

    def _optimise(self, model, policy, starts_m, starts_s, target, weights):
        if self._optimise_fn is None:
            self._optimise_fn = jax.jit(functools.partial(pilco_lib.optimise_policy, self.config))
        return self._optimise_fn(model, policy, starts_m, starts_s, target, weights)

    def model_rows(self, n: int, method: str) -> int:
        """Rows handed to the fit. Exact: the whole ring (the fit picks `max_points` of them). FITC:
        the valid rows padded to a bucket `max_points * 2^k` (capped by the capacity), so that
        padding costs at most 2x and a run compiles the fit a few times, not once per iteration."""
        if method == "exact" or n >= self.capacity:
            return self.capacity
        rows = self.config.gp.max_points
        while rows < n:
            rows *= 2
        return min(rows, self.capacity)

    def improve(self, state: PilcoState, key: jax.Array, start_samples: np.ndarray) -> tuple[PilcoState, dict]:
        """Fit the GP to all data and optimise the policy from the start samples (K, Ds)."""
        cfg = self.config
        n = self.valid(state)
        method = cfg.gp.method_for(n)
        rows = self.model_rows(n, method)
        mask = (np.arange(rows) < n).astype(np.float64)
        t0 = time.perf_counter()
        with jax.enable_x64(cfg.precision == "float64"):
            dt = cfg.dtype
            x = jnp.concatenate([state.x[:rows], state.u[:rows]], 1).astype(dt)
            gp_params, model, metrics = self._fit_fn(method)(
                _cast(state.gp, dt), x, state.dx[:rows].astype(dt), jnp.asarray(mask, dt), key)
            jax.block_until_ready(model)
            t1 = time.perf_counter()
            starts_m, starts_s = pilco_lib.start_distribution(cfg, jnp.asarray(start_samples, dt))
            target, weights = jnp.asarray(self.target, dt), jnp.asarray(self.weights, dt)
            policy, info = self._optimise(model, _cast(state.policy, dt), starts_m, starts_s, target, weights)
            metrics.update(expected_cost_before=info["expected_cost_before"], restarts_won=0.0)
            states = jnp.asarray(np.asarray(state.x)[:n], dt)
            for k in jax.random.split(jax.random.fold_in(key, 1), cfg.policy_restarts):
                fresh = pilco_lib.init_policy(cfg, k, states, self.action_dim)
                candidate, candidate_info = self._optimise(model, fresh, starts_m, starts_s, target, weights)
                if candidate_info["expected_cost_after"] < info["expected_cost_after"]:
                    policy, info = candidate, candidate_info
                    metrics["restarts_won"] += 1.0
            metrics["expected_cost_after"] = info["expected_cost_after"]
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            gp_params, policy = _cast(gp_params, jnp.float32), _cast(policy, jnp.float32)
        t2 = time.perf_counter()
        metrics.update(model_rows=n, gp_sparse=float(method == "fitc"), fit_seconds=t1 - t0, optimise_seconds=t2 - t1)
        return state.replace(gp=gp_params, policy=policy), metrics

    def real_cost(self, states: np.ndarray) -> float:
        """Mean saturating cost of the first `horizon` visited next states (what the objective predicts)."""
        h = states[: self.config.horizon]
        if h.shape[0] == 0:
            return float("nan")
        r = h - self.target
        return float(np.mean(1.0 - np.exp(-0.5 * np.sum(self.weights * r * r, -1))))


class _PilcoDriver:
    """The iteration logic shared by the simulator and the gymnasium drivers. Subclasses provide
    `run_episode(policy_or_None, key) -> Episode`, `sample_starts(key, n) -> (n, Ds)`,
    `episode_length` (env steps) and `learner`."""

    learner: PilcoLearner
    episode_length: int

    def run_episode(self, policy, key: jax.Array, count: bool = True) -> Episode:  # pragma: no cover
        raise NotImplementedError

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
        eps = [self.run_episode(state.policy, jax.random.fold_in(key, i), count=False) for i in range(self.eval_episodes)]
        returns = [ep.episode_return for ep in eps]
        return {"eval_return": float(np.mean(returns)), "eval_return_std": float(np.std(returns)),
                "eval_task_length": float(np.mean([ep.env_steps for ep in eps]))}

    def runner(self, eval_episodes: int = 0):
        """The object `ipk_jax.loops.epochs.run_epochs` drives: one epoch = one PILCO iteration."""
        from ipk_jax.loops.epochs import EpochRunner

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


def _seed_of(key: jax.Array) -> int:
    return int(jax.random.randint(key, (), 0, 2**31 - 1))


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

    def run_episode(self, policy, key: jax.Array, count: bool = True) -> Episode:
        reset_key, act_key = jax.random.split(key)
        rng = np.random.default_rng(_seed_of(act_key))
        env_state = self.env.jit_reset(reset_key)
        obs = np.asarray(env_state.obs)
        xs, us, xns, total, steps, done = [], [], [], 0.0, 0, False
        while not done and steps < self.episode_length:
            x = obs[self.dims]
            u = self._act(policy, x, rng)
            full = True
            for _ in range(self.action_repeat):
                env_state, obs_j, reward, terminated, truncated, _ = self.env.jit_step(env_state, jnp.asarray(u))
                total += float(reward)
                steps += 1
                obs = np.asarray(obs_j)
                if bool(terminated) or bool(truncated) or steps >= self.episode_length:
                    done = True
                    full = _ == self.action_repeat - 1 or bool(terminated)
                    break
            if full:
                xs.append(x)
                us.append(u)
                xns.append(obs[self.dims])
        return _episode(xs, us, xns, total, steps, len(self.dims), self.env.action_size)


def _episode(xs, us, xns, total, steps, ds, du) -> Episode:
    return Episode(
        x=np.asarray(xs, np.float64).reshape(-1, ds),
        u=np.asarray(us, np.float64).reshape(-1, du),
        x_next=np.asarray(xns, np.float64).reshape(-1, ds),
        episode_return=total,
        env_steps=steps,
    )


# ------------------------------------------------------------------------------------ gymnasium
class GymPilco(_PilcoDriver):
    """PILCO on a gymnasium env with a flat Box observation (the GP state) and a bounded Box action
    (PILCO acts in [-1, 1], mapped linearly onto the env's bounds)."""

    def __init__(self, env_id: str, config: PilcoConfig = PilcoConfig(),
                 algo_config: PilcoAlgoConfig = PilcoAlgoConfig(), seed: int = 0):
        from ipk_jax.loops.host import make_gym_env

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
        a = self._low + (np.clip(u, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)
        return a.astype(self.env.action_space.dtype)

    def sample_starts(self, key: jax.Array, n: int) -> np.ndarray:
        seed = _seed_of(key)
        return np.stack([self.start_env.reset(seed=seed + i)[0] for i in range(n)]).astype(np.float64)

    def run_episode(self, policy, key: jax.Array, count: bool = True) -> Episode:
        env = self.env if count else self.eval_env
        reset_key, act_key = jax.random.split(key)
        rng = np.random.default_rng(_seed_of(act_key))
        obs, _ = env.reset(seed=_seed_of(reset_key))
        ds, du = self.learner.state_dim, self.learner.action_dim
        xs, us, xns, total, steps, done = [], [], [], 0.0, 0, False
        while not done and steps < self.episode_length:
            x = np.asarray(obs, np.float64)
            u = self._act(policy, x, rng)
            full = True
            for i in range(self.action_repeat):
                obs, reward, terminated, truncated, _ = env.step(self.to_env_action(u))
                total += float(reward)
                steps += 1
                if terminated or truncated or steps >= self.episode_length:
                    done = True
                    full = i == self.action_repeat - 1 or terminated
                    break
            if full:
                xs.append(x)
                us.append(u)
                xns.append(np.asarray(obs, np.float64))
        return _episode(xs, us, xns, total, steps, ds, du)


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
        rows.append({"epoch": e, "env_steps": high, "episodes": n, "train_return": mean("train_return"),
                     "train_task_length": mean("train_task_length")})
    return rows


def sim_runner(env, config: PilcoConfig = PilcoConfig(), algo_config: PilcoAlgoConfig = PilcoAlgoConfig(),
               eval_episodes: int = 0):
    """EpochRunner for `train sim --algo pilco`."""
    return SimPilco(env, config, algo_config).runner(eval_episodes)


def gym_runner(env_id: str, config: PilcoConfig = PilcoConfig(), algo_config: PilcoAlgoConfig = PilcoAlgoConfig(),
               seed: int = 0, eval_episodes: int = 0):
    """EpochRunner for `train gym --env ENV --algo pilco`."""
    return GymPilco(env_id, config, algo_config, seed).runner(eval_episodes)
