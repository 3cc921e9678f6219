"""Probabilistic ensemble dynamics model (PETS / MBPO, Chua et al. 2018, Janner et al. 2019).

``members`` Gaussian MLPs, stored as ONE network whose parameters carry a leading members
axis (``jax.vmap`` of the flax ``init`` / ``apply``). Each member maps the normalised input
``(o, a)`` to the mean and log-variance of the normalised target ``[r, Δo]`` (reward first).

Everything is a pure function over explicit state, jittable with a static config
(``jax.jit(train, static_argnums=0)``) and ``vmap``-able over seeds:

* :func:`init`             fresh :class:`EnsembleState`
* :func:`train`            one MBPO model-training call (hold-out split, early stop, elites)
* :func:`predict`          one sampled step ``(next_obs, reward, info)``, random elite per row
* :func:`predict_moments`  per-member mean / variance of ``[r, Δo]`` in raw units

Design choices (MBPO's where it has one):

* Loss per member (MBPO ``BNN``): ``mean_{b,t} (μ - y)² e^{-log σ²} + mean_{b,t} log σ²``,
  summed over members, plus the soft-bound regulariser
  ``0.01 (Σ max_logvar - Σ min_logvar)`` and an L2 penalty ``decay_l · ½ Σ W_l²`` on the
  kernels of layer ``l`` (not the biases). Adam without decoupled decay, as in MBPO.
* ``log σ²`` is soft-clamped to learned bounds (``max - softplus(max - v)``, then
  ``min + softplus(v - min)``), initialised to 0.5 and -10 (PETS/MBPO). The bounds are
  per member (MBPO shares one pair), so members are fully independent and a per-member
  snapshot restores the member's own bounds with its weights.
* Per-layer weight decay: ``weight_decay=None`` (default) ramps linearly from 2.5e-5 (first
  layer) to 1e-4 (output layer), MBPO's schedule (2.5e-5 ... 1e-4 over its 5 layers) fitted
  to ``len(hidden) + 1`` layers; a float applies one value to all layers; a tuple gives one
  value per layer.
* Normaliser: inputs AND targets are standardised with mean / std of the training rows (the
  hold-out rows excluded, like MBPO's scaler). A std below ``min_std`` is replaced by 1
  (MBPO's ``StandardScaler`` rule; a constant column then just stays centred). Predictions
  are de-normalised (``μ · std + mean``, ``σ² · std²``).
* Hold-out loss, early stopping and elites use the hold-out MSE of the mean in NORMALISED
  target units (MBPO uses MSE, in raw units; normalising weights reward and Δo alike).
* Split: a random permutation of the ``valid_count`` real rows (padding rows are sorted
  last); the first ``min(floor(holdout_ratio · valid), max_holdout)`` (at least 1) are the
  hold-out, the rest the training rows. Hold-out evaluation runs on a static
  ``min(max_holdout, floor(holdout_ratio · capacity))`` rows with a mask.
* Minibatches: each gradient step draws, per member, ``batch_size`` training rows uniformly
  WITH replacement (independent per member: a bootstrap in expectation). An "epoch" is
  ``ceil(n_train / batch_size)`` such steps (MBPO's pass over the data), optionally capped by
  ``max_steps_per_epoch``; the count is traced, so the step loop is a ``while_loop``.
* Early stop (MBPO ``_save_best``): after each epoch, member ``i`` improves when its hold-out
  MSE is below ``(1 - improvement) ·`` its best so far (best starts at +inf each call); then
  its parameters are snapshotted. Training stops after ``patience`` consecutive epochs in
  which no member improved, or at ``max_epochs``. (MBPO stops when the count EXCEEDS its 5,
  i.e. its setting equals ``patience=6`` here.) Each member is then restored to its last
  snapshot and the ``elites`` members with the lowest hold-out MSE become the elites.
* Training warm-starts from the state's parameters and Adam state (MBPO keeps its model
  between calls); the normaliser is refitted every call, as MBPO does.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Optional, Sequence, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from ipk_jax.agents.networks import ACTIVATIONS, MLP

PyTree = Any
Metrics = dict[str, jax.Array]

ACTIVATION_ALIASES = {"swish": "silu"}
MBPO_DECAY_FIRST = 2.5e-5
MBPO_DECAY_LAST = 1e-4


# --------------------------------------------------------------------------- config


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _positive_int(name: str, value: Any) -> None:
    if not _is_int(value) or value <= 0:
        raise ValueError(f"ensemble.{name} must be an int > 0, got {value!r}")


def _positive_real(name: str, value: Any) -> None:
    if not _is_real(value) or value <= 0:
        raise ValueError(f"ensemble.{name} must be a finite number > 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
    """Ensemble hyperparameters; defaults are MBPO's / the paper's (7 members, 5 elites).

    ``max_epochs`` caps one training call; ``patience`` is the number of consecutive epochs
    without a > ``improvement`` relative hold-out gain (in any member) that stops it.
    ``max_steps_per_epoch=None`` makes an epoch one pass (``ceil(n_train / batch_size)``
    steps). All fields are static (hashable), so the config can be a static jit argument.
    """

    members: int = 7
    """Ensemble members."""
    elites: int = 5
    """Members with the lowest hold-out loss, used for rollouts."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of each member."""
    activation: str = "swish"
    """Hidden activation (swish = silu, relu, tanh, elu, gelu)."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: Union[None, float, tuple[float, ...]] = None
    """L2 decay of the kernels: None ramps 2.5e-5 to 1e-4 over the layers (MBPO), a float or one per layer."""
    batch_size: int = 256
    """Rows per member per gradient step."""
    holdout_ratio: float = 0.2
    """Share of the data held out for early stopping and elite choice."""
    max_holdout: int = 5000
    """Cap on the hold-out rows."""
    max_epochs: int = 50
    """Cap on the epochs of one training call."""
    patience: int = 5
    """Epochs without improvement before stopping."""
    improvement: float = 0.01
    """Relative hold-out gain that counts as an improvement."""
    max_steps_per_epoch: Optional[int] = None
    """Cap on gradient steps per epoch (None: one pass over the training rows)."""
    init_max_logvar: float = 0.5
    """Initial upper soft bound of the log-variance."""
    init_min_logvar: float = -10.0
    """Initial lower soft bound of the log-variance."""
    logvar_bound_coef: float = 0.01
    """Weight of the bound regulariser (sum max_logvar - sum min_logvar)."""
    min_std: float = 1e-6
    """Normaliser: a std below this is replaced by 1."""

    def __post_init__(self) -> None:
        # Lists and numpy scalars would make the config unhashable or odd as a static argument.
        if isinstance(self.hidden, (list, tuple)) and all(_is_int(h) for h in self.hidden):
            object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if isinstance(self.weight_decay, (list, tuple)) and all(_is_real(d) for d in self.weight_decay):
            object.__setattr__(self, "weight_decay", tuple(float(d) for d in self.weight_decay))
        for name in ("members", "elites", "batch_size", "max_holdout", "max_epochs", "patience", "max_steps_per_epoch"):
            value = getattr(self, name)
            if _is_int(value):
                object.__setattr__(self, name, int(value))
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field (``ensemble.<field>``) and its range."""
        for name in ("members", "elites", "batch_size", "max_holdout", "max_epochs", "patience"):
            _positive_int(name, getattr(self, name))
        if self.elites > self.members:
            raise ValueError(f"ensemble.elites must be <= ensemble.members ({self.members}), got {self.elites!r}")
        if (
            not isinstance(self.hidden, tuple)
            or len(self.hidden) == 0
            or not all(_is_int(h) and h > 0 for h in self.hidden)
        ):
            raise ValueError(f"ensemble.hidden must be a non-empty tuple of positive ints, got {self.hidden!r}")
        choices = sorted(set(ACTIVATIONS) | set(ACTIVATION_ALIASES))
        if not isinstance(self.activation, str) or self.activation_name not in ACTIVATIONS:
            raise ValueError(f"ensemble.activation must be one of {choices}, got {self.activation!r}")
        _positive_real("lr", self.lr)
        wd = self.weight_decay
        if wd is None:
            pass
        elif isinstance(wd, tuple):
            if len(wd) != len(self.hidden) + 1 or not all(_is_real(d) and d >= 0 for d in wd):
                raise ValueError(
                    "ensemble.weight_decay as a tuple needs one finite value >= 0 per layer "
                    f"(len(hidden) + 1 = {len(self.hidden) + 1}), got {wd!r}"
                )
        elif not _is_real(wd) or wd < 0:
            raise ValueError(f"ensemble.weight_decay must be None, a finite number >= 0 or a tuple, got {wd!r}")
        if not _is_real(self.holdout_ratio) or not 0.0 < self.holdout_ratio < 1.0:
            raise ValueError(f"ensemble.holdout_ratio must be in (0, 1), got {self.holdout_ratio!r}")
        if not _is_real(self.improvement) or not 0.0 <= self.improvement < 1.0:
            raise ValueError(f"ensemble.improvement must be in [0, 1), got {self.improvement!r}")
        if self.max_steps_per_epoch is not None:
            _positive_int("max_steps_per_epoch", self.max_steps_per_epoch)
        for name in ("init_max_logvar", "init_min_logvar"):
            if not _is_real(getattr(self, name)):
                raise ValueError(f"ensemble.{name} must be a finite number, got {getattr(self, name)!r}")
        if not self.init_min_logvar < self.init_max_logvar:
            raise ValueError(
                "ensemble.init_min_logvar must be < ensemble.init_max_logvar, "
                f"got {self.init_min_logvar!r} >= {self.init_max_logvar!r}"
            )
        if not _is_real(self.logvar_bound_coef) or self.logvar_bound_coef < 0:
            raise ValueError(f"ensemble.logvar_bound_coef must be a finite number >= 0, got {self.logvar_bound_coef!r}")
        _positive_real("min_std", self.min_std)

    @property
    def activation_name(self) -> str:
        """The activation's key in ``networks.ACTIVATIONS`` ("swish" is "silu")."""
        return ACTIVATION_ALIASES.get(self.activation, self.activation)

    @property
    def layer_decays(self) -> tuple[float, ...]:
        """Weight-decay coefficient per layer: ``len(hidden)`` hidden layers, then the output."""
        n = len(self.hidden) + 1
        if self.weight_decay is None:
            if n == 1:
                return (MBPO_DECAY_LAST,)
            step = (MBPO_DECAY_LAST - MBPO_DECAY_FIRST) / (n - 1)
            return tuple(MBPO_DECAY_FIRST + i * step for i in range(n))
        if isinstance(self.weight_decay, tuple):
            return self.weight_decay
        return (float(self.weight_decay),) * n


# --------------------------------------------------------------------------- state


@struct.dataclass
class Normaliser:
    """Standardisation of inputs ``(o, a)`` and targets ``[r, Δo]``; std never below min_std."""

    input_mean: jax.Array
    input_std: jax.Array
    target_mean: jax.Array
    target_std: jax.Array


@struct.dataclass
class EnsembleState:
    """All the ensemble learns; a pytree (vmap over seeds). Parameter leaves lead with members.

    ``holdout_losses`` is each member's hold-out MSE (normalised targets) after the last
    training call (+inf before the first); ``elite_indices`` the ``elites`` best members,
    best first. ``steps`` / ``epochs`` / ``calls`` count gradient steps, epochs and calls.
    """

    params: PyTree
    opt_state: optax.OptState
    normaliser: Normaliser
    elite_indices: jax.Array
    holdout_losses: jax.Array
    steps: jax.Array
    epochs: jax.Array
    calls: jax.Array

    @property
    def obs_size(self) -> int:
        return int(self.normaliser.target_mean.shape[-1]) - 1

    @property
    def input_size(self) -> int:
        return int(self.normaliser.input_mean.shape[-1])


# --------------------------------------------------------------------------- network


class GaussianMember(nn.Module):
    """One member: MLP → (mean, log-variance), log-variance soft-clamped to learned bounds."""

    hidden: Sequence[int]
    out_size: int
    activation: str = "silu"
    init_max_logvar: float = 0.5
    init_min_logvar: float = -10.0

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.out_size, self.activation, name="mlp")(x)
        mean, raw_logvar = jnp.split(out, 2, axis=-1)
        max_logvar = self.param("max_logvar", nn.initializers.constant(self.init_max_logvar), (self.out_size,))
        min_logvar = self.param("min_logvar", nn.initializers.constant(self.init_min_logvar), (self.out_size,))
        logvar = max_logvar - nn.softplus(max_logvar - raw_logvar)
        logvar = min_logvar + nn.softplus(logvar - min_logvar)
        return mean, logvar


def _member(config: EnsembleConfig, target_size: int) -> GaussianMember:
    return GaussianMember(
        config.hidden,
        target_size,
        config.activation_name,
        float(config.init_max_logvar),
        float(config.init_min_logvar),
    )


def _optimizer(config: EnsembleConfig) -> optax.GradientTransformation:
    return optax.adam(config.lr)


def apply_members(config: EnsembleConfig, params: PyTree, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Normalised (mean, logvar) of every member: ``x`` is (M, B, D), outputs are (M, B, T)."""
    target_size = params["params"]["max_logvar"].shape[-1]
    return jax.vmap(_member(config, target_size).apply)(params, x)


def init(config: EnsembleConfig, key: jax.Array, obs_size: int, action_size: int) -> EnsembleState:
    """Fresh ensemble: members initialised with independent keys, identity normaliser."""
    for name, value in (("obs_size", obs_size), ("action_size", action_size)):
        if not _is_int(value) or value <= 0:
            raise ValueError(f"ensemble init: {name} must be an int > 0, got {value!r}")
    in_size, target_size = obs_size + action_size, obs_size + 1
    keys = jax.random.split(key, config.members)
    dummy = jnp.zeros((1, in_size), jnp.float32)
    params = jax.vmap(lambda k: _member(config, target_size).init(k, dummy))(keys)
    return EnsembleState(
        params=params,
        opt_state=_optimizer(config).init(params),
        normaliser=Normaliser(
            input_mean=jnp.zeros((in_size,), jnp.float32),
            input_std=jnp.ones((in_size,), jnp.float32),
            target_mean=jnp.zeros((target_size,), jnp.float32),
            target_std=jnp.ones((target_size,), jnp.float32),
        ),
        elite_indices=jnp.arange(config.elites, dtype=jnp.int32),
        holdout_losses=jnp.full((config.members,), jnp.inf, jnp.float32),
        steps=jnp.zeros((), jnp.int32),
        epochs=jnp.zeros((), jnp.int32),
        calls=jnp.zeros((), jnp.int32),
    )


# --------------------------------------------------------------------------- data


def make_inputs_targets(
    obs: jax.Array, action: jax.Array, reward: jax.Array, next_obs: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Model data from transitions: inputs ``[o, a]`` and targets ``[r, o' - o]``."""
    obs = jnp.asarray(obs, jnp.float32)
    reward = jnp.asarray(reward, jnp.float32).reshape(obs.shape[:-1] + (1,))
    inputs = jnp.concatenate([obs, jnp.asarray(action, jnp.float32)], axis=-1)
    targets = jnp.concatenate([reward, jnp.asarray(next_obs, jnp.float32) - obs], axis=-1)
    return inputs, targets


def holdout_rows(config: EnsembleConfig, capacity: int) -> int:
    """Static number of rows the hold-out evaluation runs on (a mask selects the real ones)."""
    return max(1, min(config.max_holdout, int(math.floor(config.holdout_ratio * capacity))))


def split(
    config: EnsembleConfig, capacity: int, valid_count: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Random split of rows ``[0, valid_count)``: ``(perm, n_holdout, n_train)``.

    ``perm`` (capacity,) lists the valid rows in random order, then the padding rows;
    ``perm[:n_holdout]`` is the hold-out and ``perm[n_holdout:n_holdout + n_train]`` the
    training rows. :func:`train` calls this with ``jax.random.split(key)[0]``.
    """
    valid = jnp.clip(jnp.asarray(valid_count, jnp.int32), 0, capacity)
    u = jax.random.uniform(key, (capacity,))
    u = jnp.where(jnp.arange(capacity) < valid, u, 2.0)  # padding after every valid row
    perm = jnp.argsort(u).astype(jnp.int32)
    n_hold = jnp.floor(config.holdout_ratio * valid.astype(jnp.float32)).astype(jnp.int32)
    n_hold = jnp.minimum(jnp.maximum(n_hold, 1), config.max_holdout)
    n_hold = jnp.minimum(n_hold, valid)
    return perm, n_hold, valid - n_hold


def _masked_moments(x: jax.Array, mask: jax.Array, min_std: float) -> tuple[jax.Array, jax.Array]:
    count = jnp.maximum(jnp.sum(mask), 1).astype(jnp.float32)
    m = mask[:, None]
    mean = jnp.sum(jnp.where(m, x, 0.0), axis=0) / count
    var = jnp.sum(jnp.where(m, (x - mean) ** 2, 0.0), axis=0) / count
    std = jnp.sqrt(var)
    return mean, jnp.where(std < min_std, 1.0, std)


# --------------------------------------------------------------------------- losses


def _kernels(params: PyTree, n_hidden: int) -> list[jax.Array]:
    mlp = params["params"]["mlp"]
    return [mlp[f"hidden_{i}"]["kernel"] for i in range(n_hidden)] + [mlp["out"]["kernel"]]


def _mse(mean: jax.Array, y: jax.Array) -> jax.Array:
    return jnp.mean((mean - y) ** 2, axis=-1)


def _nll(mean: jax.Array, logvar: jax.Array, y: jax.Array) -> jax.Array:
    """MBPO's per-row Gaussian loss (no ½, no log 2π): mean_t (μ - y)² e^{-v} + v."""
    return jnp.mean((mean - y) ** 2 * jnp.exp(-logvar) + logvar, axis=-1)


def loss_fn(config: EnsembleConfig, params: PyTree, x: jax.Array, y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Training loss over all members, and each member's mean NLL (M,).

    ``x`` (M, B, D), ``y`` (M, B, T) are normalised; the total is
    ``Σ_m NLL_m + c (Σ max_logvar - Σ min_logvar) + Σ_l decay_l ½ Σ W_l²``.
    """
    mean, logvar = apply_members(config, params, x)
    nll = jnp.mean(_nll(mean, logvar, y), axis=-1)
    p = params["params"]
    bound = config.logvar_bound_coef * (jnp.sum(p["max_logvar"]) - jnp.sum(p["min_logvar"]))
    decay = sum(
        d * 0.5 * jnp.sum(w**2) for d, w in zip(config.layer_decays, _kernels(params, len(config.hidden))) if d > 0
    )
    return jnp.sum(nll) + bound + decay, nll


def holdout_mse(config: EnsembleConfig, params: PyTree, x: jax.Array, y: jax.Array, mask: jax.Array) -> jax.Array:
    """Per-member MSE (M,) of the mean over the masked rows of normalised ``x`` (H, D), ``y``."""
    m = config.members
    mean, _ = apply_members(config, params, jnp.broadcast_to(x, (m,) + x.shape))
    err = jnp.where(mask[None], _mse(mean, y[None]), 0.0)
    return jnp.sum(err, axis=-1) / jnp.maximum(jnp.sum(mask), 1).astype(jnp.float32)


# --------------------------------------------------------------------------- train


def _select_members(take: jax.Array, new: PyTree, old: PyTree) -> PyTree:
    def pick(a, b):
        return jnp.where(take.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

    return jax.tree_util.tree_map(pick, new, old)


def _prepare(config: EnsembleConfig, state: EnsembleState, inputs, targets, valid_count, key) -> dict:
    """What every epoch of one training call reads: the normalised rows, the split, the hold-out, the
    steps an epoch and the loop's key (`train`)."""
    capacity, in_size = inputs.shape
    target_size = targets.shape[-1]
    if in_size != state.input_size or target_size != state.obs_size + 1:
        raise ValueError(
            f"ensemble train: inputs/targets of width {in_size}/{target_size} do not match the "
            f"state's {state.input_size}/{state.obs_size + 1}"
        )
    if targets.shape[0] != capacity:
        raise ValueError(
            f"ensemble train: inputs and targets need the same rows, got {capacity} and {targets.shape[0]}"
        )
    split_key, loop_key = jax.random.split(key)
    perm, n_hold, n_train = split(config, capacity, valid_count, split_key)
    valid = n_hold + n_train
    rank = jnp.zeros((capacity,), jnp.int32).at[perm].set(jnp.arange(capacity, dtype=jnp.int32))
    row_valid = jnp.arange(capacity) < valid
    inputs = jnp.where(row_valid[:, None], jnp.asarray(inputs, jnp.float32), 0.0)
    targets = jnp.where(row_valid[:, None], jnp.asarray(targets, jnp.float32), 0.0)

    train_rows = (rank >= n_hold) & (rank < valid)
    in_mean, in_std = _masked_moments(inputs, train_rows, config.min_std)
    tg_mean, tg_std = _masked_moments(targets, train_rows, config.min_std)
    xn = (inputs - in_mean) / in_std
    yn = (targets - tg_mean) / tg_std

    h = holdout_rows(config, capacity)
    hold_idx = perm[:h]
    steps_per_epoch = (n_train + config.batch_size - 1) // config.batch_size
    if config.max_steps_per_epoch is not None:
        steps_per_epoch = jnp.minimum(steps_per_epoch, config.max_steps_per_epoch)
    return {
        "xn": xn,
        "yn": yn,
        "perm": perm,
        "n_hold": n_hold,
        "n_train": n_train,
        "x_hold": xn[hold_idx],
        "y_hold": yn[hold_idx],
        "hold_mask": jnp.arange(h) < n_hold,
        "steps_per_epoch": steps_per_epoch,
        "normaliser": Normaliser(in_mean, in_std, tg_mean, tg_std),
        "loop_key": loop_key,
    }


def _start(config: EnsembleConfig, state: EnsembleState, prep: dict) -> tuple:
    """The epoch loop's carry before its first epoch: (epoch, epochs without improvement, params, Adam
    state, best params, best loss, best epoch, key, last epoch's NLL)."""
    m = config.members
    return (
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        state.params,
        state.opt_state,
        state.params,
        jnp.full((m,), jnp.inf, jnp.float32),
        jnp.zeros((m,), jnp.int32),
        prep["loop_key"],
        jnp.zeros((m,), jnp.float32),
    )


def _training(config: EnsembleConfig, carry) -> jax.Array:
    """Whether a call goes on to another epoch: below max_epochs and within its patience."""
    epoch, since = carry[0], carry[1]
    return (epoch < config.max_epochs) & (since < config.patience)


def _epoch(config: EnsembleConfig, prep: dict, carry) -> tuple:
    """One epoch: `steps_per_epoch` gradient steps, then the hold-out loss and the early-stop count."""
    m = config.members
    optimizer = _optimizer(config)
    grad_fn = jax.value_and_grad(lambda p, x, y: loss_fn(config, p, x, y), has_aux=True)
    n_hold, n_train, perm = prep["n_hold"], prep["n_train"], prep["perm"]

    def grad_step(_, inner):
        params, opt_state, key, nll_sum = inner
        key, sub = jax.random.split(key)
        pos = n_hold + jax.random.randint(sub, (m, config.batch_size), 0, jnp.maximum(n_train, 1))
        idx = perm[pos]
        (_, nll), grads = grad_fn(params, prep["xn"][idx], prep["yn"][idx])
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, key, nll_sum + nll

    epoch, since, params, opt_state, best_params, best_loss, best_epoch, key, _ = carry
    steps = prep["steps_per_epoch"]
    params, opt_state, key, nll_sum = jax.lax.fori_loop(
        0, steps, grad_step, (params, opt_state, key, jnp.zeros((m,), jnp.float32))
    )
    loss = holdout_mse(config, params, prep["x_hold"], prep["y_hold"], prep["hold_mask"])
    improved = loss < best_loss * (1.0 - config.improvement)
    epoch = epoch + 1
    best_params = _select_members(improved, params, best_params)
    best_loss = jnp.where(improved, loss, best_loss)
    best_epoch = jnp.where(improved, epoch, best_epoch)
    since = jnp.where(jnp.any(improved), 0, since + 1)
    train_nll = nll_sum / jnp.maximum(steps, 1).astype(jnp.float32)
    return epoch, since, params, opt_state, best_params, best_loss, best_epoch, key, train_nll


def _finish(config: EnsembleConfig, state: EnsembleState, prep: dict, carry) -> tuple[EnsembleState, Metrics]:
    """Each member restored to its best epoch, the elites chosen, the call's metrics."""
    epochs, _, _, opt_state, params, best_loss, best_epoch, _, train_nll = carry
    elites = jnp.argsort(best_loss)[: config.elites].astype(jnp.int32)
    n_steps = epochs * prep["steps_per_epoch"]
    new_state = EnsembleState(
        params=params,
        opt_state=opt_state,
        normaliser=prep["normaliser"],
        elite_indices=elites,
        holdout_losses=best_loss,
        steps=state.steps + n_steps.astype(jnp.int32),
        epochs=state.epochs + epochs,
        calls=state.calls + 1,
    )
    metrics = {
        "holdout_loss": jnp.mean(best_loss[elites]),
        "holdout_losses": best_loss,
        "train_loss": jnp.mean(train_nll),
        "elite_indices": elites,
        "epochs_trained": epochs,
        "steps": n_steps.astype(jnp.int32),
        "best_epoch": best_epoch,
        "n_train": prep["n_train"],
        "n_holdout": prep["n_hold"],
    }
    return new_state, metrics


def train(
    config: EnsembleConfig,
    state: EnsembleState,
    inputs: jax.Array,
    targets: jax.Array,
    valid_count: jax.Array,
    key: jax.Array,
) -> tuple[EnsembleState, Metrics]:
    """One model-training call on rows ``[0, valid_count)`` of fixed-capacity data.

    ``inputs`` (N, obs+act) are ``[o, a]`` and ``targets`` (N, 1+obs) are ``[r, Δo]``
    (:func:`make_inputs_targets`); rows from ``valid_count`` on are padding and never
    influence the result (they are zeroed first). ``valid_count`` may be traced. Jit with
    ``static_argnums=0``. Returns the new state and metrics: ``holdout_loss`` (mean hold-out
    MSE of the elites), ``train_loss`` (mean member NLL over the last epoch), ``holdout_losses``
    (M,), ``elite_indices``, ``epochs_trained``, ``steps``, ``best_epoch`` (M,, 0 = never
    improved), ``n_train``, ``n_holdout``.
    """
    prep = _prepare(config, state, inputs, targets, valid_count, key)
    carry = jax.lax.while_loop(
        lambda c: _training(config, c), lambda c: _epoch(config, prep, c), _start(config, state, prep)
    )
    return _finish(config, state, prep, carry)


def train_many(
    config: EnsembleConfig, states, inputs, targets, valid_counts, keys, together: int = 0
) -> tuple[EnsembleState, Metrics]:
    """`train` of each of a batch of models (every argument with a leading axis of models), each with
    its own early stopping, without the batch's slowest call setting every call's length: the epochs
    run batched only while more than `together` calls train on (a batched loop runs its body for
    every member until the last stops), then each call still training finishes its own epochs one
    model after another, and a call that has stopped does no more epochs. `together` 0: one after
    another from the start (no call computes an epoch it does not keep; what a compute-bound CPU
    wants), larger: fewer, wider steps (what a GPU, whose width is cheap, wants)."""
    prep = jax.vmap(_prepare, in_axes=(None, 0, 0, 0, 0, 0))(config, states, inputs, targets, valid_counts, keys)
    carry = jax.vmap(_start, in_axes=(None, 0, 0))(config, states, prep)
    training = jax.vmap(lambda c: _training(config, c))
    if together > 0:

        def epoch_together(c):
            new = jax.vmap(lambda p, c: _epoch(config, p, c))(prep, c)
            going = training(c)
            return jax.tree.map(lambda n, o: jnp.where(going.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, c)

        carry = jax.lax.while_loop(lambda c: jnp.sum(training(c)) > together, epoch_together, carry)
    carry = jax.lax.map(
        lambda a: jax.lax.while_loop(lambda c: _training(config, c), lambda c: _epoch(config, a[0], c), a[1]),
        (prep, carry),
    )
    return jax.vmap(_finish, in_axes=(None, 0, 0, 0))(config, states, prep, carry)


# --------------------------------------------------------------------------- predict


def predict_moments(
    config: EnsembleConfig, state: EnsembleState, obs: jax.Array, action: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Every member's mean and variance of ``[r, Δo]`` in raw units, each (M, *batch, 1+obs)."""
    norm = state.normaliser
    x = jnp.concatenate([jnp.asarray(obs, jnp.float32), jnp.asarray(action, jnp.float32)], axis=-1)
    batch_shape = x.shape[:-1]
    x = ((x - norm.input_mean) / norm.input_std).reshape((-1, x.shape[-1]))
    mean, logvar = apply_members(config, state.params, jnp.broadcast_to(x, (config.members,) + x.shape))
    mean = mean * norm.target_std + norm.target_mean
    var = jnp.exp(logvar) * norm.target_std**2
    out_shape = (config.members,) + batch_shape + (mean.shape[-1],)
    return mean.reshape(out_shape), var.reshape(out_shape)


def sample_elites(config: EnsembleConfig, state: EnsembleState, key: jax.Array, shape) -> jax.Array:
    """Member indices drawn uniformly among the elites, of the given shape."""
    pick = jax.random.randint(key, shape, 0, config.elites)
    return state.elite_indices[pick]


def predict(
    config: EnsembleConfig,
    state: EnsembleState,
    obs: jax.Array,
    action: jax.Array,
    key: jax.Array,
    member_idx: Optional[jax.Array] = None,
    deterministic: bool = False,
) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
    """One model step for a batch: ``(next_obs, reward, info)``.

    Each row uses one member: ``member_idx`` (shape ``batch`` or scalar) if given, else one
    drawn uniformly among the elites per row. The row's ``[r, Δo]`` is drawn from that member's
    Gaussian (its mean if ``deterministic``, a static flag), de-normalised, and
    ``next_obs = obs + Δo``. ``info``: ``member`` (batch), ``mean`` and ``var`` (batch, 1+obs)
    of the chosen member, ``elite_spread`` (batch): the std across the elites' means of the image
    motion Δo[:2], RMS over its two axes.
    """
    obs = jnp.asarray(obs, jnp.float32)
    batch_shape = obs.shape[:-1]
    member_key, noise_key = jax.random.split(key)
    if member_idx is None:
        member = sample_elites(config, state, member_key, batch_shape)
    else:
        member = jnp.broadcast_to(jnp.asarray(member_idx, jnp.int32), batch_shape)
    means, variances = predict_moments(config, state, obs, action)  # (M, *batch, T)
    flat_member = member.reshape(-1)
    rows = jnp.arange(flat_member.shape[0])
    t = means.shape[-1]
    mean = means.reshape((config.members, -1, t))[flat_member, rows].reshape(batch_shape + (t,))
    var = variances.reshape((config.members, -1, t))[flat_member, rows].reshape(batch_shape + (t,))
    if deterministic:
        sample = mean
    else:
        sample = mean + jnp.sqrt(var) * jax.random.normal(noise_key, mean.shape)
    reward, delta = sample[..., 0], sample[..., 1:]
    # the elites' disagreement on the step's image motion (Δo[:2]): large off the data they share
    spread = jnp.sqrt(jnp.mean(jnp.var(means[state.elite_indices][..., 1:3], axis=0), axis=-1))
    return obs + delta, reward, {"member": member, "mean": mean, "var": var, "elite_spread": spread}
