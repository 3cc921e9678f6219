"""A robot run as every run goes: resolve, prior, build, `ipk_jax.experiment.run(experiment, sink)`.
The robot's episodes are the epochs of its `Experiment` (`ipk_jax.robot.runner.HostLoop.epoch`),
its records a sim run's (`RealSink`, a `ipk_jax.sink.RunSink`): config.json, prior.json (the
calibrated table), episodes.csv (+ TensorBoard, W&B), returns.png and `checkpoints/`, one at every
episode end (networks and buffers included).

    python -m ipk_jax.train real --camera 0 --port /dev/ttyUSB0 --algo sac --episodes 50
    python -m ipk_jax.train real --camera sim --port sim         # the whole path on the simulator
    python -m ipk_jax.train real --resume runs/real-sac-tracking-...   # go on after a stop
    python -m ipk_jax.train real --env.mode distance --init-from RUN   # Mode II from a Mode I run

`--camera sim --port sim` renders the simulator's tip camera as the camera and runs the simulated
firmware on a pseudo-terminal as the motor controller, so the same driver, detector and loop code
run as on hardware. `ipk_jax.runs.run_real` runs a `real` command through here.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Callable

import numpy as np

from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE
from ipk_jax.experiment import Experiment, run_name
from ipk_jax.loops.epochs import EpochRunner, TrainingDiverged
from ipk_jax.robot.backends import Backends, open_backends
from ipk_jax.robot.command import RealCommand
from ipk_jax.robot.errors import RobotFault, RobotStopped, TargetNotFound
from ipk_jax.robot.runner import HostLoop, calibrate_prior
from ipk_jax.robot.safety import Halt, describe, return_to_zero
from ipk_jax.rundir import CHECKPOINTS, RunDir
from ipk_jax.sink import RunSink


class RealSink(RunSink):
    """A robot run's records: a sim run's (`RunSink`) with its episodes as the epochs (episodes.csv,
    tb/episodes/), each checkpoint's metadata giving its episode count and outcome, and each
    episode's line printed; `rows` are this session's."""

    def __init__(self, run: RunDir, cmd: RealCommand):
        super().__init__(
            run,
            keep=cmd.run.keep_checkpoints,
            wandb=cmd.run.wandb,
            progress=False,  # a line per episode instead of a bar
            plot_ys=("episode_return",),
            name="episodes",
            unit="episode",
        )
        self.say = cmd.run.progress
        self.rows: list[dict] = []

    def log(self, state, metrics: dict, seconds: float) -> None:
        super().log(state, metrics, seconds)
        self.rows.append(self.row)

    def meta(self, state) -> dict:
        return {**super().meta(state), "episodes": int(state.episodes), "outcome": self.row.get("outcome")}

    def show(self, state) -> None:
        super().show(state)
        if self.say:
            r = self.row
            print(
                f"episode {int(r['episode'])}: return {r['episode_return']:8.2f}  task length "
                f"{int(r['task_length']):3d}  waypoints {int(r['waypoints']):2d}  ({r['outcome']})",
                flush=True,
            )


@dataclasses.dataclass
class SessionResult:
    run_dir: pathlib.Path
    state: Any  # None after --calibrate-only
    rows: list[dict]  # the episodes of this session
    calibration: Any = None
    periods: list[float] = dataclasses.field(default_factory=list)  # every SET-to-SET interval of its episodes
    finished: bool = True  # whether the run reached its end (False: stopped by Ctrl-C)


# the configs that shape each algorithm's learned state
LEARNER_SECTIONS = {
    "basic": (),
    "sac": ("sac", "sac_algo"),
    "mbpo": ("sac", "sac_algo", "ensemble", "mbpo"),
    "ipk": ("sac", "sac_algo", "ensemble", "mbpo", "ipk"),
}


def checked(cmd: RealCommand) -> RealCommand:
    """The command a run of `cmd` runs (a resumed run's saved one; a command built in code states
    its camera, port and episode count, the total to reach), its --init-from checked: ValueError
    before anything is written or the hardware is touched."""
    from ipk_jax.resume import resumed_command

    cmd = resumed_command(cmd, None, {"real": RealCommand}, stated=("camera", "port", "episodes"))
    cmd.check_target_motion()
    init_source(cmd)
    return cmd


def init_source(cmd: RealCommand):
    """The command of `cmd.init_from`'s run (a real or a simulator run), or None without it.
    ValueError where that run cannot seed this one: another algorithm, or learner settings whose
    state would not fit (each differing setting named)."""
    if cmd.init_from is None:
        return None
    import warnings

    from ipk_jax.agents.registry import LEARNED, SettingsWarning, resolve, total_env_steps, warn_if_never_learning
    from ipk_jax.commands import SimCommand
    from ipk_jax.metrics_log import flat_settings
    from ipk_jax.records import to_jsonable
    from ipk_jax.resume import saved_command

    path = pathlib.Path(cmd.init_from)
    _, source = saved_command(path, {"real": RealCommand, "sim": SimCommand})
    if source.algo != cmd.algo:
        raise ValueError(f"--init-from {path}: a run of --algo {source.algo}, this one is --algo {cmd.algo}")
    with warnings.catch_warnings():  # resolve's settings warnings were given when the command was made
        warnings.simplefilter("ignore", SettingsWarning)
        mine, theirs = resolve(cmd), resolve(source)
    differ = []
    for section in LEARNER_SECTIONS[cmd.algo]:
        here, there = (flat_settings(to_jsonable(getattr(c, section))) for c in (mine, theirs))
        differ += [
            f"{section}.{name} ({value} there, {here.get(name)} here)"
            for name, value in there.items()
            if here.get(name) != value
        ]
    if differ:
        raise ValueError(
            f"--init-from {path}: its learned state does not fit these settings; give the same "
            f"values as that run: " + "; ".join(differ)
        )
    if cmd.algo in LEARNED:  # this run goes on from the source's env steps (all of them, for a finished run)
        warn_if_never_learning(cmd, total_env_steps(source) + total_env_steps(cmd), stacklevel=3)
    return source


def init_template(cmd: RealCommand, state, table):
    """The structure `cmd.init_from`'s checkpoints restore into: this run's state for a real run; a
    simulator run's trainer state (its agent is what this run takes) for a simulator run."""
    source = init_source(cmd)
    if isinstance(source, RealCommand):
        return state
    import jax

    from ipk_jax.agents.registry import make_algo
    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.loops.sim import Trainer

    env = ContinuumEnv(source.env)
    trainer = Trainer(env, make_algo(source, env.obs_size, env.action_size, table), source.train)
    return jax.eval_shape(trainer.init, jax.random.key(0))


def prior_of(cmd: RealCommand, backends: Backends, detector):
    """The prior the run acts on (`ipk_jax.rundir.Prior`): read back on resume, from --prior.table
    or --init-from's run, else calibrated through the robot (`calibrate_prior`)."""
    from ipk_jax.rundir import find_prior

    return find_prior(
        cmd.prior,
        lambda: calibrate_prior(cmd, backends, detector),
        resume=cmd.resume,
        init_from=cmd.init_from,
        progress=cmd.run.progress,
        source=f"camera {cmd.camera}, port {cmd.port}",
    )


def build(cmd: RealCommand, loop: HostLoop, prior) -> Experiment:
    """The experiment of a robot run: `loop`'s episodes (one an epoch) until `cmd.episodes` are
    done, or the episode that brings this run's env steps to `cmd.max_env_steps` (counted from its
    start: an --init-from run's source's steps are not among them)."""

    def init(key):
        state = loop.init_state(key)
        if cmd.init_from is None:
            return state
        from ipk_jax import checkpoint

        template = init_template(cmd, state, prior.table)
        other, _ = checkpoint.restore(pathlib.Path(cmd.init_from) / CHECKPOINTS, template)
        return state.replace(agent=other.agent, env_steps=other.env_steps, start_env_steps=other.env_steps)

    runner = EpochRunner(
        init=init,
        epoch=loop.epoch,
        evaluate=None,
        epoch_of=lambda s: int(s.episodes),
        steps_per_epoch=cmd.env.task_length,
        params_of=lambda s: getattr(s.agent, "sac", None),  # the basic controller has none
    )
    # this run's own env steps: an --init-from run's are its source's beside them
    until = (
        None
        if cmd.max_env_steps is None
        else (lambda s: int(s.env_steps) - int(s.start_env_steps) >= cmd.max_env_steps)
    )
    resume = cmd.resume is not None
    return Experiment(
        run_name(cmd), runner, cmd.episodes, cmd.run.seed, resume=resume, cmd=cmd, prior=prior, until=until
    )


def size_calibrated(cmd: RealCommand, backends: Backends, run: RunDir):
    """The detector: `cmd.detector`, or with --size-distance its size calibration measured now
    (recorded in detector.json)."""
    from ipk_jax.robot.detection import calibrate_size

    if cmd.size_distance is None:
        return cmd.detector
    frame = backends.camera.read(cmd.safety.frame_timeout_s)
    try:
        detector = calibrate_size(frame, cmd.size_distance, cmd.detector)
    except ValueError as err:
        raise TargetNotFound(f"size calibration: {err}") from None
    run.write_json("detector.json", detector)
    return detector


def run_session(cmd: RealCommand, backends: Backends, run: RunDir | None = None) -> SessionResult:
    """Calibrate (or read) the prior, then run the episodes of `cmd` on `backends` through
    `ipk_jax.experiment.run`, recorded in `run` (a locked RunDir; default: the command's, locked
    for the session).

    Whatever stops it early, the motors are stopped first (`Halt`). After Ctrl-C they are also
    returned to zero and the result says it did not finish; after SIGTERM or SIGHUP the same, then
    `Terminated` is raised again. After a fault or any other error (a diverged run excepted),
    `RobotStopped` says why; the episode under way was saved as the last (counted)."""
    from ipk_jax.agents.registry import make_algo
    from ipk_jax.experiment import run as run_experiment

    if run is None:
        from ipk_jax.rundir import opened_run_dir

        with opened_run_dir(cmd, run_name(cmd)) as run:
            return run_session(cmd, backends, run)
    driver = backends.driver
    halt = Halt(driver, cmd.safety)
    loop: HostLoop | None = None
    try:
        info = driver.hello()
        if cmd.run.progress:
            print(f"motor controller on {driver.port}: firmware {info.version}, travel ±{info.travel:g}", flush=True)
        return_to_zero(driver, cmd.safety)
        backends.rig.start_episode()
        detector = size_calibrated(cmd, backends, run)
        prior = prior_of(cmd, backends, detector)
        if prior.calibration is not None:
            backends.rig.start_episode()
        sink = RealSink(run, cmd)
        if cmd.calibrate_only:
            sink.record(cmd, prior)
            return SessionResult(run.path, None, [], prior.calibration)
        loop = HostLoop(cmd, backends, make_algo(cmd, OBS_SIZE, ACTION_SIZE, prior.table), detector, halt)
        experiment = build(cmd, loop, prior)
        state = run_experiment(experiment, sink)
        finished = experiment.done(state)
        if finished and cmd.run.progress and sink.rows:
            returns = [r["episode_return"] for r in sink.rows]
            print(f"mean return {np.mean(returns):.2f} over {len(returns)} episodes; wrote {sink.logger.csv_path}")
        return SessionResult(run.path, state, sink.rows, prior.calibration, loop.periods, finished)
    except BaseException as err:  # noqa: BLE001  any failure: the motors stop first
        note = halt(err)
        if isinstance(err, (KeyboardInterrupt, TrainingDiverged)):
            raise
        raise RobotStopped(f"stopped: {describe(err)}. {note}") from err
    finally:
        if loop is not None:
            loop.close_learner()


def on_robot(cmd: RealCommand, run: RunDir, sim_env=None, setup: Callable[[Backends], None] | None = None) -> bool:
    """Open the camera and the motor controller (or their simulated stand-ins on `sim_env`, a
    ContinuumEnv whose compiled step they reuse), run `setup(backends)` (fault injection in
    tests), then the session in `run`; whether the run reached its end."""
    try:
        backends = open_backends(cmd, sim_env)
    except RobotFault as err:
        raise RobotStopped(describe(err)) from None
    with backends:
        if setup is not None:
            setup(backends)
        return run_session(cmd, backends, run).finished
