"""MBPO (Janner et al. 2019) as an algorithm of the trainer (docs/method.md §6.3).

Uniform random initial exploration, an ensemble trained on the env buffer every
`model_train_freq` env steps, k-step model rollouts from env-buffer states into a model buffer,
and G SAC updates per env step on a `real_ratio` mix of the two buffers.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from ipk_jax import replay
from ipk_jax.agents import ensemble
from ipk_jax.agents.base import Knobs, Transition
from ipk_jax.agents.mbpo import model_rollout
from ipk_jax.agents.sac import equations as sac_lib
from ipk_jax.agents.sac.agent import SACAlgo, SACAlgoConfig, require_resolved


@dataclasses.dataclass(frozen=True)
class MBPOConfig:
    """Model usage of MBPO; the paper's values where it gives them."""

    model_train_freq: int = 250
    """Env steps between model trainings (each followed by model rollouts)."""
    rollout_length: int | None = None
    """k: model steps per rollout (the maximum, when a schedule is set); None: the algorithm's
    (MBPO 5, IPK-MBPO 20; `ipk_jax.agents.registry.algo_defaults`)."""
    rollout_schedule: tuple[float, float, float, float] | None = None
    """MBPO's linear schedule (min_epoch, max_epoch, min_length, max_length); None: fixed k."""
    rollout_batch: int = 2_000
    """Start states per model training (MBPO's 100k is sized for GPUs; 2k suits a laptop CPU)."""
    model_retain_epochs: int = 1
    """Epochs of model rollouts the model buffer keeps."""
    real_ratio: float | None = None
    """Share of env-buffer transitions in each SAC batch; None: the algorithm's (MBPO 0.5,
    IPK-MBPO 0.05; `ipk_jax.agents.registry.algo_defaults`)."""
    epoch_length: int | None = None
    """Env steps per epoch, for the schedule and the model-buffer size; None: train.steps_per_epoch
    (set by `ipk_jax.agents.registry.resolve`; a different explicit value is refused there)."""
    view_limit: float | None = None
    """A model rollout ends (done = 1, not continued) where the predicted |w| or |l| reaches this,
    as the task ends when the target leaves the view; None: the simulator's
    env.reward.out_of_view (set by `ipk_jax.agents.registry.resolve`), no termination on gym envs."""

    def __post_init__(self):
        for name in ("model_train_freq", "rollout_length", "rollout_batch", "model_retain_epochs"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"mbpo.{name} must be >= 1, got {getattr(self, name)}")
        if self.epoch_length is not None and self.epoch_length < 1:
            raise ValueError(f"mbpo.epoch_length must be >= 1 or None, got {self.epoch_length}")
        if self.view_limit is not None and not self.view_limit > 0:
            raise ValueError(f"mbpo.view_limit must be > 0 or None, got {self.view_limit}")
        if self.real_ratio is not None and not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"mbpo.real_ratio must be in [0, 1], got {self.real_ratio}")
        if self.rollout_schedule is not None:
            if len(self.rollout_schedule) != 4 or (
                self.rollout_length is not None and self.rollout_schedule[3] > self.rollout_length
            ):
                raise ValueError(
                    "mbpo.rollout_schedule must be (min_epoch, max_epoch, min_length, max_length) "
                    f"with max_length <= mbpo.rollout_length={self.rollout_length}, got {self.rollout_schedule}"
                )

    @property
    def model_capacity(self) -> int:
        if self.epoch_length is None:
            raise ValueError(
                "mbpo.epoch_length is unset: build the algorithm with "
                "ipk_jax.agents.registry.make_algo, which sets it to train.steps_per_epoch"
            )
        trainings = max(1, self.epoch_length // self.model_train_freq)
        return self.rollout_batch * self.rollout_length * trainings * self.model_retain_epochs


@struct.dataclass
class MBPOState:
    sac: sac_lib.SACState
    env_buffer: replay.ReplayBuffer
    model_buffer: replay.ReplayBuffer
    model: ensemble.EnsembleState
    model_metrics: dict  # of the last model training


def crossed(env_steps, batch: int, every: int):
    """True on the env step (batch of env steps) that passes a multiple of `every`."""
    return (env_steps // every) > ((env_steps - batch) // every)


def reached(env_steps, batch: int, threshold: int):
    """True on the one env step (batch of env steps) that reaches `threshold` steps."""
    return (env_steps >= threshold) & (env_steps - batch < threshold)


ERROR_HORIZONS = (1, 5, 10, 20)
"""Steps ahead at which the model's error and its rollouts' disagreement are logged."""


def model_metrics_template(ens_config: ensemble.EnsembleConfig) -> dict:
    nan = jnp.float32(jnp.nan)
    return {
        "model_holdout_loss": nan,
        "model_train_loss": nan,
        "model_epochs": jnp.int32(0),
        "model_trainings": jnp.int32(0),
        "elites": jnp.zeros(ens_config.elites, jnp.int32),
        "rollout_length": jnp.int32(0),
        "rollout_terminated": nan,
        **{f"model_error_h{h}": nan for h in ERROR_HORIZONS},
        **{f"rollout_spread_h{h}": nan for h in ERROR_HORIZONS},
    }


def masked_mean(x, mask):
    """Mean of `x` where `mask`; NaN where nothing is."""
    return jnp.where(mask.any(), jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(mask.sum(), 1), jnp.nan)


def open_loop_error(ens_config, model, data, valid_count, newest: int, key, batch: int = 256) -> dict:
    """The model's error h steps ahead (`ERROR_HORIZONS`; docs/method.md §6.3): from `batch` real
    states among the newest `newest` rows (those it has not been trained on yet), the model is
    stepped through the real actions that followed, and its image position (obs[:2]) compared with
    the real one (Euclidean, the observation's units). A segment counts for h only where its h rows
    are consecutive steps of one episode (each row's next state is the next row's state)."""
    h_max = max(ERROR_HORIZONS)
    start_key, roll_key = jax.random.split(key)
    lo = jnp.maximum(valid_count - newest, 0)
    starts = lo + jax.random.randint(start_key, (batch,), 0, jnp.maximum(valid_count - lo, 1))
    rows = starts[:, None] + jnp.arange(h_max)[None]  # (batch, h_max)
    idx = jnp.minimum(rows, data.obs.shape[0] - 1)
    obs, action, next_obs = data.obs[idx], data.action[idx], data.next_obs[idx]
    follows = jnp.all(jnp.isclose(next_obs[:, :-1], obs[:, 1:], atol=1e-6), axis=-1)
    inside = rows < valid_count
    links = jnp.concatenate([inside[:, :1], inside[:, 1:] & follows], axis=1)
    whole = jnp.cumprod(links.astype(jnp.int32), axis=1).astype(bool)  # [:, h-1]: rows t..t+h-1 one episode

    def step(o, xs):
        a, k = xs
        o, _, _ = ensemble.predict(ens_config, model, o, a, k)
        return o, o

    keys = jax.random.split(roll_key, h_max)
    _, predicted = jax.lax.scan(step, obs[:, 0], (jnp.swapaxes(action, 0, 1), keys))  # (h_max, batch, obs)
    error = jnp.linalg.norm(predicted[..., :2] - jnp.swapaxes(next_obs, 0, 1)[..., :2], axis=-1)
    return {f"model_error_h{h}": masked_mean(error[h - 1], whole[:, h - 1]) for h in ERROR_HORIZONS}


def rollout_metrics(rollout: dict, length: int) -> dict:
    """The share of model branches a predicted termination ended (the view lost) within their
    kept length, and the elites' disagreement at each of `ERROR_HORIZONS`' steps of the branches
    still running (NaN past the rollout's length)."""
    valid = rollout["valid"].reshape(length, -1)
    done = rollout["done"].reshape(length, -1) > 0.5
    spread = rollout["elite_spread"].reshape(length, -1)
    out = {"rollout_terminated": jnp.mean(jnp.any(valid & done, axis=0))}
    for h in ERROR_HORIZONS:
        out[f"rollout_spread_h{h}"] = masked_mean(spread[h - 1], valid[h - 1]) if h <= length else jnp.float32(jnp.nan)
    return out


def view_lost(obs, limit):
    """The target out of view in an observation [w, l, ...]: |w| or |l| at the limit."""
    return jnp.any(jnp.abs(obs[..., :2]) >= limit, axis=-1)


@dataclasses.dataclass(frozen=True)
class ModelBranch:
    """Model training plus rollouts into the model buffer: the part MBPO and IPK share."""

    ens_config: ensemble.EnsembleConfig
    config: MBPOConfig

    def termination(self):
        """The task's end as a model-rollout termination function, or None (never ends early)."""
        if self.config.view_limit is None:
            return None
        return lambda obs, action, next_obs: view_lost(next_obs, self.config.view_limit)

    def rollout_length(self, env_steps):
        if self.config.rollout_schedule is None:
            return jnp.int32(self.config.rollout_length)
        return model_rollout.rollout_length(self.config.rollout_schedule, env_steps // self.config.epoch_length)

    @staticmethod
    def keys(key) -> dict:
        """The draws of one model training and its rollouts from the step's `key`."""
        train_key, start_key, roll_key = jax.random.split(key, 3)
        # the error's draw is a fold of its own: the others stay as they were before it was logged
        return {"train": train_key, "start": start_key, "roll": roll_key, "error": jax.random.fold_in(key, 1)}

    def fit(self, model, data, valid_count, key):
        """The model's error on the rows it has not seen yet, then its training on `data` (a
        Transition-like pytree; rows < valid_count real). Returns (model, fit figures, errors)."""
        errors, inputs, targets = self._before_training(model, data, valid_count, key)
        with jax.named_scope("model_train"):
            model, fit = ensemble.train(self.ens_config, model, inputs, targets, valid_count, self.keys(key)["train"])
        return model, fit, errors

    def fit_many(self, models, data, valid_counts, keys, together: int):
        """`fit` of a batch of models (every argument with a leading axis of models), each with its
        own early stopping: `ensemble.train_many` (`together`: see there)."""
        errors, inputs, targets = jax.vmap(self._before_training)(models, data, valid_counts, keys)
        train_keys = jax.vmap(lambda k: self.keys(k)["train"])(keys)
        with jax.named_scope("model_train"):
            models, fit = ensemble.train_many(
                self.ens_config, models, inputs, targets, valid_counts, train_keys, together
            )
        return models, fit, errors

    def _before_training(self, model, data, valid_count, key):
        """The error on the rows not yet trained on, and the training's inputs and targets."""
        with jax.named_scope("model_error"):  # before training: on the rows it has not seen
            errors = open_loop_error(
                self.ens_config, model, data, valid_count, self.config.model_train_freq, self.keys(key)["error"]
            )
        inputs, targets = ensemble.make_inputs_targets(data.obs, data.action, data.reward, data.next_obs)
        return errors, inputs, targets

    def roll(
        self, model, model_buffer, start_obs, policy_fn, key, env_steps, rollout_length=None, capacity=None, steps=None
    ):
        """Rollouts of the policy from `start_obs` into the model buffer; `key` is the training's
        (`keys`). `rollout_length`, `capacity` (traced, at most the config's): a run's own k and
        model buffer size inside a program compiled for the largest (`ipk_jax.family`); `steps`
        (static, at least every run's k): the model steps computed, None the config's k. Returns
        (model buffer, the rollouts' figures)."""
        steps = steps or self.config.rollout_length
        length = self.rollout_length(env_steps)
        if rollout_length is not None:
            length = jnp.minimum(length, rollout_length)
        with jax.named_scope("model_rollout"):
            rollout = model_rollout.rollout(
                self.ens_config,
                model,
                policy_fn,
                start_obs,
                self.keys(key)["roll"],
                length=steps,
                termination_fn=self.termination(),
                valid_length=length,
            )
            rows = Transition(
                rollout["obs"], rollout["action"], rollout["reward"], rollout["next_obs"], rollout["done"]
            )
            model_buffer = replay.insert_valid(model_buffer, rows, rollout["valid"], capacity)
        return model_buffer, {"rollout_length": length, **rollout_metrics(rollout, steps)}

    @staticmethod
    def figures(fit, errors, rolled, metrics) -> dict:
        """The model's metrics after a training (`fit`) and its rollouts (`roll`)."""
        return {
            "model_holdout_loss": fit["holdout_loss"],
            "model_train_loss": fit["train_loss"],
            "model_epochs": fit["epochs_trained"].astype(jnp.int32),
            "model_trainings": metrics["model_trainings"] + 1,
            "elites": fit["elite_indices"].astype(jnp.int32),
            **errors,
            **rolled,
        }

    def train_and_rollout(
        self,
        model,
        model_buffer,
        data,
        valid_count,
        start_obs_fn,
        policy_fn,
        key,
        env_steps,
        metrics,
        rollout_length=None,
        capacity=None,
    ):
        """Fit the ensemble on `data` (a Transition-like pytree; rows < valid_count real),
        then roll `rollout_batch` model trajectories of the policy into the model buffer
        (`fit`, then `roll`)."""
        model, fit, errors = self.fit(model, data, valid_count, key)
        start_obs = start_obs_fn(self.keys(key)["start"], self.config.rollout_batch)
        model_buffer, rolled = self.roll(
            model, model_buffer, start_obs, policy_fn, key, env_steps, rollout_length, capacity
        )
        return model, model_buffer, self.figures(fit, errors, rolled, metrics)


@dataclasses.dataclass(frozen=True)
class MBPOAlgo:
    sac_config: sac_lib.SACConfig
    sac_algo: SACAlgoConfig
    ens_config: ensemble.EnsembleConfig
    config: MBPOConfig
    obs_size: int
    action_size: int
    masked_updates: bool = False  # see SACAlgo.masked_updates

    def __post_init__(self):
        require_resolved(sac=self.sac_config, sac_algo=self.sac_algo, mbpo=self.config)

    @functools.cached_property  # built once: a frozen dataclass keeps it in its __dict__
    def base(self) -> SACAlgo:
        return SACAlgo(self.sac_config, self.sac_algo, self.obs_size, self.action_size, self.masked_updates)

    @functools.cached_property
    def branch(self) -> ModelBranch:
        return ModelBranch(self.ens_config, self.config)

    @property
    def exploration_steps(self) -> int:
        return self.sac_algo.initial_exploration

    def init(self, key: jax.Array, knobs: Knobs | None = None) -> MBPOState:
        sac_key, model_key = jax.random.split(key)
        example = Transition.example(self.obs_size, self.action_size)
        return MBPOState(
            sac=self.base.init_sac(sac_key, knobs),
            env_buffer=replay.init(example, self.sac_algo.replay_capacity),
            model_buffer=replay.init(example, self.config.model_capacity),
            model=ensemble.init(self.ens_config, model_key, self.obs_size, self.action_size),
            model_metrics=model_metrics_template(self.ens_config),
        )

    def knobs(self) -> Knobs:
        return self.base.knobs()

    def act(self, state: MBPOState, obs, key, env_steps):
        return self.base.act(state, obs, key, env_steps)  # uniform, then the SAC policy

    def eval_act(self, state: MBPOState, obs, key):
        return self.base.eval_act(state, obs, key)

    def q_value(self, state: MBPOState, obs, action):
        return self.base.q_value(state, obs, action)

    def policy_fn(self, sac_state) -> Callable:
        return lambda obs, key: sac_lib.sample_action(self.base.sac, sac_state.actor_params, obs, key)[0]

    def observe(self, state: MBPOState, transition: Transition, key, env_steps):
        model_key, learn_key = jax.random.split(key)
        env_buffer = replay.insert(state.env_buffer, transition.row())
        n = transition.reward.shape[0]
        explored = env_steps >= self.sac_algo.initial_exploration
        train_model = explored & (
            crossed(env_steps, n, self.config.model_train_freq)
            | reached(env_steps, n, self.sac_algo.initial_exploration)
        )

        def fit(args):
            model, model_buffer, metrics = args
            return self.branch.train_and_rollout(
                model,
                model_buffer,
                env_buffer.data,
                env_buffer.size,
                lambda k, b: replay.sample(env_buffer, k, b).obs,
                self.policy_fn(state.sac),
                model_key,
                env_steps,
                metrics,
            )

        model, model_buffer, model_metrics = jax.lax.cond(
            train_model, fit, lambda args: args, (state.model, state.model_buffer, state.model_metrics)
        )
        ready = (model_buffer.size > 0) & (env_steps >= self.sac_algo.learning_starts)
        sample = lambda k: self.sample_batch(env_buffer, model_buffer, k)[0]
        sac_state, metrics = self.base.learn(state.sac, sample, learn_key, ready)
        new = MBPOState(
            sac=sac_state, env_buffer=env_buffer, model_buffer=model_buffer, model=model, model_metrics=model_metrics
        )
        return new, metrics

    def sample_batch(self, env_buffer, model_buffer, key):
        """One SAC batch: round(real_ratio·B) env rows, the rest model rows; and the env-row mask."""
        return replay.sample_mixed(env_buffer, model_buffer, key, self.sac_config.batch_size, self.config.real_ratio)

    def summary(self, state: MBPOState) -> dict:
        """Per-epoch figures that are state, not per-step averages."""
        return dict(state.model_metrics, model_buffer_size=state.model_buffer.size)
