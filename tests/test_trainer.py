"""The jitted trainer: an epoch, vmap over seeds, exact resume, NaN stop, Ctrl-C.

Each test runs on the toy env (tests/toy.py: the simulator's interface, compiled in seconds) and,
under `-m slow`, on the simulator (its epoch compiles for about 2 minutes on 2 cores). The default
run builds the simulator's epoch program without compiling it
(test_the_simulators_epoch_builds_with_the_toys_metrics_and_an_inline_cholesky)."""

from __future__ import annotations

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_sweep import NV, cholesky_batches
from toy import ToyEnv, assert_batched_epochs_equal_separate_runs, run_epochs

from ipk_jax import checkpoint
from ipk_jax.agents.registry import with_algo_defaults
from ipk_jax.agents.sac.agent import SACAlgo, SACAlgoConfig
from ipk_jax.agents.sac.equations import SACConfig
from ipk_jax.family import lapack_inline_batch
from ipk_jax.loops.epochs import EpochRunner, TrainingDiverged
from ipk_jax.loops.sim import TrainConfig, Trainer
from ipk_jax.rundir import CHECKPOINTS, RunDir

# One small configuration for every test here, so the epoch compiles once (single) and once (vmapped)
# on each env.
SAC = SACConfig(hidden=(32, 32), batch_size=16)
ALGO = SACAlgoConfig(replay_capacity=256, initial_exploration=8, learning_starts=8, updates_per_step=2)
TRAIN = TrainConfig(epochs=3, steps_per_epoch=16, num_envs=2, eval_episodes=0)
TIMING = {"steps_per_s", "epoch_seconds"}


def make_trainer(env):
    c = with_algo_defaults("sac", env.action_size, sac=SAC, sac_algo=ALGO)
    return Trainer(env, SACAlgo(c["sac"], c["sac_algo"], env.obs_size, env.action_size), TRAIN)


# the simulator's epoch compiles for about 2 minutes on 2 cores; by default the toy's runs each test and
# test_the_simulators_epoch_builds_with_the_toys_metrics_and_an_inline_cholesky builds the simulator's
@pytest.fixture(scope="module", params=["toy", pytest.param("simulator", marks=pytest.mark.slow)])
def trainer(request):
    return make_trainer(ToyEnv() if request.param == "toy" else request.getfixturevalue("env"))


@pytest.fixture(scope="module")
def jitted(trainer):
    """`init` commits its state to the device, as `ipk_jax.experiment.run` does (and a restored state is), so
    every test here runs the one compiled epoch: committed and uncommitted arguments compile apart."""
    jit_init = jax.jit(trainer.init)
    device = jax.devices()[0]
    return (lambda key: jax.device_put(jit_init(key), device)), jax.jit(trainer.epoch)


def runner_for(jitted, epoch=None):
    init, jit_epoch = jitted
    return EpochRunner(
        init=init,
        epoch=epoch or jit_epoch,
        evaluate=None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=TRAIN.steps_per_epoch,
        params_of=lambda s: s.agent.sac,
    )


def test_an_epoch_acts_stores_and_learns(jitted):
    init, epoch = jitted
    state = init(jax.random.key(0))
    state, m1 = epoch(state)
    state, m2 = epoch(state)
    assert int(state.env_steps) == 2 * TRAIN.steps_per_epoch and int(state.epoch) == 2
    assert int(state.agent.buffer.size) == 2 * TRAIN.steps_per_epoch
    # after the initial exploration every step of the second epoch ran G updates
    assert int(m2["update_steps"]) == TRAIN.steps_per_epoch // TRAIN.num_envs
    assert int(state.agent.sac.step) == ALGO.updates_per_step * (int(m1["update_steps"]) + int(m2["update_steps"]))
    assert np.isfinite(float(m2["critic_loss"])) and np.isfinite(float(m2["mean_reward"]))


def test_batched_epoch_over_seeds_equals_separate_runs(jitted, trainer):
    init, epoch = jitted
    keys = jnp.stack([jax.random.key(1), jax.random.key(2)])
    vinit, vepoch = jax.jit(jax.vmap(trainer.init)), jax.jit(trainer.batched_epoch)
    batched, _ = assert_batched_epochs_equal_separate_runs(vinit(keys), vepoch, [init(k) for k in keys], epoch)
    # the two seeds really differ
    assert not np.allclose(np.asarray(batched.env_state.obs[0]), np.asarray(batched.env_state.obs[1]))


def test_the_simulators_epoch_builds_with_the_toys_metrics_and_an_inline_cholesky(env):
    """The trainer on the simulator, lowered (the tests above run it compiled under -m slow): its
    epoch gives the toy's metrics, and the batched MJX step factors num_envs matrices a call, inside
    the inline path of jaxlib's CPU Cholesky (a larger batch may deadlock: ipk_jax/family.py)."""
    shapes = {}
    for name, on in (("toy", ToyEnv()), ("simulator", env)):
        state = jax.eval_shape(make_trainer(on).init, jax.random.key(0))
        lowered = jax.jit(make_trainer(on).epoch).lower(state)
        _, metrics = lowered.out_info
        shapes[name] = {k: (v.shape, v.dtype) for k, v in metrics.items()}
    assert shapes["simulator"] == shapes["toy"] and "critic_loss" in shapes["toy"]
    assert cholesky_batches(lowered) == [TRAIN.num_envs] and TRAIN.num_envs <= lapack_inline_batch(NV)


def read_rows(path):
    with open(path) as f:
        return [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def test_stopped_and_resumed_run_equals_uninterrupted_run(jitted, tmp_path):
    full = RunDir(tmp_path / "full")
    run_epochs(runner_for(jitted), full, epochs=3, seed=7, progress=False)
    part = RunDir(tmp_path / "part")
    run_epochs(runner_for(jitted), part, epochs=1, seed=7, progress=False)
    assert checkpoint.latest_step(part.path / CHECKPOINTS) == 1
    run_epochs(runner_for(jitted), part, epochs=3, seed=7, resume=True, progress=False)
    assert len(read_rows(full.path / "metrics.csv")) == 3
    assert read_rows(full.path / "metrics.csv") == read_rows(part.path / "metrics.csv")
    assert (part.path / "returns.png").stat().st_size > 0


def test_nan_in_parameters_stops_with_the_quantity_named(jitted, tmp_path):
    _, epoch = jitted
    calls = {"n": 0}

    def poisoned(state):
        state, metrics = epoch(state)
        calls["n"] += 1
        if calls["n"] == 2:
            sac = state.agent.sac
            bad = jax.tree.map(lambda x: x * jnp.nan, sac.critic_params)
            state = state.replace(agent=state.agent.replace(sac=sac.replace(critic_params=bad)))
        return state, metrics

    run = RunDir(tmp_path / "nan")
    with pytest.raises(TrainingDiverged, match="critic_params"):
        run_epochs(runner_for(jitted, poisoned), run, epochs=3, seed=0, progress=False)
    assert checkpoint.latest_step(run.path / CHECKPOINTS) == 1  # the last good state


def test_ctrl_c_saves_the_last_completed_epoch(jitted, tmp_path):
    _, epoch = jitted
    calls = {"n": 0}

    def interrupted(state):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return epoch(state)

    run = RunDir(tmp_path / "int")
    state = run_epochs(runner_for(jitted, interrupted), run, epochs=3, seed=0, progress=False)
    assert int(state.epoch) == 1 and checkpoint.latest_step(run.path / CHECKPOINTS) == 1


def test_bad_train_config_names_the_field():
    with pytest.raises(ValueError, match=r"train\.steps_per_epoch"):
        TrainConfig(steps_per_epoch=10, num_envs=3)
    with pytest.raises(ValueError, match=r"sac_algo\.replay_capacity"):
        SACAlgoConfig(replay_capacity=0)
