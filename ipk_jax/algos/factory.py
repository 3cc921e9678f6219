"""The one place that builds an algorithm from a command's configs, for every entry point (train,
sweep, the comparison, the benchmarks, the robot loop).

Some config values must agree with others: the model buffer and the rollout schedule follow the
epoch length, IPK's augmentation uses the env's action scale and motor travel, MBPO's rollouts end
where the simulator's task ends. They are left None in their own configs and filled here from their
source; an explicit value that disagrees with its source is refused, naming both fields.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from ipk_jax.envs.continuum import EnvConfig

ALGOS = ("basic", "sac", "mbpo", "ipk")


def _agree(section: str, field: str, value, source: str, expected):
    """`expected` where `value` is None; an explicit value must equal it."""
    if value is None:
        return expected
    if value != expected:
        raise ValueError(f"{section}.{field}={value!r} disagrees with {source}={expected!r}; "
                         f"leave {section}.{field} unset (it follows {source})")
    return value


def derive(cmd: Any) -> Any:
    """`cmd` with every derived value filled from its source (idempotent).

    `cmd` is any command dataclass with some of the fields env (an EnvConfig, or a gymnasium id),
    train, mbpo, ipk; the others are left as they are."""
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


def make_algo(cmd: Any, obs_size: int, action_size: int, table=None):
    """The algorithm `cmd.algo` names, with the derived configs (`table`: the prior, for basic/ipk)."""
    from ipk_jax.algos.basic import BasicAlgo
    from ipk_jax.algos.ipk import IPKAlgo
    from ipk_jax.algos.mbpo import MBPOAlgo
    from ipk_jax.algos.sac import SACAlgo

    cmd = derive(cmd)
    if cmd.algo == "basic":
        return BasicAlgo(table_tuple(table), obs_size, action_size)
    if cmd.algo == "sac":
        return SACAlgo(cmd.sac, cmd.sac_algo, obs_size, action_size)
    if cmd.algo == "mbpo":
        return MBPOAlgo(cmd.sac, cmd.sac_algo, cmd.ensemble, cmd.mbpo, obs_size, action_size)
    if cmd.algo == "ipk":
        return IPKAlgo(cmd.sac, cmd.sac_algo, cmd.ensemble, cmd.mbpo, cmd.ipk, table_tuple(table), obs_size,
                       action_size)
    raise ValueError(f"algo {cmd.algo!r} has no jitted trainer; choose one of {list(ALGOS)}")
