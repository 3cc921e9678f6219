"""The baselines' plumbing: derived config values, algorithm defaults, MBPO's rollout termination and
the provenance of its SAC batches (issue: baselines that learn like their standard implementations)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax import replay
from ipk_jax.agents import ensemble
from ipk_jax.agents import registry as factory
from ipk_jax.agents.base import Transition
from ipk_jax.agents.ensemble import EnsembleConfig
from ipk_jax.agents.mbpo import model_rollout
from ipk_jax.agents.mbpo.agent import MBPOAlgo, MBPOConfig, ModelBranch, open_loop_error, rollout_metrics
from ipk_jax.agents.registry import IPK_ROLLOUTS, MBPO_ROLLOUTS, MODEL_BASED_UPDATES
from ipk_jax.agents.sac import equations as sac_lib
from ipk_jax.agents.sac.agent import SACAlgoConfig
from ipk_jax.agents.sac.equations import SACConfig
from ipk_jax.commands import SimCommand
from ipk_jax.envs.continuum import EnvConfig, RewardConfig
from ipk_jax.loops.sim import TrainConfig
from ipk_jax.train import main

TABLE = ((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))


def build(algo, **changes):
    return factory.make_algo(dataclasses.replace(SimCommand(algo=algo), **changes), 7, 4, TABLE)


def test_derived_values_follow_their_source_for_every_algorithm():
    env = EnvConfig(action_scale=0.2, motor_travel=1.2, reward=RewardConfig(out_of_view=25.0))
    algo = build("ipk", env=env, train=TrainConfig(steps_per_epoch=500))
    assert algo.mbpo.epoch_length == 500 and algo.mbpo.view_limit == 25.0
    assert (algo.config.action_scale, algo.config.motor_travel) == (0.2, 1.2)
    mbpo = build("mbpo", train=TrainConfig(steps_per_epoch=500))
    # the model buffer holds one epoch of rollouts: trainings per epoch x batch x length
    assert mbpo.mbpo.model_capacity == (500 // 250) * 2000 * MBPO_ROLLOUTS["rollout_length"]
    # an explicit value that disagrees is refused, naming both fields
    with pytest.raises(ValueError, match=r"mbpo\.epoch_length=1000 disagrees with train\.steps_per_epoch=500"):
        build("mbpo", mbpo=MBPOConfig(epoch_length=1000), train=TrainConfig(steps_per_epoch=500))
    with pytest.raises(ValueError, match=r"ipk\.action_scale.*env\.action_scale"):
        factory.resolve(
            dataclasses.replace(SimCommand(), env=env, ipk=dataclasses.replace(SimCommand().ipk, action_scale=0.1))
        )


def test_rollout_length_and_real_ratio_default_per_algorithm_and_explicit_values_stay():
    # MBPO: short rollouts, half the batch real (measured best); IPK-MBPO: the paper's table
    mbpo, ipk = build("mbpo"), build("ipk")
    assert (mbpo.mbpo.rollout_length, mbpo.mbpo.real_ratio) == (5, 0.5) == tuple(MBPO_ROLLOUTS.values())
    assert (ipk.mbpo.rollout_length, ipk.mbpo.real_ratio) == (20, 0.05) == tuple(IPK_ROLLOUTS.values())
    # and they reach what uses them: the model buffer holds one epoch of rollouts of that length,
    # and the settings a program holds as data (`VariantKnobs`) are the run's own
    assert mbpo.mbpo.model_capacity == 4 * 2000 * 5 and ipk.mbpo.model_capacity == 4 * 2000 * 20
    for algo in (mbpo, ipk):
        v = algo.knobs().variant
        assert (int(v.rollout_length), int(v.model_capacity)) == (algo.mbpo.rollout_length, algo.mbpo.model_capacity)
        assert float(v.real_ratio) == pytest.approx(algo.mbpo.real_ratio)
    given = build("mbpo", mbpo=MBPOConfig(rollout_length=3, real_ratio=0.25))
    assert (given.mbpo.rollout_length, given.mbpo.real_ratio) == (3, 0.25)
    given = build("ipk", mbpo=MBPOConfig(rollout_length=3, real_ratio=0.25))
    assert (given.mbpo.rollout_length, given.mbpo.real_ratio) == (3, 0.25)


def test_every_entry_point_builds_what_it_offers_through_the_one_factory():
    from ipk_jax.agents.basic import BasicAlgo
    from ipk_jax.agents.ipk.agent import IPKAlgo
    from ipk_jax.agents.registry import GymAlgo, RealAlgo, SimAlgo, offered
    from ipk_jax.agents.sac.agent import SACAlgo
    from ipk_jax.commands import GymCommand
    from ipk_jax.robot.command import RealCommand

    kinds = {"basic": BasicAlgo, "sac": SACAlgo, "mbpo": MBPOAlgo, "ipk": IPKAlgo}
    assert set(offered(SimAlgo)) == {*kinds, "pilco"} and set(offered(GymAlgo)) == {"sac", "mbpo", "pilco"}
    assert set(offered(RealAlgo)) == set(kinds)  # the robot runs every algorithm of the common interface
    for cmd in [GymCommand(algo=a) for a in ("sac", "mbpo")] + [RealCommand(algo=a) for a in kinds]:
        assert isinstance(factory.make_algo(cmd, 7, 4, TABLE), kinds[cmd.algo]), cmd
    # on the simulator every algorithm is a variant of the one learner (one program for the comparison)
    for name in kinds:
        algo = factory.make_algo(SimCommand(algo=name), 7, 4, TABLE)
        assert isinstance(algo, IPKAlgo) and algo.variant == name
    with pytest.raises(ValueError, match="calibrated prior"):
        factory.make_algo(SimCommand(algo="basic"), 7, 4)
    # the robot's MBPO ends model rollouts where its task does, as the simulator's
    assert factory.make_algo(RealCommand(algo="mbpo"), 7, 4).config.view_limit == EnvConfig().reward.out_of_view


def test_the_cli_refuses_a_disagreeing_value_before_compiling(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["sim", "--train.steps-per-epoch", "500", "--mbpo.epoch-length", "1000", "--run.root", "/nonexistent"])
    assert exit_info.value.code == 2
    assert "mbpo.epoch_length" in capsys.readouterr().err


def test_algorithm_defaults_sac_is_standard_model_based_use_layer_norm():
    sac = build("sac")
    assert sac.sac_algo.updates_per_step == 1 and sac.sac_config.critic_layer_norm is False
    assert sac.sac_config.target_entropy == -4.0 and sac.base.sac.target_entropy == -4.0  # −dim(A), as SB3
    for name, entropy in (("mbpo", -4.0), ("ipk", -2.0)):  # IPK: the paper's table
        algo = build(name)
        assert algo.sac_algo.updates_per_step == MODEL_BASED_UPDATES and algo.sac_config.critic_layer_norm is True
        assert algo.base.sac.target_entropy == entropy
    g20 = build("sac", sac_algo=SACAlgoConfig(updates_per_step=20), sac=SACConfig(critic_layer_norm=True))
    assert g20.sac_algo.updates_per_step == 20 and g20.sac_config.critic_layer_norm is True
    params = sac_lib.init(g20.base.sac, jax.random.key(0)).critic_params["params"]["critics"]["mlp"]
    assert (
        "norm_0" in params
        and "norm_0" not in sac_lib.init(sac.base.sac, jax.random.key(0)).critic_params["params"]["critics"]["mlp"]
    )


def test_default_initialisation_is_pytorchs_and_keeps_the_fresh_actor_unsaturated():
    sac = build("sac").base.sac
    params = sac_lib.init(sac, jax.random.key(0)).actor_params["params"]["trunk"]
    for name, fan_in in (("hidden_0", 7), ("hidden_1", 256), ("out", 256)):
        bound = 1.0 / np.sqrt(fan_in)
        for leaf in ("kernel", "bias"):
            values = np.asarray(params[name][leaf])
            assert 0.5 * bound < np.abs(values).max() <= bound, (name, leaf)
    obs = jnp.tile(jnp.array([[20.0, -15.0, 0.0, 0.5, -0.3, 0.0, 0.0]]), (64, 1))
    _, log_prob, _ = sac_lib.sample_action(
        sac, sac_lib.init(sac, jax.random.key(0)).actor_params, obs, jax.random.key(1)
    )
    lecun_sac = sac_lib.SAC(dataclasses.replace(build("sac").sac_config, weight_init="lecun"), 7, 4)
    _, lecun_log_prob, _ = sac_lib.sample_action(
        lecun_sac, sac_lib.init(lecun_sac, jax.random.key(0)).actor_params, obs, jax.random.key(1)
    )
    assert float(log_prob.mean()) < 2.0 < float(lecun_log_prob.mean())  # a wide policy, vs a saturated one


def drifting_model(delta_w: float) -> tuple[EnsembleConfig, ensemble.EnsembleState]:
    """An ensemble whose every prediction is Δw = delta_w (target std ~0: the network's output
    does not matter), so rollouts walk towards the view limit."""
    config = EnsembleConfig(members=3, elites=2, hidden=(8,), batch_size=8, max_epochs=1)
    state = ensemble.init(config, jax.random.key(0), 7, 4)
    norm = state.normaliser
    mean = jnp.zeros_like(norm.target_mean).at[1].set(delta_w)  # [r, Δw, Δl, ...]
    return config, state.replace(
        normaliser=norm.replace(target_mean=mean, target_std=jnp.full_like(norm.target_std, 1e-6))
    )


def test_a_rollout_crossing_the_view_limit_is_done_and_not_extended():
    config, model = drifting_model(4.0)
    branch = ModelBranch(config, MBPOConfig(rollout_length=6, epoch_length=1000, view_limit=30.0))
    start = jnp.array([[20.0, 0, 0, 0, 0, 0, 0], [-10.0, 0, 0, 0, 0, 0, 0]])
    out = model_rollout.rollout(
        config,
        model,
        lambda o, k: jnp.zeros((o.shape[0], 4)),
        start,
        jax.random.key(1),
        length=6,
        termination_fn=branch.termination(),
    )
    w_next = np.asarray(out["next_obs"][:, 0]).reshape(6, 2)
    done = np.asarray(out["done"]).reshape(6, 2)
    valid = np.asarray(out["valid"]).reshape(6, 2)
    np.testing.assert_allclose(w_next[:, 0][:3], [24.0, 28.0, 32.0], atol=1e-3)
    # row 0 crosses 30 at its third step: done there, nothing after it is kept
    np.testing.assert_array_equal(done[:3, 0], [0, 0, 1])
    np.testing.assert_array_equal(valid[:, 0], [True, True, True, False, False, False])
    # row 1 (from -10: -6, -2, 2, 6, 10, 14) never reaches the limit
    assert valid[:, 1].all() and not done[:, 1].any()
    # inserted into a buffer, the rollout keeps exactly the valid rows
    rows = Transition(out["obs"], out["action"], out["reward"], out["next_obs"], out["done"])
    buf = replay.insert_valid(replay.init(Transition.example(7, 4), 64), rows, out["valid"])
    assert int(buf.size) == 3 + 6
    # without a view limit (gymnasium envs) nothing ends early
    assert ModelBranch(config, MBPOConfig(epoch_length=1000)).termination() is None


def test_rollout_metrics_count_the_terminated_branches_and_the_elites_spread_within_k():
    config, model = drifting_model(4.0)
    branch = ModelBranch(config, MBPOConfig(rollout_length=6, epoch_length=1000, view_limit=30.0))
    start = jnp.array([[20.0, 0, 0, 0, 0, 0, 0], [-10.0, 0, 0, 0, 0, 0, 0]])
    policy = lambda o, k: jnp.zeros((o.shape[0], 4))  # noqa: E731
    out = model_rollout.rollout(config, model, policy, start, jax.random.key(1), 6, branch.termination())
    m = {k: float(v) for k, v in rollout_metrics(out, 6).items()}
    assert m["rollout_terminated"] == 0.5  # the branch from w = 20 left the view, the other did not
    assert 0.0 <= m["rollout_spread_h5"] < 1e-3  # the members agree (all predict Δw = 4)
    assert np.isnan(m["rollout_spread_h10"]) and np.isnan(m["rollout_spread_h20"])  # past k = 6
    # a run keeping k = 2 steps of the same rollouts: the view is lost at step 3, past what it keeps
    kept = model_rollout.rollout(config, model, policy, start, jax.random.key(1), 6, branch.termination(), jnp.int32(2))
    assert float(rollout_metrics(kept, 6)["rollout_terminated"]) == 0.0


def test_open_loop_error_grows_along_episodes_and_stops_at_their_ends():
    """A model predicting Δw = 1 against a robot whose w moves 1.5 a step: 0.5 h apart after h
    steps, measured only over h consecutive steps of one episode (episodes of 8 rows here) and
    only on rows that hold data (40 of 64)."""
    config, model = drifting_model(1.0)
    capacity, valid, episode = 64, 40, 8
    t = np.arange(capacity) % episode
    obs = np.zeros((capacity, 7), np.float32)
    obs[:, 0] = 1.5 * t + 100.0 * (np.arange(capacity) // episode)  # each episode starts elsewhere
    next_obs = obs.copy()
    next_obs[:, 0] += 1.5
    data = Transition(jnp.asarray(obs), jnp.zeros((capacity, 4)), jnp.zeros(capacity), jnp.asarray(next_obs), None)
    m = {
        k: float(v) for k, v in open_loop_error(config, model, data, jnp.int32(valid), valid, jax.random.key(0)).items()
    }
    np.testing.assert_allclose([m["model_error_h1"], m["model_error_h5"]], [0.5, 2.5], atol=1e-3)
    assert np.isnan(m["model_error_h10"]) and np.isnan(m["model_error_h20"])  # no episode is that long


def marked_buffer(reward: float, capacity: int = 64) -> replay.ReplayBuffer:
    rows = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape), Transition.example(7, 4))
    rows = rows.replace(reward=jnp.full(capacity, reward))
    return replay.insert(replay.init(Transition.example(7, 4), capacity), rows)


@pytest.mark.parametrize("real_ratio", [0.05, 0.3, 0.5])
def test_mbpo_batches_hold_the_intended_share_of_env_rows(real_ratio):
    from ipk_jax.commands import GymCommand  # MBPO's own class (gymnasium envs, the robot)

    algo = factory.make_algo(GymCommand(algo="mbpo", mbpo=MBPOConfig(real_ratio=real_ratio)), 7, 4)
    env_buf, model_buf = marked_buffer(1.0), marked_buffer(2.0)
    for seed in range(3):
        batch, from_env = algo.sample_batch(env_buf, model_buf, jax.random.key(seed))
        reward = np.asarray(batch.reward)
        n_env = (reward == 1.0).sum()
        assert abs(n_env - real_ratio * 256) <= 1 and n_env + (reward == 2.0).sum() == 256
        np.testing.assert_array_equal(np.asarray(from_env), reward == 1.0)
