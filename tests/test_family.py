"""The family programs (`ipk_jax.family`): every configuration of a batched program gives the
metrics of its own run, on the toy env (compiles in seconds)."""

from __future__ import annotations

import dataclasses

import jax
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


def assert_members_equal_own_runs(members, epochs=2):
    """One program over `members` gives each member's own-run metrics, epoch by epoch."""
    [members_] = family.group(members)
    program = family.build(members_, TABLE, ToyEnv(), "test")
    state = jax.jit(jax.vmap(program.trainer.init))(program.keys, program.knobs)
    epoch, evaluate = jax.jit(program.trainer.batched_epoch), jax.jit(jax.vmap(program.trainer.evaluate))
    owns = [family.own_trainer(m, toy_env(m.mode), TABLE) for m in members]
    singles = [jax.jit(own.init)(jax.random.key(m.seed)) for own, m in zip(owns, members)]
    for e in range(epochs):
        state, batched = epoch(state)
        batched = {**batched, **evaluate(state, program.eval_keys(e))}
        for i, (own, m) in enumerate(zip(owns, members)):
            singles[i], metrics = jax.jit(own.epoch)(singles[i])
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(m.seed), 0x5EED), e)
            metrics = {**metrics, **jax.jit(own.evaluate)(singles[i], key)}
            for name, value in metrics.items():
                np.testing.assert_allclose(
                    np.asarray(batched[name])[i],
                    np.asarray(value),
                    rtol=2e-3,
                    atol=2e-3,
                    err_msg=f"{m.variant} {m.mode} seed {m.seed}: {name}",
                )
    return batched


def test_sac_family_runs_g_layernorm_entropy_and_mode_as_data():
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
    program = family.build(family.group(members)[0], TABLE, ToyEnv(), "sac")
    assert program.masked_updates and program.trainer.algo.sac_config.critic_layer_norm
    batched = assert_members_equal_own_runs(members)
    assert int(batched["update_steps"][0]) == 60  # both learned in epoch 2, each at its own G


@pytest.mark.slow  # the whole IPK epoch, vmapped (about 30 s on 2 cores); the SAC family test covers the mechanism
def test_ipk_family_runs_kl_mode_and_the_fixed_rule_as_data():
    """The paper's IPK-MBPO beside one member that differs in every IPK switch at once (the KL
    stored at acting time, ζ_bas fixed, H̄ = −4, Mode II): each equals its own run, model
    training and rollouts included."""
    members = [
        member("ipk", "ipk", "tracking", 0),
        member(
            "ipk_stored_zeta03",
            "ipk",
            "distance",
            2,
            **{
                "ipk.kl_mode": "stored",
                "sac.target_entropy": -4.0,
                "ipk.zeta.zeta_rule": "fixed",
                "ipk.zeta.zeta_fixed": 0.3,
            },
        ),
    ]
    batched = assert_members_equal_own_runs(members)
    # the fixed rule holds ζ_bas at its value; the dual rule starts from 1 and moves
    np.testing.assert_allclose(batched["zeta_bas"][1], 0.3, rtol=1e-6)
    assert float(batched["zeta_bas"][0]) > 0.9 and int(batched["model_trainings"][0]) >= 2


@pytest.mark.slow
def test_mbpo_family_equals_own_runs():
    members = [
        member("mbpo", "mbpo", "tracking", 0),
        member("mbpo_te4", "mbpo", "distance", 1, **{"sac.target_entropy": -4.0}),
    ]
    assert_members_equal_own_runs(members)


def test_static_differences_split_the_programs():
    members = [
        member("mbpo", "mbpo", "tracking", 0, **{"mbpo.rollout_length": 2}),
        member("mbpo_k1", "mbpo", "tracking", 0, **{"mbpo.rollout_length": 1}),
        member("mbpo_te4", "mbpo", "distance", 1, **{"mbpo.rollout_length": 2, "sac.target_entropy": -4.0}),
        member("sac", "sac", "tracking", 0),
    ]
    groups = family.group(members)
    assert [[m.variant for m in g] for g in groups] == [["mbpo", "mbpo_te4"], ["mbpo_k1"], ["sac"]]
    with pytest.raises(ValueError, match="static setting"):
        family.build(members[:2], TABLE, ToyEnv(), "mixed")
