"""PILCO: the GP fits a known function, moment matching agrees with Monte Carlo through the same
GP and policy, the analytic policy gradient matches finite differences, the loop improves on
Pendulum-v1, its state checkpoints, and config validation names the field.

The maths runs in float64 inside `jax.enable_x64(True)` (as the PILCO driver does); the global
x64 flag is never set. Sizes are small so that each jitted function compiles in seconds; the
full Pendulum swing-up run is marked slow.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax.agents.pilco import equations as pilco_lib
from ipk_jax.agents.pilco import gp as gp_lib
from ipk_jax.agents.pilco.agent import PilcoAlgoConfig, PilcoLearner, PilcoState
from ipk_jax.agents.pilco.equations import PilcoConfig
from ipk_jax.agents.pilco.gp import GPConfig
from ipk_jax.loops.pilco import GymPilco, SimPilco, per_epoch

gp_lib.limit_blas_threads(1)

F64 = jnp.float64


def _toy_data(n, noise=0.05, seed=0):
    """A smooth 2-D -> 2-D map: y0 = sin(x0) + 0.5 x1, y1 = 0.3 x0 cos(x1)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3.0, 3.0, (n, 2))
    f = np.stack([np.sin(x[:, 0]) + 0.5 * x[:, 1], 0.3 * x[:, 0] * np.cos(x[:, 1])], 1)
    return x, f + noise * rng.normal(size=f.shape), f


def _padded(x, y, capacity):
    n = x.shape[0]
    xp = np.zeros((capacity, x.shape[1]))
    yp = np.zeros((capacity, y.shape[1]))
    xp[:n], yp[:n] = x, y
    return jnp.asarray(xp, F64), jnp.asarray(yp, F64), jnp.asarray(np.arange(capacity) < n, F64)


CFG = GPConfig(max_points=64, num_inducing=24, fitc_max_points=64, fit_steps=250)


@pytest.fixture(scope="module")
def models():
    """Exact and FITC GPs fitted to 60 noisy rows of the toy map (padded to 64 rows)."""
    out = {}
    with jax.enable_x64(True):
        x, y, _ = _toy_data(60)
        xp, yp, mask = _padded(x, y, 64)
        fit = jax.jit(gp_lib.fit, static_argnames=("method", "cfg"))
        for method in ("exact", "fitc"):
            params = gp_lib.init_params(jax.random.key(0), 2, 2, CFG.num_inducing, F64)
            params, norm, info = fit(params, xp, yp, mask, jax.random.key(1), method=method, cfg=CFG)
            out[method] = (gp_lib.posterior(params, norm, info["x"], info["y"], info["mask"], method, CFG), info)
    return out


# ------------------------------------------------------------------------------ config
@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: PilcoConfig(horizon=0), "pilco.horizon"),
        (lambda: PilcoConfig(policy="mlp"), "pilco.policy"),
        (lambda: PilcoConfig(optimizer="sgd"), "pilco.optimizer"),
        (lambda: PilcoConfig(start_var=0.0), "pilco.start_var"),
        (lambda: PilcoConfig(precision="float16"), "pilco.precision"),
        (lambda: GPConfig(max_points=0), "pilco.gp.max_points"),
        (lambda: GPConfig(method="svgp"), "pilco.gp.method"),
        (lambda: GPConfig(curb_power=3), "pilco.gp.curb_power"),
        (lambda: GPConfig(max_snr=1.0), "pilco.gp.max_snr"),
        (lambda: PilcoAlgoConfig(initial_episodes=0), "pilco_algo.initial_episodes"),
        (lambda: PilcoAlgoConfig(action_repeat=0), "pilco_algo.action_repeat"),
        (lambda: PilcoAlgoConfig(cost_target=(1.0,)), "pilco_algo.cost_target"),
        (lambda: PilcoAlgoConfig(cost_target=(1.0, 0.0), cost_weights=(1.0,)), "pilco_algo.cost_weights"),
    ],
)
def test_config_validation_names_the_field(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        make()


def test_gym_env_without_cost_preset_needs_a_target():
    with pytest.raises(ValueError, match=r"pilco_algo\.cost_target"):
        GymPilco("MountainCarContinuous-v0")


def test_auto_method_switches_to_fitc():
    assert GPConfig(max_points=50).method_for(50) == "exact"
    assert GPConfig(max_points=50).method_for(51) == "fitc"
    assert GPConfig(method="exact", max_points=50).method_for(500) == "exact"


def test_fitc_rows_are_bucketed():
    learner = PilcoLearner(PilcoConfig(gp=GPConfig(max_points=100)), 2, 1, 1000, (0.0, 0.0), (1.0, 1.0))
    assert learner.model_rows(80, "exact") == 1000  # the exact fit draws its 100 rows from the ring
    assert [learner.model_rows(n, "fitc") for n in (101, 200, 201, 799, 999, 1000)] == [200, 200, 400, 800, 1000, 1000]


def test_per_epoch_bins_iterations_by_env_steps():
    iterations = [  # (env_steps at the end, episodes, mean return, mean length)
        dict(env_steps=600, episodes=2, train_return=1.0, train_task_length=300.0),
        dict(env_steps=900, episodes=1, train_return=4.0, train_task_length=300.0),
        dict(env_steps=1000, episodes=1, train_return=2.0, train_task_length=100.0),
        dict(env_steps=1300, episodes=1, train_return=5.0, train_task_length=300.0),
        dict(env_steps=3100, episodes=1, train_return=9.0, train_task_length=300.0),
    ]
    rows = per_epoch(iterations, 1000, 3)
    assert [r["episodes"] for r in rows] == [4, 1, 0]
    assert rows[0]["train_return"] == pytest.approx((2 * 1.0 + 4.0 + 2.0) / 4)
    assert rows[0]["train_task_length"] == pytest.approx(250.0)
    assert rows[1]["train_return"] == 5.0 and np.isnan(rows[2]["train_return"])  # 3100 is past the budget
    assert [r["env_steps"] for r in rows] == [1000, 2000, 3000]


def test_sim_driver_state_and_cost(env):
    """Mode I keeps [w, l, acc] and costs (w, l); Mode II keeps h too and costs it."""
    driver = SimPilco(env, PilcoConfig(), PilcoAlgoConfig(cost_width=10.0))
    assert tuple(driver.dims) == (0, 1, 3, 4, 5, 6) and driver.episode_length == env.config.task_length
    np.testing.assert_allclose(driver.learner.weights, [0.01, 0.01, 0, 0, 0, 0])
    assert driver.learner.input_dim == 10
    from ipk_jax.loops.pilco import sim_state_dims

    assert sim_state_dims("distance") == (0, 1, 2, 3, 4, 5, 6)


def test_moment_matching_has_no_lapack_calls(models):
    """The small D x D factorisations are pure JAX (jaxlib 0.10.2's batched CPU LAPACK kernels
    can deadlock XLA's thread pool when two run at once): the policy gradient lowers to a program
    without any LAPACK custom call."""
    model, _ = models["exact"]
    with jax.enable_x64(True):
        cfg = PilcoConfig(num_basis=4, horizon=3)
        params = pilco_lib.init_policy(cfg, jax.random.key(0), jnp.zeros((5, 1), F64), 1)
        one = model.replace(
            beta=model.beta[:1],
            iK=model.iK[:1],
            log_ell=model.log_ell[:1],
            log_sf2=model.log_sf2[:1],
            log_sn2=model.log_sn2[:1],
            norm=model.norm.replace(y_scale=model.norm.y_scale[:1]),
        )
        grad = jax.jit(
            jax.grad(
                lambda p: pilco_lib.expected_cost(
                    one, p, jnp.zeros((2, 1), F64), jnp.zeros((2, 1, 1), F64), 3, jnp.ones(1, F64), jnp.ones(1, F64)
                )
            )
        )
        text = grad.lower(params).as_text()
    assert "lapack" not in text.lower()


# ------------------------------------------------------------------------------ GP
def test_gp_fits_a_known_function(models):
    with jax.enable_x64(True):
        xt, _, ft = _toy_data(400, seed=7)
        for method, (model, info) in models.items():
            mean, var = gp_lib.predict(model, jnp.asarray(xt, F64))
            rmse = np.sqrt(np.mean((np.asarray(mean) - ft) ** 2, 0))
            assert np.all(rmse < 0.08), (method, rmse)
            assert info["nll"] < info["nll_start"], method
            noise_std = np.sqrt(np.exp(np.asarray(model.log_sn2))) * np.asarray(model.norm.y_scale)
            if method == "exact":  # (FITC is known to move noise into its diagonal Λ: not checked)
                assert np.all((noise_std > 0.03) & (noise_std < 0.08)), (method, noise_std)  # true noise 0.05
            ell = np.asarray(gp_lib.lengthscales(model))
            # y0 = sin(x0) + 0.5 x1: a wiggle of length-scale ~1-3 in x0, nearly linear (long) in x1
            assert 0.5 < ell[0, 0] < 4.0 and ell[0, 1] > ell[0, 0], (method, ell)
            # predictive sd is calibrated on the noisy targets: within a factor 2 of the noise
            assert 0.5 < np.sqrt(np.mean(var)) / 0.05 < 2.0, method


def test_fitc_on_more_rows_than_inducing_points():
    """FITC with 16 pseudo-inputs on 200 rows of sin(3x) on [-2, 2] (the "auto" switch case)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        x = rng.uniform(-2, 2, (200, 1))
        y = np.sin(3 * x) + 0.1 * rng.normal(size=x.shape)
        xp, yp, mask = _padded(x, y, 256)
        cfg = GPConfig(method="auto", max_points=100, num_inducing=16, fitc_max_points=256, fit_steps=200)
        method = cfg.method_for(200)
        assert method == "fitc"
        params = gp_lib.init_params(jax.random.key(0), 1, 1, 16, F64)
        params, norm, info = jax.jit(gp_lib.fit, static_argnames=("method", "cfg"))(
            params, xp, yp, mask, jax.random.key(2), method=method, cfg=cfg
        )
        model = gp_lib.posterior(params, norm, info["x"], info["y"], info["mask"], method, cfg)
        xt = np.linspace(-1.9, 1.9, 100)[:, None]
        mean, _ = gp_lib.predict(model, jnp.asarray(xt, F64))
        assert np.sqrt(np.mean((np.asarray(mean) - np.sin(3 * xt)) ** 2)) < 0.06


# ------------------------------------------------------------------------------ moment matching vs MC
def _mc_stats(x, y, batches=20):
    """Monte-Carlo mean, covariance and cross-covariance with standard errors from batch means."""

    def stats(xb, yb):
        xc, yc = xb - xb.mean(0), yb - yb.mean(0)
        return yb.mean(0), yc.T @ yc / len(yb), xc.T @ yc / len(yb)

    full = stats(x, y)
    parts = [stats(xb, yb) for xb, yb in zip(np.array_split(x, batches), np.array_split(y, batches))]
    se = [np.std(np.stack(p), 0) / np.sqrt(batches) for p in zip(*parts)]
    return full, se


def _assert_close(analytic, mc, se, name, k=5.0, floor=1e-4):
    analytic, mc, se = (np.asarray(a) for a in (analytic, mc, se))
    bad = np.abs(analytic - mc) > k * se + floor
    assert not bad.any(), f"{name}: analytic {analytic} vs MC {mc} (se {se})"


@pytest.mark.parametrize("method", [pytest.param("exact", marks=pytest.mark.slow), "fitc"])  # the default run: fitc
def test_gp_moment_matching_agrees_with_monte_carlo(models, method):
    """Mean, covariance and input-output covariance of the GP predictive distribution at an
    uncertain input: samples x ~ N(m, S), y ~ N(mean(x), var(x)) (independent output GPs)."""
    model, _ = models[method]
    with jax.enable_x64(True):
        m = jnp.asarray([0.3, -0.5], F64)
        S = jnp.asarray([[0.8, 0.3], [0.3, 0.5]], F64)
        mean, cov, cross = pilco_lib.gp_moments(model, m, S)
        kx, ke = jax.random.split(jax.random.key(11))
        x = jax.random.multivariate_normal(kx, m, S, (200_000,), dtype=F64)
        mu, var = jax.jit(gp_lib.predict)(model, x)
        y = mu + jnp.sqrt(var) * jax.random.normal(ke, mu.shape, F64)
        (mc_mean, mc_cov, mc_cross), se = _mc_stats(np.asarray(x), np.asarray(y))
    _assert_close(mean, mc_mean, se[0], "mean")
    _assert_close(cov, mc_cov, se[1], "cov")
    _assert_close(cross, mc_cross, se[2], "cross-cov")
    assert np.all(np.linalg.eigvalsh(np.asarray(cov)) > 0)


@pytest.mark.slow  # the RBF policy's programs (about 9 s of compile), as its gradient test
def test_rbf_policy_and_sin_squash_moments_agree_with_monte_carlo():
    """The RBF network's output moments are exact (SE-kernel integrals); sin-squash moments are
    exact for a Gaussian argument; the linear controller through sin is exact end to end."""
    with jax.enable_x64(True):
        cfg = PilcoConfig(num_basis=12)
        k0, k1, k2, k3 = jax.random.split(jax.random.key(5), 4)
        states = jax.random.normal(k0, (50, 3), F64)
        rbf = pilco_lib.init_policy(cfg, k1, states, 2)
        rbf = rbf.replace(weights=3.0 * rbf.weights / 0.1 * 0.3)  # sizeable outputs
        m = jnp.asarray([0.2, -0.1, 0.4], F64)
        S = jnp.asarray([[0.5, 0.1, 0.0], [0.1, 0.4, -0.1], [0.0, -0.1, 0.3]], F64)
        x = jax.random.multivariate_normal(k2, m, S, (200_000,), dtype=F64)

        mean, cov, cross = pilco_lib.policy_moments(rbf, m, S)
        u = jax.vmap(lambda xi: pilco_lib.policy_raw(rbf, xi))(x)
        (mc_mean, mc_cov, mc_cross), se = _mc_stats(np.asarray(x), np.asarray(u))
        _assert_close(mean, mc_mean, se[0], "rbf mean")
        _assert_close(cov, mc_cov, se[1], "rbf cov")
        _assert_close(cross, mc_cross, se[2], "rbf cross-cov")

        mu = jnp.asarray([0.7, -1.2], F64)
        su = jnp.asarray([[0.9, 0.4], [0.4, 0.6]], F64)
        z = jax.random.multivariate_normal(k3, mu, su, (200_000,), dtype=F64)
        s_mean, s_cov, g = pilco_lib.sin_moments(mu, su)
        (mc_mean, mc_cov, mc_cross), se = _mc_stats(np.asarray(z), np.asarray(jnp.sin(z)))
        _assert_close(s_mean, mc_mean, se[0], "sin mean")
        _assert_close(s_cov, mc_cov, se[1], "sin cov")
        _assert_close(su * g[None, :], mc_cross, se[2], "sin cross-cov")

        lin = pilco_lib.LinearPolicy(
            A=jnp.asarray([[0.8, -0.5, 0.3], [0.2, 0.9, -0.7]], F64), b=jnp.asarray([0.3, -0.2], F64)
        )
        mj, sj = pilco_lib.state_action_joint(lin, m, S)
        xu = jnp.concatenate([x, jax.vmap(lambda xi: pilco_lib.policy_action(lin, xi))(x)], 1)
        (mc_mean, mc_cov, _), se = _mc_stats(np.asarray(xu), np.asarray(xu))
        _assert_close(mj, mc_mean, se[0], "linear joint mean")
        _assert_close(sj, mc_cov, se[1], "linear joint cov")


def test_expected_saturating_cost_agrees_with_monte_carlo():
    with jax.enable_x64(True):
        m = jnp.asarray([0.5, -0.3, 1.0], F64)
        S = jnp.asarray([[0.3, 0.1, 0.0], [0.1, 0.2, 0.05], [0.0, 0.05, 0.4]], F64)
        target, weights = jnp.asarray([1.0, 0.0, 0.0], F64), jnp.asarray([1.0, 2.0, 0.0], F64)
        x = jax.random.multivariate_normal(jax.random.key(2), m, S, (400_000,), dtype=F64)
        c = np.asarray(pilco_lib.saturating_cost(x, target, weights))
        analytic = float(pilco_lib.expected_saturating_cost(m, S, target, weights))
    assert abs(analytic - c.mean()) < 5 * c.std() / np.sqrt(c.size)
    # a deterministic state: the expectation is the cost itself
    with jax.enable_x64(True):
        zero = jnp.zeros((3, 3), F64)
        assert np.isclose(
            float(pilco_lib.expected_saturating_cost(m, zero, target, weights)),
            float(pilco_lib.saturating_cost(m, target, weights)),
        )


# ------------------------------------------------------------------------------ policy gradient
@pytest.mark.parametrize("policy", [pytest.param("rbf", marks=pytest.mark.slow), "linear"])  # rbf: 16 s of compile
def test_policy_gradient_matches_finite_differences(models, policy):
    """jax.grad of the expected cost through a 6-step analytic rollout (a 1-D state with a 1-D
    action: the toy GP's inputs are [x, u], its first output is Δx) vs central differences."""
    model, _ = models["exact"]
    with jax.enable_x64(True):
        # a 1-state-dim model: take output 0 of the toy GP as Δx
        one = model.replace(
            beta=model.beta[:1],
            iK=model.iK[:1],
            log_ell=model.log_ell[:1],
            log_sf2=model.log_sf2[:1],
            log_sn2=model.log_sn2[:1],
            norm=model.norm.replace(y_scale=model.norm.y_scale[:1]),
        )
        cfg = PilcoConfig(policy=policy, num_basis=5, horizon=6)
        states = jax.random.uniform(jax.random.key(3), (20, 1), F64, -2.0, 2.0)
        params = pilco_lib.init_policy(cfg, jax.random.key(4), states, 1)
        if policy == "rbf":
            params = params.replace(weights=params.weights * 5.0)
        starts_m = jnp.asarray([[0.5], [-1.0]], F64)
        starts_s = jnp.asarray([[[0.1]], [[0.05]]], F64)
        target, weights = jnp.asarray([2.0], F64), jnp.asarray([0.5], F64)
        loss = jax.jit(lambda p: pilco_lib.expected_cost(one, p, starts_m, starts_s, cfg.horizon, target, weights))
        grad = jax.jit(
            jax.grad(lambda p: pilco_lib.expected_cost(one, p, starts_m, starts_s, cfg.horizon, target, weights))
        )(params)
        flat, unravel = jax.flatten_util.ravel_pytree(params)
        g = jax.flatten_util.ravel_pytree(grad)[0]
        # The GP's variance term sf2 - tr(iK Q) cancels (|iK| ~ 500 here), which leaves the objective
        # with ~1e-9 of float64 rounding noise; a step of 1e-3 keeps the difference quotient's
        # rounding error ~1e-9/1e-3 and its truncation error ~eps² below the tolerance.
        eps = 1e-3
        fd = np.array(
            [
                (loss(unravel(flat.at[i].add(eps))) - loss(unravel(flat.at[i].add(-eps)))) / (2 * eps)
                for i in range(flat.size)
            ]
        )
    assert np.abs(g).max() > 1e-3  # the check is not vacuous
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-4, atol=2e-6)


# ------------------------------------------------------------------------------ the loop
FAST = PilcoConfig(
    horizon=15,
    num_basis=10,
    policy_steps=12,
    start_samples=3,
    start_mixture=True,
    gp=GPConfig(max_points=64, fit_steps=150),
)


def _pendulum(cfg=FAST, algo=PilcoAlgoConfig(capacity=400), seed=0):
    return GymPilco("Pendulum-v1", cfg, algo, seed=seed)


@pytest.fixture(scope="module")
def pendulum_two_iterations():
    """Iterations 0 and 1 of FAST on Pendulum-v1 with a 64-row ring (no restarts), run once for the
    two tests below: (runner, shapes and dtypes of the initial state, state and metrics after
    iteration 0, state and metrics after iteration 1)."""
    runner = _pendulum(algo=PilcoAlgoConfig(capacity=64)).runner()
    state = runner.init(jax.random.key(0))
    shapes = jax.tree.map(lambda a: (a.shape, a.dtype), state)
    state0, m0 = runner.epoch(state)
    return runner, shapes, state0, m0, *runner.epoch(state0)


@pytest.mark.slow  # two PILCO iterations on Pendulum: about 90 s on 2 cores
def test_pendulum_iteration_improves_expected_cost_and_state_is_checkpointable(tmp_path, pendulum_two_iterations):
    """Iteration 0 (a random episode: 100 PILCO steps, of which a 64-row ring keeps the last 64)
    then one PILCO iteration on the exact GP: the optimiser lowers the expected cost, the state
    keeps its shapes and dtypes, it round-trips through a checkpoint, and an iteration from the
    restored state repeats the original's exactly (resume)."""
    from ipk_jax import checkpoint

    runner, shapes, state0, m0, state, m1 = pendulum_two_iterations
    assert (m0["epoch"], m0["env_steps"], m0["episodes"], m0["train_task_length"]) == (1, 200, 1, 200.0)
    assert int(state0.count) == 100 and runner.epoch_of(state0) == 1  # 200 env steps, action repeat 2
    assert m1["gp_sparse"] == 0.0 and m1["model_rows"] == 64
    assert m1["expected_cost_after"] < m1["expected_cost_before"] - 0.02, m1
    assert np.isfinite(m1["gp_nll"]) and m1["env_steps"] == 400 and runner.env_steps_of(state) == 400
    for key in ("epoch", "env_steps", "episodes", "train_return", "train_task_length"):
        assert key in m1
    assert jax.tree.map(lambda a: (a.shape, a.dtype), state) == shapes
    assert all(a.dtype != jnp.float64 for a in jax.tree.leaves(state))

    checkpoint.save(tmp_path, 2, state, {"epoch": 2})
    restored, _ = checkpoint.restore(tmp_path, runner.init(jax.random.key(1)))
    assert isinstance(restored, PilcoState)
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored)):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    _, again = runner.epoch(restored)
    _, m2 = runner.epoch(state)
    for key in ("train_return", "expected_cost_after", "gp_nll", "env_steps"):
        assert again[key] == m2[key], key


@pytest.mark.slow  # two PILCO iterations on Pendulum: about 90 s on 2 cores
def test_policy_restarts_keep_the_lowest_expected_cost(pendulum_two_iterations):
    """Fresh-controller restarts only ever replace the warm-started policy by a better one: same data,
    same fit, so the expected cost with restarts is at most the one without."""
    assert FAST.policy_restarts == 0  # the shared run is the one without restarts
    costs = {0: pendulum_two_iterations[-1]}
    for restarts in (2,):
        runner = _pendulum(dataclasses.replace(FAST, policy_restarts=restarts), PilcoAlgoConfig(capacity=64)).runner()
        state, _ = runner.epoch(runner.init(jax.random.key(0)))
        _, m = runner.epoch(state)
        costs[restarts] = m
    assert costs[0]["restarts_won"] == 0.0 and costs[2]["restarts_won"] in (0.0, 1.0, 2.0)
    assert costs[0]["expected_cost_before"] == costs[2]["expected_cost_before"]
    assert costs[2]["expected_cost_after"] <= costs[0]["expected_cost_after"]
    with pytest.raises(ValueError, match="policy_restarts"):
        PilcoConfig(policy_restarts=-1)


@pytest.mark.slow
def test_pendulum_swings_up_and_balances():
    """The Pendulum-v1 run of docs/measurements.md (3 s horizon, start mixture, one restart): 2 random episodes, then
    12 PILCO episodes; one of the last four swings up and balances (Pendulum-v1 returns: random about
    -1200 to -1600, swung up and balanced about -100 to -400, a start already upright near 0)."""
    cfg = PilcoConfig(horizon=30, policy_steps=60, policy_restarts=1, start_mixture=True, gp=GPConfig(max_points=300))
    runner = _pendulum(cfg, PilcoAlgoConfig(initial_episodes=2, capacity=2400)).runner()
    state, m0 = runner.epoch(runner.init(jax.random.key(0)))
    returns = []
    for _ in range(12):
        state, m = runner.epoch(state)
        returns.append(m["train_return"])
    assert max(returns[-4:]) > -400 and max(returns[-4:]) > m0["train_return"] + 600, (m0["train_return"], returns)


@pytest.mark.slow
def test_sim_pilco_iterations(env):
    """Two PILCO iterations on the simulator (Mode I, 20-step episodes): the loop runs through the
    env's shared jitted step, the model and policy stay finite, the counters add up."""
    cfg = PilcoConfig(
        horizon=8, num_basis=10, policy_steps=6, start_samples=2, gp=GPConfig(max_points=64, fit_steps=100)
    )
    driver = SimPilco(env, cfg, PilcoAlgoConfig(episode_steps=20, capacity=128))
    runner = driver.runner(eval_episodes=1)
    state = runner.init(jax.random.key(0))
    steps = 0
    for _ in range(3):
        state, m = runner.epoch(state)
        steps += m["train_task_length"]
        assert 1 <= m["train_task_length"] <= 20 and np.isfinite(m["train_return"])
    assert runner.env_steps_of(state) == steps and runner.epoch_of(state) == 3
    assert np.isfinite(m["expected_cost_after"]) and m["expected_cost_after"] <= m["expected_cost_before"]
    assert np.isfinite(runner.evaluate(state, jax.random.key(1))["eval_return"])


class _RouteEnv:
    """A stand-in for the simulator: records the keys it is reset with; route i (in reset order)
    completes at step 3 (i = 0), loses the target at step 2 (i = 1) or times out (i = 2), its
    target centred once at step 1; reward 1 a step."""

    def __init__(self):
        from types import SimpleNamespace

        self.config, self.action_size, self.keys = SimpleNamespace(mode="tracking", task_length=5), 4, []
        self.state = SimpleNamespace

    def jit_reset(self, key):
        self.keys.append(np.asarray(jax.random.key_data(key)))
        return self.state(obs=np.zeros(7, np.float32), route=len(self.keys) - 1, t=0)

    def jit_step(self, s, u):
        t = s.t + 1
        finished, lost = s.route == 0 and t == 3, s.route == 1 and t == 2
        info = {"centred": t == 1, "finished": finished, "lost": lost, "nonfinite": False}
        return self.state(obs=s.obs, route=s.route, t=t), s.obs, 1.0, finished or lost, t >= 5, info


def test_sim_pilco_evaluates_on_the_trainers_routes():
    """SimPilco.evaluate starts episode i from the i-th key of split(split(key)[0], n), as the jitted
    trainers' evaluation does, and tallies their columns."""
    env = _RouteEnv()
    driver = SimPilco(env, PilcoConfig(num_basis=4), PilcoAlgoConfig())
    driver.eval_episodes = 3
    key = jax.random.key(7)
    got = driver.evaluate(driver.init(jax.random.key(0)), key)
    expect = jax.random.key_data(jax.random.split(jax.random.split(key)[0], 3))
    np.testing.assert_array_equal(np.stack(env.keys[-3:]), np.asarray(expect))
    np.testing.assert_array_equal(got["eval_episode_returns"], [3.0, 2.0, 5.0])
    assert got["eval_completion_rate"] == pytest.approx(1 / 3) and got["eval_lost_rate"] == pytest.approx(1 / 3)
    assert got["eval_timeout_rate"] == pytest.approx(1 / 3)
    assert got["eval_waypoints"] == pytest.approx((2 + 1 + 1) / 3)  # centred once each, +1 for the finish
    assert got["eval_task_length"] == pytest.approx((3 + 2 + 5) / 3)
