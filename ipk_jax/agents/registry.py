"""The one place that builds an algorithm from a command's configs, for every entry point (train
sim/gym/real, the sweep, the comparison, the benchmarks), and says which algorithms each offers.

Some config values must agree with others: the model buffer and the rollout schedule follow the
epoch length, IPK's augmentation uses the env's action scale and motor travel, MBPO's rollouts end
where the simulator's task ends. They are left None in their own configs and filled here from their
source; an explicit value that disagrees with its source is refused, naming both fields.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

from ipk_jax.envs.continuum import EnvConfig

# The algorithms with the interface of `ipk_jax.agents.base`: they run in the jitted epoch, in the
# gymnasium host loop and on the robot alike.
ALGOS = ("basic", "sac", "mbpo", "ipk")
# What each entry point offers. basic and ipk need the continuum robot's calibrated prior, so not
# gymnasium envs; PILCO runs whole episodes through its own host loop (`ipk_jax.loops.pilco`), on
# environments that reset on request, so not on the robot.
SimAlgo = Literal["ipk", "basic", "sac", "mbpo", "pilco"]
GymAlgo = Literal["sac", "mbpo", "pilco"]
RealAlgo = Literal["basic", "sac", "mbpo", "ipk"]


def offered(menu) -> tuple[str, ...]:
    """The names of a menu (SimAlgo, GymAlgo, RealAlgo)."""
    return get_args(menu)


def _agree(section: str, field: str, value, source: str, expected):
    """`expected` where `value` is None; an explicit value must equal it."""
    if value is None:
        return expected
    if value != expected:
        raise ValueError(f"{section}.{field}={value!r} disagrees with {source}={expected!r}; "
                         f"leave {section}.{field} unset (it follows {source})")
    return value


LEARNED = ("sac", "mbpo", "ipk")  # the algorithms with a SAC learner and a replay buffer


class SettingsWarning(UserWarning):
    """Settings that are allowed but make part of a run do nothing."""


def total_env_steps(cmd: Any) -> int | None:
    """Env steps a run of `cmd` takes at most: epochs x steps per epoch, or (the robot) episodes x
    task length; None where the command has neither."""
    train = getattr(cmd, "train", None)
    if train is not None and hasattr(train, "epochs") and hasattr(train, "steps_per_epoch"):
        return int(train.epochs) * int(train.steps_per_epoch)
    env = getattr(cmd, "env", None)
    if hasattr(cmd, "episodes") and isinstance(env, EnvConfig):
        return int(cmd.episodes) * int(env.task_length)
    return None


def warn_if_never_learning(cmd: Any, last_step: int | None, stacklevel: int = 2) -> None:
    """SettingsWarning where `cmd`'s run ends (at env step `last_step`) before learning_starts."""
    starts = cmd.sac_algo.learning_starts
    if last_step is not None and starts >= last_step:
        import warnings

        warnings.warn(f"sac_algo.learning_starts={starts} >= the run's {last_step} env steps: no gradient "
                      f"update will run (lower sac_algo.learning_starts or train longer)",
                      SettingsWarning, stacklevel=stacklevel)


def check(cmd: Any) -> None:
    """The rules that join fields of different configs (each config checks its own fields).

    Raises ValueError naming the fields and what is allowed; warns (SettingsWarning) where a
    setting is allowed but makes part of the run do nothing."""
    algo = getattr(cmd, "algo", None)
    sac, sac_algo = getattr(cmd, "sac", None), getattr(cmd, "sac_algo", None)
    if algo in LEARNED and sac is not None and sac_algo is not None:
        if sac_algo.replay_capacity < sac.batch_size:
            raise ValueError(
                f"sac_algo.replay_capacity={sac_algo.replay_capacity} is below sac.batch_size={sac.batch_size}: "
                f"the buffer never holds a batch, so no update would run; sac_algo.replay_capacity must be "
                f">= sac.batch_size")
        # a run seeded --init-from another starts at that run's env steps: init_source checks it
        if getattr(cmd, "init_from", None) is None:
            warn_if_never_learning(cmd, total_env_steps(cmd), stacklevel=4)
    ipk = getattr(cmd, "ipk", None)
    zeta = getattr(ipk, "zeta", None)
    if algo == "ipk" and zeta is not None and not zeta.d0 < 0:
        raise ValueError(
            f"ipk.zeta.d0={zeta.d0!r} must be < 0: the KL is >= 0, so with D0 >= 0 the dual step "
            f"zeta_lr*(KL + D0) is never negative and zeta_bas can only grow (the paper uses -1.5)")


def derive(cmd: Any) -> Any:
    """`cmd` with every derived value filled from its source (idempotent), its cross-field rules
    checked (`check`).

    `cmd` is any command dataclass with some of the fields env (an EnvConfig, or a gymnasium id),
    train, mbpo, ipk; the others are left as they are."""
    check(cmd)
    changes = {}
    sim_env = getattr(cmd, "env", None) if isinstance(getattr(cmd, "env", None), EnvConfig) else None
    mbpo = getattr(cmd, "mbpo", None)
    if mbpo is not None:
        steps = cmd.train.steps_per_epoch if hasattr(cmd, "train") else None
        epoch_length = mbpo.epoch_length if steps is None else _agree(
            "mbpo", "epoch_length", mbpo.epoch_length, "train.steps_per_epoch", steps)
        view_limit = mbpo.view_limit
        if view_limit is None and sim_env is not None:
            view_limit = sim_env.reward.out_of_view
        changes["mbpo"] = dataclasses.replace(mbpo, epoch_length=epoch_length, view_limit=view_limit)
    ipk = getattr(cmd, "ipk", None)
    if ipk is not None and sim_env is not None:
        changes["ipk"] = dataclasses.replace(
            ipk,
            action_scale=_agree("ipk", "action_scale", ipk.action_scale, "env.action_scale", sim_env.action_scale),
            motor_travel=_agree("ipk", "motor_travel", ipk.motor_travel, "env.motor_travel", sim_env.motor_travel),
        )
    return dataclasses.replace(cmd, **changes)


def table_tuple(table) -> tuple:
    """The calibrated 4x2 prior as nested tuples of floats (static and hashable)."""
    return tuple(tuple(float(x) for x in row) for row in table)


def make_algo(cmd: Any, obs_size: int, action_size: int, table=None, masked_updates: bool = False):
    """The algorithm `cmd.algo` names, with the derived configs (`table`: the prior, for basic/ipk).
    `masked_updates`: see `SACAlgo.masked_updates` (the family programs of `ipk_jax.family`)."""
    from ipk_jax.agents.basic import BasicAlgo
    from ipk_jax.agents.ipk.agent import IPKAlgo
    from ipk_jax.agents.mbpo.agent import MBPOAlgo
    from ipk_jax.agents.sac.agent import SACAlgo

    cmd = derive(cmd)
    if cmd.algo == "basic":
        return BasicAlgo(table_tuple(table), obs_size, action_size)
    if cmd.algo == "sac":
        return SACAlgo(cmd.sac, cmd.sac_algo, obs_size, action_size, masked_updates)
    if cmd.algo == "mbpo":
        return MBPOAlgo(cmd.sac, cmd.sac_algo, cmd.ensemble, cmd.mbpo, obs_size, action_size, masked_updates)
    if cmd.algo == "ipk":
        return IPKAlgo(cmd.sac, cmd.sac_algo, cmd.ensemble, cmd.mbpo, cmd.ipk, table_tuple(table), obs_size,
                       action_size, masked_updates)
    raise ValueError(f"algo {cmd.algo!r} has no jitted trainer; choose one of {list(ALGOS)}")
