"""The family programs (`ipk_jax.family`): every variant of the comparison (IPK-MBPO, MBPO, SAC,
the basic controller) and every setting held as data in one batched program gives the metrics of
its own run, on the toy env (compiles in seconds)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_evaluation import SMALL
from toy import TABLE, ToyConfig, ToyEnv

from ipk_jax import family
from ipk_jax.commands import SimCommand
from ipk_jax.envs.continuum import EnvConfig


def member(variant, algo, mode, seed, **overrides):
    cmd = dataclasses.replace(SimCommand(algo=algo, env=EnvConfig(mode=mode)), **SMALL)
    cmd = family.with_overrides(cmd, {"sac_algo.learning_starts": 36, **overrides})
    return family.Member(variant, cmd, seed)


def toy_env(mode):
    return ToyEnv(ToyConfig(distance_weight=EnvConfig(mode=mode).distance_weight))


def assert_members_equal_own_runs(members, epochs=2, chunk=0):
    """One program over `members` (laid out as it runs: each part on its members' range; `chunk`:
    the most members of one chunk of its training step) gives each member's own-run metrics, epoch
    by epoch; returns the program and the last epoch's metrics, per member."""
    [members_] = family.group(members)
    program = family.build(members_, TABLE, ToyEnv(), "test", chunk)
    state = program.start()
    owns = [family.own_trainer(m, toy_env(m.mode), TABLE) for m in members]
    singles = [jax.jit(own.init)(jax.random.key(m.seed)) for own, m in zip(owns, members)]
    for e in range(epochs):
        state, out = program.epoch(state)
        batched = program.per_member({**out, **program.evaluate(state, program.placed(program.eval_keys(e)))})
        for i, (own, m) in enumerate(zip(owns, members)):
            singles[i], metrics = jax.jit(own.epoch)(singles[i])
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(m.seed), 0x5EED), e)
            metrics = {**metrics, **jax.jit(own.evaluate)(singles[i], key)}
            assert set(program.reported(i, batched)) == set(metrics), f"{m.variant}: the figures its own run has"
            for name, value in metrics.items():
                np.testing.assert_allclose(
                    np.asarray(batched[name])[i],
                    np.asarray(value),
                    rtol=2e-3,
                    atol=2e-3,
                    err_msg=f"{m.variant} {m.mode} seed {m.seed}: {name}",
                )
    return program, batched


def test_sac_family_runs_g_layernorm_entropy_and_mode_as_data():
    """SAC at two settings in one program (no model part: cheap; the basic controller joins them in
    the slow test of every variant)."""
    members = [
        member("sac", "sac", "tracking", 0, **{"sac_algo.updates_per_step": 1}),
        member(
            "sac_matched",
            "sac",
            "distance",
            1,
            **{"sac_algo.updates_per_step": 3, "sac.critic_layer_norm": True, "sac.target_entropy": -2.0},
        ),
    ]
    program = family.build(family.group(members)[0], TABLE, ToyEnv(), "sac", chunk=1)
    assert isinstance(program.trainer.env, family.ChunkedSteps)  # the training step one member at a time
    assert program.masked_updates and program.trainer.algo.sac_config.critic_layer_norm
    assert not program.trainer.algo.parts.model  # no member uses the model: none is compiled
    # G = 3 first: its rounds 1 and 2 run on it alone
    assert [m.variant for m in program.members] == ["sac", "sac_matched"] and program.layout.index == (1, 0)
    assert program.trainer.algo.slices.rounds == ((0, 2), (0, 1), (0, 1))
    _, batched = assert_members_equal_own_runs(members, chunk=1)
    assert [int(n) for n in batched["update_steps"]] == [60, 60]  # both learned in epoch 2, each at its own G


@pytest.mark.slow  # every variant's whole epoch, vmapped, and five own runs (minutes on 2 cores); the SAC family test covers the mechanism
def test_every_variant_of_the_comparison_is_one_program_equal_to_its_own_runs():
    """IPK-MBPO, an IPK-MBPO that differs in every IPK switch at once (the KL stored at acting time,
    rollouts of the actor alone, ζ_bas fixed, H̄ = −4, Mode II), MBPO at another k and real ratio, SAC and the basic
    controller: one program, each member equal to its own run, model training and rollouts
    included."""
    members = [
        member("ipk", "ipk", "tracking", 0),
        member(
            "ipk_stored_zeta03",
            "ipk",
            "distance",
            2,
            **{
                "ipk.kl_mode": "stored",
                "ipk.rollout_policy": "actor",
                "sac.target_entropy": -4.0,
                "ipk.zeta.zeta_rule": "fixed",
                "ipk.zeta.zeta_fixed": 0.3,
            },
        ),
        member("mbpo_k1", "mbpo", "distance", 1, **{"mbpo.rollout_length": 1, "mbpo.real_ratio": 0.25}),
        member("sac", "sac", "tracking", 3),
        member("basic", "basic", "distance", 4),
    ]
    assert len(family.group(members)) == 1
    program, batched = assert_members_equal_own_runs(members, chunk=2)  # the training step in 3 chunks
    # the fixed rule holds ζ_bas at its value; the dual rule starts from 1 and moves; MBPO and
    # SAC have no ζ; the model is MBPO's and IPK-MBPO's alone, each rollout its own length
    np.testing.assert_allclose(batched["zeta_bas"][1], 0.3, rtol=1e-6)
    assert float(batched["zeta_bas"][0]) > 0.9 and int(batched["model_trainings"][0]) >= 2
    assert np.isnan(batched["zeta_bas"][2:4]).all()
    assert [int(k) for k in batched["rollout_length"]] == [2, 2, 1, 0, 0]
    assert int(batched["model_buffer_size"][3]) == 0 and int(batched["model_buffer_size"][2]) > 0
    assert int(batched["update_steps"][4]) == 0 and np.isnan(batched["eval_q0"][4])  # basic learns nothing
    assert np.isfinite(batched["model_error_h1"][:3]).all() and np.isnan(batched["model_error_h1"][3:]).all()


def test_only_shapes_and_structure_split_the_programs():
    members = [
        member("mbpo", "mbpo", "tracking", 0, **{"mbpo.rollout_length": 2}),
        member("mbpo_k1", "mbpo", "tracking", 0, **{"mbpo.rollout_length": 1}),
        member("mbpo_te4", "mbpo", "distance", 1, **{"mbpo.rollout_length": 2, "sac.target_entropy": -4.0}),
        member("sac", "sac", "tracking", 0),
        member("basic", "basic", "tracking", 0),
        member("ipk", "ipk", "tracking", 0),
        member("ipk_actor", "ipk", "tracking", 0, **{"ipk.rollout_policy": "actor"}),
        member("ipk_tanh", "ipk", "tracking", 0, **{"ipk.zeta.zeta_rule": "tanh"}),
        member("sac_wide", "sac", "tracking", 0, **{"sac.batch_size": 16}),
    ]
    groups = family.group(members)
    assert [[m.variant for m in g] for g in groups] == [
        ["mbpo", "mbpo_k1", "mbpo_te4", "sac", "basic", "ipk", "ipk_actor"],
        ["ipk_tanh"],
        ["sac_wide"],
    ]
    with pytest.raises(ValueError, match="static setting"):
        family.build([members[0], members[-1]], TABLE, ToyEnv(), "mixed")


@pytest.mark.parametrize("together", [0, 1])
def test_models_trained_together_stop_each_by_its_own_rule(together):
    """`ensemble.train_many` (a family's model slice): each model's call equals its own `train`, though
    the calls stop after different numbers of epochs (one after another from the start with
    together 0, batched while more than one trains with 1)."""
    from ipk_jax.agents import ensemble

    config = ensemble.EnsembleConfig(
        members=3, elites=2, hidden=(8,), batch_size=8, max_epochs=12, patience=2, improvement=0.05, lr=1e-2
    )
    keys = jax.random.split(jax.random.key(1), 4)
    inputs = jax.random.normal(keys[0], (3, 64, 11))
    # the first model's targets a function of its inputs, the others' mostly noise: they stop sooner
    noise = jax.random.normal(keys[1], (3, 64, 8)) * jnp.array([0.0, 10.0, 10.0])[:, None, None]
    targets = noise + inputs[..., :8]
    valid = jnp.array([64, 40, 24])
    states = jax.vmap(lambda k: ensemble.init(config, k, 7, 4))(jax.random.split(keys[2], 3))
    train_keys = jax.random.split(keys[3], 3)
    many, fits = jax.jit(ensemble.train_many, static_argnums=(0, 6))(
        config, states, inputs, targets, valid, train_keys, together
    )
    one = jax.jit(ensemble.train, static_argnums=0)
    epochs = []
    for i in range(3):
        state, fit = one(config, jax.tree.map(lambda x: x[i], states), inputs[i], targets[i], valid[i], train_keys[i])
        epochs.append(int(fit["epochs_trained"]))
        for name in fit:
            np.testing.assert_allclose(fits[name][i], fit[name], rtol=1e-5, atol=1e-6, err_msg=name)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a[i], b, rtol=1e-5, atol=1e-6), many.params, state.params)
    assert len(set(epochs)) == 3, epochs  # the calls stopped at three different epochs
