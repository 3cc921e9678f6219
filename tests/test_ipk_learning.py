"""IPK-MBPO's learning half (docs/method.md §6.7-6.8): which rows reach a SAC batch, and the KL(G_bas‖G_gau)
computed at update time that shapes the critic's reward and regularises the actor."""

from __future__ import annotations

import dataclasses
import functools

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax import replay
from ipk_jax.agents import registry as factory
from ipk_jax.agents.base import Transition
from ipk_jax.agents.ipk import equations as ipk_lib
from ipk_jax.agents.ipk.agent import SOURCE_MBPO, SOURCE_MODEL, SOURCE_REAL, example_ipk_transition
from ipk_jax.agents.mbpo.agent import MBPOConfig
from ipk_jax.agents.sac import equations as sac_lib
from ipk_jax.commands import SimCommand
from ipk_jax.priors import accuracy
from ipk_jax.priors.basic import basic_action_with, motor_choices

TABLE = ((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))


def ipk_algo(**changes):
    return factory.make_algo(dataclasses.replace(SimCommand(algo="ipk"), **changes), 7, 4, TABLE)


@functools.cache
def fresh_state():
    """The default IPK-MBPO algorithm's fresh state, initialised by one compiled program for the tests
    here that share it (ipk.var_floor, which one of them changes, is not part of the state)."""
    return jax.jit(ipk_algo().init)(jax.random.key(0))


def tuple_buffer(capacity=64):
    """D_env rows whose real half has reward 1 and MBPO half reward 2 (so a batch row tells its source)."""
    rows = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape), example_ipk_transition(7, 4))
    rows["r_real"], rows["r_mbpo"] = jnp.full(capacity, 1.0), jnp.full(capacity, 2.0)
    return replay.insert(replay.init(example_ipk_transition(7, 4), capacity), rows)


def model_buffer(capacity=64):
    rows = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape), Transition.example(7, 4))
    rows = rows.replace(reward=jnp.full(capacity, 3.0))
    return replay.insert(replay.init(Transition.example(7, 4), capacity), rows)


@pytest.mark.parametrize("real_ratio, share", [(0.05, 0.1), (0.05, 0.9), (0.3, 0.5), (0.5, 0.1), (1.0, 0.5)])
def test_batch_rows_split_real_mbpo_and_model_as_intended(real_ratio, share):
    algo = ipk_algo(mbpo=MBPOConfig(real_ratio=real_ratio))
    env_buf, model_buf = tuple_buffer(), model_buffer()
    batch, source = algo.sample_batch(env_buf, model_buf, jax.random.key(0), jnp.float32(share))
    reward, source = np.asarray(batch.reward), np.asarray(source)
    n_env = real_ratio * 256
    counts = {r: int((reward == r).sum()) for r in (1.0, 2.0, 3.0)}
    assert abs(counts[1.0] - (1 - share) * n_env) <= 1  # executed (o, a_fus, r_real, o'_real) tuples
    assert abs(counts[2.0] - share * n_env) <= 1  # MBPO halves
    assert abs(counts[3.0] - (256 - n_env)) <= 1  # model rollouts
    assert counts[1.0] >= 1  # real tuples always reach SAC
    np.testing.assert_array_equal(source == SOURCE_REAL, reward == 1.0)
    np.testing.assert_array_equal(source == SOURCE_MBPO, reward == 2.0)
    np.testing.assert_array_equal(source == SOURCE_MODEL, reward == 3.0)


def test_update_time_kl_is_the_expectation_of_the_closed_form_over_motor_choices():
    algo = ipk_algo()
    state = fresh_state().replace(mu_hat=jnp.array([0.1, -0.2, 0.05, 0.3]), sigma2_hat=jnp.array([0.2, 0.4, 0.1, 0.3]))
    obs = jnp.array([[10.0, -4.0, 0, 0, 0, 0, 0], [-3.0, 20.0, 1, 0.2, 0, 0, 0], [0.5, 0.5, 0, 0, 0, 0, 0]])
    mu_gau, std_gau = sac_lib.actor_gaussian(algo.base.sac, state.sac.actor_params, obs)
    kl = np.asarray(jax.jit(algo.prior_kl)(state, obs, mu_gau, std_gau**2))
    choices, probability = motor_choices(TABLE)
    assert len(choices) == 4 and np.isclose(sum(probability), 1.0)
    expected = np.zeros(3)
    for motors, p in zip(choices, probability):
        a_bas = jax.vmap(lambda o: basic_action_with(state.table, o, motors))(obs)
        mu_bas, var_bas = accuracy.basic_gaussian(a_bas, state.mu_hat, state.sigma2_hat, algo.config.var_floor)
        mb, vb = ipk_lib.merge_motor_pairs(mu_bas, var_bas, state.table)
        mg, vg = ipk_lib.merge_motor_pairs(mu_gau, std_gau**2, state.table)
        d = distrax.MultivariateNormalDiag(mb, jnp.sqrt(vb)).kl_divergence(
            distrax.MultivariateNormalDiag(mg, jnp.sqrt(vg))
        )
        expected += p * np.asarray(d)
    np.testing.assert_allclose(kl, expected, rtol=1e-4)
    # and it is the KL the acting step reports for the ζ rule
    _, extras = jax.jit(algo.act)(state, obs, jax.random.key(1), 10_000)
    np.testing.assert_allclose(np.asarray(extras["kl"]), kl, rtol=1e-5)


SAC = sac_lib.SAC(sac_lib.SACConfig(hidden=(16, 16), batch_size=8, actor_lr=1e-2, critic_lr=1e-9), 7, 4)
MU_BAS = jnp.array([1.2, -1.0, 0.9, 1.1])  # away from 0, where a flat Q's entropy pull leads


def kl_to_fixed(actor_params, obs):
    """KL(N(MU_BAS, 0.1²) ‖ G_gau(s)) per row: a stand-in for G_bas."""
    mu, std = sac_lib.actor_gaussian(SAC, actor_params, obs)
    return ipk_lib.kl_diag_gaussians(MU_BAS, jnp.full(4, 0.01), mu, std**2)


def penalty(weight, offset):
    return sac_lib.PolicyPenalty(kl_to_fixed, weight, offset)


# Each compiled once and shared by the tests below (called eagerly, every small op compiles apart);
# the penalty's weight and offset are arguments, so ζ = 0 is a value the program computes with.
plain_critic_loss = jax.jit(lambda *args: sac_lib.critic_loss(SAC, *args)[0])
penalised_critic_loss = jax.jit(
    lambda *args, weight, offset: sac_lib.critic_loss(SAC, *args, penalty(weight, offset))[0]
)
plain_actor_loss = jax.jit(lambda *args: sac_lib.actor_loss(SAC, *args)[0])
penalised_actor_loss = jax.jit(lambda *args, weight, offset: sac_lib.actor_loss(SAC, *args, penalty(weight, offset))[0])
plain_update = jax.jit(lambda state, batch, key: sac_lib.update(SAC, state, batch, key))
penalised_update = jax.jit(
    lambda state, batch, key, weight, offset: sac_lib.update(SAC, state, batch, key, penalty(weight, offset))
)


def toy_batch(key):
    k1, k2, k3 = jax.random.split(key, 3)
    return Transition(
        obs=jax.random.normal(k1, (8, 7)),
        action=jax.random.uniform(k2, (8, 4), minval=-1, maxval=1),
        reward=jax.random.normal(k3, (8,)),
        next_obs=jax.random.normal(k1, (8, 7)),
        done=jnp.zeros(8),
    )


def test_zero_zeta_gives_plain_sac_losses():
    state, batch, key = sac_lib.init(SAC, jax.random.key(0)), toy_batch(jax.random.key(1)), jax.random.key(2)
    zero = dict(weight=jnp.float32(0.0), offset=jnp.float32(-1.5))
    args = (state.critic_params, state.target_critic_params, state.actor_params, state.log_alpha, batch, key)
    assert float(plain_critic_loss(*args)) == float(penalised_critic_loss(*args, **zero))
    a_args = (state.actor_params, state.critic_params, state.log_alpha, batch.obs, key)
    assert float(plain_actor_loss(*a_args)) == float(penalised_actor_loss(*a_args, **zero))


@pytest.mark.slow  # op by op: about 5 s of CPU, where the losses above are compiled programs
def test_zero_zeta_gives_the_plain_sac_update_bit_for_bit():
    state, batch, key = sac_lib.init(SAC, jax.random.key(0)), toy_batch(jax.random.key(1)), jax.random.key(2)
    zero = dict(weight=jnp.float32(0.0), offset=jnp.float32(-1.5))
    # eager: two compiled update programs may round differently, and this equality is exact
    plain, _ = sac_lib.update(SAC, state, batch, key)
    shaped, _ = sac_lib.update(SAC, state, batch, key, penalty(**zero))
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(shaped)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_critic_learns_the_shaped_reward_on_every_row():
    state, batch, key = sac_lib.init(SAC, jax.random.key(0)), toy_batch(jax.random.key(1)), jax.random.key(2)
    zeta, d0 = jnp.float32(0.7), jnp.float32(-1.5)
    args = (state.critic_params, state.target_critic_params, state.actor_params, state.log_alpha)
    shaped_batch = batch.replace(reward=batch.reward - zeta * (kl_to_fixed(state.actor_params, batch.obs) + d0))
    np.testing.assert_allclose(
        float(penalised_critic_loss(*args, batch, key, weight=zeta, offset=d0)),
        float(plain_critic_loss(*args, shaped_batch, key)),
        rtol=1e-6,
    )


def test_with_a_flat_critic_the_actor_moves_towards_g_bas():
    state = sac_lib.init(SAC, jax.random.key(0))
    # Q ≡ 0 (and a negligible critic step rate keeps it so): only the KL and α log π act on the actor
    flat = jax.tree.map(jnp.zeros_like, state.critic_params)
    state = state.replace(critic_params=flat, target_critic_params=flat, log_alpha=jnp.log(jnp.float32(1e-4)))
    batch = toy_batch(jax.random.key(1))
    one = dict(weight=jnp.float32(1.0), offset=jnp.float32(-1.5))
    distance = lambda s: float(jnp.mean(jnp.abs(sac_lib.actor_gaussian(SAC, s.actor_params, batch.obs)[0] - MU_BAS)))
    start, moved = distance(state), state
    for i in range(20):
        moved, metrics = penalised_update(moved, batch, jax.random.key(10 + i), **one)
    # without the penalty the same steps only follow α log π (Adam scales even its tiny gradient
    # up), which pulls the pre-tanh mean towards 0, not towards G_bas
    plain = state
    for i in range(20):
        plain, _ = plain_update(plain, batch, jax.random.key(10 + i))
    assert distance(moved) < 0.5 * start and distance(moved) < 0.5 * distance(plain)


def test_rollouts_follow_the_fused_controller():
    """IPK's model rollouts act with the controller the robot executes (docs/method.md §6.3): at ζ_bas = 0 it
    is the actor's own sample, at ζ_bas = 1 a draw from G_bas."""
    algo = ipk_algo(ipk=dataclasses.replace(SimCommand().ipk, var_floor=1e-8))
    state = fresh_state().replace(mu_hat=jnp.array([0.1, -0.2, 0.05, 0.3]))
    obs = jnp.array([[10.0, -4.0, 0, 0, 0, 0, 0], [-3.0, 20.0, 1, 0.2, 0, 0, 0]])
    key = jax.random.key(5)
    actor_only = state.replace(zeta=state.zeta.replace(zeta=jnp.float32(0.0)))
    np.testing.assert_array_equal(
        np.asarray(algo.fused_policy(actor_only, obs, key)),
        np.asarray(sac_lib.sample_action(algo.base.sac, state.sac.actor_params, obs, jax.random.split(key)[1])[0]),
    )
    prior_only = state.replace(zeta=state.zeta.replace(zeta=jnp.float32(1.0)))
    action = np.asarray(algo.fused_policy(prior_only, obs, key))
    for row in range(2):  # one of the basic controller's motor choices, corrected by μ̂, squashed
        options = [
            np.tanh(np.asarray(basic_action_with(state.table, obs[row], m)) * (1 + np.asarray(state.mu_hat)))
            for m in motor_choices(TABLE)[0]
        ]
        assert min(np.abs(action[row] - o).max() for o in options) < 1e-3
    assert algo.config.rollout_policy == "fused"


def test_stored_kl_is_an_ablation_and_update_mode_stores_the_real_reward():
    obs = jnp.array([[10.0, -4.0, 0, 0, 0, 0, 0], [-3.0, 20.0, 1, 0.2, 0, 0, 0]])
    transition = Transition(
        obs=obs,
        action=jnp.zeros((2, 4)),
        reward=jnp.array([1.0, -2.0]),
        next_obs=obs,
        done=jnp.zeros(2),
        moved_on=jnp.zeros(2),
        extras={"a_bas": jnp.zeros((2, 4)), "a_mbpo": jnp.full((2, 4), 0.3), "kl": jnp.array([4.0, 0.5])},
    )
    for mode in ("update", "stored"):
        algo = ipk_algo(ipk=dataclasses.replace(SimCommand().ipk, kl_mode=mode))
        state = jax.jit(algo.init)(jax.random.key(0))  # kl_mode is held in the state
        rows = algo._tuples(state, transition, jax.random.key(1), jnp.bool_(False))  # after exploration
        expected = (
            transition.reward
            if mode == "update"
            else ipk_lib.shaped_reward(
                transition.reward, transition.extras["kl"], state.zeta.zeta, state.zeta_params.d0
            )
        )
        np.testing.assert_allclose(np.asarray(rows["r_mbpo"]), np.asarray(expected), rtol=1e-6)
