"""MBPO: model training on schedule, rollouts into the model buffer, mixed SAC batches, vmap, host loop."""

from __future__ import annotations

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy import run_epochs

from ipk_jax.agents.base import Transition
from ipk_jax.agents.ensemble import EnsembleConfig
from ipk_jax.agents.mbpo.agent import MBPOAlgo, MBPOConfig, crossed, reached
from ipk_jax.agents.registry import with_algo_defaults
from ipk_jax.agents.sac.agent import SACAlgoConfig
from ipk_jax.agents.sac.equations import SACConfig
from ipk_jax.loops.epochs import EpochRunner
from ipk_jax.loops.host import HostTrainer, make_gym_env
from ipk_jax.rundir import RunDir

SAC = SACConfig(hidden=(32, 32), batch_size=16)
BASE = SACAlgoConfig(replay_capacity=512, initial_exploration=40, learning_starts=40, updates_per_step=2)
ENS = EnsembleConfig(members=3, elites=2, hidden=(32, 32), batch_size=32, max_epochs=5, patience=2)
MBPO = MBPOConfig(model_train_freq=20, rollout_length=3, rollout_batch=16, epoch_length=60)


def make(obs_size=3, action_size=1):
    c = with_algo_defaults("mbpo", action_size, sac=SAC, sac_algo=BASE, mbpo=MBPO)
    return MBPOAlgo(c["sac"], c["sac_algo"], ENS, c["mbpo"], obs_size, action_size)


def synthetic_transition(key, n=1, obs_size=3, action_size=1):
    k1, k2 = jax.random.split(key)
    obs = jax.random.normal(k1, (n, obs_size))
    action = jax.random.uniform(k2, (n, action_size), minval=-1, maxval=1)
    next_obs = 0.9 * obs + 0.1 * action.sum(-1, keepdims=True)
    return Transition(
        obs=obs, action=action, reward=-jnp.sum(obs**2, -1), next_obs=next_obs, done=jnp.zeros(n), extras={}
    )


def run_steps(algo, key, steps):
    """`steps` env steps of synthetic data through `observe`, as the trainer does (one scan)."""

    def body(carry, i):
        state, key = carry
        key, data_key, learn_key = jax.random.split(key, 3)
        state, metrics = algo.observe(state, synthetic_transition(data_key), learn_key, i + 1)
        return (state, key), metrics

    init_key, key = jax.random.split(key)
    (state, _), metrics = jax.lax.scan(body, (algo.init(init_key), key), jnp.arange(steps))
    return state, metrics


@pytest.fixture(scope="module")
def ran():
    algo = make()
    run = jax.jit(lambda k: run_steps(algo, k, 100))
    return algo, run


def test_crossed_fires_once_per_multiple():
    steps = jnp.arange(1, 101)
    assert int(jnp.sum(crossed(steps, 1, 25))) == 4
    assert int(jnp.sum(crossed(jnp.arange(4, 101, 4), 4, 25))) == 4  # batches of 4 envs
    assert int(jnp.sum(reached(steps, 1, 40))) == 1 and int(jnp.argmax(reached(steps, 1, 40))) == 39


def test_model_trains_on_schedule_and_fills_the_model_buffer(ran):
    algo, run = ran
    state, metrics = run(jax.random.key(0))
    # trainings at the end of exploration (40) and every 20 steps after: 40, 60, 80, 100
    assert int(state.model_metrics["model_trainings"]) == 4
    written = 4 * MBPO.rollout_batch * MBPO.rollout_length
    assert MBPO.model_capacity == 3 * MBPO.rollout_batch * MBPO.rollout_length  # one epoch's rollouts
    assert int(state.model_buffer.size) == MBPO.model_capacity
    assert int(state.model_buffer.insert_pos) == written % MBPO.model_capacity
    assert np.isfinite(float(state.model_metrics["model_holdout_loss"]))
    elites = np.asarray(state.model_metrics["elites"])
    assert len(set(elites.tolist())) == ENS.elites and elites.max() < ENS.members
    updated = np.asarray(metrics["updated"])
    assert updated[:39].sum() == 0 and updated[39:].all()  # SAC learns once the model buffer has data
    assert int(state.sac.step) == BASE.updates_per_step * int(updated.sum())
    # model rollouts start from env-buffer states and follow the policy's action bounds
    rows = int(state.model_buffer.size)
    assert np.all(np.abs(np.asarray(state.model_buffer.data.action[:rows])) <= 1.0)


def test_vmap_over_seeds_equals_separate_runs(ran):
    algo, run = ran
    keys = jnp.stack([jax.random.key(1), jax.random.key(2)])
    batched, bm = jax.jit(jax.vmap(lambda k: run_steps(algo, k, 100)))(keys)
    for i in range(2):
        single, sm = run(keys[i])
        np.testing.assert_allclose(
            np.asarray(bm["critic_loss"][i]), np.asarray(sm["critic_loss"]), rtol=2e-3, atol=2e-3
        )
        np.testing.assert_allclose(
            float(batched.model_metrics["model_holdout_loss"][i]),
            float(single.model_metrics["model_holdout_loss"]),
            rtol=2e-3,
            atol=1e-4,
        )
        np.testing.assert_array_equal(
            np.asarray(batched.model_metrics["elites"][i]), np.asarray(single.model_metrics["elites"])
        )


def test_mbpo_through_the_host_loop_logs_model_figures(tmp_path):
    env = make_gym_env("Pendulum-v1", 0)
    algo = make(env.observation_space.shape[0], env.action_space.shape[0])
    trainer = HostTrainer(env, algo, steps_per_epoch=60, eval_episodes=0, seed=0)
    runner = EpochRunner(
        init=trainer.init,
        epoch=trainer.epoch,
        evaluate=None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=60,
        params_of=lambda s: s.agent.sac,
    )
    run = RunDir(tmp_path / "mbpo")
    run_epochs(runner, run, epochs=2, seed=0, progress=False)
    rows = list(csv.DictReader(open(run.path / "metrics.csv")))
    assert len(rows) == 2
    last = rows[-1]
    for name in ("model_holdout_loss", "elites", "rollout_length", "model_buffer_size", "critic_loss"):
        assert last[name] != "", name
    assert float(last["model_buffer_size"]) > 0 and int(float(last["rollout_length"])) == MBPO.rollout_length


def test_bad_mbpo_config_names_the_field():
    with pytest.raises(ValueError, match=r"mbpo\.real_ratio"):
        MBPOConfig(real_ratio=1.5)
    with pytest.raises(ValueError, match=r"mbpo\.rollout_schedule"):
        MBPOConfig(rollout_length=5, rollout_schedule=(0, 10, 1, 15))
