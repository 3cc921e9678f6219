"""IPK-MBPO's fusion controller, KL and exploitation coefficient ζ as pure functions (docs/method.md §6.5-6.8).

Each paper equation is one small function:

* :func:`weighted_kalman_fusion`  μ_fus, σ²_fus (paper eq. weighted_kalman, docs/method.md §6.5)
* :func:`fused_action`            a_fus = tanh(x), x ~ G_fus (docs/method.md §6.5)
* :func:`merge_motor_pairs`       the 4-D action Gaussian as a 2-D one, per image axis (paper
                                  §"Implementation Details", docs/method.md §6.6)
* :func:`kl_diag_gaussians`       KL(p‖q), closed form (paper eq. KL)
* :func:`zeta_loss`               −ζ (KL + D0) (paper Theorem "Exploitation Coefficient
                                  Auto-Adjustment"); :func:`zeta_update` steps it (docs/method.md §6.6)
* :func:`shaped_reward`           r_gau = ζ_bas(−KL − D0 + r_real) + ζ_real r_real (docs/method.md §6.7)
* :func:`mbpo_share`              share of MBPO tuples in a SAC batch (docs/method.md §6.8)

Static choices (which ζ rule, which sampling rule) live in the frozen, hashable :class:`ZetaConfig`;
numbers that a sweep varies (D0, the fixed ζ, the initial ζ, the dual step size) live in the
:class:`ZetaParams` pytree, so they can be traced and vmapped without recompiling; the learned ζ
lives in :class:`ZetaState`.

Spaces: G_gau is the actor's Gaussian *before* the tanh (:func:`ipk_jax.agents.sac.actor_gaussian`)
and G_bas (:func:`ipk_jax.priors.accuracy.basic_gaussian`) is built from the basic action in
[-1, 1]; as in the paper, the two are fused as they are and the sample is squashed afterwards.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import jax
import jax.numpy as jnp
from flax import struct

from ipk_jax.agents.sac.equations import squashed_gaussian

ZETA_RULES = ("dual", "tanh", "fixed")
SAMPLING_RULES = ("zeta", "fixed_half")


# --------------------------------------------------------------------------- fusion


def weighted_kalman_fusion(
    mu_gau: jax.Array,
    var_gau: jax.Array,
    mu_bas: jax.Array,
    var_bas: jax.Array,
    zeta_bas: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Weighted Kalman fusion, paper eq. weighted_kalman (docs/method.md §6.5), elementwise::

        μ_fus  = (ζ_real σ²_bas μ_gau + ζ_bas σ²_gau μ_bas) / (ζ_real σ²_bas + ζ_bas σ²_gau)
        σ²_fus = 1 / (ζ_bas / σ²_bas + ζ_real / σ²_gau),        ζ_real = 1 − ζ_bas

    This is the normalised weighted geometric mean G_bas^ζ_bas · G_gau^ζ_real (precisions add
    with weights ζ_bas, ζ_real). So ζ_bas = 1 gives G_bas and 0 gives G_gau — returned exactly,
    not up to rounding — and σ²_fus lies between the two input variances (clipped there against
    rounding). At ζ_bas = ½ the mean is eq. kalman's (the product of the two Gaussians) and the
    variance twice the product's. Variances must be > 0.
    """
    zeta_bas = jnp.asarray(zeta_bas, jnp.result_type(mu_gau, float))
    zeta_real = 1.0 - zeta_bas
    denom = zeta_real * var_bas + zeta_bas * var_gau  # > 0 for ζ in [0, 1], variances > 0
    weight_bas = jnp.clip(zeta_bas * var_gau / denom, 0.0, 1.0)
    mu = mu_gau + weight_bas * (mu_bas - mu_gau)  # = the eq.'s ratio, a convex combination
    var = var_bas * var_gau / denom  # = 1 / (ζ_bas/σ²_bas + ζ_real/σ²_gau)
    var = jnp.clip(var, jnp.minimum(var_bas, var_gau), jnp.maximum(var_bas, var_gau))
    is_gau, is_bas = zeta_bas == 0.0, zeta_bas == 1.0
    mu = jnp.where(is_gau, mu_gau, jnp.where(is_bas, mu_bas, mu))
    var = jnp.where(is_gau, var_gau, jnp.where(is_bas, var_bas, var))
    return mu, var


def fused_action(
    mu_gau: jax.Array,
    std_gau: jax.Array,
    mu_bas: jax.Array,
    var_bas: jax.Array,
    zeta_bas: jax.Array,
    key: jax.Array,
) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """The fusion controller's action (docs/method.md §6.5): fuse G_gau = N(mu_gau, std_gau²) (pre-tanh) with
    G_bas, draw x ~ G_fus, return ``(tanh(x), (mu_fus, var_fus))``. Squashed the same way as the
    SAC actor (:func:`ipk_jax.agents.sac.squashed_gaussian`), so ζ_bas = 0 draws exactly what
    :func:`ipk_jax.agents.sac.sample_action` draws from the same key.
    """
    mu_fus, var_fus = weighted_kalman_fusion(mu_gau, std_gau * std_gau, mu_bas, var_bas, zeta_bas)
    std_fus = jnp.where(jnp.asarray(zeta_bas) == 0.0, std_gau, jnp.sqrt(var_fus))
    action = squashed_gaussian(mu_fus, std_fus).sample(seed=key)
    return action, (mu_fus, var_fus)


# --------------------------------------------------------------------------- KL


def merge_motor_pairs(mean: jax.Array, var: jax.Array, table: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A diagonal Gaussian over the 4 motors as one over the 2 image axes (paper §"Implementation
    Details": "merge the two of same direction action distributions by sum up their means and
    average their variances"; docs/method.md §6.6). ``mean``, ``var``: (..., 4) -> (..., 2).

    Axis k takes the motors whose ``table[:, k]`` is nonzero. The means are summed *signed by the
    table*, ``Σ_i table[i,k] μ_i``: the merged mean is the image-direction command along k, so two
    motors that move the image the same way count together even where their '+' directions are
    opposite ("a_4+ or a_2−"). The variances are averaged over those motors (a motor that drives
    both axes counts in both). An axis no motor drives gets mean 0 and variance 1 (for both
    Gaussians of a KL, so it adds nothing).
    """
    merged_mean = jnp.sum(mean[..., :, None] * table, axis=-2)
    member = (table != 0).astype(var.dtype)  # (4, 2)
    count = jnp.sum(member, axis=0)
    merged_var = jnp.sum(var[..., :, None] * member, axis=-2) / jnp.maximum(count, 1.0)
    merged_var = jnp.where(count > 0, merged_var, 1.0)
    return merged_mean, merged_var


def kl_diag_gaussians(mu_p: jax.Array, var_p: jax.Array, mu_q: jax.Array, var_q: jax.Array) -> jax.Array:
    """KL(p‖q) of diagonal Gaussians over the last axis, paper eq. KL (p = 1 = G_bas, q = 2 = G_gau)::

    ½ [log |Σ_q|/|Σ_p| − n + tr(Σ_q⁻¹ Σ_p) + (μ_q − μ_p)ᵀ Σ_q⁻¹ (μ_q − μ_p)]
    """
    ratio = var_p / var_q
    diff = mu_q - mu_p
    return 0.5 * jnp.sum(ratio - 1.0 - jnp.log(ratio) + diff * diff / var_q, axis=-1)


def prior_kl(
    mu_bas: jax.Array,
    var_bas: jax.Array,
    mu_gau: jax.Array,
    var_gau: jax.Array,
    table: jax.Array,
) -> jax.Array:
    """KL(G_bas ‖ G_gau) between the motor-pair-merged 2-D Gaussians (docs/method.md §6.6): the KL that
    drives ζ and shapes the MBPO reward."""
    return kl_diag_gaussians(*merge_motor_pairs(mu_bas, var_bas, table), *merge_motor_pairs(mu_gau, var_gau, table))


# --------------------------------------------------------------------------- ζ


def _finite(name: str, value, low: float | None = None, high: float | None = None) -> None:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (low is None or value >= low) and (high is None or value <= high)
    if not ok:
        bounds = f" in [{low}, {high}]" if low is not None and high is not None else ""
        raise ValueError(f"ipk.{name} must be a finite number{bounds}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class ZetaConfig:
    """How the exploitation coefficient ζ_bas is set and used (docs/method.md §6.6, §6.8).

    The rule names are static (they choose code); the numbers are the defaults of
    :class:`ZetaParams`, which a sweep can replace by traced arrays.
    """

    zeta_rule: str = "dual"
    """dual (the paper's theorem: projected gradient steps on −ζ(KL + D0)), tanh (the reference's
    ζ = clip(tanh(0.5 (KL + D0)), 0, 1)) or fixed (zeta_fixed; ablations and sweeps)."""
    d0: float = -1.5
    """Target divergence D0 (paper: −1.5). ζ_bas grows while the mean KL exceeds −D0."""
    zeta_lr: float = 3e-4
    """Step size of the dual rule (ζ ← ζ + zeta_lr (KL + D0), projected onto [0, 1])."""
    zeta_init: float = 1.0
    """ζ_bas when the fusion phase starts (dual, tanh): full trust in the basic controller that ran
    the exploration; the paper's Fig. KL_zeta shows ζ falling from high."""
    zeta_fixed: float = 0.5
    """ζ_bas of the fixed rule."""
    sampling_rule: str = "zeta"
    """zeta (MBPO share of each SAC batch = ζ_real, clipped to [share_min, share_max]) or
    fixed_half (the reference's 50/50)."""
    share_min: float = 0.1
    """Lowest MBPO share of a SAC batch under the zeta sampling rule."""
    share_max: float = 0.9
    """Highest MBPO share of a SAC batch under the zeta sampling rule."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field (as ``ipk.<field>``) and what is allowed."""
        if self.zeta_rule not in ZETA_RULES:
            raise ValueError(f"ipk.zeta_rule must be one of {list(ZETA_RULES)}, got {self.zeta_rule!r}")
        if self.sampling_rule not in SAMPLING_RULES:
            raise ValueError(f"ipk.sampling_rule must be one of {list(SAMPLING_RULES)}, got {self.sampling_rule!r}")
        _finite("d0", self.d0)
        _finite("zeta_lr", self.zeta_lr)
        if self.zeta_lr <= 0:
            raise ValueError(f"ipk.zeta_lr must be > 0, got {self.zeta_lr!r}")
        for name in ("zeta_init", "zeta_fixed", "share_min", "share_max"):
            _finite(name, getattr(self, name), 0.0, 1.0)
        if self.share_min > self.share_max:
            raise ValueError(f"ipk.share_min must be <= ipk.share_max, got {self.share_min!r} > {self.share_max!r}")


NUMBERS = ("d0", "zeta_lr", "zeta_init", "zeta_fixed")  # ZetaConfig's fields that ZetaParams carries


@struct.dataclass
class ZetaParams:
    """The numbers and switches of the ζ rules, as (possibly traced, possibly batched) arrays, so
    sweeps and the family programs (`ipk_jax.family`) vmap over them."""

    d0: jax.Array
    zeta_lr: jax.Array
    zeta_init: jax.Array
    zeta_fixed: jax.Array
    fixed_rule: jax.Array  # bool: ζ_bas = zeta_fixed in place of the config's rule
    kl_at_update: jax.Array  # bool: ipk.kl_mode "update" (the KL applied at update time), else "stored"

    @classmethod
    def from_config(cls, config: ZetaConfig, kl_mode: str = "update", **overrides) -> "ZetaParams":
        """The config's numbers as float32 arrays and its rule and `kl_mode` as switches;
        ``overrides`` (e.g. ``d0=jnp.array([...])``) replace some, for a vmapped sweep."""
        values = {name: jnp.asarray(getattr(config, name), jnp.float32) for name in NUMBERS}
        values.update(
            fixed_rule=jnp.asarray(config.zeta_rule == "fixed"), kl_at_update=jnp.asarray(kl_mode == "update")
        )
        values.update({k: jnp.asarray(v, values[k].dtype) for k, v in overrides.items()})
        return cls(**values)


@struct.dataclass
class ZetaState:
    """The learned exploitation coefficient ζ_bas ∈ [0, 1] (the dual rule's parameter, kept in
    [0, 1] by projection; the tanh and fixed rules just record their last value)."""

    zeta: jax.Array


def zeta_init(config: ZetaConfig, params: ZetaParams | None = None) -> ZetaState:
    """ζ_bas at the start of the fusion phase: ``zeta_fixed`` for the fixed rule, else ``zeta_init``."""
    params = ZetaParams.from_config(config) if params is None else params
    zeta = jnp.where(params.fixed_rule, params.zeta_fixed, params.zeta_init)
    return ZetaState(zeta=jnp.asarray(zeta, jnp.float32))


def zeta_loss(zeta_bas: jax.Array, kl_mean: jax.Array, d0: jax.Array) -> jax.Array:
    """The theorem's objective, J(ζ) = −ζ_bas (E[KL(G_bas‖G_gau)] + D0), minimised over ζ ∈ [0, 1]
    (paper Theorem "Exploitation Coefficient Auto-Adjustment"; the appendix's Lagrangian of
    "max return s.t. E[KL] ≤ −D0", with ζ the multiplier, as SAC's α for entropy)."""
    return -zeta_bas * (jax.lax.stop_gradient(kl_mean) + d0)


def zeta_tanh(kl_mean: jax.Array, d0: jax.Array) -> jax.Array:
    """The reference's rule: ζ_bas = clip(tanh(0.5 (KL + D0)), 0, 1) (docs/method.md §6.6)."""
    return jnp.clip(jnp.tanh(0.5 * (kl_mean + d0)), 0.0, 1.0)


def zeta_update(
    config: ZetaConfig,
    state: ZetaState,
    kl_mean: jax.Array,
    params: ZetaParams | None = None,
) -> tuple[ZetaState, jax.Array]:
    """One ζ step from the mean KL(G_bas‖G_gau) over a batch of states (the theorem's expectation).
    Returns ``(state, zeta_bas)``, ``zeta_bas`` the new value, to use from now on.

    dual: one projected gradient step on :func:`zeta_loss`, ζ ← clip(ζ − zeta_lr ∂J/∂ζ, 0, 1)
    = clip(ζ + zeta_lr (KL + D0), 0, 1). So ζ_bas rises while KL > −D0 (the policy strays further
    from the prior than the target divergence allows: trust the prior more, penalise the KL more)
    and falls while KL < −D0. J is linear in ζ: for a fixed KL the minimiser is the boundary
    ζ = 1 (KL > −D0) or 0 (KL < −D0), reached in finitely many steps; when the KL falls as ζ
    rises (the shaped reward pulls the policy to the prior), ζ settles where KL = −D0. The
    parameter is ζ itself, projected onto [0, 1] (rather than a logit), so it reaches and leaves
    the boundaries without a vanishing gradient.
    tanh: :func:`zeta_tanh`. fixed (the config's rule, or ``params.fixed_rule``): ``zeta_fixed``.
    ``params`` defaults to the config's numbers; pass traced ones to sweep.
    """
    params = ZetaParams.from_config(config) if params is None else params
    kl_mean = jnp.asarray(kl_mean, jnp.float32)
    if config.zeta_rule == "dual":
        grad = jax.grad(zeta_loss)(state.zeta, kl_mean, params.d0)
        zeta = jnp.clip(state.zeta - params.zeta_lr * grad, 0.0, 1.0)
    elif config.zeta_rule == "tanh":
        zeta = zeta_tanh(kl_mean, params.d0)
    else:
        zeta = params.zeta_fixed
    # the traced switch: configurations of different rules share one program
    zeta = jnp.where(params.fixed_rule, params.zeta_fixed, zeta)
    zeta = jnp.asarray(jnp.broadcast_to(zeta, jnp.shape(state.zeta)), jnp.float32)
    return state.replace(zeta=zeta), zeta


# --------------------------------------------------------------------------- reward, sampling


def shaped_reward(r_real: jax.Array, kl: jax.Array, zeta_bas: jax.Array, d0: jax.Array) -> jax.Array:
    """The MBPO branch's reward (docs/method.md §6.7, paper eq. r_gau):
    r_gau = ζ_bas (−KL − D0 + r_real) + ζ_real r_real  (= r_real − ζ_bas (KL + D0))."""
    return zeta_bas * (-kl - d0 + r_real) + (1.0 - zeta_bas) * r_real


def mbpo_share(zeta_bas: jax.Array, rule: str = "zeta", low: float = 0.1, high: float = 0.9) -> jax.Array:
    """Fraction of each SAC batch drawn from the MBPO tuples (o, a_mbpo, r_mbpo, o'_mbpo) (docs/method.md §6.8):
    ζ_real = 1 − ζ_bas clipped to [low, high] ("zeta"), or 0.5 ("fixed_half", the reference's)."""
    if rule == "zeta":
        return jnp.clip(1.0 - jnp.asarray(zeta_bas, jnp.float32), low, high)
    if rule == "fixed_half":
        return jnp.full(jnp.shape(zeta_bas), 0.5, jnp.float32)
    raise ValueError(f"ipk.sampling_rule must be one of {list(SAMPLING_RULES)}, got {rule!r}")
