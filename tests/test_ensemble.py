"""Probabilistic ensemble dynamics model and model rollouts (ipk_jax.agents.ensemble / model_rollout).

Tiny networks and one data capacity (N rows) so that only a handful of programs compile:
train with early stopping (FAST), train to the cap (CAPPED), the vmapped CAPPED train, and a
rollout.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax import replay
from ipk_jax.agents import ensemble as ens
from ipk_jax.agents.mbpo import model_rollout as mr

OBS, ACT = 2, 1
N = 4096  # static capacity of every training array in this file
VALID = 4000  # real rows; rows VALID..N-1 are padding
NOISE_STD = 0.1

FAST = ens.EnsembleConfig(members=3, elites=2, hidden=(32, 32), batch_size=64, lr=3e-3, max_epochs=200, patience=5)
CAPPED = dataclasses.replace(FAST, max_epochs=40, patience=10**6)

train_jit = jax.jit(ens.train, static_argnums=0)
moments_jit = jax.jit(ens.predict_moments, static_argnums=0)


@pytest.fixture(scope="module")
def linear_data():
    """y = A x + b + N(0, 0.1²) on x = [o, a] ~ U(-1, 1)³; padding rows are zero."""
    rng = np.random.default_rng(0)
    a_mat = rng.normal(size=(1 + OBS, OBS + ACT))
    b = rng.normal(size=1 + OBS)
    x = rng.uniform(-1, 1, size=(N, OBS + ACT))
    y = x @ a_mat.T + b + NOISE_STD * rng.normal(size=(N, 1 + OBS))
    x[VALID:] = 0.0
    y[VALID:] = 0.0
    return x.astype(np.float32), y.astype(np.float32), a_mat, b


@pytest.fixture(scope="module")
def init_state():
    return ens.init(FAST, jax.random.key(0), OBS, ACT)


@pytest.fixture(scope="module")
def fast_trained(linear_data, init_state):
    x, y, _, _ = linear_data
    return train_jit(FAST, init_state, x, y, jnp.int32(VALID), jax.random.key(1))


@pytest.fixture(scope="module")
def capped_trained(linear_data, init_state):
    x, y, _, _ = linear_data
    return train_jit(CAPPED, init_state, x, y, jnp.int32(VALID), jax.random.key(1))


def _test_points(a_mat, b, n=400):
    x = np.random.default_rng(1).uniform(-1, 1, size=(n, OBS + ACT)).astype(np.float32)
    return x, x @ a_mat.T + b


# --------------------------------------------------------------------------- fitting


def test_recovers_linear_gaussian_mean(linear_data, fast_trained):
    _, _, a_mat, b = linear_data
    state, _ = fast_trained
    x, truth = _test_points(a_mat, b)
    mean, _ = moments_jit(FAST, state, x[:, :OBS], x[:, OBS:])
    elite_mean = np.asarray(mean)[np.asarray(state.elite_indices)].mean(axis=0)
    r2 = 1 - ((elite_mean - truth) ** 2).sum(0) / ((truth - truth.mean(0)) ** 2).sum(0)
    assert np.all(r2 > 0.98), r2
    rmse = np.sqrt(((elite_mean - truth) ** 2).mean(0))
    assert np.all(rmse < 0.5 * NOISE_STD), rmse


def test_recovers_noise_variance_and_runs_to_cap(linear_data, capped_trained):
    _, _, a_mat, b = linear_data
    state, metrics = capped_trained
    # With patience beyond the cap, it trains exactly max_epochs full passes.
    assert int(metrics["epochs_trained"]) == CAPPED.max_epochs
    n_train = int(metrics["n_train"])
    assert n_train == VALID - int(0.2 * VALID)
    steps = CAPPED.max_epochs * -(-n_train // CAPPED.batch_size)
    assert int(metrics["steps"]) == int(state.steps) == steps
    x, truth = _test_points(a_mat, b)
    mean, var = moments_jit(CAPPED, state, x[:, :OBS], x[:, OBS:])
    elites = np.asarray(state.elite_indices)
    elite_var = np.asarray(var)[elites].mean(axis=(0, 1))
    np.testing.assert_allclose(elite_var, NOISE_STD**2, rtol=0.4)
    elite_mean = np.asarray(mean)[elites].mean(axis=0)
    assert np.sqrt(((elite_mean - truth) ** 2).mean()) < 0.5 * NOISE_STD


def test_early_stopping(fast_trained):
    state, metrics = fast_trained
    epochs = int(metrics["epochs_trained"])
    assert FAST.patience <= epochs < FAST.max_epochs
    # It stops exactly `patience` epochs after the last epoch in which some member improved.
    assert int(np.max(metrics["best_epoch"])) + FAST.patience == epochs
    assert int(state.epochs) == epochs and int(state.calls) == 1
    assert np.all(np.asarray(metrics["best_epoch"]) >= 1)
    assert np.isfinite(float(metrics["train_loss"]))


def test_elites_are_best_holdout_members(linear_data, fast_trained):
    x, y, _, _ = linear_data
    state, metrics = fast_trained
    # Recompute the hold-out MSE (normalised targets) of each member from its predictions.
    split_key = jax.random.split(jax.random.key(1))[0]
    perm, n_hold, n_train = ens.split(FAST, N, jnp.int32(VALID), split_key)
    perm, n_hold = np.asarray(perm), int(n_hold)
    assert n_hold == int(metrics["n_holdout"]) == VALID // 5 and int(n_train) == VALID - VALID // 5
    assert np.all(perm[:VALID] < VALID) and len(set(perm[:VALID])) == VALID
    hold = perm[:n_hold]
    mean, _ = moments_jit(FAST, state, x[hold, :OBS], x[hold, OBS:])
    std = np.asarray(state.normaliser.target_std)
    mse = (((np.asarray(mean) - y[hold][None]) / std) ** 2).mean(axis=(1, 2))
    np.testing.assert_allclose(np.asarray(state.holdout_losses), mse, rtol=1e-4)
    expected = np.argsort(mse)[: FAST.elites]
    np.testing.assert_array_equal(np.asarray(state.elite_indices), expected)
    np.testing.assert_array_equal(np.asarray(metrics["elite_indices"]), expected)
    np.testing.assert_allclose(float(metrics["holdout_loss"]), mse[expected].mean(), rtol=1e-4)
    # The normaliser was fitted on the training rows only.
    train_rows = perm[n_hold:VALID]
    np.testing.assert_allclose(np.asarray(state.normaliser.input_mean), x[train_rows].mean(0), atol=1e-5)


def test_padding_rows_do_not_matter(linear_data, init_state, fast_trained):
    x, y, _, _ = linear_data
    state, metrics = fast_trained
    rng = np.random.default_rng(5)
    x_junk, y_junk = x.copy(), y.copy()
    x_junk[VALID:] = rng.normal(scale=1e6, size=x_junk[VALID:].shape)
    y_junk[VALID:] = rng.normal(scale=1e6, size=y_junk[VALID:].shape)
    x_junk[VALID::7] = np.nan
    junk_state, junk_metrics = train_jit(FAST, init_state, x_junk, y_junk, jnp.int32(VALID), jax.random.key(1))
    np.testing.assert_array_equal(junk_state.elite_indices, state.elite_indices)
    np.testing.assert_allclose(junk_state.holdout_losses, state.holdout_losses, rtol=1e-5)
    assert int(junk_metrics["epochs_trained"]) == int(metrics["epochs_trained"])
    for a, b in zip(jax.tree_util.tree_leaves(junk_state.params), jax.tree_util.tree_leaves(state.params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_vmap_over_seeds_matches_separate_runs(linear_data):
    x, y, _, _ = linear_data
    cfg = dataclasses.replace(CAPPED, max_epochs=4)  # short: only the batching is under test
    init_keys = jnp.stack([jax.random.key(0), jax.random.key(7)])
    train_keys = jnp.stack([jax.random.key(1), jax.random.key(8)])
    states = jax.vmap(lambda k: ens.init(cfg, k, OBS, ACT))(init_keys)
    vtrain = jax.jit(jax.vmap(functools.partial(ens.train, cfg), in_axes=(0, None, None, None, 0)))
    v_states, v_metrics = vtrain(states, x, y, jnp.int32(VALID), train_keys)
    for i in range(2):
        s, m = train_jit(cfg, ens.init(cfg, init_keys[i], OBS, ACT), x, y, jnp.int32(VALID), train_keys[i])
        np.testing.assert_array_equal(v_states.elite_indices[i], s.elite_indices)
        np.testing.assert_allclose(v_states.holdout_losses[i], s.holdout_losses, rtol=1e-3)
        assert int(v_metrics["epochs_trained"][i]) == int(m["epochs_trained"])
        np.testing.assert_allclose(v_metrics["train_loss"][i], m["train_loss"], rtol=1e-3, atol=1e-3)


# --------------------------------------------------------------------------- predict / rollout


def test_predict_uses_member_and_adds_delta(fast_trained):
    state, _ = fast_trained
    obs = jnp.array([[0.1, -0.2], [0.3, 0.4]], jnp.float32)
    action = jnp.array([[0.5], [-0.5]], jnp.float32)
    mean, var = ens.predict_moments(FAST, state, obs, action)
    assert mean.shape == var.shape == (FAST.members, 2, 1 + OBS)
    member = jnp.array([0, 2], jnp.int32)
    next_obs, reward, info = ens.predict(FAST, state, obs, action, jax.random.key(0), member, deterministic=True)
    chosen = np.asarray(mean)[np.asarray(member), np.arange(2)]
    np.testing.assert_allclose(reward, chosen[:, 0], rtol=1e-5)
    np.testing.assert_allclose(next_obs, np.asarray(obs) + chosen[:, 1:], rtol=1e-5)
    np.testing.assert_array_equal(info["member"], member)


def _policy(obs, key):
    return jax.random.uniform(key, (obs.shape[0], ACT), minval=-1.0, maxval=1.0)


def _terminate(obs, action, next_obs):
    return jnp.abs(next_obs[:, 0]) > 3.0


def test_rollout_uses_only_elites(fast_trained):
    state, _ = fast_trained
    elites = np.asarray(state.elite_indices)
    bad = np.setdiff1d(np.arange(FAST.members), elites)
    assert len(bad) == FAST.members - FAST.elites
    # Sabotage the non-elite members: any row they predict would be ~1e6.
    out = state.params["params"]["mlp"]["out"]
    bias = out["bias"].at[bad].set(1e6)
    params = jax.tree_util.tree_map(lambda v: v, state.params)
    params["params"]["mlp"]["out"] = dict(out, bias=bias)
    state = state.replace(params=params)
    nxt, _, _ = ens.predict(FAST, state, jnp.zeros((1, OBS)), jnp.zeros((1, ACT)), jax.random.key(0), int(bad[0]))
    assert float(jnp.max(jnp.abs(nxt))) > 1e4  # the sabotage shows when a bad member is used

    batch, length = 16, 6
    start = jax.random.uniform(jax.random.key(2), (batch, OBS), minval=-1.0, maxval=1.0)
    roll = jax.jit(functools.partial(mr.rollout, FAST, policy_fn=_policy, length=length, termination_fn=_terminate))
    tr = roll(state, start_obs=start, key=jax.random.key(3), valid_length=jnp.int32(4))
    n = length * batch
    assert tr["obs"].shape == tr["next_obs"].shape == (n, OBS)
    assert tr["action"].shape == (n, ACT)
    for k in ("reward", "done", "valid", "member"):
        assert tr[k].shape == (n,), k
    for k in ("obs", "action", "reward", "next_obs", "done"):
        assert np.all(np.isfinite(np.asarray(tr[k]))), k
    assert np.all(np.abs(np.asarray(tr["next_obs"])) < 1e3)
    assert set(np.unique(np.asarray(tr["member"]))) <= set(elites.tolist())
    # Step-major chaining: step t's next_obs is step t+1's obs.
    np.testing.assert_array_equal(tr["next_obs"][:-batch], tr["obs"][batch:])
    np.testing.assert_array_equal(tr["obs"][:batch], start)
    # valid: within valid_length and not after a termination.
    valid = np.asarray(tr["valid"]).reshape(length, batch)
    done = np.asarray(tr["done"]).reshape(length, batch) > 0
    assert not valid[4:].any()
    alive = np.ones(batch, bool)
    for t in range(4):
        np.testing.assert_array_equal(valid[t], alive)
        alive &= ~done[t]


def test_rollout_without_termination_all_valid(fast_trained):
    state, _ = fast_trained
    start = jnp.zeros((3, OBS))
    tr = mr.rollout(FAST, state, _policy, start, jax.random.key(0), length=2)
    assert tr["obs"].shape == (6, OBS)
    assert np.all(np.asarray(tr["valid"])) and np.all(np.asarray(tr["done"]) == 0)


def test_rollout_length_schedule():
    schedule = (20, 100, 1, 15)  # MBPO: (min_epoch, max_epoch, min_length, max_length)
    got = [int(mr.rollout_length(schedule, e)) for e in (0, 20, 60, 100, 500)]
    assert got == [1, 1, 8, 15, 15]
    traced = jax.jit(lambda e: mr.rollout_length(schedule, e))(jnp.int32(60))
    assert int(traced) == 8
    assert int(mr.rollout_length((0, 0, 20, 20), 3)) == 20
    with pytest.raises(ValueError, match="schedule"):
        mr.rollout_length((1, 2, 3), 0)


def test_insert_valid_writes_only_valid_rows():
    buf = replay.init({"obs": jnp.zeros(2), "reward": jnp.zeros(())}, 5)
    buf = replay.insert(buf, {"obs": jnp.ones((3, 2)), "reward": jnp.ones(3)})
    batch = {"obs": jnp.arange(8.0).reshape(4, 2), "reward": jnp.arange(4.0) + 10, "extra": jnp.zeros(4)}
    valid = jnp.array([True, False, True, True])
    out = jax.jit(replay.insert_valid)(buf, batch, valid)
    assert int(out.size) == 5 and int(out.insert_pos) == 1
    np.testing.assert_array_equal(out.data["reward"], [13.0, 1.0, 1.0, 10.0, 12.0])
    np.testing.assert_array_equal(out.data["obs"][3], [0.0, 1.0])


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"members": 3, "elites": 4}, "ensemble.elites"),
        ({"members": 0}, "ensemble.members"),
        ({"hidden": ()}, "ensemble.hidden"),
        ({"activation": "sigmoidish"}, "ensemble.activation"),
        ({"lr": -1.0}, "ensemble.lr"),
        ({"weight_decay": (1e-5, 1e-5)}, "ensemble.weight_decay"),
        ({"weight_decay": -1.0}, "ensemble.weight_decay"),
        ({"batch_size": 0}, "ensemble.batch_size"),
        ({"holdout_ratio": 0.0}, "ensemble.holdout_ratio"),
        ({"holdout_ratio": 1.0}, "ensemble.holdout_ratio"),
        ({"max_holdout": 0}, "ensemble.max_holdout"),
        ({"max_epochs": 0}, "ensemble.max_epochs"),
        ({"patience": 0}, "ensemble.patience"),
        ({"max_steps_per_epoch": 0}, "ensemble.max_steps_per_epoch"),
        ({"init_min_logvar": 1.0}, "ensemble.init_min_logvar"),
        ({"min_std": 0.0}, "ensemble.min_std"),
    ],
)
def test_config_validation_names_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        ens.EnsembleConfig(**kwargs)


def test_config_defaults():
    c = ens.EnsembleConfig()
    assert (c.members, c.elites, c.hidden, c.batch_size, c.holdout_ratio) == (7, 5, (256, 256), 256, 0.2)
    assert c.activation_name == "silu"
    np.testing.assert_allclose(c.layer_decays, (2.5e-5, 6.25e-5, 1e-4))
    assert ens.EnsembleConfig(weight_decay=1e-4).layer_decays == (1e-4,) * 3
    assert ens.EnsembleConfig(hidden=[8, 8, 8, 8]).layer_decays[-1] == pytest.approx(1e-4)
    hash(ens.EnsembleConfig(hidden=[8, 8], weight_decay=[0.0, 1e-5, 1e-4]))


@pytest.mark.parametrize("valid_count", [0, 1, 3])
def test_tiny_valid_count_stays_finite(linear_data, init_state, valid_count):
    x, y, _, _ = linear_data
    state, metrics = train_jit(FAST, init_state, x, y, jnp.int32(valid_count), jax.random.key(1))
    for leaf in jax.tree_util.tree_leaves((state.params, state.normaliser)):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert int(metrics["n_holdout"]) + int(metrics["n_train"]) == valid_count
    if int(metrics["n_train"]) == 0:  # nothing to fit: one improving epoch (from +inf), then patience
        assert int(metrics["epochs_trained"]) == FAST.patience + 1 and int(metrics["steps"]) == 0
