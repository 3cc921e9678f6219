"""Running a command: the commands the command line and the Python API take (sim, gym, real), the
basic controller's episodes, a training run of the simulator or a gymnasium env, and how a
resume, a bad gym id or Ctrl-C end one. `ipk_jax.train` (the command line) and `ipk_jax.api`
(the Python API) both run commands through these functions.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
from typing import NoReturn

from ipk_jax import resume
from ipk_jax.checkpoint import CheckpointCorruptError
from ipk_jax.commands import GymCommand, SimCommand
from ipk_jax.exits import INTERRUPTED, UserError
from ipk_jax.records import DamagedRecord, DiskFull, disk_full, no_space
from ipk_jax.robot.command import RealCommand
from ipk_jax.rundir import CHECKPOINTS, opened_run_dir

COMMANDS = {"sim": SimCommand, "gym": GymCommand, "real": RealCommand}
COMMAND_NAMES = {cls: name for name, cls in COMMANDS.items()}


def resumed_command(cmd, argv: list[str] | None = None):
    """The command `--resume` runs, a run of any of this command line's commands being told
    apart (see `ipk_jax.resume.resumed_command`)."""
    return resume.resumed_command(cmd, argv, COMMANDS)


def run_basic(cmd: SimCommand) -> pathlib.Path:
    """Calibrate the prior on the simulator, then run the basic controller; returns the run dir."""
    import jax
    import numpy as np
    from tqdm import tqdm

    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.loops.host import EnvRunner, calibrated_prior
    from ipk_jax.priors import basic_action

    run = opened_run_dir(cmd, f"basic-sim-{cmd.env.mode}")
    run.write_json("config.json", cmd)
    key = jax.random.key(cmd.run.seed)
    calib_key, key = jax.random.split(key)

    env = ContinuumEnv(cmd.env)
    print(f"run directory: {run.path}", flush=True)
    table = calibrated_prior(cmd, env, run, calib_key)
    table = jax.numpy.asarray(table)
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


def interrupted_status(err: BaseException | None) -> int:
    """The exit status after an interrupt: 130 after Ctrl-C, 128 + the signal's number after
    SIGTERM (143) or SIGHUP (129)."""
    from ipk_jax.loops.epochs import Terminated

    return 128 + err.signum if isinstance(err, Terminated) else INTERRUPTED


def how_to_go_on(cmd, run_path: pathlib.Path) -> str:
    """The resume command of a run that stopped early, or why there is none."""
    from ipk_jax import checkpoint

    if checkpoint.all_steps(run_path / CHECKPOINTS):
        return f"continue with: python -m ipk_jax.train {COMMAND_NAMES[type(cmd)]} --resume {run_path}"
    return (
        f"no checkpoint was saved in {run_path}, so there is nothing to resume: start a new run, "
        f"into it with --run.overwrite or into another --run.dir"
    )


def stop_interrupted(cmd, run_path: pathlib.Path, err: BaseException | None = None) -> NoReturn:
    """After Ctrl-C (or SIGTERM, SIGHUP: `err`): say so and how to go on (`interrupted_status`)."""
    what = f"terminated by {err}" if interrupted_status(err) != INTERRUPTED else "interrupted"
    print(f"{what}; {how_to_go_on(cmd, run_path)}", file=sys.stderr, flush=True)
    raise SystemExit(interrupted_status(err))


# A run's record found damaged while it runs (prior.json, every checkpoint): one line, exit 2.
RECORD_ERRORS = (DamagedRecord, CheckpointCorruptError)


def checked_gym_env(cmd: GymCommand):
    """The gymnasium env of `cmd`, made (and its spaces checked) before the run directory exists;
    an id that cannot be made, or whose sizes make the replay buffer too large, raises UserError."""
    from ipk_jax import validate
    from ipk_jax.loops.host import make_gym_env

    try:
        env = make_gym_env(cmd.env, cmd.run.seed)
        validate.check_replay_memory(cmd, env.observation_space.shape[0], env.action_space.shape[0])
        return env
    except ValueError as err:
        raise UserError(str(err)) from None


def recorded_prior(cmd: SimCommand, env, run):
    """The prior table an IPK run learns with, recorded in its directory: calibrated on `env` (or
    read from --prior.table) and written to prior.json, or read back on resume; None for the other
    algorithms, which use none."""
    import jax

    from ipk_jax.loops.host import calibrated_prior

    if cmd.algo != "ipk":
        return None
    return calibrated_prior(cmd, env, run, jax.random.fold_in(jax.random.key(cmd.run.seed), 1))


def sim_epoch_runner(cmd: SimCommand, env, table=None):
    """The jitted trainer for `sim --algo ipk|sac|mbpo|pilco` on `env` (`table`: IPK's prior), wrapped
    for the host epoch loop; builds only, writes nothing."""
    import jax

    from ipk_jax.agents.registry import make_algo
    from ipk_jax.loops.epochs import EpochRunner
    from ipk_jax.loops.sim import Trainer

    if cmd.algo == "pilco":  # host-side iterations (fit, optimise, one episode), not a jitted epoch
        from ipk_jax.loops.pilco import sim_runner

        return sim_runner(env, cmd.pilco, cmd.pilco_algo, cmd.train.eval_episodes)
    trainer = Trainer(env, make_algo(cmd, env.obs_size, env.action_size, table), cmd.train)
    return EpochRunner(
        init=jax.jit(trainer.init),
        epoch=jax.jit(trainer.epoch),
        evaluate=jax.jit(trainer.evaluate) if cmd.train.eval_episodes else None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=cmd.train.steps_per_epoch,
        params_of=lambda s: s.agent.sac,
    )


def gym_epoch_runner(cmd: GymCommand, env):
    """The host-loop trainer on `env` (`checked_gym_env(cmd)`)."""
    from ipk_jax.agents.registry import make_algo
    from ipk_jax.loops.epochs import EpochRunner
    from ipk_jax.loops.host import HostTrainer

    if cmd.algo == "pilco":
        from ipk_jax.loops.pilco import gym_runner

        env.close()  # PILCO makes its own
        return gym_runner(cmd.env, cmd.pilco, cmd.pilco_algo, cmd.run.seed, cmd.train.eval_episodes)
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
    """Train `cmd` (resumed already, see `resumed_command`); returns the run dir."""
    from ipk_jax.loops.epochs import run_epochs

    sim = isinstance(cmd, SimCommand)
    name = f"{cmd.algo}-sim-{cmd.env.mode}" if sim else f"{cmd.algo}-{cmd.env}"
    gym_env = None if sim else checked_gym_env(cmd)
    run = opened_run_dir(cmd, name)
    interrupt = full = None
    try:
        run.write_json("config.json", cmd)
        print(f"run directory: {run.path}", flush=True)
        if sim:  # the prior is measured and recorded first; the build writes nothing
            from ipk_jax.envs import ContinuumEnv

            env = ContinuumEnv(cmd.env)
            runner = sim_epoch_runner(cmd, env, recorded_prior(cmd, env, run))
        else:
            runner = gym_epoch_runner(cmd, gym_env)
        if sim:
            print("compiling the training epoch (cached after the first run)...", flush=True)
        state = run_epochs(
            runner,
            run,
            cmd.train.epochs,
            cmd.run.seed,
            resume=cmd.resume is not None,
            progress=cmd.run.progress,
            desc=name,
            keep=cmd.run.keep_checkpoints,
            wandb=cmd.run.wandb,
        )
    except KeyboardInterrupt as err:  # while building or compiling, or SIGTERM/SIGHUP in the epoch loop
        state, interrupt = None, err
    except Exception as err:  # a full disk, wherever it was met (orbax, TensorBoard, a CSV, a plot)
        if not no_space(err):
            raise
        full = err if isinstance(err, DiskFull) else disk_full(run.path)
    finally:
        run.unlock()  # the run is over, whichever way: `--resume` may take it at once
    if full is not None:  # the temporaries are gone, the last finished epoch's checkpoint is intact
        raise UserError(f"{full}, then {how_to_go_on(cmd, run.path)}")
    if state is None or runner.epoch_of(state) < cmd.train.epochs:  # run_epochs returns early only after Ctrl-C
        stop_interrupted(cmd, run.path, interrupt)
    print(f"wrote {run.path / 'metrics.csv'} and {run.path / 'returns.png'}")
    return run.path
