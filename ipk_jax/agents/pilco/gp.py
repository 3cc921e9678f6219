"""Gaussian-process regression for PILCO's dynamics model (Rasmussen & Williams 2006; Deisenroth
& Rasmussen 2011; Snelson & Ghahramani 2006 for FITC).

One independent GP per output dimension ``a`` on ``x -> y_a`` (PILCO: ``x = [state, action]``,
``y = Δstate``), zero prior mean, squared-exponential kernel with ARD length-scales

    k_a(x, x') = sf2_a exp(-½ Σ_d (x_d - x'_d)² / ell_ad²),     y_a = f_a(x) + ε,  ε ~ N(0, sn2_a)

Everything is log-parametrised (``log_ell``, ``log_sf2``, ``log_sn2``) and fitted by maximising
the marginal likelihood with optax Adam inside one ``lax.scan`` (jittable; warm-started from the
previous hyperparameters), plus PILCO's ``hypCurb`` penalty (length-scales at most
``max_lengthscale_ratio`` x the input's std, signal-to-noise ratio at most ``max_snr``), which
keeps the kernel matrix well conditioned.

Normalisation: inputs are standardised (masked mean / std of the data) and each output is
divided by its root-mean-square (no mean is subtracted: the prior stays "no change", PILCO's
zero-mean prior on Δstate). All hyperparameters and inducing inputs live in those normalised
units; :class:`GPModel` keeps the normaliser, and the predictions (here and the moment matching
in ``ipk_jax.agents.pilco.equations``) are mapped back to raw units (an affine map, so exact).

Data are fixed-capacity arrays with a 0/1 ``mask`` (padding rows are neutral: identity rows of
the kernel matrix, zero targets), so every shape is static and one compile serves a run.

Two methods:
  * ``exact``: the full GP on at most ``max_points`` rows (a uniformly random subset of the valid
    rows once there are more: "subset of data").
  * ``fitc``: the FITC sparse GP (Snelson & Ghahramani 2006) on at most ``fitc_max_points`` rows
    (a random subset beyond), with ``num_inducing``
    pseudo-inputs shared by the output GPs, initialised at a uniformly random subset of the data
    (no k-means) and optimised jointly with the hyperparameters.
  * ``auto`` (default): ``exact`` while the data fit in ``max_points`` rows, ``fitc`` after.

Both give the same predictive form (PILCO's ``gp0``/``gp1``):
    mean_a(x*) = k_a(x*, Z)ᵀ beta_a,   var_a(x*) = sf2_a - k_a(x*, Z)ᵀ iK_a k_a(x*, Z) + sn2_a
with ``Z`` the training inputs (exact; ``beta = (K + sn2 I)⁻¹ y``, ``iK = (K + sn2 I)⁻¹``) or the
inducing inputs (FITC; ``beta = (Kmm + Kmn Λ⁻¹ Knm)⁻¹ Kmn Λ⁻¹ y``, ``iK = Kmm⁻¹ - (Kmm + Kmn Λ⁻¹ Knm)⁻¹``).

Precision: the functions follow the dtype of their arguments. PILCO's driver runs them in float64
(inside ``jax.enable_x64(True)``, never the global flag): kernel matrices of a few hundred rows with
signal-to-noise ratios up to ``max_snr`` have condition numbers near 1e7-1e8, and the moment
matching's variance term cancels (see ``ipk_jax.agents.pilco.equations``).

CPU notes: every LAPACK call here has a batch of one (the output GPs are mapped with ``lax.map``,
not ``vmap``), because jaxlib 0.10.2 splits batched CPU LAPACK calls over XLA's intra-op thread
pool and blocks on them, which deadlocks when two run at once on a small pool (seen on 2 cores);
and :func:`limit_blas_threads` stops OpenBLAS's own threads from fighting XLA's.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.scipy.linalg import cho_solve, solve_triangular

METHODS = ("auto", "exact", "fitc")
LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class GPConfig:
    """The GP dynamics model and how its hyperparameters are fitted."""

    method: Literal["auto", "exact", "fitc"] = "auto"
    """exact (full GP on at most max_points rows), fitc (sparse, num_inducing pseudo-inputs), or
    auto (exact while the data fit in max_points rows, fitc after)."""
    max_points: int = 200
    """Rows of the exact GP; a random subset of the data once there are more."""
    num_inducing: int = 100
    """FITC pseudo-inputs (shared by the output GPs)."""
    fitc_max_points: int = 2000
    """Rows FITC is trained on; a random subset of the data once there are more."""
    fit_steps: int = 300
    """Adam steps on the negative log marginal likelihood per model fit (warm-started)."""
    learning_rate: float = 0.05
    """Adam learning rate of the hyperparameter fit (log-parameters, normalised units)."""
    max_snr: float = 500.0
    """PILCO hypCurb: signal-to-noise ratio sf/sn above this is penalised."""
    max_lengthscale_ratio: float = 100.0
    """PILCO hypCurb: length-scales above this many input stds are penalised."""
    curb_power: int = 30
    """Exponent of the hypCurb penalty, an even integer (steep: nearly free inside the bounds)."""
    min_noise: float = 1e-6
    """Floor of the noise variance, in units of the output's mean square."""
    jitter: float = 1e-6
    """Added to the diagonal of inducing-point kernel matrices (times sf2)."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"pilco.gp.method must be one of {METHODS}, got {self.method!r}")
        for name in ("max_points", "num_inducing", "fitc_max_points", "fit_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"pilco.gp.{name} must be >= 1, got {getattr(self, name)}")
        if self.curb_power < 2 or self.curb_power % 2:
            raise ValueError(f"pilco.gp.curb_power must be an even integer >= 2, got {self.curb_power}")
        for name in ("learning_rate", "min_noise", "jitter"):
            if not getattr(self, name) > 0:
                raise ValueError(f"pilco.gp.{name} must be > 0, got {getattr(self, name)}")
        for name in ("max_snr", "max_lengthscale_ratio"):
            if not getattr(self, name) > 1:
                raise ValueError(f"pilco.gp.{name} must be > 1, got {getattr(self, name)}")

    def method_for(self, count: int) -> str:
        """The method used when the data hold `count` rows (resolves auto)."""
        if self.method != "auto":
            return self.method
        return "exact" if count <= self.max_points else "fitc"


@struct.dataclass
class GPParams:
    """Hyperparameters of E output GPs on D inputs, in normalised units (see module doc)."""

    log_ell: jax.Array  # (E, D) log length-scales
    log_sf2: jax.Array  # (E,) log signal variances
    log_sn2: jax.Array  # (E,) log noise variances
    inducing: jax.Array  # (M, D) FITC pseudo-inputs (unused by the exact GP)


@struct.dataclass
class Normaliser:
    x_mean: jax.Array  # (D,)
    x_std: jax.Array  # (D,)
    y_scale: jax.Array  # (E,)


@struct.dataclass
class GPModel:
    """A fitted GP ready for prediction: predictive form ``mean = k(x*, Z) beta``, see module doc.
    ``inputs``, ``beta``, ``iK`` and the hyperparameters are in normalised units."""

    inputs: jax.Array  # (M, D) Z
    beta: jax.Array  # (E, M)
    iK: jax.Array  # (E, M, M)
    log_ell: jax.Array  # (E, D)
    log_sf2: jax.Array  # (E,)
    log_sn2: jax.Array  # (E,)
    norm: Normaliser


def init_params(key: jax.Array, input_dim: int, output_dim: int, num_inducing: int, dtype=jnp.float32) -> GPParams:
    """PILCO's initialisation in normalised units: length-scales = input std, sf2 = output
    mean square, sn2 = sf2 / 100; inducing inputs drawn N(0, I) (re-drawn from the data at a fit)."""
    return GPParams(
        log_ell=jnp.zeros((output_dim, input_dim), dtype),
        log_sf2=jnp.zeros((output_dim,), dtype),
        log_sn2=jnp.full((output_dim,), math.log(0.01), dtype),
        inducing=jax.random.normal(key, (num_inducing, input_dim), dtype),
    )


# --------------------------------------------------------------------------------- kernel
def se_kernel(x1: jax.Array, x2: jax.Array, log_ell: jax.Array, log_sf2: jax.Array) -> jax.Array:
    """SE-ARD kernel matrix (N1, N2) for one output's hyperparameters."""
    a = x1 / jnp.exp(log_ell)
    b = x2 / jnp.exp(log_ell)
    sq = jnp.sum(a * a, -1)[:, None] + jnp.sum(b * b, -1)[None, :] - 2.0 * a @ b.T
    return jnp.exp(log_sf2 - 0.5 * jnp.maximum(sq, 0.0))


def fit_normaliser(x: jax.Array, y: jax.Array, mask: jax.Array) -> Normaliser:
    """Masked input mean / std and output root-mean-square (floored, so a constant column is kept)."""
    n = jnp.maximum(mask.sum(), 1.0)
    x_mean = (mask[:, None] * x).sum(0) / n
    x_var = (mask[:, None] * (x - x_mean) ** 2).sum(0) / n
    y_ms = (mask[:, None] * y * y).sum(0) / n
    x_std = jnp.sqrt(x_var)
    y_scale = jnp.sqrt(y_ms)
    return Normaliser(
        x_mean=x_mean,
        x_std=jnp.where(x_std > 1e-6, x_std, 1.0),
        y_scale=jnp.where(y_scale > 1e-8, y_scale, 1.0),
    )


def normalise(norm: Normaliser, x, y, mask):
    xn = (x - norm.x_mean) / norm.x_std
    yn = y / norm.y_scale
    return xn * mask[:, None], yn * mask[:, None]


def _noise(params: GPParams, cfg: GPConfig):
    """Noise variance with the floor applied smoothly (normalised units)."""
    return jnp.exp(params.log_sn2) + cfg.min_noise


# --------------------------------------------------------------------------------- likelihoods
def exact_nll(params: GPParams, xn, yn, mask, cfg: GPConfig) -> jax.Array:
    """Negative log marginal likelihood of the exact GPs (summed over outputs), padding rows neutral."""
    n = mask.sum()
    mm = mask[:, None] * mask[None, :]
    eye = jnp.eye(xn.shape[0], dtype=xn.dtype)

    def one(log_ell, log_sf2, sn2, y):
        k = se_kernel(xn, xn, log_ell, log_sf2) + sn2 * eye
        k = mm * k + (1.0 - mask) * eye  # padding rows: identity
        chol = jnp.linalg.cholesky(k)
        alpha = cho_solve((chol, True), y)
        return 0.5 * y @ alpha + jnp.sum(jnp.log(jnp.diag(chol))) + 0.5 * n * LOG_2PI

    return jnp.sum(_per_output(one, params.log_ell, params.log_sf2, _noise(params, cfg), yn.T))


def _per_output(fn, *args):
    """fn over the output GPs one after another (lax.map, not vmap): each LAPACK call then has a
    batch of one. jaxlib 0.10.2 splits batched CPU LAPACK calls over XLA's thread pool and blocks
    on them, which deadlocks when two run at once on a small pool (seen on 2 cores)."""
    return jax.lax.map(lambda a: fn(*a), args)


def _fitc_parts(log_ell, log_sf2, sn2, z, xn, mask, jitter):
    """Whitened FITC pieces for one output: Lm = chol(Kmm), V = Lm⁻¹ Kmn (masked columns), the
    diagonal Λ (masked rows 1) and LA = chol(I + V Λ⁻¹ Vᵀ)."""
    m = z.shape[0]
    sf2 = jnp.exp(log_sf2)
    eye = jnp.eye(m, dtype=xn.dtype)
    kmm = se_kernel(z, z, log_ell, log_sf2) + jitter * sf2 * eye
    lm = jnp.linalg.cholesky(kmm)
    kmn = se_kernel(z, xn, log_ell, log_sf2) * mask[None, :]
    v = solve_triangular(lm, kmn, lower=True)
    lam = sf2 - jnp.sum(v * v, 0) + sn2
    lam = mask * jnp.maximum(lam, sn2) + (1.0 - mask)
    a = eye + (v / lam[None, :]) @ v.T
    la = jnp.linalg.cholesky(a)
    return lm, v, lam, la


def fitc_nll(params: GPParams, xn, yn, mask, cfg: GPConfig) -> jax.Array:
    """Negative log marginal likelihood of FITC (summed over outputs): y ~ N(0, Qnn + Λ),
    Qnn = Knm Kmm⁻¹ Kmn, Λ = diag(Knn - Qnn) + sn2 I, through the Woodbury identity."""
    n = mask.sum()

    def one(log_ell, log_sf2, sn2, y):
        _, v, lam, la = _fitc_parts(log_ell, log_sf2, sn2, params.inducing, xn, mask, cfg.jitter)
        c = solve_triangular(la, v @ (y / lam), lower=True)
        quad = jnp.sum(y * y / lam) - jnp.sum(c * c)
        logdet = jnp.sum(mask * jnp.log(lam)) + 2.0 * jnp.sum(jnp.log(jnp.diag(la)))
        return 0.5 * quad + 0.5 * logdet + 0.5 * n * LOG_2PI

    return jnp.sum(_per_output(one, params.log_ell, params.log_sf2, _noise(params, cfg), yn.T))


def curb_penalty(params: GPParams, cfg: GPConfig) -> jax.Array:
    """PILCO's hypCurb: Σ ((log ell - log std_x) / log ls)^p + Σ ((log sf - log sn) / log snr)^p
    (inputs are standardised, so log std_x = 0)."""
    p = cfg.curb_power
    ls = jnp.sum((params.log_ell / math.log(cfg.max_lengthscale_ratio)) ** p)
    snr = jnp.sum(((0.5 * (params.log_sf2 - params.log_sn2)) / math.log(cfg.max_snr)) ** p)
    return ls + snr


# --------------------------------------------------------------------------------- fitting
def select_rows(key: jax.Array, mask: jax.Array, size: int) -> jax.Array:
    """Indices of `size` rows: the first `size` while no more rows are valid, else a uniformly
    random subset of the valid rows (padding rows last either way)."""
    count = mask.sum()
    capacity = mask.shape[0]
    if size >= capacity:
        return jnp.arange(capacity)
    scores = jnp.where(mask > 0, jax.random.uniform(key, mask.shape), 2.0)
    random_rows = jnp.argsort(scores)[:size]
    first_rows = jnp.argsort(jnp.where(mask > 0, jnp.arange(capacity), capacity + jnp.arange(capacity)))[:size]
    return jnp.where(count <= size, first_rows, random_rows)


def training_set(key, x, y, mask, method: str, cfg: GPConfig):
    """The rows a method trains on: `max_points` (exact) or `fitc_max_points` (fitc) rows, a
    uniformly random subset of the valid rows when there are more."""
    rows = select_rows(key, mask, cfg.max_points if method == "exact" else cfg.fitc_max_points)
    return x[rows], y[rows], mask[rows]


def objective(params: GPParams, xn, yn, mask, method: str, cfg: GPConfig) -> jax.Array:
    nll = exact_nll(params, xn, yn, mask, cfg) if method == "exact" else fitc_nll(params, xn, yn, mask, cfg)
    return nll + curb_penalty(params, cfg)


def fit(params: GPParams, x, y, mask, key: jax.Array, method: str, cfg: GPConfig):
    """Fit the hyperparameters (and FITC's inducing inputs) by Adam on the penalised negative log
    marginal likelihood; warm-starts from `params`. Jittable with `method`, `cfg` static.

    Returns `(params, norm, info)`; `info` holds the final `nll` per data row, and the training
    set actually used (`x`, `y`, `mask`, normalised), which :func:`posterior` takes.
    """
    if method not in ("exact", "fitc"):
        raise ValueError(f"method must be exact or fitc, got {method!r} (resolve auto with GPConfig.method_for)")
    subset_key, induce_key = jax.random.split(key)
    x, y, mask = training_set(subset_key, x, y, mask, method, cfg)
    norm = fit_normaliser(x, y, mask)
    xn, yn = normalise(norm, x, y, mask)
    if method == "fitc":  # pseudo-inputs start at a random subset of the data (no k-means)
        rows = select_rows(induce_key, mask, params.inducing.shape[0])
        params = params.replace(
            inducing=xn[rows] + 1e-3 * jax.random.normal(induce_key, params.inducing.shape, xn.dtype)
        )
    opt = optax.adam(cfg.learning_rate)
    loss = lambda p: objective(p, xn, yn, mask, method, cfg)  # noqa: E731

    def step(carry, _):
        p, s = carry
        value, grad = jax.value_and_grad(loss)(p)
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        updates, s = opt.update(grad, s, p)
        return (optax.apply_updates(p, updates), s), value

    (params, _), values = jax.lax.scan(step, (params, opt.init(params)), None, length=cfg.fit_steps)
    final = loss(params)
    n = jnp.maximum(mask.sum(), 1.0)
    info = {"nll": final / n, "nll_start": values[0] / n, "x": xn, "y": yn, "mask": mask}
    return params, norm, info


def posterior(params: GPParams, norm: Normaliser, xn, yn, mask, method: str, cfg: GPConfig) -> GPModel:
    """The predictive form (Z, beta, iK) of the fitted GPs from their normalised training set."""
    noise = _noise(params, cfg)
    if method == "exact":
        eye = jnp.eye(xn.shape[0], dtype=xn.dtype)
        mm = mask[:, None] * mask[None, :]

        def one(log_ell, log_sf2, sn2, y):
            k = mm * (se_kernel(xn, xn, log_ell, log_sf2) + sn2 * eye) + (1.0 - mask) * eye
            chol = jnp.linalg.cholesky(k)
            return cho_solve((chol, True), y), mm * cho_solve((chol, True), eye)

        beta, ik = _per_output(one, params.log_ell, params.log_sf2, noise, yn.T)
        inputs = xn
    else:
        m = params.inducing.shape[0]
        eye = jnp.eye(m, dtype=xn.dtype)

        def one(log_ell, log_sf2, sn2, y):
            lm, v, lam, la = _fitc_parts(log_ell, log_sf2, sn2, params.inducing, xn, mask, cfg.jitter)
            inv_a = cho_solve((la, True), eye)
            lm_inv = solve_triangular(lm, eye, lower=True)  # Lm⁻¹
            beta = lm_inv.T @ (inv_a @ (v @ (y / lam)))
            ik = lm_inv.T @ (eye - inv_a) @ lm_inv
            return beta, 0.5 * (ik + ik.T)

        beta, ik = _per_output(one, params.log_ell, params.log_sf2, noise, yn.T)
        inputs = params.inducing
    return GPModel(
        inputs=inputs,
        beta=beta,
        iK=ik,
        log_ell=params.log_ell,
        log_sf2=params.log_sf2,
        log_sn2=jnp.log(noise),
        norm=norm,
    )


def predict(model: GPModel, x: jax.Array, noise: bool = True):
    """Predictive mean and variance (raw units) of every output at deterministic inputs x (N, D)."""
    xn = (x - model.norm.x_mean) / model.norm.x_std

    def one(log_ell, log_sf2, log_sn2, beta, ik):
        k = se_kernel(xn, model.inputs, log_ell, log_sf2)  # (N, M)
        mean = k @ beta
        var = jnp.exp(log_sf2) - jnp.sum((k @ ik) * k, -1) + noise * jnp.exp(log_sn2)
        return mean, var

    mean, var = jax.vmap(one)(model.log_ell, model.log_sf2, model.log_sn2, model.beta, model.iK)
    s = model.norm.y_scale
    return mean.T * s, var.T * s * s


def limit_blas_threads(threads: int = 1) -> list[str]:
    """Cap the OpenBLAS thread pools of numpy and scipy (the LAPACK behind ``jnp.linalg`` on CPU).

    On a small, shared CPU OpenBLAS's own threads fight XLA's and the other processes': measured
    here, a 300 x 300 Cholesky took 0.48 s with the default pool and 1 ms with one thread (the same
    as setting OPENBLAS_NUM_THREADS=1 before numpy is imported). The PILCO runners call this;
    returns the libraries it changed (empty where none was found, e.g. off Linux).
    """
    import numpy  # noqa: F401  (load both OpenBLAS builds: numpy's and scipy's, which jaxlib uses)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import ThreadpoolController

    blas = ThreadpoolController().select(user_api="blas")
    blas.limit(limits=threads)
    return [lib.filepath for lib in blas.lib_controllers]


def lengthscales(model: GPModel) -> jax.Array:
    """Length-scales in raw input units (E, D)."""
    return jnp.exp(model.log_ell) * model.norm.x_std
