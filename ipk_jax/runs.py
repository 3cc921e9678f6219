"""Running a command: the commands the command line and the Python API take (sim, gym, real), the
basic controller's episodes, a training run of the simulator or a gymnasium env, and how a
resume, a bad gym id or Ctrl-C end one. `ipk_jax.train` (the command line) and `ipk_jax.api`
(the Python API) both run commands through these functions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
import sys
from typing import Callable, NoReturn

from ipk_jax import resume
from ipk_jax.checkpoint import CheckpointCorruptError
from ipk_jax.commands import GymCommand, SimCommand
from ipk_jax.exits import ROBOT_FAULT, UserError, fail
from ipk_jax.records import DamagedRecord, DiskFull, disk_full, no_space
from ipk_jax.robot.command import RealCommand
from ipk_jax.robot.errors import RobotFault
from ipk_jax.rundir import CHECKPOINTS, RunDir, opened_run_dir

COMMANDS = {"sim": SimCommand, "gym": GymCommand, "real": RealCommand}
COMMAND_NAMES = {cls: name for name, cls in COMMANDS.items()}


def resumed_command(cmd, argv: list[str] | None = None):
    """The command `--resume` runs, a run of any of this command line's commands being told
    apart (see `ipk_jax.resume.resumed_command`)."""
    return resume.resumed_command(cmd, argv, COMMANDS)


def prepared(cmd, argv: list[str] | None = None):
    """(command, env) of a run, for the command line and the Python API alike: a `--resume`d run's
    saved command with the settings it may change (`resumed_command`; `argv`: the command line
    that gave them), checked (types, NaN/inf, the seed, the step count, memory) and resolved
    (`ipk_jax.agents.registry.resolve`) with its env's action size, before anything is written.
    The env (`ipk_jax.experiment.made_env`; None for `real`) is made once, here. ValueError names a
    bad setting, UserError an env that cannot be made."""
    from ipk_jax import validate
    from ipk_jax.agents.registry import resolve
    from ipk_jax.experiment import action_size, made_env

    if cmd.resume is not None:
        cmd = resumed_command(cmd, argv)
    validate.check_command(cmd)
    if isinstance(cmd, RealCommand):
        return resolve(cmd), None
    env = made_env(cmd)
    return resolve(cmd, action_size(env)), env  # values that follow others, checked before anything compiles


def execute(cmd, env=None) -> pathlib.Path:
    """Run a `prepared` command on its env: the robot loop, the basic controller's episodes or a
    training run; returns its run directory."""
    if isinstance(cmd, RealCommand):
        return run_real(cmd)
    if isinstance(cmd, SimCommand) and cmd.algo == "basic":
        return run_basic(cmd, env)
    return run_training(cmd, env)


def run_basic(cmd: SimCommand, env) -> pathlib.Path:
    """Calibrate the prior on the simulator, then run the basic controller; returns the run dir."""
    import jax
    import numpy as np
    from tqdm import tqdm

    from ipk_jax.loops.host import EnvRunner, simulator_prior
    from ipk_jax.priors import basic_action

    run = opened_run_dir(cmd, f"basic-sim-{cmd.env.mode}")
    run.write_json("config.json", cmd)
    key = jax.random.key(cmd.run.seed)
    calib_key, key = jax.random.split(key)
    print(f"run directory: {run.path}", flush=True)
    prior = simulator_prior(cmd, env, calib_key)
    run.record_prior(prior)
    table = jax.numpy.asarray(prior.table)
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
    from ipk_jax.stops import exit_status, signum_of

    return exit_status(signum_of(err))


def how_to_go_on(cmd, run_path: pathlib.Path) -> str:
    """The resume command of a run that stopped early, or why there is none."""
    from ipk_jax import checkpoint

    if checkpoint.all_steps(run_path / CHECKPOINTS):
        return f"continue with: python -m ipk_jax.train {COMMAND_NAMES[type(cmd)]} --resume {run_path}"
    if not run_path.exists():  # stopped before it wrote anything: `RunDir.unlock` removed it
        return f"nothing was written (the run directory {run_path} is removed), so there is nothing to resume"
    return (
        f"no checkpoint was saved in {run_path}, so there is nothing to resume: start a new run, "
        f"into it with --run.overwrite or into another --run.dir"
    )


def stopped_by(err: BaseException | None) -> str:
    """ "interrupted" after Ctrl-C, "terminated by SIGTERM" (SIGHUP) after a signal."""
    from ipk_jax import stops

    return stops.stopped_by(stops.signum_of(err))


def stop_interrupted(cmd, run_path: pathlib.Path, err: BaseException | None = None) -> NoReturn:
    """After Ctrl-C (or SIGTERM, SIGHUP: `err`): say so and how to go on (`interrupted_status`)."""
    print(f"{stopped_by(err)}; {how_to_go_on(cmd, run_path)}", file=sys.stderr, flush=True)
    raise SystemExit(interrupted_status(err))


# A run's record found damaged while it runs (prior.json, every checkpoint): one line, exit 2.
RECORD_ERRORS = (DamagedRecord, CheckpointCorruptError)


def in_run_dir(cmd, train: Callable[[RunDir], bool], cut_anywhere: bool = False) -> pathlib.Path:
    """Run `train(run_dir)` (whether the run reached its end) in `cmd`'s run directory, locked
    meanwhile, and end the way every run ends: after Ctrl-C, SIGTERM or SIGHUP (from here on taken
    as Ctrl-C) with `stop_interrupted`; on a full disk with UserError; after a robot's fault with
    its message and exit status 4; each saying how to go on. A second stop signal ends the process
    at once (after a save in flight), the lock gone and how to go on said. `cut_anywhere`: a stop
    signal raises at once anywhere in `train` (a robot's, which stops the motors); else it is
    acted on at the run's stop points (`ipk_jax.stops`). Returns the run directory."""
    from ipk_jax.experiment import run_name
    from ipk_jax.stops import stop_error, stop_signals

    finished, stop, run_dir = False, None, None

    def last_words(signum: int) -> str:  # a second stop signal's: the lock gone, how to go on
        run_dir.unlock()
        return f"{stopped_by(stop_error(signum))}; {how_to_go_on(cmd, run_dir.path)}"

    with stop_signals() as stops:  # a signal while the prior is measured or the epoch compiles as well
        try:
            with stops.held():  # made and locked whole, so that the `finally` below unlocks (or removes) it
                run_dir = opened_run_dir(cmd, run_name(cmd))
            print(f"run directory: {run_dir.path}", flush=True)
            stops.expect(lambda: "the run stops before its first epoch, once the step under way ends")
            with stops.exiting(last_words), stops.cuttable() if cut_anywhere else contextlib.nullcontext():
                finished = train(run_dir)
        except KeyboardInterrupt as err:  # while building or compiling, or a stop signal in the epoch loop
            stops.take()
            stop = err
        except Exception as err:  # a full disk (orbax, TensorBoard, a CSV, a plot) or a robot's fault
            if run_dir is None or not (no_space(err) or isinstance(err, RobotFault)):
                raise
            stop = err
        finally:
            if run_dir is not None:
                run_dir.unlock()  # the run is over, whichever way: `--resume` may take it at once
    if run_dir is None:  # stopped before the directory was made
        raise stop
    if no_space(stop):  # the temporaries are gone, the last finished epoch's checkpoint is intact
        full = stop if isinstance(stop, DiskFull) else disk_full(run_dir.path)
        go_on = how_to_go_on(cmd, run_dir.path)
        raise UserError(f"{full}, then {go_on}" if go_on.startswith("continue") else f"{full}; {go_on}")
    if isinstance(stop, RobotFault):  # the motors are stopped, the episode under way saved
        fail(f"{stop}; {how_to_go_on(cmd, run_dir.path)}", ROBOT_FAULT)
    if not finished:  # `train` returns early only after Ctrl-C
        stop_interrupted(cmd, run_dir.path, stop)
    return run_dir.path


def run_training(cmd, env) -> pathlib.Path:
    """Train `cmd` on `env` (both `prepared`) as `ipk_jax.experiment` lays out, into its run
    directory (`ipk_jax.sink.RunSink`); returns that directory."""
    from ipk_jax.experiment import build, prior_of, run
    from ipk_jax.sink import RunSink

    built = []  # held here, so that a stopped command line exits without tearing it down (`ipk_jax.train`)

    def train(run_dir: RunDir) -> bool:
        experiment = build(cmd, env, prior_of(cmd, env))
        built.append(experiment)
        if isinstance(cmd, SimCommand):
            print("compiling the training epoch (cached after the first run)...", flush=True)
        sink = RunSink(run_dir, keep=cmd.run.keep_checkpoints, wandb=cmd.run.wandb, progress=cmd.run.progress)
        return experiment.done(run(experiment, sink))

    path = in_run_dir(cmd, train)
    print(f"wrote {path / 'metrics.csv'} and {path / 'returns.png'}")
    return path


def run_real(cmd: RealCommand, sim_env=None, setup=None) -> pathlib.Path:
    """A `real` command's run on the robot (`ipk_jax.robot.session`), ended as every run is
    (`in_run_dir`); a bad command stops with one line and status 2 before the hardware is touched.
    `sim_env` (a ContinuumEnv) is the simulated robot of 'sim', to reuse its compiled step;
    `setup(backends)` runs once they are open (fault injection in tests)."""
    from ipk_jax.robot.session import checked, on_robot

    try:
        cmd = checked(cmd)
    except ValueError as err:
        fail(err)
    # the robot's loop is written to be cut anywhere (it stops the motors): a stop signal raises at once
    return in_run_dir(cmd, lambda run_dir: on_robot(cmd, run_dir, sim_env, setup), cut_anywhere=True)
