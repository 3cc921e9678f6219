"""Soft Actor-Critic (Haarnoja et al. 2018, with learned temperature) as pure functions.

Static things (config, sizes, network modules, optimisers) live in the frozen,
hashable :class:`SAC` spec; everything that changes during training lives in
the :class:`SACState` pytree. So a spec can be closed over (or passed as a
static argument) in ``jit``, and states can be ``vmap``-ed over seeds.

Actions live in [-1, 1] (tanh squashing); the caller scales them to the robot.
Each paper equation is one small function:

* :func:`soft_td_target`   y = r + γ (1 - d) (min_i Q'_i(s', a') - α log π(a'|s'))
* :func:`critic_loss`      J_Q = Σ_i ½ E[(Q_i(s, a) - y)²]
* :func:`actor_loss`       J_π = E[α log π(a|s) - min_i Q_i(s, a)],  a ~ π(·|s)
* :func:`alpha_loss`       J_α = E[-log α (log π(a|s) + H̄)]
* :func:`polyak_update`    θ' ← (1 - τ) θ' + τ θ
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Callable

import distrax
import jax
import jax.numpy as jnp
import optax
from flax import struct

from ipk_jax.agents.networks import (
    ACTIVATIONS,
    INITS,
    LOG_STD_MAX,
    LOG_STD_MIN,
    GaussianActor,
    TwinQ,
)

PyTree = Any
Batch = Any  # an ipk_jax.agents.base.Transition of B rows
Metrics = dict[str, jax.Array]


# --------------------------------------------------------------------------- config


def _positive_finite(name: str, value: float) -> None:
    if not isinstance(value, numbers.Real) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"SACConfig.{name} must be a finite number > 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters; defaults are the paper's (Adam 3e-4, 2x256, γ 0.99, H̄ -2)."""

    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics."""
    alpha_lr: float = 3e-4
    """Adam learning rate of the temperature."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actor and the critics."""
    activation: str = "relu"
    """Hidden activation: relu, tanh, elu, gelu or silu."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    target_entropy: float | None = None
    """Entropy the temperature steers the policy towards; None: the algorithm's default (SAC and
    MBPO: −dim(A), the standard heuristic; IPK-MBPO: the paper's −2)."""
    init_alpha: float = 1.0
    """Initial temperature."""
    batch_size: int = 256
    """Transitions per gradient update."""
    log_std_min: float = LOG_STD_MIN
    """Lower clip of the actor's log standard deviation."""
    log_std_max: float = LOG_STD_MAX
    """Upper clip of the actor's log standard deviation."""
    weight_init: str = "torch"
    """Initialisation of every layer: torch (PyTorch's nn.Linear, as Stable-Baselines3's SAC has:
    uniform in ±1/√fan_in) or lecun (flax's default, 3x the variance). On this robot's unnormalised
    observations (|w|, |l| up to 48) lecun's actor starts saturated and nearly deterministic
    (log π ≈ 19 at a typical state, against −0.7 with torch's), and SAC learned 150–250 return
    per epoch slower (docs/measurements.md, "The baselines against a standard SAC")."""
    critic_layer_norm: bool | None = None
    """LayerNorm in the critics' hidden layers (as DroQ and RLPD): keeps Q bounded at high
    update-to-data ratios. None takes the algorithm's default (SAC off; MBPO and IPK-MBPO on)."""

    def __post_init__(self) -> None:
        # Lists (and numpy ints) would make the config unhashable or odd as a
        # static jit argument; normalise integer-like values to plain ints.
        if isinstance(self.hidden, (list, tuple)) and all(
            isinstance(h, numbers.Integral) and not isinstance(h, bool) for h in self.hidden
        ):
            object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if isinstance(self.batch_size, numbers.Integral) and not isinstance(self.batch_size, bool):
            object.__setattr__(self, "batch_size", int(self.batch_size))
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field and its allowed range."""
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            _positive_finite(name, getattr(self, name))
        if (
            not isinstance(self.hidden, tuple)
            or len(self.hidden) == 0
            or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in self.hidden)
        ):
            raise ValueError(f"SACConfig.hidden must be a non-empty tuple of positive ints, got {self.hidden!r}")
        if self.weight_init not in INITS:
            raise ValueError(f"SACConfig.weight_init must be one of {list(INITS)}, got {self.weight_init!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"SACConfig.activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if not isinstance(self.gamma, (int, float)) or not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"SACConfig.gamma must be in (0, 1], got {self.gamma!r}")
        if not isinstance(self.tau, (int, float)) or not 0.0 < self.tau <= 1.0:
            raise ValueError(f"SACConfig.tau must be in (0, 1], got {self.tau!r}")
        if self.target_entropy is not None and (
            not isinstance(self.target_entropy, (int, float)) or not math.isfinite(self.target_entropy)
        ):
            raise ValueError(f"SACConfig.target_entropy must be a finite number, got {self.target_entropy!r}")
        if not isinstance(self.batch_size, int) or isinstance(self.batch_size, bool) or self.batch_size <= 0:
            raise ValueError(f"SACConfig.batch_size must be an int > 0, got {self.batch_size!r}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(
                f"SACConfig.log_std_min must be < log_std_max, got {self.log_std_min!r} >= {self.log_std_max!r}"
            )


# --------------------------------------------------------------------------- penalty


@dataclasses.dataclass(frozen=True)
class PolicyPenalty:
    """A per-state penalty on the current policy for KL-regularised SAC (IPK-MBPO, docs/method.md §6.7).

    ``fn(actor_params, obs) -> (B,)``, e.g. KL(G_bas(s) ‖ π(s)), is differentiable in the actor's
    parameters. With weight ζ and offset D0 the critic learns the shaped reward
    ``r − ζ (fn(s) + D0)`` on every row (fn at the row's state, current actor, no gradient), and
    the actor's loss gains ``ζ fn(s)`` beside ``α log π``. ``weight = 0`` gives plain SAC.
    """

    fn: Callable[[PyTree, jax.Array], jax.Array]
    weight: jax.Array
    offset: jax.Array


# --------------------------------------------------------------------------- state


@struct.dataclass
class SACKnobs:
    """The settings SAC reads from its state rather than its static spec, so that one compiled
    program can run configurations that differ in them (``ipk_jax.family``): each is a (possibly
    batched) array, filled from the config by :func:`init`."""

    target_entropy: jax.Array  # float32, H̄
    critic_layer_norm: jax.Array  # bool: LayerNorm on in the critics (their LayerNorm layers must exist)
    updates_per_step: jax.Array  # int32, G; updates past it are masked out (see `update_many`)

    @classmethod
    def of(cls, sac: "SAC", updates_per_step: int = 1) -> "SACKnobs":
        return cls(
            jnp.float32(sac.target_entropy), jnp.bool_(bool(sac.config.critic_layer_norm)), jnp.int32(updates_per_step)
        )


@struct.dataclass
class SACState:
    """Everything SAC learns or accumulates; a pytree, so it can be vmapped over seeds."""

    actor_params: PyTree
    critic_params: PyTree
    target_critic_params: PyTree
    log_alpha: jax.Array
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    step: jax.Array
    knobs: SACKnobs


@dataclasses.dataclass(frozen=True)
class SAC:
    """Static SAC spec: config and sizes; builds modules and optimisers on demand.

    Frozen and hashable, so it can be closed over or passed as a static jit
    argument; the module-level functions take it as their first argument.
    """

    config: SACConfig
    obs_size: int
    action_size: int

    def __post_init__(self) -> None:
        for name in ("obs_size", "action_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"SAC.{name} must be an int > 0, got {value!r}")

    @property
    def target_entropy(self) -> float:
        """The configured target entropy, or −dim(A) where it is None."""
        c = self.config.target_entropy
        return -float(self.action_size) if c is None else float(c)

    @property
    def actor(self) -> GaussianActor:
        c = self.config
        return GaussianActor(c.hidden, self.action_size, c.activation, c.log_std_min, c.log_std_max, c.weight_init)

    @property
    def critic(self) -> TwinQ:
        return TwinQ(
            self.config.hidden,
            self.config.activation,
            layer_norm=bool(self.config.critic_layer_norm),
            weight_init=self.config.weight_init,
        )

    # Adam on the parameters raveled into one vector (optax.flatten): the same arithmetic, one fused
    # step instead of one a parameter array (fewer kernels per update on a GPU).
    @property
    def actor_optimizer(self) -> optax.GradientTransformation:
        return optax.flatten(optax.adam(self.config.actor_lr))

    @property
    def critic_optimizer(self) -> optax.GradientTransformation:
        return optax.flatten(optax.adam(self.config.critic_lr))

    @property
    def alpha_optimizer(self) -> optax.GradientTransformation:
        return optax.adam(self.config.alpha_lr)


def init(sac: SAC, key: jax.Array, updates_per_step: int = 1) -> SACState:
    """Fresh parameters and optimiser states; the target critic starts as a copy. The knobs
    (`SACKnobs`) come from the spec's config and `updates_per_step` (G)."""
    actor_key, critic_key = jax.random.split(key)
    obs = jnp.zeros((1, sac.obs_size), jnp.float32)
    action = jnp.zeros((1, sac.action_size), jnp.float32)
    actor_params = sac.actor.init(actor_key, obs)
    critic_params = sac.critic.init(critic_key, obs, action)
    log_alpha = jnp.asarray(math.log(sac.config.init_alpha), jnp.float32)
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=jax.tree_util.tree_map(jnp.copy, critic_params),
        log_alpha=log_alpha,
        actor_opt_state=sac.actor_optimizer.init(actor_params),
        critic_opt_state=sac.critic_optimizer.init(critic_params),
        alpha_opt_state=sac.alpha_optimizer.init(log_alpha),
        step=jnp.zeros((), jnp.int32),
        knobs=SACKnobs.of(sac, updates_per_step),
    )


def q_values(sac: SAC, critic_params: PyTree, knobs: SACKnobs, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Q_i(s, a) of every critic, shape (num_critics, B); LayerNorm as the knobs say."""
    return sac.critic.apply(critic_params, obs, action, knobs.critic_layer_norm)


# --------------------------------------------------------------------------- policy


def actor_gaussian(sac: SAC, actor_params: PyTree, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The PRE-tanh diagonal Gaussian ``(mean, std)``; the fusion controller needs it unsquashed."""
    return sac.actor.apply(actor_params, obs)


def squashed_gaussian(mean: jax.Array, std: jax.Array) -> distrax.Distribution:
    """tanh(N(mean, diag std²)); its log_prob includes the tanh Jacobian correction.

    Shared with the fusion controller, which squashes a fused Gaussian the same way.
    """
    return distrax.Transformed(distrax.MultivariateNormalDiag(mean, std), distrax.Block(distrax.Tanh(), 1))


def sample_action(
    sac: SAC, actor_params: PyTree, obs: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array, tuple[jax.Array, jax.Array]]:
    """Reparameterised tanh-Gaussian sample: ``(action, log_prob, (mean, std))``.

    The log-prob comes from the pre-tanh sample (no atanh), so it stays
    accurate when the action saturates near ±1.
    """
    mean, std = actor_gaussian(sac, actor_params, obs)
    action, log_prob = squashed_gaussian(mean, std).sample_and_log_prob(seed=key)
    return action, log_prob, (mean, std)


def deterministic_action(sac: SAC, actor_params: PyTree, obs: jax.Array) -> jax.Array:
    """tanh(mean): the evaluation action."""
    mean, _ = actor_gaussian(sac, actor_params, obs)
    return jnp.tanh(mean)


# --------------------------------------------------------------------------- losses


def _per_row(x: jax.Array) -> jax.Array:
    """Reward/done as shape (B,), accepting (B,) or (B, 1)."""
    x = jnp.asarray(x, jnp.float32)
    return x[..., 0] if x.ndim == 2 and x.shape[-1] == 1 else x


def soft_td_target(
    reward: jax.Array,
    done: jax.Array,
    next_q: jax.Array,
    next_log_prob: jax.Array,
    alpha: jax.Array,
    gamma: float,
) -> jax.Array:
    """y = r + γ (1 - done) (min_i Q'_i - α log π); ``done`` = terminated only, not truncated.

    ``next_q`` has shape (num_critics, B).
    """
    soft_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
    return reward + gamma * (1.0 - done) * soft_value


def critic_loss(
    sac: SAC,
    critic_params: PyTree,
    target_critic_params: PyTree,
    actor_params: PyTree,
    log_alpha: jax.Array,
    batch: Batch,
    key: jax.Array,
    penalty: PolicyPenalty | None = None,
    knobs: SACKnobs | None = None,
) -> tuple[jax.Array, Metrics]:
    """J_Q = Σ_i ½ mean_B (Q_i(s, a) - y)², y from the target critics at a' ~ π(·|s').

    ``key`` is used directly to draw a'. The target is a constant (stop_gradient). A ``penalty``
    shapes the reward: r − weight (fn(s) + offset).
    """
    reward = _per_row(batch.reward)
    if penalty is not None:
        reward = reward - penalty.weight * (penalty.fn(actor_params, batch.obs) + penalty.offset)
    done = _per_row(batch.done)
    next_action, next_log_prob, _ = sample_action(sac, actor_params, batch.next_obs, key)
    knobs = SACKnobs.of(sac) if knobs is None else knobs
    next_q = q_values(sac, target_critic_params, knobs, batch.next_obs, next_action)
    alpha = jnp.exp(log_alpha)
    target = jax.lax.stop_gradient(soft_td_target(reward, done, next_q, next_log_prob, alpha, sac.config.gamma))
    q = q_values(sac, critic_params, knobs, batch.obs, batch.action)
    loss = 0.5 * jnp.sum(jnp.mean((q - target[None]) ** 2, axis=-1))
    return loss, {"q_mean": jnp.mean(q), "target_mean": jnp.mean(target)}


def actor_loss(
    sac: SAC,
    actor_params: PyTree,
    critic_params: PyTree,
    log_alpha: jax.Array,
    obs: jax.Array,
    key: jax.Array,
    penalty: PolicyPenalty | None = None,
    knobs: SACKnobs | None = None,
) -> tuple[jax.Array, Metrics]:
    """J_π = mean_B (α log π(a|s) - min_i Q_i(s, a) [+ weight fn(s)]), a reparameterised from ``key``.

    Gradients flow through the action (and the penalty) into the actor only (critic params and α
    are held fixed by the caller differentiating w.r.t. ``actor_params``).
    """
    action, log_prob, _ = sample_action(sac, actor_params, obs, key)
    knobs = SACKnobs.of(sac) if knobs is None else knobs
    q = jnp.min(q_values(sac, critic_params, knobs, obs, action), axis=0)
    alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))
    per_row = alpha * log_prob - q
    metrics = {"log_prob": log_prob, "entropy": -jnp.mean(log_prob)}
    if penalty is not None:
        value = penalty.fn(actor_params, obs)
        per_row = per_row + jax.lax.stop_gradient(penalty.weight) * value
        metrics["penalty"] = jnp.mean(value)
    return jnp.mean(per_row), metrics


def alpha_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy) -> jax.Array:
    """J_α = mean(-log α (log π + H̄)): α grows when the entropy -log π is below H̄.

    Parameterised by log α so α stays positive under unconstrained Adam steps.
    """
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def polyak_update(target: PyTree, online: PyTree, tau: float) -> PyTree:
    """θ' ← (1 - τ) θ' + τ θ: the slowly moving target critic."""
    return optax.incremental_update(online, target, tau)


# --------------------------------------------------------------------------- update


def optimiser_step(
    optimizer: optax.GradientTransformation, loss_fn, params: PyTree, opt_state: optax.OptState, has_aux: bool = True
):
    """One gradient step on `loss_fn(params)` (-> (loss, aux), or the loss alone without `has_aux`):
    returns (what `loss_fn` returned, the new params, the new optimiser state)."""
    out, grads = jax.value_and_grad(loss_fn, has_aux=has_aux)(params)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return out, optax.apply_updates(params, updates), opt_state


def update(
    sac: SAC, state: SACState, batch: Batch, key: jax.Array, penalty: PolicyPenalty | None = None
) -> tuple[SACState, Metrics]:
    """One SAC step: critic, then actor (on the new critic), then α, then polyak target.

    The α step uses the log-probs drawn in the actor step (pre-update actor). ``penalty``: see
    :class:`PolicyPenalty` (None: plain SAC).
    """
    critic_key, actor_key = jax.random.split(key)

    with jax.named_scope("critic"):
        (c_loss, c_aux), critic_params, critic_opt_state = optimiser_step(
            sac.critic_optimizer,
            lambda p: critic_loss(
                sac,
                p,
                state.target_critic_params,
                state.actor_params,
                state.log_alpha,
                batch,
                critic_key,
                penalty,
                state.knobs,
            ),
            state.critic_params,
            state.critic_opt_state,
        )
    with jax.named_scope("actor"):
        (a_loss, a_aux), actor_params, actor_opt_state = optimiser_step(
            sac.actor_optimizer,
            lambda p: actor_loss(sac, p, critic_params, state.log_alpha, batch.obs, actor_key, penalty, state.knobs),
            state.actor_params,
            state.actor_opt_state,
        )
    al_loss, log_alpha, alpha_opt_state = optimiser_step(
        sac.alpha_optimizer,
        lambda p: alpha_loss(p, a_aux["log_prob"], state.knobs.target_entropy),
        state.log_alpha,
        state.alpha_opt_state,
        has_aux=False,
    )

    new_state = SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=polyak_update(state.target_critic_params, critic_params, sac.config.tau),
        log_alpha=log_alpha,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        alpha_opt_state=alpha_opt_state,
        step=state.step + 1,
        knobs=state.knobs,
    )
    metrics = {
        "critic_loss": c_loss,
        "actor_loss": a_loss,
        "alpha_loss": al_loss,
        "alpha": jnp.exp(log_alpha),
        "entropy": a_aux["entropy"],
        "q_mean": c_aux["q_mean"],
    }
    if penalty is not None:
        metrics["penalty"] = a_aux["penalty"]
    return new_state, metrics


def update_many(
    sac: SAC,
    state: SACState,
    sample_fn: Callable[[jax.Array], Batch],
    key: jax.Array,
    num_updates: int,
    penalty: PolicyPenalty | None = None,
    masked: bool = False,
) -> tuple[SACState, Metrics]:
    """``num_updates`` (static G) SAC steps in one ``lax.scan``, a fresh batch each.

    ``sample_fn(key) -> batch`` typically closes over the replay buffer(s), e.g.
    ``lambda k: replay.sample_mixed(env_buf, model_buf, k, bs, ratio)[0]``. Update i draws from
    ``fold_in(key, i)``, so the first g updates of a longer scan are those of a scan of g.
    With ``masked`` only the first ``state.knobs.updates_per_step`` updates change the state (the
    others are computed and dropped): configurations of different G share one program
    (``ipk_jax.family``). Returns the final state and metrics stacked along a leading (G,) axis
    (masked updates' metrics are NaN).
    """

    def body(carry: SACState, i: jax.Array):
        sample_key, update_key = jax.random.split(jax.random.fold_in(key, i))
        with jax.named_scope("sample"):
            batch = sample_fn(sample_key)
        new, metrics = update(sac, carry, batch, update_key, penalty)
        if masked:
            active = i < carry.knobs.updates_per_step
            new = jax.tree.map(lambda n, o: jnp.where(active, n, o), new, carry)
            metrics = jax.tree.map(lambda m: jnp.where(active, m, jnp.nan), metrics)
        return new, metrics

    return jax.lax.scan(body, state, jnp.arange(num_updates))
