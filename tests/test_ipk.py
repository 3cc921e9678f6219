"""IPK-MBPO as an algorithm: exploration by the basic controller with the 7-tuple, accuracy
estimated once, fusion afterwards, ζ following the KL, ζ-weighted batches, vmap over D0."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax.agents.base import Transition
from ipk_jax.agents.ensemble import EnsembleConfig
from ipk_jax.agents.ipk import equations as ipk_lib
from ipk_jax.agents.ipk.agent import IPKAlgo, IPKConfig
from ipk_jax.agents.mbpo.agent import MBPOConfig
from ipk_jax.agents.registry import with_algo_defaults
from ipk_jax.agents.sac.agent import SACAlgoConfig
from ipk_jax.agents.sac.equations import SACConfig
from ipk_jax.priors import accuracy

TABLE = ((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))  # as calibrated on the simulator
RESPONSE = jnp.array([[0.0, 3.0], [-3.0, 0.0], [0.0, 6.0], [-6.0, 0.0]])  # image motion per unit action
SAC = SACConfig(hidden=(32, 32), batch_size=16)
BASE = SACAlgoConfig(replay_capacity=512, initial_exploration=40, learning_starts=40, updates_per_step=2)
ENS = EnsembleConfig(members=3, elites=2, hidden=(32, 32), batch_size=32, max_epochs=5, patience=2)
MBPO = MBPOConfig(model_train_freq=20, rollout_length=3, rollout_batch=16, epoch_length=60)
EXPLORE = BASE.initial_exploration


def make(zeta=ipk_lib.ZetaConfig(zeta_lr=0.05)):
    c = with_algo_defaults("ipk", 4, sac=SAC, sac_algo=BASE, mbpo=MBPO)
    return IPKAlgo(
        c["sac"], c["sac_algo"], ENS, c["mbpo"], IPKConfig(zeta=zeta, action_scale=0.1, motor_travel=1.5), TABLE, 7, 4
    )


def toy_step(obs, action, key):
    """A linear stand-in for the robot: the image moves by RESPONSE^T a, with a sideways error on
    motor 3 (index 2) so the basic controller's accuracy is not perfect."""
    wl = obs[:, :2] + action @ RESPONSE + 0.5 * action[:, 2:3] * jnp.array([1.0, 0.0])
    wl = wl + 0.05 * jax.random.normal(key, wl.shape)
    acc = jnp.clip(obs[:, 3:] + 0.1 * action, -1.5, 1.5)
    next_obs = jnp.concatenate([wl, obs[:, 2:3], acc], axis=1)
    reward = jnp.sum(jnp.abs(obs[:, :2]) - jnp.abs(wl), axis=1)
    return next_obs, reward


def run(algo, key, steps, zeta_params=None):
    init_key, key = jax.random.split(key)
    state = algo.init(init_key) if zeta_params is None else algo.init(init_key, zeta_params)

    def body(carry, i):
        state, obs, key = carry
        key, act_key, env_key, learn_key, reset_key = jax.random.split(key, 5)
        action, extras = algo.act(state, obs, act_key, i)
        next_obs, reward = toy_step(obs, action, env_key)
        lost = jnp.any(jnp.abs(next_obs[:, :2]) >= 30, axis=1)
        transition = Transition(
            obs=obs,
            action=action,
            reward=reward,
            next_obs=next_obs,
            done=lost.astype(jnp.float32),
            moved_on=jnp.zeros(1),
            extras=extras,
        )
        state, metrics = algo.observe(state, transition, learn_key, i + 1)
        fresh = jnp.concatenate([jax.random.uniform(reset_key, (1, 2), minval=-15, maxval=15), jnp.zeros((1, 5))], 1)
        obs = jnp.where(lost[:, None] | ((i + 1) % 25 == 0), fresh, next_obs)
        return (state, obs, key), (metrics, action, extras)

    obs0 = jnp.array([[10.0, -8.0, 0, 0, 0, 0, 0]])
    (state, _, _), out = jax.lax.scan(body, (state, obs0, key), jnp.arange(steps))
    return state, out


@pytest.fixture(scope="module")
def ran():
    algo = make()
    return algo, jax.jit(lambda k: run(algo, k, 100))


def test_exploration_runs_the_basic_controller_and_stores_the_seven_tuple(ran):
    algo, fn = ran
    state, (metrics, actions, extras) = fn(jax.random.key(0))
    data = state.env_buffer.data
    assert int(state.env_buffer.size) == 100
    # the robot executed the basic controller while exploring: one motor per image axis
    explore = np.asarray(data["a_real"][:EXPLORE])
    np.testing.assert_array_equal(explore, np.asarray(extras["a_bas"][:EXPLORE, 0]))
    assert np.all((explore != 0).sum(axis=1) <= 2)
    # ... and the MBPO half holds the uniform action, its estimated outcome and reward
    a_uni = np.asarray(data["a_mbpo"][:EXPLORE])
    assert not np.allclose(a_uni, explore) and np.all(np.abs(a_uni) <= 1)
    r_uni = np.asarray(data["r_mbpo"][:EXPLORE])
    deviation = np.abs(np.asarray(accuracy.axis_command(jnp.asarray(a_uni - explore), jnp.asarray(TABLE)))).sum(1)
    expected = np.asarray(data["r_real"][:EXPLORE]) - (deviation + float(state.zeta_params.d0))
    np.testing.assert_allclose(r_uni, expected, rtol=1e-5, atol=1e-5)
    # after exploration the fusion controller acts; the MBPO half is the actor's own sample
    after = np.asarray(data["a_real"][EXPLORE:100])
    assert np.mean((after != 0).sum(axis=1)) > 3.5  # fused actions move all motors


def test_accuracy_is_estimated_once_at_the_end_of_exploration(ran):
    algo, fn = ran
    state, _ = fn(jax.random.key(1))
    mu = np.asarray(state.mu_hat)
    assert np.any(mu != 0) and np.all(np.isfinite(mu)) and np.all(np.asarray(state.sigma2_hat) >= 0)
    # exactly the estimate from the exploration rows (later rows, run by the fusion controller,
    # do not change it)
    d = state.env_buffer.data
    rows = np.arange(d["obs"].shape[0])
    valid = (rows < EXPLORE) & (np.asarray(d["done"]) < 0.5)
    mu_ref, s2_ref = accuracy.estimate_accuracy(
        d["obs"][:, :2],
        d["next_real"][:, :2],
        d["a_real"],
        jnp.asarray(valid),
        algo.config.eps,
        table=jnp.asarray(TABLE),
        min_action=algo.config.accuracy_min_action,
    )
    np.testing.assert_allclose(mu, np.asarray(mu_ref), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(state.sigma2_hat), np.asarray(s2_ref), rtol=1e-5, atol=1e-6)


def test_zeta_follows_the_kl_and_sets_the_batch_shares(ran):
    algo, fn = ran
    state, (metrics, _, _) = fn(jax.random.key(2))
    zeta = np.asarray(metrics["zeta_bas"])
    kl = np.asarray(metrics["kl"])
    d0 = float(state.zeta_params.d0)
    assert np.all(zeta[: EXPLORE - 1] == 1.0)  # unchanged while exploring
    steps = np.diff(zeta[EXPLORE:])
    expected = np.sign(kl[EXPLORE + 1 :] + d0)
    moving = (zeta[EXPLORE:-1] > 0) & (zeta[EXPLORE:-1] < 1)
    assert np.all(np.sign(steps[moving]) == expected[moving])  # dual rule: up while KL > -D0
    share = np.asarray(metrics["mbpo_share"])
    np.testing.assert_allclose(share, np.clip(1 - zeta, 0.1, 0.9), atol=1e-6)
    assert int(state.model_metrics["model_trainings"]) >= 3 and int(state.model_buffer.size) > 0


@pytest.mark.slow  # its own vmapped program: about 30 s to compile on 2 cores (tests/test_sweep.py covers the sweep by default)
def test_fixed_zeta_sweep_vmaps_over_d0_and_zeta(ran):
    algo = make(ipk_lib.ZetaConfig(zeta_rule="fixed"))
    params = ipk_lib.ZetaParams.from_config(algo.config.zeta)
    grid = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    grid = grid.replace(d0=jnp.array([-3.0, -1.0]), zeta_fixed=jnp.array([0.2, 0.8]))
    key = jax.random.key(3)
    batched, (bm, _, _) = jax.jit(jax.vmap(lambda p: run(algo, key, 60, p)))(grid)
    for i in range(2):
        one = jax.tree.map(lambda x: x[i], grid)
        single, (sm, _, _) = jax.jit(lambda p: run(algo, key, 60, p))(one)
        np.testing.assert_allclose(np.asarray(bm["zeta_bas"][i]), np.asarray(sm["zeta_bas"]), atol=1e-6)
        np.testing.assert_allclose(
            np.asarray(bm["critic_loss"][i]), np.asarray(sm["critic_loss"]), rtol=2e-3, atol=2e-3
        )
    assert float(bm["zeta_bas"][0, -1]) == pytest.approx(0.2) and float(bm["zeta_bas"][1, -1]) == pytest.approx(0.8)
    # the imitation reward of the exploration rows uses each configuration's own D0 (same actions,
    # so the two differ by exactly D0_1 − D0_0 = 2)
    r_uni = np.asarray(batched.env_buffer.data["r_mbpo"][:, :EXPLORE])
    r_real = np.asarray(batched.env_buffer.data["r_real"][:, :EXPLORE])
    np.testing.assert_allclose((r_uni[0] - r_real[0]) - (r_uni[1] - r_real[1]), 2.0, rtol=1e-5)


def test_bad_ipk_config_names_the_field():
    with pytest.raises(ValueError, match=r"ipk\.var_floor"):
        IPKConfig(var_floor=0.0)
    with pytest.raises(ValueError, match=r"ipk\.zeta_rule"):
        ipk_lib.ZetaConfig(zeta_rule="sometimes")
