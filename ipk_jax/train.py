"""Command line.

  python -m ipk_jax.train sim                         IPK-MBPO (the paper's method) on the simulator
  python -m ipk_jax.train sim --algo basic            the basic controller on the simulator
  python -m ipk_jax.train sim --algo sac|mbpo         the baselines, trained end to end in JAX (MJX envs)
  python -m ipk_jax.train gym --env Pendulum-v1       SAC through the host loop on a gymnasium env
  ... --resume RUN_DIR                                continue a run from its last checkpoint

Every component has its own config dataclass; `--help` on a subcommand lists every field.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time
from typing import Any, Literal

import tyro

from ipk_jax import compile_cache

compile_cache.configure_xla_flags()  # before anything starts the JAX backend

from ipk_jax.agents.ensemble import EnsembleConfig  # noqa: E402
from ipk_jax.agents.sac import SACConfig
from ipk_jax.algos.ipk import IPKConfig
from ipk_jax.agents.pilco import PilcoConfig  # noqa: E402
from ipk_jax.algos.mbpo import MBPOConfig
from ipk_jax.algos.pilco import PilcoAlgoConfig  # noqa: E402
from ipk_jax.algos.sac import SACAlgoConfig
from ipk_jax.envs.continuum import EnvConfig
from ipk_jax.robot.loop import RealCommand  # noqa: E402
from ipk_jax.trainer import TrainConfig  # noqa: E402


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """Calibration of the prior: which way each motor moves the target image."""

    drive_steps: int = 5
    """Control steps each motor is driven '+' during calibration."""
    threshold: float = 0.3
    """An image axis counts for a motor if it carries this fraction of the motor's largest response."""

    def __post_init__(self):
        if self.drive_steps < 1:
            raise ValueError(f"prior.drive_steps must be >= 1, got {self.drive_steps}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"prior.threshold must be in (0, 1), got {self.threshold}")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Where a run writes and how it reports."""

    seed: int = 0
    """Seed of every random draw of the run."""
    root: pathlib.Path = pathlib.Path("runs")
    """Run directories are created under this folder."""
    dir: pathlib.Path | None = None
    """Exact run directory (default: <root>/<algo>-<env>-<timestamp>)."""
    progress: bool = True
    """Show a progress bar."""
    episodes: int = 3
    """Episodes to run (basic controller only)."""
    overwrite: bool = False
    """Let a fresh run use a --run.dir that already holds a run, removing that run's files
    (config, metrics, TensorBoard events, checkpoints) first. Without it such a directory is refused."""

    def __post_init__(self):
        if self.episodes < 1:
            raise ValueError(f"run.episodes must be >= 1, got {self.episodes}")


@dataclasses.dataclass(frozen=True)
class SimCommand:
    """Train or run a controller on the simulated continuum robot (MJX)."""

    algo: Literal["ipk", "basic", "sac", "mbpo", "pilco"] = "ipk"
    """Algorithm: ipk (IPK-MBPO, the paper's method), basic (the rule-based prior controller), sac,
    mbpo or pilco."""
    env: EnvConfig = EnvConfig()
    prior: PriorConfig = PriorConfig()
    sac: SACConfig = SACConfig()
    sac_algo: SACAlgoConfig = SACAlgoConfig()
    ensemble: EnsembleConfig = EnsembleConfig()
    mbpo: MBPOConfig = MBPOConfig()
    ipk: IPKConfig = IPKConfig()
    pilco: PilcoConfig = PilcoConfig()
    pilco_algo: PilcoAlgoConfig = PilcoAlgoConfig()
    train: TrainConfig = TrainConfig()
    run: RunConfig = RunConfig()
    resume: pathlib.Path | None = None
    """Continue the run in this directory from its last checkpoint (its saved config is used;
    only --train.epochs may be raised)."""


@dataclasses.dataclass(frozen=True)
class GymCommand:
    """Train on a gymnasium environment through the host loop (the env is stepped in Python)."""

    env: str = "Pendulum-v1"
    """Gymnasium id of an env with Box observation and action spaces."""
    algo: Literal["sac", "mbpo", "pilco"] = "sac"
    """Algorithm: sac, mbpo or pilco."""
    sac: SACConfig = SACConfig()
    sac_algo: SACAlgoConfig = SACAlgoConfig(updates_per_step=1, initial_exploration=1000, learning_starts=1000)
    ensemble: EnsembleConfig = EnsembleConfig()
    mbpo: MBPOConfig = MBPOConfig()
    pilco: PilcoConfig = PilcoConfig()
    pilco_algo: PilcoAlgoConfig = PilcoAlgoConfig()
    train: TrainConfig = TrainConfig(epochs=15, steps_per_epoch=1000, eval_episodes=5)
    run: RunConfig = RunConfig()
    resume: pathlib.Path | None = None
    """Continue the run in this directory from its last checkpoint."""


COMMANDS = {"sim": SimCommand, "gym": GymCommand, "real": RealCommand}


def from_jsonable(cls, data: Any):
    """Rebuild a (nested) config dataclass from its JSON form."""
    if dataclasses.is_dataclass(cls) and isinstance(data, dict):
        hints = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for name, value in data.items():
            if name not in hints:
                raise ValueError(f"saved config has an unknown field {cls.__name__}.{name}")
            default = getattr(cls(), name) if name in hints else None
            field_cls = type(default) if dataclasses.is_dataclass(default) else None
            if field_cls is not None:
                kwargs[name] = from_jsonable(field_cls, value)
            elif isinstance(value, list):
                kwargs[name] = tuple(value)
            elif isinstance(default, pathlib.Path) or (name in ("root", "dir", "resume") and value is not None):
                kwargs[name] = pathlib.Path(value)
            else:
                kwargs[name] = value
        return cls(**kwargs)
    return data


def resumed_command(cmd):
    """The saved command of the run being resumed, with the new epoch count."""
    saved = json.loads((pathlib.Path(cmd.resume) / "config.json").read_text())
    saved.pop("resume", None)
    old = from_jsonable(type(cmd), saved)
    train = dataclasses.replace(old.train, epochs=max(cmd.train.epochs, old.train.epochs))
    return dataclasses.replace(old, train=train, resume=cmd.resume)


def run_basic(cmd: SimCommand) -> pathlib.Path:
    """Calibrate the prior on the simulator, then run the basic controller; returns the run dir."""
    import jax
    import numpy as np
    from tqdm import tqdm

    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.priors import basic_action, calibrate
    from ipk_jax.rollout import EnvRunner, calibration_fns

    run = opened_run_dir(cmd, f"basic-sim-{cmd.env.mode}")
    run.write_json("config.json", cmd)
    key = jax.random.key(cmd.run.seed)
    calib_key, key = jax.random.split(key)

    env = ContinuumEnv(cmd.env)
    print(f"run directory: {run.path}\ncompiling the environment step (cached after the first run)...", flush=True)
    t0 = time.perf_counter()
    calibration = calibrate(*calibration_fns(env, calib_key), drive_steps=cmd.prior.drive_steps, threshold=cmd.prior.threshold)
    print(f"calibrated the prior in {time.perf_counter() - t0:.1f} s:\n{calibration.table}", flush=True)
    run.write_json("prior.json", {"table": calibration.table, "response": calibration.response})

    table = jax.numpy.asarray(calibration.table)
    runner = EnvRunner(env, lambda obs, k: basic_action(table, obs, k))
    rows = []
    total_steps = cmd.run.episodes * cmd.env.task_length
    with tqdm(total=total_steps, disable=not cmd.run.progress, unit="step", desc="basic") as bar:
        for episode in range(cmd.run.episodes):
            key, sub = jax.random.split(key)
            stats = runner.episode(sub, episode, on_step=lambda: bar.update(1))
            rows.append(dataclasses.asdict(stats))
            run.write_csv("episodes.csv", rows)
            bar.set_postfix(ret=f"{stats.episode_return:.1f}", len=stats.task_length)
            tqdm.write(
                f"episode {episode}: return {stats.episode_return:8.2f}  task length {stats.task_length:3d}  "
                f"waypoints {stats.waypoints:2d}  ({stats.outcome})"
            )
    returns = np.array([r["episode_return"] for r in rows])
    lengths = np.array([r["task_length"] for r in rows])
    print(f"mean return {returns.mean():.2f} ± {returns.std():.2f}, mean task length {lengths.mean():.1f}")
    print(f"wrote {run.path / 'episodes.csv'}")
    return run.path


def opened_run_dir(cmd, name: str):
    """The command's run directory, locked by this process (see `ipk_jax.run_loop.open_run_dir`);
    a directory that is busy or (for a fresh run) not empty stops with exit 2 and the reason."""
    from ipk_jax.run_loop import open_run_dir

    try:
        return open_run_dir(cmd.run.root, cmd.run.dir, getattr(cmd, "resume", None), name,
                            overwrite=cmd.run.overwrite)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def make_algo(cmd, obs_size: int, action_size: int, table=None):
    """The algorithm a command asks for (`table`: the calibrated prior, for ipk)."""
    from ipk_jax.algos import factory

    return factory.make_algo(cmd, obs_size, action_size, table)


def calibrated_prior(cmd: SimCommand, env, run) -> "np.ndarray":
    """The prior table: calibrated on the simulator (saved to prior.json), or read back on resume."""
    import jax
    import numpy as np

    from ipk_jax.priors import calibrate
    from ipk_jax.rollout import calibration_fns

    path = run.path / "prior.json"
    if cmd.resume is not None and path.exists():
        return np.asarray(json.loads(path.read_text())["table"], np.float32)
    print("calibrating the prior (compiles the env step, cached after the first run)...", flush=True)
    key = jax.random.fold_in(jax.random.key(cmd.run.seed), 1)
    calibration = calibrate(*calibration_fns(env, key), drive_steps=cmd.prior.drive_steps, threshold=cmd.prior.threshold)
    run.write_json("prior.json", {"table": calibration.table, "response": calibration.response})
    print(f"prior (motor image directions, w l):\n{calibration.table}", flush=True)
    return calibration.table


def sim_epoch_runner(cmd: SimCommand, run=None):
    """The jitted trainer for `sim --algo ipk|sac|mbpo`, wrapped for the host epoch loop."""
    import jax

    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.run_loop import EpochRunner
    from ipk_jax.trainer import Trainer

    env = ContinuumEnv(cmd.env)
    if cmd.algo == "pilco":  # host-side iterations (fit, optimise, one episode), not a jitted epoch
        from ipk_jax.algos.pilco import sim_runner

        return sim_runner(env, cmd.pilco, cmd.pilco_algo, cmd.train.eval_episodes)
    table = calibrated_prior(cmd, env, run) if cmd.algo == "ipk" else None
    trainer = Trainer(env, make_algo(cmd, env.obs_size, env.action_size, table), cmd.train)
    return EpochRunner(
        init=jax.jit(trainer.init),
        epoch=jax.jit(trainer.epoch),
        evaluate=jax.jit(trainer.evaluate) if cmd.train.eval_episodes else None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=cmd.train.steps_per_epoch,
        params_of=lambda s: s.agent.sac,
    )


def gym_epoch_runner(cmd: GymCommand):
    from ipk_jax.host_loop import HostTrainer, make_gym_env
    from ipk_jax.run_loop import EpochRunner

    if cmd.algo == "pilco":
        from ipk_jax.algos.pilco import gym_runner

        make_gym_env(cmd.env, cmd.run.seed)  # checks the id and spaces up front
        return gym_runner(cmd.env, cmd.pilco, cmd.pilco_algo, cmd.run.seed, cmd.train.eval_episodes)
    env = make_gym_env(cmd.env, cmd.run.seed)
    algo = make_algo(cmd, env.observation_space.shape[0], env.action_space.shape[0])
    trainer = HostTrainer(env, algo, cmd.train.steps_per_epoch, cmd.train.eval_episodes, cmd.run.seed)
    return EpochRunner(
        init=trainer.init,
        epoch=trainer.epoch,
        evaluate=trainer.evaluate if cmd.train.eval_episodes else None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=cmd.train.steps_per_epoch,
        params_of=lambda s: s.agent.sac,
    )


def run_training(cmd) -> pathlib.Path:
    from ipk_jax.run_loop import run_epochs

    if cmd.resume is not None:
        cmd = resumed_command(cmd)
    sim = isinstance(cmd, SimCommand)
    name = f"{cmd.algo}-sim-{cmd.env.mode}" if sim else f"{cmd.algo}-{cmd.env}"
    run = opened_run_dir(cmd, name)
    run.write_json("config.json", cmd)
    print(f"run directory: {run.path}", flush=True)
    runner = sim_epoch_runner(cmd, run) if sim else gym_epoch_runner(cmd)
    if sim:
        print("compiling the training epoch (cached after the first run)...", flush=True)
    run_epochs(runner, run, cmd.train.epochs, cmd.run.seed, resume=cmd.resume is not None,
               progress=cmd.run.progress, desc=name)
    print(f"wrote {run.path / 'metrics.csv'} and {run.path / 'returns.png'}")
    return run.path


def main(argv: list[str] | None = None) -> None:
    try:
        cmd = tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv)
        if cmd.resume is not None and not (pathlib.Path(cmd.resume) / "config.json").exists():
            raise ValueError(f"--resume {cmd.resume}: not a run directory (no config.json)")
        from ipk_jax.algos.factory import derive

        cmd = derive(cmd)  # values that follow others, checked before anything compiles
    except ValueError as err:  # config validation: say which field is wrong, before any compiling
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    compile_cache.enable()
    from ipk_jax.run_loop import TrainingDiverged

    try:
        if isinstance(cmd, RealCommand):
            from ipk_jax.robot.loop import run_real

            run_real(cmd)
        elif isinstance(cmd, SimCommand) and cmd.algo == "basic":
            run_basic(cmd)
        else:
            run_training(cmd)
    except TrainingDiverged as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(3) from None


if __name__ == "__main__":
    main()
