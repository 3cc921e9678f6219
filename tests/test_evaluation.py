"""Evaluation that tells the actor from the prior (docs/method.md §6.9) and training returns without the
exploration steps, on a toy env with the simulator's interface (compiles in seconds)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy import TABLE, ToyConfig, ToyEnv, assert_batched_epochs_equal_separate_runs

from ipk_jax.agents import registry as factory
from ipk_jax.agents.ensemble import EnsembleConfig
from ipk_jax.agents.mbpo.agent import MBPOConfig
from ipk_jax.agents.sac.agent import SACAlgoConfig
from ipk_jax.agents.sac.equations import SACConfig
from ipk_jax.commands import SimCommand
from ipk_jax.loops.sim import TrainConfig, Trainer

SMALL = dict(
    sac=SACConfig(hidden=(16, 16), batch_size=8),
    sac_algo=SACAlgoConfig(replay_capacity=128, initial_exploration=36, learning_starts=10_000),
    ensemble=EnsembleConfig(members=3, elites=2, hidden=(8,), batch_size=8, max_epochs=1),
    mbpo=MBPOConfig(rollout_batch=4, rollout_length=2, model_train_freq=30),
    train=TrainConfig(steps_per_epoch=60, eval_episodes=3),
)


def trainer_for(algo_name, env=ToyEnv(), **changes):
    cmd = dataclasses.replace(SimCommand(algo=algo_name), **{**SMALL, **changes})
    return Trainer(env, factory.make_algo(cmd, 7, 4, TABLE), cmd.train)


def rollout(env, policy, state, gamma):
    """(return, discounted return, first action) of one deterministic episode, stepped by hand."""
    total, discounted, first = 0.0, 0.0, None
    for t in range(env.config.task_length):
        action = policy(state.obs[None])[0]
        first = action if first is None else first
        state, _, reward, terminated, truncated, _ = env.step(state, action)
        total, discounted = total + float(reward), discounted + gamma**t * float(reward)
        if terminated or truncated:
            break
    return total, discounted, first


def test_ipk_evaluation_reports_the_fused_controller_and_the_actor_alone():
    trainer = trainer_for("ipk")
    algo, env = trainer.algo, trainer.env
    ts = trainer.init(jax.random.key(0))
    key = jax.random.key(7)
    metrics = jax.jit(trainer.evaluate)(ts, key)
    for name in (
        "eval_return",
        "eval_actor_return",
        "eval_q0",
        "eval_mc_return0",
        "eval_actor_q0",
        "eval_actor_mc_return0",
        "eval_task_length",
        "eval_actor_task_length",
    ):
        assert np.isfinite(float(metrics[name])), name
    # the actor alone, tanh(μ_gau), re-run by hand from the same start states
    starts = jax.vmap(env.reset)(jax.random.split(jax.random.split(key)[0], 3))
    gamma = algo.sac_config.gamma
    runs = [
        rollout(env, lambda o: algo.eval_actor(ts.agent, o, None), jax.tree.map(lambda x: x[i], starts), gamma)
        for i in range(3)
    ]
    np.testing.assert_allclose(float(metrics["eval_actor_return"]), np.mean([r[0] for r in runs]), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(
        float(metrics["eval_actor_mc_return0"]), np.mean([r[1] for r in runs]), rtol=1e-4, atol=1e-4
    )
    q0 = algo.q_value(ts.agent, starts.obs, jnp.stack([r[2] for r in runs]))
    np.testing.assert_allclose(float(metrics["eval_actor_q0"]), float(jnp.mean(q0)), rtol=1e-4, atol=1e-5)
    # the policies step as one batch: the fused controller's episodes are those it runs alone
    fused_key = jax.random.fold_in(jax.random.split(key)[1], 0)
    alone = jax.jit(lambda: trainer._eval_episodes(ts, starts, [algo.eval_act], [fused_key], gamma))()
    np.testing.assert_allclose(float(metrics["eval_return"]), float(jnp.mean(alone["return"])), rtol=1e-5, atol=1e-5)
    # at ζ_bas = 1 the fused controller is G_bas: it differs from the untrained actor
    assert float(ts.agent.zeta.zeta) == 1.0
    assert abs(float(metrics["eval_return"]) - float(metrics["eval_actor_return"])) > 1e-3


def test_evaluation_tells_completed_lost_and_timed_out_episodes():
    """Each episode's outcome, counted by hand from the same start states and keys, gives the
    completion, lost and time-out rates (they sum to 1) and the waypoints centred."""
    env = ToyEnv(ToyConfig(task_length=6, view=20.0, finish=1.0))
    trainer = trainer_for("basic", env, train=TrainConfig(steps_per_epoch=60, eval_episodes=8))
    ts, key = trainer.init(jax.random.key(0)), jax.random.key(3)
    metrics = jax.jit(trainer.evaluate)(ts, key)
    reset_key, policy_key = jax.random.split(key)
    episode_keys = jax.random.split(jax.random.fold_in(policy_key, 0), 8)
    outcomes = []
    starts = jax.vmap(env.reset)(jax.random.split(reset_key, 8))
    for i in range(8):
        state = jax.tree.map(lambda x: x[i], starts)
        for t in range(env.config.task_length):
            action = trainer.algo.eval_act(ts.agent, state.obs[None], jax.random.fold_in(episode_keys[i], t))[0]
            state, _, _, terminated, truncated, info = env.step(state, action)
            if terminated or truncated:
                break
        outcomes.append("completed" if info["finished"] else "lost" if terminated else "timeout")
    rates = {k: outcomes.count(k) / 8 for k in ("completed", "lost", "timeout")}
    assert 0 < rates["completed"] < 1, outcomes  # the routes tell the outcomes apart
    np.testing.assert_allclose(float(metrics["eval_completion_rate"]), rates["completed"])
    np.testing.assert_allclose(float(metrics["eval_lost_rate"]), rates["lost"])
    np.testing.assert_allclose(float(metrics["eval_timeout_rate"]), rates["timeout"])
    # the toy's only waypoint is centred where the route completes
    np.testing.assert_allclose(float(metrics["eval_waypoints"]), rates["completed"])
    assert np.asarray(metrics["eval_episode_returns"]).shape == (8,)
    # a view the targets start outside of: every episode loses its target at the first step
    narrow = trainer_for(
        "basic",
        ToyEnv(ToyConfig(task_length=6, view=0.5, finish=0.1)),
        train=TrainConfig(steps_per_epoch=60, eval_episodes=8),
    )
    lost = jax.jit(narrow.evaluate)(ts, key)
    assert float(lost["eval_lost_rate"]) == 1.0 and float(lost["eval_task_length"]) == 1.0


def test_ipk_evaluates_the_prior_as_it_executes_it():
    """eval_prior_* is tanh(a_bas (1 + μ̂)): tanh of the basic controller's action while μ̂ = 0,
    other episodes once μ̂ is estimated."""
    trainer = trainer_for("ipk")
    ts, key = trainer.init(jax.random.key(0)), jax.random.key(7)
    evaluate = jax.jit(trainer.evaluate)
    fresh = evaluate(ts, key)
    starts = jax.vmap(trainer.env.reset)(jax.random.split(jax.random.split(key)[0], 3))
    basic = trainer_for("basic").algo
    prior_key = jax.random.fold_in(jax.random.split(key)[1], 2)  # the third of IPK's policies
    by_hand = jax.jit(
        lambda: trainer._eval_episodes(
            ts, starts, [lambda s, o, k: jnp.tanh(basic.eval_act(basic.init(k), o, k))], [prior_key], 1.0
        )
    )()
    np.testing.assert_allclose(
        float(fresh["eval_prior_return"]), float(jnp.mean(by_hand["return"])), rtol=1e-5, atol=1e-5
    )
    estimated = ts.replace(agent=ts.agent.replace(mu_hat=jnp.full(4, -0.6)))
    assert abs(float(evaluate(estimated, key)["eval_prior_return"]) - float(fresh["eval_prior_return"])) > 1e-3


def test_each_evaluation_episode_draws_its_own_keys():
    trainer = trainer_for("basic")
    env = trainer.env
    same = jax.vmap(env.reset)(jnp.stack([jax.random.key(3)] * 4))  # four identical start states
    ts = trainer.init(jax.random.key(0))
    ret = jax.jit(lambda k: trainer._eval_episodes(ts, same, [trainer.algo.eval_act], [k], 1.0))(jax.random.key(0))[
        "return"
    ]
    # the basic controller picks one of two motors per axis at random (responses 3 and 6): with a
    # fresh key per episode and step, identical starts give different episodes
    assert len(np.unique(np.round(np.asarray(ret[0]), 4))) > 1


def test_training_return_leaves_out_episodes_begun_during_exploration():
    env = ToyEnv(ToyConfig(task_length=12, view=1e9))  # no early ends: episodes of exactly 12 steps
    trainer = trainer_for("sac", env)
    _, metrics = jax.jit(trainer.epoch)(trainer.init(jax.random.key(0)))
    # 60 steps: episodes begin at 0, 12, 24, 36, 48; exploration is 36 steps, so 2 are counted
    assert int(metrics["episodes"]) == 5 and int(metrics["train_episodes_counted"]) == 2
    assert np.isfinite(float(metrics["train_return"])) and np.isfinite(float(metrics["train_return_all"]))


@pytest.mark.slow  # tests/test_family.py's IPK-MBPO family checks the same, model training included
def test_batched_epoch_over_seeds_equals_separate_runs_with_model_training():
    """`batched_epoch` keeps the step-count conditions (model training, rollouts) real branches;
    its results equal separate runs' (the MJX version of this test is marked slow)."""
    trainer = trainer_for("mbpo", sac_algo=dataclasses.replace(SMALL["sac_algo"], learning_starts=36))
    keys = jnp.stack([jax.random.key(1), jax.random.key(2)])
    batched = jax.jit(jax.vmap(trainer.init))(keys)
    single_init = jax.jit(trainer.init)
    _, bm = assert_batched_epochs_equal_separate_runs(
        batched, jax.jit(trainer.batched_epoch), [single_init(k) for k in keys], jax.jit(trainer.epoch)
    )
    assert int(bm["model_trainings"][0]) >= 2 and int(bm["update_steps"][0]) == 60  # every step of epoch 2 learned
