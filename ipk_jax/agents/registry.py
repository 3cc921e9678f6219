"""The one place that builds an algorithm from a command's configs, for every entry point (train
sim/gym/real, the sweep, the comparison, the benchmarks), and says which algorithms each offers.

`resolve` turns a command into the concrete one that runs, saved as the run's config.json:
- values that must agree with others are left None in their own configs and filled from their
  source (the model buffer and the rollout schedule follow the epoch length, IPK's augmentation
  uses the env's action scale and motor travel, MBPO's rollouts end where the simulator's task
  ends); an explicit value that disagrees with its source is refused, naming both fields;
- the settings where the algorithms differ are left None and filled from `algo_defaults`, the one
  table of per-algorithm defaults.
A resumed run reads its saved values back, so a default changed in code later never changes it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

from ipk_jax.envs.continuum import ACTION_SIZE, EnvConfig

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
        raise ValueError(
            f"{section}.{field}={value!r} disagrees with {source}={expected!r}; "
            f"leave {section}.{field} unset (it follows {source})"
        )
    return value


LEARNED = ("sac", "mbpo", "ipk")  # the algorithms with a SAC learner and a replay buffer

MODEL_BASED_UPDATES = 5
"""G of MBPO and IPK-MBPO. The paper's table gives no G; MBPO's reference implementation (Janner
et al. 2019) uses 20. On this robot G = 20 made the critics diverge (q_mean 1e4-1e6) with or without
the model, and G = 5 with LayerNorm critics learned best of the settings measured (docs/measurements.md)."""

MBPO_ROLLOUTS = dict(rollout_length=5, real_ratio=0.5)
"""MBPO's rollout length and real ratio. With the paper's k = 20 and real ratio 0.05, 95% of each
batch is model data, wrong exactly where the target jumps (the next waypoint is not in the
observation); k = 5 with half the batch real learned best of the settings measured."""

IPK_TARGET_ENTROPY = -2.0  # the paper's table
IPK_ROLLOUTS = dict(rollout_length=20, real_ratio=0.05)
"""IPK-MBPO's model rollouts: the paper's table (what experiments/results/long_comparison ran)."""


def algo_defaults(algo: str, action_size: int) -> dict[str, dict[str, Any]]:
    """{section: {field: value}}: what `algo` takes where a command leaves a field None. SAC is a
    standard SAC (as Stable-Baselines3's): G = 1, no LayerNorm, target entropy −dim(A)."""
    standard_entropy = -float(action_size)
    return {
        "sac": {
            "sac_algo": dict(updates_per_step=1),
            "sac": dict(critic_layer_norm=False, target_entropy=standard_entropy),
        },
        "mbpo": {
            "sac_algo": dict(updates_per_step=MODEL_BASED_UPDATES),
            "sac": dict(critic_layer_norm=True, target_entropy=standard_entropy),
            "mbpo": MBPO_ROLLOUTS,
        },
        "ipk": {
            "sac_algo": dict(updates_per_step=MODEL_BASED_UPDATES),
            "sac": dict(critic_layer_norm=True, target_entropy=IPK_TARGET_ENTROPY),
            "mbpo": IPK_ROLLOUTS,
        },
    }.get(algo, {})


def with_algo_defaults(algo: str, action_size: int, **configs) -> dict[str, Any]:
    """`configs` (section name -> config) with `algo`'s defaults where a field is None."""
    defaults = algo_defaults(algo, action_size)
    return {
        section: dataclasses.replace(
            config, **{k: v for k, v in defaults.get(section, {}).items() if getattr(config, k) is None}
        )
        for section, config in configs.items()
    }


FOLLOWING = {"mbpo": ("epoch_length",), "ipk": ("action_scale", "motor_travel")}
"""The fields that can only equal their source (`resolve` fills them and refuses another value): a
saved config read back as a new run's settings leaves them out, to follow the new sources."""


def followers_left_to_follow(data: dict) -> dict:
    """A saved config's settings (config.json as data) read back as a new run's: the `FOLLOWING`
    fields left out, so that a new `--train.steps-per-epoch` or env beside the file is followed."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for section, names in FOLLOWING.items():
        if isinstance(data.get(section), dict):
            for name in names:
                data[section].pop(name, None)
    return data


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

        warnings.warn(
            f"sac_algo.learning_starts={starts} >= the run's {last_step} env steps: no gradient "
            f"update will run (lower sac_algo.learning_starts or train longer)",
            SettingsWarning,
            stacklevel=stacklevel,
        )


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
                f">= sac.batch_size"
            )
        # a run seeded --init-from another starts at that run's env steps: init_source checks it
        if getattr(cmd, "init_from", None) is None:
            warn_if_never_learning(cmd, total_env_steps(cmd), stacklevel=4)
    ipk = getattr(cmd, "ipk", None)
    zeta = getattr(ipk, "zeta", None)
    if algo == "ipk" and zeta is not None and not zeta.d0 < 0:
        raise ValueError(
            f"ipk.zeta.d0={zeta.d0!r} must be < 0: the KL is >= 0, so with D0 >= 0 the dual step "
            f"zeta_lr*(KL + D0) is never negative and zeta_bas can only grow (the paper uses -1.5)"
        )


def command_action_size(cmd: Any) -> int:
    """Action dimensions of `cmd`'s env: the robot's motors, or a gymnasium env's Box (made to read it)."""
    if isinstance(getattr(cmd, "env", None), EnvConfig) or not hasattr(cmd, "env"):
        return ACTION_SIZE
    from ipk_jax.loops.host import make_gym_env

    env = make_gym_env(cmd.env, cmd.run.seed)
    try:
        return int(env.action_space.shape[0])
    finally:
        env.close()


def resolve(cmd: Any, action_size: int | None = None) -> Any:
    """The concrete command `cmd` runs as (idempotent): every derived value filled from its source,
    the algorithm's defaults where a field is None (`algo_defaults`; `action_size`: the env's, read
    from it when None), the cross-field rules checked (`check`).

    `cmd` is any command dataclass with some of the fields env (an EnvConfig, or a gymnasium id),
    train, sac, sac_algo, mbpo, ipk; the others are left as they are."""
    check(cmd)
    algo = getattr(cmd, "algo", None)
    if algo in LEARNED:
        size = command_action_size(cmd) if action_size is None else action_size
        cmd = dataclasses.replace(
            cmd,
            **with_algo_defaults(
                algo, size, **{section: getattr(cmd, section) for section in algo_defaults(algo, size)}
            ),
        )
    changes = {}
    sim_env = getattr(cmd, "env", None) if isinstance(getattr(cmd, "env", None), EnvConfig) else None
    mbpo = getattr(cmd, "mbpo", None)
    if mbpo is not None:
        steps = cmd.train.steps_per_epoch if hasattr(cmd, "train") else None
        epoch_length = (
            mbpo.epoch_length
            if steps is None
            else _agree("mbpo", "epoch_length", mbpo.epoch_length, "train.steps_per_epoch", steps)
        )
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


SIGN_TABLE_UNUSED = ((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))
"""The prior's table for a simulator run of SAC or MBPO, which has no calibrated prior: the one
learner computes its prior parts for every variant, but SAC's and MBPO's results never depend on
them (ζ_bas ≡ 0: the actor's own action, no MBPO halves, a KL weighted 0)."""


def make_algo(cmd: Any, obs_size: int, action_size: int, table=None, masked_updates: bool = False, parts=None):
    """The algorithm `cmd.algo` names, with the derived configs (`table`: the prior, for basic/ipk).
    `masked_updates`: see `SACAlgo.masked_updates`; `parts`: see `IPKAlgo.parts` (both for the
    family programs of `ipk_jax.family`).

    On the simulator every algorithm is a variant of the one learner (`IPKAlgo.variant`,
    docs/method.md §6.10), so that one compiled program runs the whole comparison; gymnasium envs and
    the robot run SAC and MBPO as their own classes, and the basic controller as its own."""
    from ipk_jax.agents.basic import BasicAlgo
    from ipk_jax.agents.ipk.agent import IPKAlgo
    from ipk_jax.agents.mbpo.agent import MBPOAlgo
    from ipk_jax.agents.sac.agent import SACAlgo

    cmd = resolve(cmd, action_size)
    if getattr(type(cmd), "one_learner", False) and cmd.algo in ALGOS:
        if table is None and cmd.algo in ("basic", "ipk"):
            raise ValueError(f"{cmd.algo} acts on the calibrated prior: pass its table")
        # the parts a variant does not use take IPK-MBPO's settings: they are never consulted
        sections = with_algo_defaults("ipk", action_size, sac=cmd.sac, sac_algo=cmd.sac_algo, mbpo=cmd.mbpo)
        return IPKAlgo(
            sections["sac"],
            sections["sac_algo"],
            cmd.ensemble,
            sections["mbpo"],
            cmd.ipk,
            table_tuple(SIGN_TABLE_UNUSED if table is None else table),
            obs_size,
            action_size,
            masked_updates,
            variant=cmd.algo,
            parts=parts,
        )
    if cmd.algo == "basic":
        return BasicAlgo(table_tuple(table), obs_size, action_size)
    if cmd.algo == "sac":
        return SACAlgo(cmd.sac, cmd.sac_algo, obs_size, action_size, masked_updates)
    if cmd.algo == "mbpo":
        return MBPOAlgo(cmd.sac, cmd.sac_algo, cmd.ensemble, cmd.mbpo, obs_size, action_size, masked_updates)
    if cmd.algo == "ipk":
        return IPKAlgo(
            cmd.sac,
            cmd.sac_algo,
            cmd.ensemble,
            cmd.mbpo,
            cmd.ipk,
            table_tuple(table),
            obs_size,
            action_size,
            masked_updates,
        )
    raise ValueError(f"algo {cmd.algo!r} has no jitted trainer; choose one of {list(ALGOS)}")
