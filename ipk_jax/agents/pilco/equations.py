"""PILCO (Deisenroth & Rasmussen 2011; Deisenroth 2010, thesis ch. 2-3): analytic moment
matching through GP dynamics and a policy, and policy improvement by the gradient of the
expected saturating cost over a horizon.

State distributions are Gaussians ``N(m, S)``. One step of the analytic rollout (PILCO's
``propagate``):

1. policy: moments of the unsquashed action ``ũ = π̃(x)`` under ``x ~ N(m, S)`` -- exact for
   the linear controller ``ũ = A x + b``; for the RBF network ``ũ_u = Σ_i w_ui exp(-½ |(x - c_i) / ℓ_u|²)``
   by the same SE-kernel integrals as the GP mean (thesis eqs. 2.34-2.45, with no model variance);
2. squashing ``u = sin(ũ)`` (PILCO's ``gSin``, actions in [-1, 1]): exact moments of the sine
   of a Gaussian, and ``cov[x, u] = cov[x, ũ] diag(E[cos ũ])`` (Stein's lemma; PILCO's chaining
   ``C1 C2`` of ``inv(S) cov`` factors is the same thing);
3. the joint ``N([m, E u], [[S, cov[x,u]], [., cov u]])`` over ``[x, u]``;
4. GP moment matching of ``Δ = x' - x``: predictive mean, covariance (with the model's
   uncertainty ``sf2 - tr(iK Q)`` and the noise ``sn2`` on the diagonal) and the input-output
   covariance ``cov[[x,u], Δ]`` (thesis eqs. 2.34-2.55; PILCO ``gp0``/``gp1``; the sparse GP
   enters through its ``beta``/``iK``);
5. ``m' = m + E Δ``, ``S' = S + cov Δ + cov[x, Δ] + cov[x, Δ]ᵀ``.

The cost is PILCO's saturating cost ``c(x) = 1 - exp(-½ (x - z)ᵀ W (x - z))`` with ``W`` diagonal,
whose expectation under ``N(m, S)`` is closed-form:
``1 - det(I + W^½ S W^½)^-½ exp(-½ rᵀ W^½ (I + W^½ S W^½)⁻¹ W^½ r)``, ``r = m - z``.
The objective is the expected cost averaged over the ``T`` predicted steps and over a set of start
distributions (one Gaussian = classic PILCO; several = a mixture for broad start distributions
such as Pendulum-v1's uniform angle). Its gradient is ``jax.grad`` through the whole rollout.

No inverse of a state covariance is ever formed (the forms below use ``I + D S D`` matrices,
positive definite for any positive semi-definite ``S``), so deterministic start states
(``S = 0``) are fine.

Precision: functions follow their arguments' dtype, and the PILCO driver runs the fit and the
policy optimisation in float64 inside ``jax.enable_x64(True)`` (the global flag is never set; the
run state stays float32). float64 is needed: the GP variance term ``sf2 - tr(iK Q)`` cancels
(``|iK|`` is in the hundreds for a GP with a few dozen rows and noise at 5% of the signal), which
leaves ~1e-9 of rounding noise in float64 and swamps float32 -- on the tests' toy GP the first
predicted variance is 0.28 in float64 and -0.87 in float32, and the float32 rollout turns NaN.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import optax
from flax import struct

from ipk_jax.agents.pilco.gp import GPConfig, GPModel

POLICIES = ("rbf", "linear")
OPTIMIZERS = ("lbfgs", "adam")
PRECISIONS = ("float64", "float32")
_CHUNK_ELEMENTS = 2**19  # N x N kernel entries per vmapped chunk of start distributions


@dataclasses.dataclass(frozen=True)
class PilcoConfig:
    """PILCO's learner: GP model, controller, analytic rollout and policy optimisation."""

    horizon: int = 10
    """T: predicted steps of the analytic rollout the expected cost is averaged over."""
    policy: Literal["rbf", "linear"] = "rbf"
    """Controller: rbf (RBF network, PILCO's nonlinear controller) or linear; sin-squashed."""
    num_basis: int = 30
    """Centres of the RBF network."""
    optimizer: Literal["lbfgs", "adam"] = "lbfgs"
    """Policy optimiser (optax): lbfgs (zoom line search) or adam."""
    policy_steps: int = 60
    """Optimiser iterations per policy improvement."""
    policy_restarts: int = 0
    """Extra optimisations per improvement, each from a fresh random controller; the lowest expected
    cost wins. Why: the RBF controller can settle on a saturated constant action (sin squash at ±1,
    length-scales grown huge), a plateau whose gradient is ~0, so warm starts never leave it."""
    policy_lr: float = 0.02
    """Adam learning rate (optimizer=adam only)."""
    start_samples: int = 8
    """Start states drawn from the env's reset distribution at each policy improvement."""
    start_mixture: bool = False
    """False: one Gaussian fitted to the start samples (classic PILCO's p(x0); right for the
    simulator, whose resets all start centred); True: the objective averages over one Gaussian per
    sample (covariance start_var I), for broad start distributions such as Pendulum-v1's."""
    start_var: float = 1e-3
    """Variance added to the start covariance(s), raw state units."""
    precision: Literal["float64", "float32"] = "float64"
    """dtype of the model fit and the policy optimisation (the run state is float32 either way);
    float32 is faster but the GP's variance terms lose all precision (module doc)."""
    gp: GPConfig = GPConfig()

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ValueError(f"pilco.policy must be one of {POLICIES}, got {self.policy!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"pilco.optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"pilco.precision must be one of {PRECISIONS}, got {self.precision!r}")
        for name in ("horizon", "num_basis", "policy_steps", "start_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"pilco.{name} must be >= 1, got {getattr(self, name)}")
        if self.policy_restarts < 0:
            raise ValueError(f"pilco.policy_restarts must be >= 0, got {self.policy_restarts}")
        for name in ("policy_lr", "start_var"):
            if not getattr(self, name) > 0:
                raise ValueError(f"pilco.{name} must be > 0, got {getattr(self, name)}")

    @property
    def dtype(self):
        return jnp.float64 if self.precision == "float64" else jnp.float32


# ------------------------------------------------------------------------------- small linear algebra
# The D x D systems of moment matching (D = state + action dims, about 3 to 11) are factored by
# pure-JAX loops instead of LAPACK: jaxlib 0.10.2's CPU LAPACK kernels split a *batched*
# call (what vmap makes of one) over XLA's intra-op thread pool and block on it, which deadlocks
# as soon as two such calls run concurrently on a 2-thread pool (observed here; fixed upstream in
# jaxlib 0.11). The matrices are all I + (PSD), so no pivoting is needed. Rolled loops (one step
# per row / column) keep the compiled program small.


def _chol(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a small SPD matrix (D, D), one column per loop step."""
    d = a.shape[-1]
    rows = jnp.arange(d)

    def column(j, low):
        v = a[:, j] - low @ low[j]  # columns >= j of `low` are still zero
        return low.at[:, j].set(jnp.where(rows >= j, v / jnp.sqrt(v[j]), 0.0))

    return jax.lax.fori_loop(0, d, column, jnp.zeros_like(a))


def _solve_lower(l: jax.Array, b: jax.Array) -> jax.Array:
    """x with L x = b (L lower triangular (D, D), b (D,) or (D, K)), forward substitution."""

    def row(i, x):
        return x.at[i].set((b[i] - l[i] @ x) / l[i, i])  # rows >= i of x are still zero

    return jax.lax.fori_loop(0, l.shape[0], row, jnp.zeros_like(b))


def _solve_upper(u: jax.Array, b: jax.Array) -> jax.Array:
    """x with U x = b (U upper triangular), back substitution."""
    d = u.shape[0]

    def row(k, x):
        i = d - 1 - k
        return x.at[i].set((b[i] - u[i] @ x) / u[i, i])  # rows <= i of x are still zero

    return jax.lax.fori_loop(0, d, row, jnp.zeros_like(b))


def _cho_solve(l: jax.Array, b: jax.Array) -> jax.Array:
    """x with (L Lᵀ) x = b."""
    return _solve_upper(l.T, _solve_lower(l, b))


# ------------------------------------------------------------------------------- controllers
@struct.dataclass
class RBFPolicy:
    """ũ_u(x) = Σ_i weights[u, i] exp(-½ |(x - centres[i]) / exp(log_ell[u])|²)."""

    centres: jax.Array  # (n, Ds)
    log_ell: jax.Array  # (U, Ds)
    weights: jax.Array  # (U, n)


@struct.dataclass
class LinearPolicy:
    """ũ(x) = A x + b."""

    A: jax.Array  # (U, Ds)
    b: jax.Array  # (U,)


def init_policy(cfg: PilcoConfig, key: jax.Array, states: jax.Array, action_dim: int):
    """A fresh controller. RBF (PILCO's init): centres at random rows of `states` (n, Ds) -- the data
    or start samples -- length-scales = the states' std, weights N(0, 0.1²). Linear: A ~ N(0, 0.01²)
    per unit state std, b = 0."""
    states = jnp.asarray(states)
    dtype = states.dtype
    ds = states.shape[-1]
    std = jnp.std(states, 0)
    std = jnp.where(std > 1e-6, std, 1.0)
    k_rows, k_w, k_jit = jax.random.split(key, 3)
    if cfg.policy == "rbf":
        rows = jax.random.randint(k_rows, (cfg.num_basis,), 0, states.shape[0])
        centres = states[rows] + 0.1 * std * jax.random.normal(k_jit, (cfg.num_basis, ds), dtype)
        return RBFPolicy(
            centres=centres,
            log_ell=jnp.broadcast_to(jnp.log(std), (action_dim, ds)).astype(dtype),
            weights=0.1 * jax.random.normal(k_w, (action_dim, cfg.num_basis), dtype),
        )
    return LinearPolicy(A=0.01 * jax.random.normal(k_w, (action_dim, ds), dtype) / std, b=jnp.zeros(action_dim, dtype))


def policy_raw(params, x: jax.Array) -> jax.Array:
    """ũ at a deterministic state x (Ds,)."""
    if isinstance(params, LinearPolicy):
        return params.A @ x + params.b
    z = (x[None, None, :] - params.centres[None, :, :]) / jnp.exp(params.log_ell)[:, None, :]  # (U, n, Ds)
    return jnp.sum(params.weights * jnp.exp(-0.5 * jnp.sum(z * z, -1)), -1)


def policy_action(params, x: jax.Array) -> jax.Array:
    """The deterministic squashed action sin(ũ(x)) in [-1, 1] the real system executes."""
    return jnp.sin(policy_raw(params, x))


# ------------------------------------------------------------------------------- moment matching
def se_moments(inputs, beta, log_ell, log_sf2, m, S, iK=None, sn2=None):
    """Moments of y_a = Σ_n beta[a, n] k_a(x, inputs[n]) (+ GP variance) under x ~ N(m, S).

    `inputs` (N, D), `beta` (E, N), `log_ell` (E, D), `log_sf2` (E,). With `iK` (E, N, N) and `sn2`
    (E,), the diagonal of the covariance gains E_x[var_f] + sn2 = sf2 - tr(iK Q) + sn2 (a GP's
    predictive distribution); without, y is a deterministic function of x (an RBF network).

    Returns (mean (E,), cov (E, E), cross (D, E) = cov[x, y]).
    """
    d = inputs.shape[1]
    eye = jnp.eye(d, dtype=m.dtype)
    inp = inputs - m  # (N, D)

    def mean_part(log_ell_a, log_sf2_a, beta_a):
        il = jnp.exp(-log_ell_a)
        scaled = inp * il
        lb_chol = _chol(il[:, None] * S * il[None, :] + eye)  # B = Λ^-½ S Λ^-½ + I
        t = _cho_solve(lb_chol, scaled.T).T  # rows B⁻¹ Λ^-½ (x_n - m)
        q = jnp.exp(log_sf2_a - jnp.sum(jnp.log(jnp.diag(lb_chol))) - 0.5 * jnp.sum(scaled * t, 1))
        lb = q * beta_a
        cross = S @ ((t * il).T @ lb)  # S (S + Λ)⁻¹ Σ_n beta_n q_n (x_n - m)
        return jnp.sum(lb), cross

    mean, cross = jax.vmap(mean_part)(log_ell, log_sf2, beta)
    e = beta.shape[0]
    ia, ib = jnp.triu_indices(e)
    il2 = jnp.exp(-2.0 * log_ell)  # (E, D)
    k = log_sf2[:, None] - 0.5 * jnp.einsum("nd,ed->en", inp * inp, il2)  # log k_a(x_n, m)  (E, N)

    def pair(a, b):
        dd = jnp.sqrt(il2[a] + il2[b])
        p_chol = _chol(dd[:, None] * S * dd[None, :] + eye)  # P = I + D S D = R
        p_inv = _cho_solve(p_chol, eye)
        qm = 0.5 * (eye - p_inv) / (dd[:, None] * dd[None, :])  # ½ (Λa⁻¹ + Λb⁻¹ + S⁻¹)⁻¹
        ii = inp * il2[a]
        ij = inp * il2[b]
        iiq = ii @ qm
        quad = jnp.sum(iiq * ii, 1)[:, None] + jnp.sum((ij @ qm) * ij, 1)[None, :] + 2.0 * iiq @ ij.T
        big_l = jnp.exp(k[a][:, None] + k[b][None, :] + quad - jnp.sum(jnp.log(jnp.diag(p_chol))))
        second = beta[a] @ big_l @ beta[b]
        trace = jnp.sum(iK[a] * big_l) if iK is not None else jnp.zeros((), m.dtype)
        return second, trace

    second, trace = jax.vmap(pair)(ia, ib)
    cov = jnp.zeros((e, e), m.dtype).at[ia, ib].set(second).at[ib, ia].set(second)
    cov = cov - jnp.outer(mean, mean)
    if iK is not None:
        diag = ia == ib
        extra = jnp.zeros((e,), m.dtype).at[ia].add(jnp.where(diag, jnp.exp(log_sf2[ia]) - trace, 0.0))
        if sn2 is not None:
            extra = extra + sn2
        cov = cov + jnp.diag(extra)
    return mean, 0.5 * (cov + cov.T), cross.T


def gp_moments(model: GPModel, m, S):
    """Moment-matched predictive distribution of the GP outputs at an uncertain input N(m, S) (raw
    units): mean (E,), covariance (E, E) (noise included) and cov[x, y] (D, E)."""
    norm = model.norm
    mn = (m - norm.x_mean) / norm.x_std
    sn = S / (norm.x_std[:, None] * norm.x_std[None, :])
    mean, cov, cross = se_moments(
        model.inputs, model.beta, model.log_ell, model.log_sf2, mn, sn, iK=model.iK, sn2=jnp.exp(model.log_sn2)
    )
    s = norm.y_scale
    return mean * s, cov * s[:, None] * s[None, :], cross * norm.x_std[:, None] * s[None, :]


def policy_moments(params, m, S):
    """Moments of the unsquashed action ũ: mean (U,), cov (U, U), cov[x, ũ] (Ds, U)."""
    if isinstance(params, LinearPolicy):
        return params.A @ m + params.b, params.A @ S @ params.A.T, S @ params.A.T
    u = params.weights.shape[0]
    return se_moments(params.centres, params.weights, params.log_ell, jnp.zeros((u,), m.dtype), m, S)


def sin_moments(mu, su):
    """u = sin(ũ), ũ ~ N(mu, su): mean, covariance and g with cov[ũ, u] = su diag(g) (PILCO gSin)."""
    v = jnp.diag(su)
    mean = jnp.exp(-0.5 * v) * jnp.sin(mu)
    vsum = 0.5 * (v[:, None] + v[None, :])
    cov = 0.5 * (
        jnp.exp(su - vsum) * jnp.cos(mu[:, None] - mu[None, :])
        - jnp.exp(-su - vsum) * jnp.cos(mu[:, None] + mu[None, :])
    ) - jnp.outer(mean, mean)
    g = jnp.exp(-0.5 * v) * jnp.cos(mu)
    return mean, 0.5 * (cov + cov.T), g


def state_action_joint(params, m, S):
    """The Gaussian over [x, u] with u = sin(π̃(x)): mean (Ds+U,), covariance (Ds+U, Ds+U)."""
    mu, su, cxu = policy_moments(params, m, S)
    mean_u, cov_u, g = sin_moments(mu, su)
    cxu = cxu * g[None, :]
    mj = jnp.concatenate([m, mean_u])
    sj = jnp.block([[S, cxu], [cxu.T, cov_u]])
    return mj, sj


def propagate(model: GPModel, params, m, S):
    """One analytic step: N(m, S) over the state -> N(m', S') of the next state (x' = x + Δ)."""
    ds = m.shape[0]
    mj, sj = state_action_joint(params, m, S)
    md, sd, cd = gp_moments(model, mj, sj)
    cross = cd[:ds]
    s_next = S + sd + cross + cross.T
    return m + md, 0.5 * (s_next + s_next.T)


def expected_saturating_cost(m, S, target, weights):
    """E[1 - exp(-½ (x - z)ᵀ diag(weights) (x - z))] under x ~ N(m, S)."""
    w = jnp.sqrt(weights)
    a_chol = _chol(jnp.eye(m.shape[0], dtype=m.dtype) + w[:, None] * S * w[None, :])
    z = _solve_lower(a_chol, w * (m - target))
    return 1.0 - jnp.exp(-0.5 * jnp.sum(z * z) - jnp.sum(jnp.log(jnp.diag(a_chol))))


def saturating_cost(x, target, weights):
    """The cost of a deterministic state (for logging real episodes)."""
    r = x - target
    return 1.0 - jnp.exp(-0.5 * jnp.sum(weights * r * r, -1))


def rollout(model: GPModel, params, m0, s0, horizon: int, target, weights):
    """Analytic rollout of `horizon` steps: expected costs (T,), means (T, Ds), covariances (T, Ds, Ds)."""

    # Rematerialised: the backward pass recomputes each step's (pairs x N x N) intermediates instead
    # of keeping them for all T steps (several GB at N = 300), which is faster as well as smaller.
    @jax.checkpoint
    def step(carry, _):
        m, s = propagate(model, params, *carry)
        return (m, s), (expected_saturating_cost(m, s, target, weights), m, s)

    _, (costs, ms, ss) = jax.lax.scan(step, (m0, s0), None, length=horizon)
    return costs, ms, ss


def expected_cost(model: GPModel, params, starts_m, starts_s, horizon: int, target, weights):
    """The policy objective: expected cost averaged over the T steps and the start Gaussians
    (`starts_m` (K, Ds), `starts_s` (K, Ds, Ds))."""
    # Starts in chunks (lax.map over vmapped batches) small enough that a step's (pairs x N x N)
    # intermediates stay in cache: all at once for small models, one at a time for big ones.
    e, n = model.beta.shape
    batch = max(1, min(starts_m.shape[0], _CHUNK_ELEMENTS // (e * (e + 1) // 2 * n * n)))
    costs = jax.lax.map(
        lambda ms: rollout(model, params, ms[0], ms[1], horizon, target, weights)[0],
        (starts_m, starts_s),
        batch_size=batch,
    )
    return jnp.mean(costs)


def start_distribution(cfg: PilcoConfig, samples: jax.Array):
    """Start Gaussians from start-state samples (K, Ds): one per sample (mixture) or one fit to all."""
    k, ds = samples.shape
    eye = jnp.eye(ds, dtype=samples.dtype)
    if cfg.start_mixture:
        return samples, jnp.broadcast_to(cfg.start_var * eye, (k, ds, ds))
    mean = samples.mean(0)
    centred = samples - mean
    cov = centred.T @ centred / max(k - 1, 1) + cfg.start_var * eye
    return mean[None], cov[None]


def optimise_policy(cfg: PilcoConfig, model: GPModel, params, starts_m, starts_s, target, weights):
    """Policy improvement: minimise `expected_cost` by `cfg.policy_steps` iterations of L-BFGS
    (optax, zoom line search; the value and gradient it finds are reused) or Adam, gradients by
    `jax.grad` through the analytic rollout. Returns the best parameters evaluated (a non-finite
    value or gradient ends the optimisation and never replaces them) and info (costs before /
    after, values per iteration). Jittable with `cfg` static."""
    loss = lambda p: expected_cost(model, p, starts_m, starts_s, cfg.horizon, target, weights)  # noqa: E731
    lbfgs = cfg.optimizer == "lbfgs"
    if lbfgs:
        opt = optax.lbfgs()
        value_and_grad = optax.value_and_grad_from_state(loss)
    else:
        opt = optax.adam(cfg.policy_lr)
        value_and_grad = lambda p, state: jax.value_and_grad(loss)(p)  # noqa: E731

    def update(carry):
        p, s, best_p, best_v, _ = carry
        value, grad = value_and_grad(p, state=s)
        ok = jnp.isfinite(value) & jnp.all(jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grad)]))
        better = ok & (value < best_v)
        best_p = jax.tree.map(lambda new, old: jnp.where(better, new, old), p, best_p)
        best_v = jnp.where(better, value, best_v)
        if lbfgs:
            updates, s = opt.update(grad, s, p, value=value, grad=grad, value_fn=loss)
        else:
            updates, s = opt.update(grad, s, p)
        return (optax.apply_updates(p, updates), s, best_p, best_v, ok), value

    def step(carry, _):
        # after a non-finite value or gradient the remaining iterations do nothing
        return jax.lax.cond(carry[-1], update, lambda c: (c, jnp.full((), jnp.nan, c[3].dtype)), carry)

    inf = jnp.full((), jnp.inf, starts_m.dtype)
    carry = (params, opt.init(params), params, inf, jnp.asarray(True))
    (last_p, _, best_p, best_v, ok), values = jax.lax.scan(step, carry, None, length=cfg.policy_steps)
    # the last update's parameters have not been evaluated yet
    last_v = loss(last_p)
    use_last = ok & jnp.isfinite(last_v) & (last_v < best_v)
    best_p = jax.tree.map(lambda a, b: jnp.where(use_last, a, b), last_p, best_p)
    best_v = jnp.where(use_last, last_v, best_v)
    return best_p, {"expected_cost_before": values[0], "expected_cost_after": best_v, "values": values}
