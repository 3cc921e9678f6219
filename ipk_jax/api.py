"""The Python API: train a run from a command and load a trained policy from its run directory.

    import ipk_jax
    run_dir, policy = ipk_jax.train("gym", {"env": "Pendulum-v1", "train.epochs": 1})
    policy = ipk_jax.load(run_dir)          # the latest checkpoint; policy.config is the run's command
    action = policy(obs)                    # numpy in and out, one observation or a batch

Both build everything through the same pieces as `python -m ipk_jax.train`: the saved config is
read by `ipk_jax.resume.saved_command`, the algorithm made by `ipk_jax.agents.registry.make_algo`,
the state restored (and verified) by `ipk_jax.checkpoint.restore`.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Mapping

import numpy as np

POLICIES = ("fused", "actor")


def command(name_or_cmd: Any = "sim", settings: Mapping[str, Any] | None = None):
    """A train command: `name_or_cmd` is "sim", "gym" or "real" (its defaults) or a command
    dataclass; `settings` replaces dotted settings as the flags name them, with '_' ("train.epochs",
    "sac_algo.learning_starts"). ValueError names an unknown command or setting."""
    from ipk_jax import resume
    from ipk_jax import runs as cli

    if isinstance(name_or_cmd, str):
        if name_or_cmd not in cli.COMMANDS:
            raise ValueError(f"command must be one of {list(cli.COMMANDS)}, got {name_or_cmd!r}")
        cmd = cli.COMMANDS[name_or_cmd]()
    elif type(name_or_cmd) in cli.COMMAND_NAMES:
        cmd = name_or_cmd
    else:
        raise ValueError(
            f"command must be one of {list(cli.COMMANDS)} or a command dataclass, got {type(name_or_cmd).__name__}"
        )
    if settings is not None and not isinstance(settings, Mapping):
        raise ValueError(
            f"settings must be a mapping of dotted names to values, such as "
            f"{{'train.epochs': 3}}, got {type(settings).__name__}"
        )
    settings = {str(k).replace("-", "_"): v for k, v in (settings or {}).items()}
    known = set(resume.leaf_settings(cmd)) | {"resume"}
    unknown = sorted(set(settings) - known)
    if unknown:
        raise ValueError(
            f"unknown setting(s) {unknown} for `{cli.COMMAND_NAMES[type(cmd)]}`; "
            f"settings are dotted names such as {sorted(known)[:6]} ..."
        )
    from ipk_jax import validate

    validate.check_settings(type(cmd), settings)  # each value's type and range, before a config is built
    settings = {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}
    if "resume" in settings and settings["resume"] is not None:
        settings["resume"] = pathlib.Path(settings["resume"])
    return resume.with_settings(cmd, settings)  # each config checks its own fields here


def train(
    name_or_cmd: Any = "sim", settings: Mapping[str, Any] | None = None, *, policy: str = "fused"
) -> tuple[pathlib.Path, "Policy"]:
    """Train (or, with the setting "resume", continue) a run as `python -m ipk_jax.train` does;
    returns (run directory, its trained policy, see `load`). A bad setting raises ValueError before
    anything is written."""
    from ipk_jax import compile_cache
    from ipk_jax import runs as cli

    compile_cache.configure_xla_flags()  # before JAX starts its backend (validation reads the device's memory)
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {list(POLICIES)}, got {policy!r}")
    cmd = command(name_or_cmd, settings)
    if isinstance(cmd, cli.RealCommand):
        raise ValueError("the `real` command runs the robot loop; start it with `python -m ipk_jax.train real`")
    cmd, env = cli.prepared(cmd)  # as the command line does, before anything is written
    compile_cache.enable()
    run_dir = cli.execute(cmd, env)
    return run_dir, load(run_dir, policy=policy)


@dataclasses.dataclass
class Policy:
    """A trained policy: `policy(obs)` -> the deterministic action, numpy in and out, for one
    observation `(obs_size,)` or a batch `(n, obs_size)`, in the env's action units (a gymnasium
    env's Box bounds; [-1, 1] on the simulator).

    `kind` is "fused" (IPK: the fusion controller, what the run evaluates as eval_return; every
    other algorithm: its one policy) or "actor" (IPK: the learned actor alone). `config` is the
    run's command (`config.env`, `config.sac`, ...); `epoch` the checkpoint's."""

    run_dir: pathlib.Path
    command_name: str
    config: Any
    kind: str
    algo: Any
    agent: Any
    epoch: int
    action_low: np.ndarray
    action_high: np.ndarray
    _act: Any = dataclasses.field(default=None, repr=False)

    def __post_init__(self):
        import jax

        fn = self.algo.eval_actor if self.kind == "actor" else self.algo.eval_act
        self._act = jax.jit(nan_where_not_finite(fn))

    @property
    def label(self) -> str:
        """ "IPK-MBPO (fused)", "IPK-MBPO (actor alone)", "SAC", ... (for captions and legends)."""
        from ipk_jax.plot import NAMES

        name = NAMES.get(self.config.algo, self.config.algo)
        return f"{name} ({'actor alone' if self.kind == 'actor' else 'fused'})" if self.config.algo == "ipk" else name

    @property
    def obs_size(self) -> int:
        return int(self.algo.obs_size)

    def act_jax(self, obs, key):
        """The algorithm's deterministic actions in [-1, 1] for a batch `(n, obs_size)` of JAX
        observations (jitted, for loops that stay in JAX, inside a caller's jit too). It cannot
        refuse what it cannot act on as `policy(obs)` does: a row of `obs` holding a NaN or an
        infinity gets NaN for every action value (`nan_where_not_finite`), never a plausible
        action; test `jnp.isnan(action).any(-1)` before sending one to an env or a robot."""
        return self._act(self.agent, obs, key)

    def __call__(self, obs, key=None) -> np.ndarray:
        """The action for `obs` (real numbers, all finite: a NaN, an infinity, a complex or a bool
        array is refused with ValueError rather than acted on). `key` (a JAX key) draws the random
        motor choice inside the basic controller (the fused controller and the basic one); None
        uses a fixed key."""
        import jax
        import jax.numpy as jnp

        from ipk_jax.loops.host import to_env_action

        raw = np.asarray(obs)
        if raw.dtype == bool or not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
            raise ValueError(f"obs must hold real numbers (an integer or floating dtype), got dtype {raw.dtype}")
        with np.errstate(over="ignore"):  # a value beyond float32's range becomes inf, refused below
            x = raw.astype(np.float32)
        if not np.all(np.isfinite(x)):
            raise ValueError(
                f"obs holds {np.size(x) - np.count_nonzero(np.isfinite(x))} non-finite value(s) "
                f"(NaN or inf, or beyond float32's range): a policy cannot act on them"
            )
        if x.ndim not in (1, 2) or x.shape[-1] != self.obs_size:
            raise ValueError(f"obs must have shape ({self.obs_size},) or (n, {self.obs_size}), got {x.shape}")
        key = jax.random.key(0) if key is None else key
        action = np.asarray(self.act_jax(jnp.asarray(x.reshape(-1, self.obs_size)), key))
        action = to_env_action(action, self.action_low, self.action_high)
        return action[0] if x.ndim == 1 else action


def nan_where_not_finite(act):
    """`act(agent, obs, key)` with every action value NaN in the rows of `obs` that hold a NaN or
    an infinity: a network turns them into NaN on its own, a rule (the basic controller's sign
    tests) into a plausible action on some motors, which this never lets out."""
    import jax.numpy as jnp

    def safe(agent, obs, key):
        action = act(agent, obs, key)
        return jnp.where(jnp.all(jnp.isfinite(obs), axis=-1, keepdims=True), action, jnp.nan)

    return safe


def _prior_table(path: pathlib.Path) -> np.ndarray:
    prior = path / "prior.json"
    if not prior.is_file():
        raise ValueError(f"{path}: no prior.json (an IPK or basic run saves its calibrated prior there)")
    from ipk_jax.rundir import read_prior

    return read_prior(prior)  # a damaged one is named


def saved(path: pathlib.Path) -> tuple[str, Any]:
    """(command name, command) of the run in `path` (`ipk_jax.resume.saved_command`); ValueError
    when it is no run directory."""
    from ipk_jax import resume
    from ipk_jax import runs as cli

    try:
        return resume.saved_command(path, cli.COMMANDS)
    except ValueError as err:  # its messages are worded for --resume
        raise ValueError(str(err).replace(f"--resume {path}", str(path))) from None


def load(run_dir, policy: str = "fused") -> Policy:
    """The policy of the run in `run_dir` at its latest intact checkpoint (a basic run: its
    calibrated prior). `policy`: "fused" or "actor" (the actor alone, IPK runs only).
    ValueError, naming what is wrong, for a directory that is no run or holds no checkpoint."""
    import jax

    from ipk_jax import checkpoint, compile_cache
    from ipk_jax.agents.registry import make_algo, resolve

    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {list(POLICIES)}, got {policy!r}")
    compile_cache.configure_xla_flags()  # before JAX starts its backend
    path = pathlib.Path(run_dir)
    name, cmd = saved(path)
    if name == "real":
        raise ValueError(f"{path}: a `real` run; load() reads `sim` and `gym` runs")
    if cmd.algo == "pilco":
        raise ValueError(
            f"{path}: a pilco run (GP policy, host-side iterations); load() reads basic, sac, mbpo and ipk runs"
        )
    if policy == "actor" and cmd.algo != "ipk":
        raise ValueError(
            f"policy='actor' is IPK's learned actor alone; {path} is a `{cmd.algo}` run "
            f"(use policy='fused', its one policy)"
        )
    key = jax.random.key(cmd.run.seed)
    if name == "sim":
        from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE

        obs_size, action_size = OBS_SIZE, ACTION_SIZE
        low, high = -np.ones(action_size, np.float32), np.ones(action_size, np.float32)
    else:
        from ipk_jax.loops.host import make_gym_env

        env = make_gym_env(cmd.env, cmd.run.seed)
        obs_size, action_size = env.observation_space.shape[0], env.action_space.shape[0]
        low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
        env.close()
    cmd = resolve(cmd, action_size)  # with the env's action size: no second env made to read it
    table = _prior_table(path) if cmd.algo in ("ipk", "basic") else None
    algo = make_algo(cmd, obs_size, action_size, table)
    if cmd.algo == "basic":  # no learned state: the calibrated prior is the policy
        return Policy(path, name, cmd, policy, algo, algo.init(key), 0, low, high)
    ckpt = path / "checkpoints"
    if not checkpoint.all_steps(ckpt):
        raise ValueError(f"{path}: no checkpoint (the run stopped before its first epoch was saved)")
    # The checkpoint holds the trainer's whole state; its agent is the policy's.
    template = jax.eval_shape(_trainer_init(name, cmd, algo), key)
    state, meta = checkpoint.restore(ckpt, template)
    return Policy(path, name, cmd, policy, algo, state.agent, int(meta.get("epoch", 0)), low, high)


def _trainer_init(name: str, cmd, algo):
    """The `init` whose state the run's checkpoints hold (the simulator trainer's or the host loop's)."""
    if name == "sim":
        from ipk_jax.envs import ContinuumEnv
        from ipk_jax.loops.sim import Trainer

        return Trainer(ContinuumEnv(cmd.env), algo, cmd.train).init
    import functools

    from ipk_jax.loops.host import init_state

    return functools.partial(init_state, algo)
