"""What the basic controller's data is worth: local-linear augmentation and accuracy (docs/method.md §6.1-6.2).

Pure JAX, jittable and vmappable. Each paper equation is one small function:

* :func:`local_linear_augmentation`  o'_uni, r_uni by local linearity (paper eq. r_uni, docs/method.md §6.1)
* :func:`estimate_accuracy`          μ̂, Σ̂ of the deviation per unit action (paper §"Basic
                                      Controller Accuracy Estimation", docs/method.md §6.2)
* :func:`basic_gaussian`             G_bas = N(a_bas (1 + μ̂), a_bas² Σ̂) (same section)

Conventions shared with :mod:`ipk_jax.priors.basic`: the observation is ``[w, l, h, acc_1..4]``
and ``table[i, k]`` is the sign (+1, -1, 0) of the image motion along axis k (0: w, 1: l) when
motor i turns '+'. The *image-direction command* of an action along axis k is
``Σ_i table[i, k] a_i``: the signed sum over the motors that drive axis k (for this robot, a pair).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

IMAGE = slice(0, 2)  # (w, l) in the observation
ACC = slice(3, 7)  # accumulated actions (the motor set-points) in the observation


def axis_command(action: jax.Array, table: jax.Array) -> jax.Array:
    """Image-direction command per image axis: ``Σ_i table[i, k] a_i`` -> shape (..., 2).

    Written as an elementwise product and a sum (no matmul), so equal inputs give bit-equal
    outputs wherever they are computed.
    """
    return jnp.sum(action[..., :, None] * table, axis=-2)


def local_linear_augmentation(
    obs: jax.Array,
    next_obs: jax.Array,
    a_bas: jax.Array,
    a_uni: jax.Array,
    r_real: jax.Array,
    table: jax.Array,
    eps: float,
    *,
    action_scale: float,
    travel: float,
    d0: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """What the uniform action ``a_uni`` would have given, by local linearity (docs/method.md §6.1,
    paper eq. r_uni). Returns ``(o'_uni, r_uni)``; works on one transition or a batch (``...``).

    Image coordinates, per axis k ∈ {w, l}, with s(a)_k = Σ_i table[i,k] a_i (the summed motor
    pair of that axis, signed by the table)::

        o'_uni,k = o_k + (o'_bas,k − o_k) / s(a_bas)_k · s(a_uni)_k

    The paper prints ``o'_uni = (o'_bas − o)/a_bas × a_uni`` (a displacement, no ``o +``); the spec's
    form is used. Computed as ``o'_bas,k + (o'_bas,k − o_k) · s(a_uni − a_bas)_k / s(a_bas)_k``
    (the same number), so ``a_uni = a_bas`` returns ``o'_bas`` bit for bit. The ratio of two
    table-signed sums carries the sign: a motor turned the other way moves the image the other way.

    Guard: where ``|s(a_bas)_k| <= eps`` the basic action did not drive axis k, so the observed
    change there is drift the action did not cause; that axis falls back to ``o'_bas,k`` (the best
    guess of what happens without a known effect of the command, and the only fallback that keeps
    ``a_uni = a_bas -> o'_bas``). Away from the guard the extrapolation factor is at most
    ``max|s(a_uni)| / eps`` (2/eps for a pair of motors).

    h: kept as ``o'_bas``'s. The prior says nothing about how the motors move the camera–target
    distance (that is why the basic controller cannot keep distance), so there is no ratio to
    extrapolate it with.

    acc (the motor set-points ``obs[3:7]``): recomputed for ``a_uni`` as the env does,
    ``clip(acc + action_scale · a_uni, ±travel)``; per motor where ``a_uni_i == a_bas_i`` the
    value of ``o'_bas`` is kept (identical up to rounding), so the exactness above holds for acc too.

    Reward, the reference's imitation form (docs/method.md §6.1):
    ``r_uni = r_real − (Σ_k |s(a_uni)_k − s(a_bas)_k| + D0)``: the real reward less how far the
    uniform action's image command strays from the basic one, against the target divergence D0.
    (The paper prints the signed sum ``Σ_i (a_uni_i − a_bas_i) + r_real``, which would reward
    driving every motor to +1 whatever the target's direction.)
    """
    o_img, next_img = obs[..., IMAGE], next_obs[..., IMAGE]
    s_bas = axis_command(a_bas, table)
    ds = axis_command(a_uni - a_bas, table)  # exactly 0 where a_uni == a_bas
    driven = jnp.abs(s_bas) > eps
    ratio = jnp.where(driven, ds / jnp.where(driven, s_bas, 1.0), 0.0)
    img = next_img + (next_img - o_img) * ratio

    acc_uni = jnp.clip(obs[..., ACC] + action_scale * a_uni, -travel, travel)
    acc = jnp.where(a_uni == a_bas, next_obs[..., ACC], acc_uni)

    next_uni = jnp.concatenate([img, next_obs[..., 2:3], acc, next_obs[..., 7:]], axis=-1)
    r_uni = r_real - (jnp.sum(jnp.abs(ds), axis=-1) + d0)
    return next_uni, r_uni


def _unit_rows(table: jax.Array) -> jax.Array:
    """Each motor's image direction as a unit vector (its table row normalised; zero rows stay 0)."""
    norm = jnp.linalg.norm(table, axis=-1, keepdims=True)
    return jnp.where(norm > 0, table / jnp.where(norm > 0, norm, 1.0), 0.0)


def deviation(wl: jax.Array, wl_next: jax.Array, eps: float) -> tuple[jax.Array, jax.Array]:
    """Per step ``d = b' − b``, ``c = b (d·b)/|b|²``, ``e = (d − c)/|d|`` (paper §"Basic Controller
    Accuracy Estimation"): the part of the image motion off the line to the centre, per unit of
    motion (|e| = sin θ). Returns ``(e, ok)``, ``ok`` false where |b| or |d| <= eps (e is 0 there).
    """
    d = wl_next - wl
    bb = jnp.sum(wl * wl, axis=-1, keepdims=True)
    nd = jnp.linalg.norm(d, axis=-1, keepdims=True)
    ok = (bb > eps * eps) & (nd > eps)
    c = wl * jnp.sum(d * wl, axis=-1, keepdims=True) / jnp.where(ok, bb, 1.0)
    e = jnp.where(ok, (d - c) / jnp.where(ok, nd, 1.0), 0.0)
    return e, ok[..., 0]


def estimate_accuracy(
    wl: jax.Array,
    wl_next: jax.Array,
    actions: jax.Array,
    valid: jax.Array,
    eps: float,
    *,
    table: jax.Array,
    min_action: float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Accuracy of the basic controller from its exploration data (docs/method.md §6.2; paper §"Basic
    Controller Accuracy Estimation": μ̂ = (1/T) Σ e_t/a_t, Σ̂ = diag (1/(T−1)) Σ (e_t/a_t − μ̂)²).

    ``wl``, ``wl_next``: (T, 2) image coordinates b_t, b_{t+1}; ``actions``: (T, 4) the basic
    actions; ``valid``: (T,) row mask (static shapes, traced count). Returns per MOTOR
    ``(mu_hat, sigma2_hat)``, each (4,).

    Per motor (the paper's example divides e_x by the x motor's action and e_y by the y motor's):
    motor i's sample is ``x_t,i = (e_t · u_i) / a_t,i`` with ``u_i`` the unit vector of its table
    row, i.e. the deviation along the image axis that motor drives, in that motor's own '+'
    direction (table sign), per unit of its action. Dividing by the signed action makes
    ``x > 0`` mean "the image went further along the direction this motor pushed than the
    centre-ward line"; the sign convention is invariant to relabelling a motor's '+'. (The
    paper's raw ``e_x / a_2`` is not: it flips sign with the table.) Hence ``table`` is needed,
    unlike the brief's signature; it is keyword-only and required.

    Rows count for motor i where ``valid``, |b_t| > eps, |d_t| > eps and |a_t,i| > min_action
    (default ``eps``). Note the estimator sees direction only: a gain error common to all motors
    moves the image along the centre-ward line and gives μ̂ = 0. Mask out of ``valid`` the steps
    whose target jumped (centred -> next waypoint) or whose episode ended.

    A motor with no counted rows gets μ̂ = 0 and Σ̂ = 0; with one row, Σ̂ = 0 (the floor of
    :func:`basic_gaussian` then applies).
    """
    min_action = eps if min_action is None else min_action
    e, ok = deviation(wl, wl_next, eps)
    along = e @ _unit_rows(table).T  # (T, 4): deviation along each motor's image direction
    used = (
        jnp.asarray(valid, bool)[:, None]
        & ok[:, None]
        & (jnp.abs(actions) > min_action)
        & (jnp.any(table != 0, axis=-1))[None, :]
    )
    x = jnp.where(used, along / jnp.where(used, actions, 1.0), 0.0)
    n = jnp.sum(used, axis=0)
    mu = jnp.sum(x, axis=0) / jnp.maximum(n, 1)
    sq = jnp.where(used, (x - mu) ** 2, 0.0)
    var = jnp.sum(sq, axis=0) / jnp.maximum(n - 1, 1)
    return mu, var


def basic_gaussian(
    a_bas: jax.Array, mu_hat: jax.Array, sigma2_hat: jax.Array, var_floor: float
) -> tuple[jax.Array, jax.Array]:
    """The basic action as a distribution, G_bas = N(a_bas (1 + μ̂), a_bas² Σ̂) (docs/method.md §6.2, paper
    §"Basic Controller Accuracy Estimation"). Returns ``(mean, var)`` per motor; the variance is
    floored at ``var_floor`` (it would be 0 where a_bas = 0 or Σ̂ = 0).
    """
    mean = a_bas * (1.0 + mu_hat)
    var = jnp.maximum(a_bas * a_bas * sigma2_hat, var_floor)
    return mean, var
