"""SAC: config validation, networks, tanh-Gaussian log-prob, losses vs hand computation,
temperature and target updates, learning on a fixed batch, vmap over seeds.

Small nets (32, 32) and batch 16 keep compiles short; each jitted function is
built once per module (fixtures) so nothing recompiles in a loop.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax.agents import networks
from ipk_jax.agents.base import Transition
from ipk_jax.agents.sac import equations as sac_lib

OBS, ACT, B = 5, 2, 16
# target_entropy 5 nats is above any tanh-Gaussian entropy on 2 actions (<= 2 log 2),
# so one update must raise alpha; the opposite sign is checked on alpha_loss alone.
CONFIG = sac_lib.SACConfig(hidden=(32, 32), batch_size=B, critic_lr=1e-3, actor_lr=1e-3, target_entropy=5.0)


@pytest.fixture(scope="module")
def sac():
    return sac_lib.SAC(CONFIG, OBS, ACT)


SEED_KEYS = jax.random.split(jax.random.key(9), 2)


@pytest.fixture(scope="module")
def states(sac):
    """Two seeds from one vmapped init (one compile serves every test)."""
    return jax.device_get(jax.jit(jax.vmap(functools.partial(sac_lib.init, sac)))(SEED_KEYS))


@pytest.fixture(scope="module")
def state(states):
    return jax.tree_util.tree_map(lambda x: x[0], states)


def _batch(seed, n=B):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    return Transition(
        obs=obs,
        action=rng.uniform(-1, 1, size=(n, ACT)).astype(np.float32),
        reward=(obs[:, 0] - 0.5 * obs[:, 1]).astype(np.float32),
        next_obs=rng.normal(size=(n, OBS)).astype(np.float32),
        done=(rng.uniform(size=n) < 0.25).astype(np.float32),
    )


@pytest.fixture(scope="module")
def jit_update(sac):
    return jax.jit(functools.partial(sac_lib.update, sac))


@pytest.fixture(scope="module")
def act(sac):
    """Jitted once: eager distrax/flax would compile each small op separately."""
    return jax.jit(functools.partial(sac_lib.sample_action, sac))


@pytest.fixture(scope="module")
def q_apply(sac):
    return jax.jit(sac.critic.apply)


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "field, value",
    [
        ("gamma", 0.0),
        ("gamma", 1.5),
        ("tau", 0.0),
        ("tau", 2.0),
        ("batch_size", 0),
        ("batch_size", 2.5),
        ("actor_lr", -1e-3),
        ("critic_lr", 0.0),
        ("alpha_lr", float("nan")),
        ("init_alpha", 0.0),
        ("activation", "swish"),
        ("hidden", ()),
        ("hidden", (32, -1)),
    ],
)
def test_config_validation_names_field(field, value):
    with pytest.raises(ValueError, match=f"SACConfig.{field}"):
        sac_lib.SACConfig(**{field: value})


def test_config_defaults_are_paper_values_and_hashable():
    c = sac_lib.SACConfig()
    assert (c.actor_lr, c.critic_lr, c.alpha_lr) == (3e-4, 3e-4, 3e-4)
    assert c.hidden == (256, 256) and c.activation == "relu"
    assert (c.gamma, c.tau, c.init_alpha, c.batch_size) == (0.99, 0.005, 1.0, 256)
    # None: the algorithm's choice; the spec alone falls back to the standard −dim(A)
    assert c.target_entropy is None and sac_lib.SAC(c, OBS, ACT).target_entropy == -ACT
    assert sac_lib.SACConfig(hidden=[8, 8]).hidden == (8, 8)
    hash(sac_lib.SAC(c, OBS, ACT))  # static-arg / closure friendly
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.gamma = 0.5


def test_network_activation_error_names_field():
    with pytest.raises(ValueError, match=r"activation must be one of \['elu', 'gelu', 'relu', 'silu', 'tanh'\]"):
        networks.MLP((4,), 1, "sigmoid").init(jax.random.key(0), jnp.zeros((1, 3)))


# --------------------------------------------------------------------------- networks


def test_init_shapes_and_independent_twin_critics(sac, state, q_apply):
    obs, action = _batch(0).obs, _batch(0).action
    q = q_apply(state.critic_params, obs, action)
    assert q.shape == (2, B)
    assert not np.allclose(q[0], q[1])  # two independently initialised critics
    jax.tree_util.tree_map(np.testing.assert_array_equal, state.target_critic_params, state.critic_params)
    np.testing.assert_allclose(jnp.exp(state.log_alpha), CONFIG.init_alpha)
    mean, std = jax.jit(functools.partial(sac_lib.actor_gaussian, sac))(state.actor_params, obs)
    assert mean.shape == std.shape == (B, ACT)
    assert np.all(std > 0)


def test_actor_std_is_clipped():
    actor = networks.GaussianActor((4,), ACT, log_std_min=-3.0, log_std_max=0.5)
    big = jnp.concatenate([jnp.full((8, OBS), 1e4), jnp.full((8, OBS), -1e4)])
    _, std = jax.jit(lambda k: actor.apply(actor.init(k, big), big))(jax.random.key(0))
    assert np.all(std >= np.exp(-3.0) * (1 - 1e-6)) and np.all(std <= np.exp(0.5) * (1 + 1e-6))
    assert np.isclose(std.min(), np.exp(-3.0)) and np.isclose(std.max(), np.exp(0.5))


def _manual_tanh_gaussian_log_prob(u, m, s):
    """log N(u; m, s²) summed, minus Σ log(1 - tanh(u)²), in float64."""
    normal_lp = -0.5 * ((u - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)
    return normal_lp.sum(-1) - np.log(1 - np.tanh(u) ** 2).sum(-1)


def test_tanh_gaussian_log_prob_matches_manual_formula(sac, state, act):
    # Small observations keep the pre-tanh sample moderate, so atanh(action) is accurate.
    obs = 0.1 * jnp.asarray(_batch(1).obs)
    action, log_prob, (mean, std) = act(state.actor_params, obs, jax.random.key(3))
    assert action.shape == (B, ACT) and log_prob.shape == (B,)
    a = np.asarray(action, np.float64)
    assert np.all(np.abs(a) < 0.999)
    m, s = np.asarray(mean, np.float64), np.asarray(std, np.float64)
    expected = _manual_tanh_gaussian_log_prob(np.arctanh(a), m, s)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-4, atol=1e-4)
    det = jax.jit(functools.partial(sac_lib.deterministic_action, sac))(state.actor_params, obs)
    np.testing.assert_allclose(det, np.tanh(m), rtol=1e-5)
    # The shared squashed distribution, on chosen pre-tanh points.
    u = np.array([[0.3, -1.2], [2.0, 0.0]])
    m2, s2 = np.array([[0.1, -0.5], [1.0, 0.2]]), np.array([[0.7, 1.3], [0.5, 2.0]])
    lp = jax.jit(lambda m, s, a: sac_lib.squashed_gaussian(m, s).log_prob(a))(
        m2.astype(np.float32), s2.astype(np.float32), np.tanh(u).astype(np.float32)
    )
    np.testing.assert_allclose(lp, _manual_tanh_gaussian_log_prob(u, m2, s2), rtol=1e-4)


# --------------------------------------------------------------------------- losses


def test_critic_loss_matches_hand_computed_td_target(sac, state, act, q_apply):
    batch = _batch(2)
    key = jax.random.key(4)
    log_alpha = jnp.float32(np.log(0.3))
    loss, _ = jax.jit(sac_lib.critic_loss, static_argnums=0)(
        sac, state.critic_params, state.target_critic_params, state.actor_params, log_alpha, batch, key
    )
    # Same network outputs, recombined in numpy: the loss uses `key` directly for a'.
    next_a, next_lp, _ = act(state.actor_params, batch.next_obs, key)
    next_q = np.asarray(q_apply(state.target_critic_params, batch.next_obs, next_a))
    q = np.asarray(q_apply(state.critic_params, batch.obs, batch.action))
    y = batch.reward + CONFIG.gamma * (1 - batch.done) * (np.minimum(next_q[0], next_q[1]) - 0.3 * np.asarray(next_lp))
    expected = 0.5 * np.mean((q[0] - y) ** 2) + 0.5 * np.mean((q[1] - y) ** 2)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)


def test_soft_td_target_ignores_next_value_when_done():
    y = sac_lib.soft_td_target(
        reward=jnp.array([1.0, 1.0]),
        done=jnp.array([0.0, 1.0]),
        next_q=jnp.array([[2.0, 2.0], [3.0, 3.0]]),
        next_log_prob=jnp.array([-1.0, -1.0]),
        alpha=0.5,
        gamma=0.9,
    )
    np.testing.assert_allclose(y, [1.0 + 0.9 * (2.0 + 0.5), 1.0])


def test_actor_loss_matches_hand_computation(sac, state, act, q_apply):
    obs = jnp.asarray(_batch(3).obs)
    key = jax.random.key(5)
    loss, aux = jax.jit(sac_lib.actor_loss, static_argnums=0)(
        sac, state.actor_params, state.critic_params, jnp.float32(0.0), obs, key
    )
    a, lp, _ = act(state.actor_params, obs, key)
    q = np.asarray(q_apply(state.critic_params, obs, a))
    np.testing.assert_allclose(loss, np.mean(np.asarray(lp) - q.min(0)), rtol=1e-5)
    np.testing.assert_allclose(aux["entropy"], -np.mean(lp), rtol=1e-5)


def test_alpha_loss_gradient_sign():
    grad = jax.grad(sac_lib.alpha_loss)
    # Entropy 1 (log_prob -1) below target 3: gradient descent must raise log alpha.
    assert grad(jnp.float32(0.0), jnp.full((4,), -1.0), 3.0) < 0
    # Entropy 1 above target -2: alpha must fall.
    assert grad(jnp.float32(0.0), jnp.full((4,), -1.0), -2.0) > 0
    np.testing.assert_allclose(grad(jnp.float32(0.7), jnp.full((4,), -1.0), 3.0), -(-1.0 + 3.0))


def test_polyak_update_moves_by_tau():
    target = {"w": jnp.array([0.0, 1.0])}
    online = {"w": jnp.array([10.0, -1.0])}
    out = sac_lib.polyak_update(target, online, 0.1)
    np.testing.assert_allclose(out["w"], [1.0, 0.8], rtol=1e-6)


# --------------------------------------------------------------------------- update


def test_update_step_target_polyak_and_alpha_direction(sac, state, jit_update):
    batch = _batch(4)
    new, metrics = jit_update(state, batch, jax.random.key(6))
    assert int(new.step) == 1
    assert set(metrics) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean"}
    assert all(np.isfinite(v) for v in metrics.values())
    # Target moved exactly tau of the way to the new online critic.
    expected = jax.tree_util.tree_map(
        lambda t, o: (1 - CONFIG.tau) * t + CONFIG.tau * o, state.target_critic_params, new.critic_params
    )
    jax.tree_util.tree_map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), new.target_critic_params, expected
    )
    # Actor and critic changed.
    assert not np.allclose(
        new.critic_params["params"]["critics"]["mlp"]["out"]["kernel"],
        state.critic_params["params"]["critics"]["mlp"]["out"]["kernel"],
    )
    assert not np.allclose(
        new.actor_params["params"]["trunk"]["out"]["kernel"], state.actor_params["params"]["trunk"]["out"]["kernel"]
    )
    # Entropy below the target: the alpha step must raise alpha.
    assert float(metrics["entropy"]) < CONFIG.target_entropy
    assert float(new.log_alpha) > float(state.log_alpha)
    np.testing.assert_allclose(metrics["alpha"], np.exp(new.log_alpha), rtol=1e-6)


def test_update_many_reduces_critic_loss_on_fixed_batch(sac, state, jit_update):
    batch = _batch(6)
    key = jax.random.key(8)
    final, metrics = jax.jit(lambda s, k: sac_lib.update_many(sac, s, lambda _: batch, k, 50))(state, key)
    losses = np.asarray(metrics["critic_loss"])
    assert losses.shape == (50,) and int(final.step) == 50
    assert losses[-5:].mean() < 0.5 * losses[:5].mean(), losses
    # The scan is G plain updates, each with its own key (split into sample, update keys).
    s = state
    for i, step_key in enumerate(jax.random.split(key, 50)[:3]):
        s, m = jit_update(s, batch, jax.random.split(step_key)[1])
        np.testing.assert_allclose(m["critic_loss"], losses[i], rtol=1e-4)
        np.testing.assert_allclose(m["actor_loss"], metrics["actor_loss"][i], rtol=1e-4, atol=1e-6)


def test_update_many_samples_a_fresh_batch_each_step(sac, state):
    seen = []

    def sample_fn(key):
        seen.append(None)
        return jax.tree_util.tree_map(
            lambda x: x + 0.01 * jax.random.normal(key, x.shape), jax.tree_util.tree_map(jnp.asarray, _batch(7))
        )

    # Trace only (no compile): the sampler is traced once inside the scan body.
    out = jax.eval_shape(lambda s, k: sac_lib.update_many(sac, s, sample_fn, k, 3), state, jax.random.key(0))
    assert len(seen) == 1
    assert out[1]["critic_loss"].shape == (3,)


def test_vmap_over_seeds_matches_separate_runs(sac, states, jit_update):
    assert states.log_alpha.shape == (2,)
    assert not np.allclose(
        states.actor_params["params"]["trunk"]["out"]["kernel"][0],
        states.actor_params["params"]["trunk"]["out"]["kernel"][1],
    )
    batches = jax.tree_util.tree_map(lambda a, b: np.stack([a, b]), _batch(10), _batch(11))
    ukeys = jax.random.split(jax.random.key(12), 2)
    v_state, v_metrics = jax.device_get(
        jax.jit(jax.vmap(functools.partial(sac_lib.update, sac)))(states, batches, ukeys)
    )
    for i in range(2):
        s_i = jax.tree_util.tree_map(lambda x: x[i], states)  # numpy slices: no eager compiles
        b_i = jax.tree_util.tree_map(lambda x: x[i], batches)
        new_i, m_i = jax.device_get(jit_update(s_i, b_i, ukeys[i]))
        jax.tree_util.tree_map(lambda v, s: np.testing.assert_allclose(v[i], s, rtol=1e-4, atol=1e-6), v_state, new_i)
        for k in m_i:
            np.testing.assert_allclose(v_metrics[k][i], m_i[k], rtol=1e-4, atol=1e-6)
    # Different seeds really are different.
    assert not np.allclose(v_metrics["critic_loss"][0], v_metrics["critic_loss"][1])
