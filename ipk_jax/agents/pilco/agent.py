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

The episodes are run by the drivers of `ipk_jax.loops.pilco`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ipk_jax.agents.pilco import equations as pilco_lib
from ipk_jax.agents.pilco import gp as gp_lib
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
    return jax.tree.map(
        lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree
    )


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
            raise ValueError(
                f"the cost needs {state_dim} target and weight entries (one per state dim), got "
                f"{self.target.shape[0]} and {self.weights.shape[0]}"
            )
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
                _cast(state.gp, dt), x, state.dx[:rows].astype(dt), jnp.asarray(mask, dt), key
            )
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
