"""IPK-MBPO's math: augmentation, accuracy estimation, fusion, KL, ζ rules (docs/method.md §6.1-6.2, §6.5-6.8)."""

from __future__ import annotations

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax.agents.ipk import equations as ipk
from ipk_jax.agents.sac.equations import squashed_gaussian
from ipk_jax.priors import accuracy

# Motors 0/2 move the image in l, 1/3 in w (the simulator's geometry, as in test_priors).
TABLE = jnp.array([[0.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
# The paper's robot: the two motors of a direction have opposite '+' ("a_4+ or a_2-").
OPPOSED = jnp.array([[0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 0.0]])
SCALE, TRAVEL, D0 = 0.1, 1.5, -1.5


def augment(obs, next_obs, a_bas, a_uni, r, table=TABLE, eps=0.05):
    return accuracy.local_linear_augmentation(
        obs, next_obs, a_bas, a_uni, r, table, eps, action_scale=SCALE, travel=TRAVEL, d0=D0
    )


def random_transitions(seed, n, table=TABLE):
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-20, 20, (n, 7)).astype(np.float32)
    obs[:, 3:] = rng.uniform(-1.5, 1.5, (n, 4))
    a_bas = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    next_obs = obs + rng.normal(0, 2, (n, 7)).astype(np.float32)
    next_obs[:, 3:] = np.clip(obs[:, 3:] + SCALE * a_bas, -TRAVEL, TRAVEL)
    a_uni = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    r = rng.normal(0, 1, n).astype(np.float32)
    return [jnp.asarray(x) for x in (obs, next_obs, a_bas, a_uni, r)]


# --------------------------------------------------------------------------- augmentation


@pytest.mark.parametrize("table", [TABLE, OPPOSED])
def test_augmentation_with_the_basic_action_returns_the_real_transition_exactly(table):
    obs, next_obs, a_bas, _, r = random_transitions(0, 256)
    a_bas = a_bas.at[:5, :].set(0.0)  # some with no command at all (the guard)
    next_uni, r_uni = jax.jit(jax.vmap(augment, in_axes=(0, 0, 0, 0, 0, None)))(obs, next_obs, a_bas, a_bas, r, table)
    np.testing.assert_array_equal(np.asarray(next_uni), np.asarray(next_obs))
    # imitation form: no deviation from the basic command, so only the target divergence remains
    np.testing.assert_allclose(np.asarray(r_uni), np.asarray(r) - D0, rtol=1e-6, atol=1e-6)


def test_augmentation_is_linear_in_the_uniform_action_per_axis():
    obs, next_obs, a_bas, a_uni, r = random_transitions(1, 64)
    _, _, _, a_two, _ = random_transitions(2, 64)
    img = lambda a: augment(obs, next_obs, a_bas, a, r)[0][:, :2]
    mid = img(0.5 * (a_uni + a_two))
    np.testing.assert_allclose(mid, 0.5 * (img(a_uni) + img(a_two)), rtol=1e-4, atol=1e-3)
    # w depends only on the w motors (1, 3), l only on the l motors (0, 2)
    changed_l_motors = a_uni.at[:, 0].set(-a_uni[:, 0]).at[:, 2].set(0.3)
    np.testing.assert_array_equal(img(changed_l_motors)[:, 0], img(a_uni)[:, 0])
    changed_w_motors = a_uni.at[:, 1].set(0.7)
    np.testing.assert_array_equal(img(changed_w_motors)[:, 1], img(a_uni)[:, 1])


def test_augmentation_hand_case_signs_acc_h_and_reward():
    obs = jnp.array([10.0, -4.0, 3.0, 0.0, 1.45, 0.0, -0.2])
    next_obs = jnp.array([8.0, -4.5, 2.5, 0.05, 1.5, 0.0, -0.2])
    # basic: motor 1 turns '+', table says '+' moves the image -w: it moved by -2 in w.
    a_bas = jnp.array([0.5, 0.6, 0.0, 0.0])
    # motor 3 drives w the same way as motor 1; turning motor 1 '-' drives it the other way.
    a_uni = jnp.array([-1.0, 0.0, 0.0, 1.0])
    next_uni, r_uni = augment(obs, next_obs, a_bas, a_uni, jnp.float32(0.25))
    # w: s_bas = -0.6, s_uni = -1.0 -> Δw = -2 * 1.0/0.6; l: s_bas = 0.5, s_uni = -1 -> Δl = +1
    np.testing.assert_allclose(next_uni[0], 10.0 - 2.0 / 0.6, rtol=1e-6)
    np.testing.assert_allclose(next_uni[1], -4.0 + 1.0, rtol=1e-6)
    assert next_uni[2] == next_obs[2]  # h kept
    np.testing.assert_allclose(next_uni[3:], [-0.1, 1.45, 0.0, -0.1], atol=1e-7)
    # r_uni = r − (Σ_axes |s(a_uni) − s(a_bas)| + D0): w: |−1.0 − (−0.6)| = 0.4, l: |−1 − 0.5| = 1.5
    np.testing.assert_allclose(r_uni, 0.25 - (0.4 + 1.5 + D0), rtol=1e-6)
    # At the travel limit the set-point clips.
    next_uni, _ = augment(obs, next_obs, a_bas, jnp.array([0.0, 1.0, 0.0, 0.0]), jnp.float32(0.0))
    assert next_uni[4] == TRAVEL
    # The other sign convention gives the same image prediction for the same image commands.
    flip = jnp.array([1.0, 1.0, -1.0, -1.0])
    opposed_uni, _ = augment(obs, next_obs, a_bas * flip, a_uni * flip, jnp.float32(0.25), OPPOSED)
    np.testing.assert_allclose(opposed_uni[:2], augment(obs, next_obs, a_bas, a_uni, 0.25)[0][:2])


def test_augmentation_guard_falls_back_to_the_real_next_image():
    obs = jnp.array([10.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    next_obs = jnp.array([9.0, 5.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    a_bas = jnp.array([0.3, 0.01, 0.0, 0.0])  # w barely driven (|s| < eps)
    next_uni, _ = augment(obs, next_obs, a_bas, jnp.array([0.6, 1.0, 0.0, -1.0]), 0.0)
    assert next_uni[0] == next_obs[0]
    np.testing.assert_allclose(next_uni[1], 5.0 + 0.5 * 2.0)
    assert np.all(np.isfinite(np.asarray(next_uni)))


# --------------------------------------------------------------------------- accuracy


def planted_steps(seed, n, mu, sigma, gain=2.0):
    """Single-motor steps whose image motion leaves the centre-ward line by a planted deviation
    per unit action: along motor i's image direction the perpendicular part of the motion,
    per unit of motion, is a_i (mu_i + sigma_i z)."""
    rng = np.random.default_rng(seed)
    unit = np.asarray(TABLE)
    motor = rng.integers(0, 4, n)
    a = rng.uniform(0.2, 1.0, n) * rng.choice([-1.0, 1.0], n)
    x = mu[motor] + sigma[motor] * rng.standard_normal(n)
    # b with its normal well inside the motor's axis: |normal · u_i| >= 0.6
    radius = rng.uniform(3, 20, n)
    angle = rng.uniform(-0.9, 0.9, n) + np.where(unit[motor, 0] != 0, np.pi / 2, 0.0)
    angle += rng.choice([0.0, np.pi], n)
    b = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    b_hat = b / radius[:, None]
    normal = np.stack([-b_hat[:, 1], b_hat[:, 0]], -1)
    s = a * x / np.sum(normal * unit[motor], -1)  # e = s * normal has e·u_i = a x
    assert np.all(np.abs(s) < 1)
    d = gain * np.abs(a)[:, None] * (-b_hat * np.sqrt(1 - s**2)[:, None] + s[:, None] * normal)
    actions = np.zeros((n, 4))
    actions[np.arange(n), motor] = a
    b_next = b + d + rng.normal(0, 1e-4, (n, 2))
    return b.astype(np.float32), b_next.astype(np.float32), actions.astype(np.float32)


def test_estimator_recovers_a_planted_per_motor_deviation_and_spread():
    mu = np.array([0.1, -0.15, 0.2, 0.05])
    sigma = np.array([0.02, 0.06, 0.03, 0.04])
    b, b_next, actions = planted_steps(0, 4000, mu, sigma)
    valid = np.ones(len(b), bool)
    # rows the estimator must ignore: invalid garbage, b = 0, no motion, no action
    b[:100], b_next[:100], valid[:100] = 1e3, -1e3, False
    b[100:120] = 0.0
    b_next[120:140] = b[120:140]
    actions[140:160] = 0.0
    est = jax.jit(lambda *x: accuracy.estimate_accuracy(*x, 1e-6, table=TABLE))
    mu_hat, var_hat = est(b, b_next, actions, valid)
    np.testing.assert_allclose(mu_hat, mu, atol=0.01)
    np.testing.assert_allclose(np.sqrt(var_hat), sigma, rtol=0.1)
    # Relabelling motors' '+' (negating their table rows and actions) changes nothing.
    flip = np.array([1.0, -1.0, -1.0, 1.0], np.float32)
    mu_f, var_f = accuracy.estimate_accuracy(b, b_next, actions * flip, valid, 1e-6, table=TABLE * flip[:, None])
    np.testing.assert_allclose(mu_f, mu_hat, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(var_f, var_hat, rtol=1e-4, atol=1e-9)


def test_estimator_leaves_out_motor_steps_below_min_action():
    b, b_next, actions = planted_steps(4, 2000, np.full(4, 0.1), np.full(4, 0.02))
    # 300 steps whose motion the motor's tiny command did not cause: e / a blows up there
    actions[:300] = 0.01 * np.sign(actions[:300])
    valid = np.ones(len(b), bool)
    mu_g, var_g = accuracy.estimate_accuracy(b, b_next, actions, valid, 1e-6, table=TABLE, min_action=0.1)
    rest = valid.copy()
    rest[:300] = False
    mu_r, var_r = accuracy.estimate_accuracy(b, b_next, actions, rest, 1e-6, table=TABLE)
    np.testing.assert_allclose(mu_g, mu_r, rtol=1e-6)
    np.testing.assert_allclose(var_g, var_r, rtol=1e-5)
    np.testing.assert_allclose(mu_g, 0.1, atol=0.01)
    _, var_all = accuracy.estimate_accuracy(b, b_next, actions, valid, 1e-6, table=TABLE, min_action=1e-3)
    assert np.all(var_all > 100 * var_g)


def test_estimator_matches_a_per_row_reference_and_sees_direction_only():
    rng = np.random.default_rng(3)
    n = 60
    b = rng.normal(0, 10, (n, 2)).astype(np.float32)
    b_next = (b + rng.normal(0, 2, (n, 2))).astype(np.float32)
    actions = (rng.uniform(-1, 1, (n, 4)) * (rng.random((n, 4)) < 0.6)).astype(np.float32)
    valid = rng.random(n) < 0.8
    b[:3] = 0.0
    mu_hat, var_hat = accuracy.estimate_accuracy(b, b_next, actions, valid, 1e-6, table=TABLE)
    samples = [[] for _ in range(4)]
    table = np.asarray(TABLE)
    for t in range(n):
        d = b_next[t] - b[t]
        if not valid[t] or np.linalg.norm(b[t]) <= 1e-6 or np.linalg.norm(d) <= 1e-6:
            continue
        c = b[t] * (d @ b[t]) / (b[t] @ b[t])
        e = (d - c) / np.linalg.norm(d)
        for i in range(4):
            if abs(actions[t, i]) > 1e-6:
                samples[i].append(e @ table[i] / actions[t, i])
    np.testing.assert_allclose(mu_hat, [np.mean(s) for s in samples], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(var_hat, [np.var(s, ddof=1) for s in samples], rtol=1e-3, atol=1e-6)
    # The basic controller with a gain error common to all motors moves the image straight to
    # the centre: no direction deviation.
    toward = (b[3:] - 0.3 * b[3:]).astype(np.float32)
    mu0, var0 = accuracy.estimate_accuracy(b[3:], toward, actions[3:], valid[3:], 1e-6, table=TABLE)
    np.testing.assert_allclose(mu0, 0.0, atol=1e-6)
    np.testing.assert_allclose(var0, 0.0, atol=1e-10)


def test_estimator_jits_and_vmaps_over_buffers_and_handles_an_empty_one():
    b, b_next, actions = planted_steps(1, 64, np.full(4, 0.1), np.full(4, 0.01))
    valid = np.ones((3, 64), bool)
    valid[2] = False
    batched = jax.jit(jax.vmap(lambda v: accuracy.estimate_accuracy(b, b_next, actions, v, 1e-6, table=TABLE)))
    mu_hat, var_hat = batched(valid)
    np.testing.assert_allclose(mu_hat[0], mu_hat[1])
    np.testing.assert_array_equal(mu_hat[2], 0.0)
    np.testing.assert_array_equal(var_hat[2], 0.0)


def test_basic_gaussian_scales_and_floors():
    a = jnp.array([0.5, -1.0, 0.0, 0.2])
    mean, var = accuracy.basic_gaussian(a, jnp.array([0.1, 0.2, 0.3, -0.5]), jnp.full(4, 0.04), 1e-3)
    np.testing.assert_allclose(mean, [0.55, -1.2, 0.0, 0.1], rtol=1e-6)
    np.testing.assert_allclose(var, [0.01, 0.04, 1e-3, 1.6e-3], rtol=1e-6)


# --------------------------------------------------------------------------- fusion


def random_gaussians(seed, n):
    rng = np.random.default_rng(seed)
    mu_g, mu_b = rng.normal(0, 2, (2, n)).astype(np.float32)
    var_g, var_b = np.exp(rng.uniform(-5, 3, (2, n))).astype(np.float32)
    return [jnp.asarray(x) for x in (mu_g, var_g, mu_b, var_b)]


def test_fusion_at_the_ends_is_exactly_one_input():
    mu_g, var_g, mu_b, var_b = random_gaussians(0, 1000)
    fuse = jax.jit(ipk.weighted_kalman_fusion)
    mu, var = fuse(mu_g, var_g, mu_b, var_b, 1.0)
    np.testing.assert_array_equal(mu, mu_b)
    np.testing.assert_array_equal(var, var_b)
    mu, var = fuse(mu_g, var_g, mu_b, var_b, 0.0)
    np.testing.assert_array_equal(mu, mu_g)
    np.testing.assert_array_equal(var, var_g)
    # no NaN in gradients at the ends either
    for zeta in (0.0, 1.0):
        grads = jax.grad(lambda *x: jnp.sum(sum(ipk.weighted_kalman_fusion(*x, zeta))), argnums=(0, 1, 2, 3))(
            mu_g, var_g, mu_b, var_b
        )
        assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_fusion_at_half_is_the_normalised_product():
    mu_g, var_g, mu_b, var_b = random_gaussians(1, 1000)
    mu, var = ipk.weighted_kalman_fusion(mu_g, var_g, mu_b, var_b, 0.5)
    # product of the two Gaussians (paper eq. kalman): precisions add
    prod_var = 1.0 / (1.0 / var_g + 1.0 / var_b)
    prod_mu = prod_var * (mu_g / var_g + mu_b / var_b)
    np.testing.assert_allclose(mu, prod_mu, rtol=1e-4, atol=1e-5)
    # the weighted form halves both precisions: the product of the square-root densities
    np.testing.assert_allclose(var, 2.0 * prod_var, rtol=1e-5)


def test_fusion_is_the_normalised_weighted_geometric_mean_on_a_grid():
    rng = np.random.default_rng(2)
    x = np.linspace(-30, 30, 200001)
    for _ in range(5):
        mu_g, mu_b = rng.normal(0, 2, 2)
        var_g, var_b = np.exp(rng.uniform(-1, 1.5, 2))
        zeta = rng.uniform()
        log_density = zeta * -((x - mu_b) ** 2) / (2 * var_b) + (1 - zeta) * -((x - mu_g) ** 2) / (2 * var_g)
        p = np.exp(log_density - log_density.max())
        p /= p.sum()
        mean = np.sum(p * x)
        mu, var = ipk.weighted_kalman_fusion(mu_g, var_g, mu_b, var_b, zeta)
        np.testing.assert_allclose(mu, mean, atol=1e-4)
        np.testing.assert_allclose(var, np.sum(p * (x - mean) ** 2), rtol=1e-4)


def test_fused_variance_never_exceeds_the_larger_input_variance():
    mu_g, var_g, mu_b, var_b = random_gaussians(3, 20000)
    zeta = jax.random.uniform(jax.random.key(0), (20000,))
    zeta = zeta.at[:100].set(0.0).at[100:200].set(1.0)
    mu, var = jax.jit(ipk.weighted_kalman_fusion)(mu_g, var_g, mu_b, var_b, zeta)
    assert np.all(var <= np.maximum(var_g, var_b))
    assert np.all(var >= np.minimum(var_g, var_b))
    assert np.all(mu <= np.maximum(mu_g, mu_b)) and np.all(mu >= np.minimum(mu_g, mu_b))


def test_fusion_weights_are_not_swapped():
    # equal variances: the mean is the ζ-weighted average, ζ_bas on the basic mean
    mu, var = ipk.weighted_kalman_fusion(0.0, 0.3, 1.0, 0.3, 0.9)
    np.testing.assert_allclose(mu, 0.9, rtol=1e-6)
    np.testing.assert_allclose(var, 0.3, rtol=1e-6)
    # a trusted, confident basic controller dominates; a distrusted one barely moves the policy
    mu_trust, _ = ipk.weighted_kalman_fusion(0.0, 1.0, 1.0, 0.1, 0.9)
    mu_distrust, _ = ipk.weighted_kalman_fusion(0.0, 1.0, 1.0, 0.1, 0.1)
    assert mu_trust > 0.98 and mu_distrust < 0.6


def test_fused_action_samples_the_fused_gaussian_and_squashes():
    key = jax.random.key(4)
    mu_g, std_g = jnp.array([0.3, -0.2, 0.1, 0.0]), jnp.array([0.5, 0.2, 1.0, 0.3])
    mu_b, var_b = jnp.array([0.8, -0.5, 0.0, 0.2]), jnp.array([0.01, 0.02, 0.05, 0.1])
    action, (mu, var) = jax.jit(ipk.fused_action)(mu_g, std_g, mu_b, var_b, 0.0, key)
    sac_draw = jax.jit(lambda m, s, k: squashed_gaussian(m, s).sample(seed=k))(mu_g, std_g, key)
    np.testing.assert_allclose(action, sac_draw, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(var, std_g**2)
    keys = jax.random.split(key, 20000)
    draw = jax.jit(jax.vmap(ipk.fused_action, in_axes=(None, None, None, None, None, 0)))
    actions, (mu, var) = draw(mu_g, std_g, mu_b, var_b, 0.7, keys)
    pre = np.arctanh(np.clip(np.asarray(actions), -1 + 1e-6, 1 - 1e-6))
    np.testing.assert_allclose(pre.mean(0), mu[0], atol=0.01)
    np.testing.assert_allclose(pre.var(0), var[0], rtol=0.05)
    assert np.all(np.abs(np.asarray(actions)) < 1.0)


# --------------------------------------------------------------------------- merge, KL


def test_merge_motor_pairs_hand_case():
    mean = jnp.array([0.2, 0.5, -0.3, -0.4])
    var = jnp.array([1.0, 2.0, 3.0, 4.0])
    m, v = ipk.merge_motor_pairs(mean, var, OPPOSED)
    # w: -0.5 (motor 1, '+' is -w) + -0.4 (motor 3, '+' is +w); l: 0.2 - (-0.3)
    np.testing.assert_allclose(m, [-0.9, 0.5], rtol=1e-6)
    np.testing.assert_allclose(v, [3.0, 2.0], rtol=1e-6)
    # a motor on both axes counts in both; an axis no motor drives is N(0, 1)
    m, v = ipk.merge_motor_pairs(mean, var, jnp.array([[1.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(m, [0.2 + 0.5 + 0.3, 0.0], rtol=1e-6)
    np.testing.assert_allclose(v, [2.0, 1.0], rtol=1e-6)
    m, v = ipk.merge_motor_pairs(mean[None], var[None], jnp.array([[1.0, 1.0], [0, 1.0], [0, 0], [0, 0]]))
    np.testing.assert_allclose(m, [[0.2, 0.7]], rtol=1e-6)
    np.testing.assert_allclose(v, [[1.0, 1.5]], rtol=1e-6)


def test_kl_matches_distrax_and_is_zero_only_when_equal():
    rng = np.random.default_rng(5)
    mu_p, mu_q = rng.normal(0, 1, (2, 500, 2)).astype(np.float32)
    var_p, var_q = np.exp(rng.uniform(-3, 2, (2, 500, 2))).astype(np.float32)
    kl = jax.jit(ipk.kl_diag_gaussians)(mu_p, var_p, mu_q, var_q)
    ref = distrax.MultivariateNormalDiag(mu_p, np.sqrt(var_p)).kl_divergence(
        distrax.MultivariateNormalDiag(mu_q, np.sqrt(var_q))
    )
    np.testing.assert_allclose(kl, ref, rtol=1e-4, atol=1e-5)
    assert np.all(np.asarray(kl) > 0)
    np.testing.assert_array_equal(ipk.kl_diag_gaussians(mu_p, var_p, mu_p, var_p), 0.0)
    assert np.all(np.asarray(ipk.kl_diag_gaussians(mu_p, var_p, mu_p + 1e-2, var_p)) > 0)
    assert np.all(np.asarray(ipk.kl_diag_gaussians(mu_p, var_p, mu_p, var_p * 1.05)) > 0)
    # prior_kl = KL of the merged Gaussians
    mb, vb, mg, vg = (jnp.asarray(rng.uniform(0.1, 1, 4), jnp.float32) for _ in range(4))
    np.testing.assert_allclose(
        ipk.prior_kl(mb, vb, mg, vg, TABLE),
        ipk.kl_diag_gaussians(*ipk.merge_motor_pairs(mb, vb, TABLE), *ipk.merge_motor_pairs(mg, vg, TABLE)),
    )


# --------------------------------------------------------------------------- ζ


def run_dual(kl_of_zeta, steps, lr, zeta0, d0=-1.5):
    config = ipk.ZetaConfig(zeta_rule="dual", zeta_lr=lr, zeta_init=zeta0, d0=d0)
    params = ipk.ZetaParams.from_config(config)

    def body(state, _):
        state, zeta = ipk.zeta_update(config, state, kl_of_zeta(state.zeta), params)
        return state, zeta

    return jax.lax.scan(body, ipk.zeta_init(config, params), None, length=steps)[1]


def test_dual_rule_moves_zeta_as_the_theorem_says():
    config = ipk.ZetaConfig(zeta_rule="dual", zeta_lr=0.01, zeta_init=0.5)
    state = ipk.zeta_init(config)
    # KL above the target divergence -D0 = 1.5: KL + D0 > 0 -> trust the prior more
    _, up = ipk.zeta_update(config, state, 3.0)
    np.testing.assert_allclose(up, 0.5 + 0.01 * 1.5, rtol=1e-6)
    _, down = ipk.zeta_update(config, state, 0.5)
    np.testing.assert_allclose(down, 0.5 - 0.01 * 1.0, rtol=1e-6)
    # a constant KL: J = -ζ(KL + D0) is linear, minimised at a boundary, reached exactly
    assert run_dual(lambda z: 4.0, 200, 0.01, 0.5)[-1] == 1.0
    assert run_dual(lambda z: 0.2, 200, 0.01, 0.5)[-1] == 0.0
    np.testing.assert_allclose(run_dual(lambda z: 1.5, 50, 0.01, 0.3)[-1], 0.3, rtol=1e-6)
    # KL falling as ζ rises (the shaped reward pulls the policy to the prior): an interior
    # equilibrium where KL = -D0, here 3 (1 - ζ) = 1.5 at ζ = 0.5, from either side
    for start in (0.0, 1.0):
        zetas = run_dual(lambda z: 3.0 * (1.0 - z), 300, 0.1, start)
        np.testing.assert_allclose(zetas[-1], 0.5, atol=1e-4)


def test_tanh_and_fixed_rules():
    for kl, expected in [(1.5, 0.0), (0.0, 0.0), (3.5, np.tanh(1.0)), (101.5, 1.0)]:
        config = ipk.ZetaConfig(zeta_rule="tanh")
        state, zeta = ipk.zeta_update(config, ipk.zeta_init(config), kl)
        np.testing.assert_allclose(zeta, expected, rtol=1e-6)
        assert state.zeta == zeta
    config = ipk.ZetaConfig(zeta_rule="fixed", zeta_fixed=0.3)
    state = ipk.zeta_init(config)
    np.testing.assert_allclose(state.zeta, 0.3)
    _, zeta = ipk.zeta_update(config, state, 50.0)
    np.testing.assert_allclose(zeta, 0.3)


def test_shaped_reward_and_mbpo_share():
    r, kl = jnp.array([1.0, -2.0]), jnp.array([0.5, 3.0])
    np.testing.assert_allclose(ipk.shaped_reward(r, kl, 0.0, -1.5), r)
    np.testing.assert_allclose(ipk.shaped_reward(r, kl, 1.0, -1.5), -kl + 1.5 + r)
    np.testing.assert_allclose(ipk.shaped_reward(r, kl, 0.4, -1.5), r - 0.4 * (kl - 1.5), rtol=1e-6)
    zeta = jnp.array([0.0, 0.05, 0.3, 0.95, 1.0])
    np.testing.assert_allclose(ipk.mbpo_share(zeta), [0.9, 0.9, 0.7, 0.1, 0.1], rtol=1e-6)
    np.testing.assert_array_equal(ipk.mbpo_share(zeta, "fixed_half"), 0.5)
    with pytest.raises(ValueError, match="ipk.sampling_rule"):
        ipk.mbpo_share(zeta, "half")


@pytest.mark.parametrize(
    "field,value",
    [
        ("zeta_rule", "adaptive"),
        ("sampling_rule", "even"),
        ("d0", float("nan")),
        ("zeta_lr", 0.0),
        ("zeta_init", 1.5),
        ("zeta_fixed", -0.1),
        ("share_min", 2.0),
    ],
)
def test_zeta_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"ipk.{field}"):
        ipk.ZetaConfig(**{field: value})
    with pytest.raises(ValueError, match=r"\['dual', 'tanh', 'fixed'\]"):
        ipk.ZetaConfig(zeta_rule="adaptive")
    with pytest.raises(ValueError, match="ipk.share_min must be <="):
        ipk.ZetaConfig(share_min=0.8, share_max=0.2)


@pytest.mark.parametrize("rule", ["dual", "tanh", "fixed"])
def test_zeta_rules_vmap_over_d0_and_zeta_without_retracing(rule):
    config = ipk.ZetaConfig(zeta_rule=rule, zeta_lr=0.1, zeta_init=0.5)
    traces = []

    @jax.jit
    @jax.vmap
    def step(params, kl_mean, r_real):
        traces.append(1)
        state, zeta = ipk.zeta_update(config, ipk.zeta_init(config, params), kl_mean, params)
        return zeta, ipk.shaped_reward(r_real, kl_mean, zeta, params.d0), ipk.mbpo_share(zeta)

    outputs = []
    for d0, fixed in ([-1.5, -1.0, -3.0], [0.2, 0.5, 0.8]), ([-0.5, -2.0, -4.0], [0.1, 0.9, 0.4]):
        params = ipk.ZetaParams.from_config(config, d0=jnp.array(d0), zeta_fixed=jnp.array(fixed))
        params = params.replace(
            zeta_lr=jnp.full(3, 0.1),
            zeta_init=jnp.full(3, 0.5),
            fixed_rule=jnp.full(3, params.fixed_rule),
            kl_at_update=jnp.full(3, params.kl_at_update),
        )
        zeta, _, _ = step(params, jnp.full(3, 2.0), jnp.ones(3))
        outputs.append((d0, fixed, np.asarray(zeta)))
    assert len(traces) == 1
    for d0, fixed, zeta in outputs:
        for i in range(3):
            one = ipk.ZetaParams.from_config(config, d0=d0[i], zeta_fixed=fixed[i])
            _, expected = ipk.zeta_update(config, ipk.zeta_init(config, one), 2.0, one)
            np.testing.assert_allclose(zeta[i], expected, rtol=1e-6)
