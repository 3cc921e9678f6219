"""The real robot's host loop (docs/method.md §7): camera frame -> target detection -> observation
`[w, l, h, acc_1..4]` -> an algorithm's jitted `act` -> motor set-points over the serial link ->
the algorithm's jitted `observe` (store, learn), episode after episode, with the safety rules of
`ipk_jax.robot.safety`.

    python -m ipk_jax.train real --camera 0 --port /dev/ttyUSB0 --algo sac --episodes 50
    python -m ipk_jax.train real --camera sim --port sim         # the whole path on the simulator
    python -m ipk_jax.train real --resume runs/real-sac-tracking-...   # go on after a stop
    python -m ipk_jax.train real --env.mode distance --init-from RUN   # Mode II from a Mode I run

(`python -m ipk_jax.robot.runner ...` takes the same arguments.) `--camera sim --port sim` renders
the simulator's tip camera as the camera and runs the simulated firmware on a pseudo-terminal as
the motor controller, so the same driver, detector and loop code run as on hardware.

Any algorithm with the interface of `ipk_jax.agents.base` (init / act / observe / eval_act) runs here
unchanged, built by `ipk_jax.agents.registry.make_algo` with the calibrated 4x2 prior.

Episodes follow docs/method.md §3 on detections: the raw reward and its special cases come from
`ipk_jax.envs.continuum.reward_and_events`, with "not visible" meaning "no valid blob in the
frame", `h` relative to the distance detected at the episode's start (the simulator's reset
reference), and the last transition of a lost target stored as terminal.

On a robot in real time (hardware, or `--realtime` on the simulator) the loop keeps a fixed
period from SET to SET (`Pacer`) and, for a learning algorithm, learns in a learner thread
(`ipk_jax.robot.learner`): an episode never waits on an update, an ensemble training or a
rollout. Every episode's row records its periods (`period_p50_s`, `period_p99_s`,
`period_max_s`) and the updates per env step the learner achieved while it ran.

Every episode ends with a return to zero and a checkpoint (networks and buffers included); each run directory holds
`config.json`, `prior.json` (the calibrated table), `episodes.csv` (+ TensorBoard) and
`checkpoints/`.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import gc
import pathlib
import sys
import time
from typing import Any, Callable

import numpy as np
from flax import struct

from ipk_jax.agents.base import learner_metrics, stack
from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE, EnvConfig
from ipk_jax.exits import INTERRUPTED as EXIT_INTERRUPTED
from ipk_jax.exits import ROBOT_FAULT as EXIT_FAULT
from ipk_jax.exits import fail
from ipk_jax.loops.host import JittedAlgo
from ipk_jax.resume import resumed_command
from ipk_jax.robot.backends import Backends, open_backends
from ipk_jax.robot.command import RealCommand
from ipk_jax.robot.detection import DetectorConfig
from ipk_jax.robot.errors import EncoderOverRange, RobotFault, TargetNotFound
from ipk_jax.robot.learner import Learner, LearnerFailed, LearnerStalled
from ipk_jax.robot.safety import SafetyConfig, clear_watchdog, describe, emergency_stop, return_to_zero
from ipk_jax.rundir import CHECKPOINTS, command_run_dir


@struct.dataclass
class RealState:
    """Everything a checkpoint holds: the algorithm's state (networks, optimisers, buffers), the
    key, and the counters."""

    agent: Any
    key: Any
    env_steps: Any  # int32
    episodes: Any  # int32, episodes completed (aborted ones included)


# ------------------------------------------------------------------------------ observation
def find_target(camera, detector: DetectorConfig, safety: SafetyConfig, reference: float | None = None):
    """Read frames until the target is detected (start of an episode, calibration)."""
    from ipk_jax.robot.detection import detect

    deadline = time.monotonic() + safety.start_timeout_s
    while True:
        found = detect(camera.read(safety.frame_timeout_s), detector, reference)
        if found is not None:
            return found
        if time.monotonic() > deadline:
            raise TargetNotFound(f"no target in view within {safety.start_timeout_s:g} s with the robot at zero")


class Pacer:
    """The control period, SET to SET: `before_set` waits until a period after the previous SET;
    `before_read` waits until the frame is due, `lead` before the next SET, where `lead` covers the
    longest read-to-SET work (frame, detection, acting; inline learning too) of the last `window`
    steps plus a margin, and at most half a period (the motors move for at least that long before
    their frame). `period_s = 0` (the lock-step simulator) waits for nothing. Either way the
    SET-to-SET intervals are recorded in `intervals` (`start` begins an episode's anew)."""

    def __init__(self, period_s: float, window: int = 25, margin_s: float = 0.005):
        self.period_s = period_s
        self.margin_s = margin_s
        self.work: collections.deque = collections.deque(maxlen=window)
        self.intervals: list[float] = []
        self._last_set: float | None = None
        self._read_at: float | None = None

    def start(self) -> None:
        self._last_set = self._read_at = None
        self.intervals = []

    @property
    def lead(self) -> float:
        work = max(self.work, default=self.period_s / 4)
        return min(self.period_s / 2, work + self.margin_s)

    @staticmethod
    def _until(when: float) -> None:
        wait = when - time.monotonic()
        if wait > 0:
            time.sleep(wait)

    def before_read(self) -> None:
        if self.period_s > 0 and self._last_set is not None:
            self._until(self._last_set + self.period_s - self.lead)
        self._read_at = time.monotonic()

    def before_set(self) -> None:
        if self._read_at is not None:
            self.work.append(time.monotonic() - self._read_at)
        if self.period_s > 0 and self._last_set is not None:
            self._until(self._last_set + self.period_s)
        now = time.monotonic()
        if self._last_set is not None:
            self.intervals.append(now - self._last_set)
        self._last_set = now


def pacer_for(cmd: RealCommand) -> Pacer:
    return Pacer(0.0 if cmd.lock_step else cmd.control_period_s)


@contextlib.contextmanager
def collector_paused():
    """Python's cyclic garbage collector off while an episode runs. A collection holds the GIL,
    so it stops the actor whichever thread's allocation starts it, and a full one walks every
    object of the process: 0.27-0.78 s in the IPK runs of docs/realtime.md, more than a control
    period (`benchmarks/realtime.py`'s step trace). Reference counting still frees the rest; the
    episode's cycles wait for `collect_garbage`."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def collect_garbage() -> float:
    """One full collection, with the robot at rest; the seconds it took."""
    t0 = time.perf_counter()
    gc.collect()
    return time.perf_counter() - t0


def calibrate_prior(cmd: RealCommand, backends: Backends, detector: DetectorConfig | None = None):
    """The prior's motor-direction calibration (`ipk_jax.priors.calibrate`) through the real
    path: reset = return to zero + a fresh target start + detection; step = one set-point
    command + detection. The target is held still meanwhile. Returns the `Calibration`."""
    from ipk_jax.priors import calibrate
    from ipk_jax.robot.detection import detect

    detector = detector or cmd.detector
    driver, camera, rig = backends.driver, backends.camera, backends.rig
    held = {"setpoint": np.zeros(ACTION_SIZE), "ref": None, "motor": -1}
    pacer = pacer_for(cmd)

    def observation(found):
        return np.array([found.w, found.l, found.h, *held["setpoint"]], np.float32)

    def reset():
        return_to_zero(driver, cmd.safety)
        rig.start_episode()
        held["setpoint"] = np.zeros(ACTION_SIZE)
        held["motor"] += 1
        pacer.start()
        found = find_target(camera, detector, cmd.safety)
        held["ref"] = found.distance
        return observation(found)

    def step(action):
        held["setpoint"] = driver.clip(held["setpoint"] + cmd.env.action_scale * np.asarray(action, np.float64))
        pacer.before_set()
        driver.set(held["setpoint"])
        pacer.before_read()
        found = detect(camera.read(cmd.safety.frame_timeout_s), detector, held["ref"])
        if found is None:
            raise TargetNotFound(
                f"target lost while calibrating motor {held['motor'] + 1}; lower --prior.drive-steps "
                "or --prior.magnitude"
            )
        return observation(found)

    rig.hold_target(True)
    try:
        return calibrate(
            reset,
            step,
            num_motors=ACTION_SIZE,
            drive_steps=cmd.prior.drive_steps,
            magnitude=cmd.prior.magnitude,
            threshold=cmd.prior.threshold,
        )
    finally:
        rig.hold_target(False)


def _events_fn(cfg: EnvConfig, num_waypoints: int, w_prev, l_prev, w, l, h, visible, waypoint):
    from ipk_jax.envs.continuum import CameraReading, reward_and_events

    out = reward_and_events(cfg, w_prev, l_prev, CameraReading(w=w, l=l, h=h, visible=visible), waypoint, num_waypoints)
    return out.reward, out.terminated, out.advance, out.finished


def route_length(env: EnvConfig) -> int:
    """Waypoints of a target route of the env's route config (the final bonus comes at the last)."""
    import jax

    from ipk_jax.envs.routes import sample_route

    return int(jax.eval_shape(lambda k: sample_route(env.route, k), jax.random.key(0)).shape[0])


# -------------------------------------------------------------------------------------- loop
class RealRunAborted(RuntimeError):
    """A fatal fault (or Ctrl-C): the motors were stopped and the state saved."""

    def __init__(self, message: str, checkpoint: pathlib.Path | None, interrupted: bool, cause: BaseException):
        super().__init__(message)
        self.checkpoint = checkpoint
        self.interrupted = interrupted
        self.cause = cause


@dataclasses.dataclass
class SessionResult:
    run_dir: pathlib.Path
    state: Any
    rows: list[dict]  # the episodes of this session
    calibration: Any = None
    periods: list[float] = dataclasses.field(default_factory=list)  # every SET-to-SET interval of its episodes


def gradient_updates(agent) -> int:
    """SAC gradient updates an algorithm's state has run (0 for one that does not learn)."""
    sac = getattr(agent, "sac", None)
    return 0 if sac is None else int(sac.step)


def period_columns(intervals: list[float]) -> dict:
    """An episode's SET-to-SET periods: median, 99th percentile and longest (NaN for none)."""
    if not intervals:
        return {"period_p50_s": float("nan"), "period_p99_s": float("nan"), "period_max_s": float("nan")}
    p = np.asarray(intervals)
    return {
        "period_p50_s": float(np.median(p)),
        "period_p99_s": float(np.percentile(p, 99)),
        "period_max_s": float(p.max()),
    }


class HostLoop:
    """Episodes on the robot with the algorithm's jitted act/observe; `self.state` is always
    the latest state (what a fault saves, through `learned_state` when a learner thread learns).

    With `cmd.learner_thread` the loop only acts: each step's transition goes to a `Learner`,
    whose newest published state the next step acts with; between episodes (during the return to
    zero, then waiting, for `learner_wait_s` at most) it learns from the rest before the checkpoint."""

    def __init__(self, cmd: RealCommand, backends: Backends, algo, detector: DetectorConfig, run_dir, logger):
        import jax

        self.cmd, self.backends, self.algo, self.detector = cmd, backends, algo, detector
        self.run_dir = pathlib.Path(run_dir)
        self.logger = logger
        self.jitted = JittedAlgo(algo)
        self._events = jax.jit(functools.partial(_events_fn, cmd.env, route_length(cmd.env)))
        self.state = None
        self.pending: dict | None = None  # the row of an episode not yet logged
        self.rows: list[dict] = []
        self.pacer = pacer_for(cmd)
        self.periods: list[float] = []  # every SET-to-SET interval of this session's episodes
        self.learner: Learner | None = None

    def init_state(self, seed: int):
        import jax
        import jax.numpy as jnp

        agent_key, key = jax.random.split(jax.random.key(seed))
        state = RealState(agent=self.algo.init(agent_key), key=key, env_steps=jnp.int32(0), episodes=jnp.int32(0))
        return jax.device_put(state, jax.devices()[0])

    def warm_up(self, state) -> None:
        """Compile act/observe/events before the motors move (no compile pause mid-episode)."""
        import jax

        zeros = np.zeros(OBS_SIZE, np.float32)
        jax.block_until_ready(
            self.jitted.step(state.agent, state.key, int(state.env_steps), zeros, lambda action: (zeros, 0.0, False))[
                :4
            ]
        )
        jax.block_until_ready(self._events(0.0, 0.0, 0.0, 0.0, 0.0, True, 0))

    # ------------------------------------------------------------------------------ episodes
    def episode(self, state) -> tuple[Any, dict]:
        import jax
        import jax.numpy as jnp

        from ipk_jax.robot.detection import detect

        cmd, driver, camera = self.cmd, self.backends.driver, self.backends.camera
        index = int(state.episodes)
        row = {
            "episode": index,
            "env_steps": int(state.env_steps),
            "episode_return": 0.0,
            "task_length": 0,
            "waypoints": 0,
            "outcome": "aborted",
        }
        self.pending = row
        t_start = time.perf_counter()
        found = find_target(camera, self.detector, cmd.safety)
        reference = found.distance
        obs = np.array([found.w, found.l, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)
        setpoint = np.zeros(ACTION_SIZE)
        agent, key, env_steps = state.agent, state.key, int(state.env_steps)
        learner = self.learner
        updates_before = gradient_updates(agent if learner is None else learner.agent)
        waypoint, errors, updates, backlog = 0, [], [], 0
        outcome = "truncated"
        self.pacer.start()
        for step in range(cmd.env.task_length):
            seen = {}

            def env_step(a):
                """Move the motors by `a`, read the camera; the task's reward and events."""
                target = driver.clip(
                    np.clip(
                        setpoint + cmd.env.action_scale * np.asarray(a, np.float64),
                        -cmd.env.motor_travel,
                        cmd.env.motor_travel,
                    )
                )
                if step == 0:  # the serial line was idle since the last return to zero (save, compile, detection)
                    row["watchdog_cleared"] = int(clear_watchdog(driver, cmd.safety))
                self.pacer.before_set()
                driver.set(target)
                seen["setpoint"] = target
                self.pacer.before_read()
                found = detect(camera.read(cmd.safety.frame_timeout_s), self.detector, reference)
                visible = found is not None
                w, l, h = (found.w, found.l, found.h) if visible else (float(obs[0]), float(obs[1]), float(obs[2]))
                reward, terminated, advance, finished = jax.device_get(
                    self._events(float(obs[0]), float(obs[1]), w, l, h, visible, waypoint)
                )
                seen.update(w=w, l=l, h=h, advance=advance, finished=finished)
                return np.array([w, l, h, *target], np.float32), reward, terminated

            try:
                if learner is None:
                    agent, key, env_steps, metrics, next_obs, reward, terminated = self.jitted.step(
                        agent, key, env_steps, obs, env_step
                    )
                    updates.append(metrics)
                else:  # act with the newest published parameters; the learner learns from the step
                    agent = learner.latest()[0]
                    key, env_steps, transition, learn_key, next_obs, reward, terminated = self.jitted.act_step(
                        agent, key, env_steps, obs, env_step
                    )
                    learner.put(transition, learn_key, env_steps)
                    backlog = max(backlog, learner.backlog())
            except EncoderOverRange as err:  # the move was refused: nothing to learn from
                row["note"] = str(err)
                outcome = "overrange"
                emergency_stop(driver)
                break
            setpoint = seen["setpoint"]
            w, l, h = seen["w"], seen["l"], seen["h"]
            self.state = state = state.replace(agent=agent, key=key, env_steps=jnp.int32(env_steps))
            row["episode_return"] += float(reward)
            row["last_reward"] = float(reward)
            row["task_length"] += 1
            row["env_steps"] = env_steps
            errors.append((abs(w), abs(l), abs(h)))
            if seen["advance"]:
                waypoint += 1
            obs = next_obs
            if terminated:
                outcome = "finished" if seen["finished"] else "lost"
                break
        row.update(outcome=outcome, waypoints=waypoint)
        if errors:
            e = np.asarray(errors)
            row.update(
                mean_abs_w=float(e[:, 0].mean()), mean_abs_l=float(e[:, 1].mean()), mean_abs_h=float(e[:, 2].mean())
            )
        row["episode_seconds"] = time.perf_counter() - t_start
        row.update(period_columns(self.pacer.intervals))
        self.periods += self.pacer.intervals
        # updates run while the episode ran (a learner thread goes on with the rest afterwards)
        row["learner_updates"] = gradient_updates(agent if learner is None else learner.agent) - updates_before
        if learner is None:
            self._learning_columns(row, updates)
        else:
            row["learner_backlog_max"] = backlog
        self.state = state = state.replace(episodes=jnp.int32(index + 1))
        return state, row

    def _learning_columns(self, row: dict, updates: list[dict]) -> None:
        """The learner's metrics of the episode's steps, and `updates_per_step`: the gradient
        updates run while it ran per env step of it that learns (G when learning kept up)."""
        import jax

        if updates:
            row.update({k: float(v) for k, v in jax.device_get(learner_metrics(stack(updates))).items()})
        learning = row.get("update_steps", 0)
        row["updates_per_step"] = row["learner_updates"] / learning if learning else float("nan")

    def start_learner(self, state) -> None:
        if self.cmd.learner_thread and self.learner is None:
            self.learner = Learner(self.jitted.observe, state.agent, int(state.env_steps), self.cmd.learner_nice)

    def close_learner(self) -> None:
        if self.learner is not None:
            self.learner.close()
            self.learner = None

    def learned_state(self, state, row: dict | None = None):
        """`state` with the learner's state once it has learned from every transition handed over
        (waiting at most `safety.learner_wait_s`; `row` gets the wait and the learner's metrics).
        Without a learner thread: `state`."""
        if self.learner is None:
            return state
        waited = self.learner.wait(self.cmd.safety.learner_wait_s)
        if row is not None:
            row["learner_wait_s"] = waited
            self._learning_columns(row, self.learner.take_metrics())
        return state.replace(agent=self.learner.agent)

    def learned_so_far(self, state):
        """`state` with what a failed or stalled learner has learned, and the env steps it has."""
        import jax.numpy as jnp

        agent, env_steps = self.learner.snapshot()
        return state.replace(agent=agent, env_steps=jnp.int32(env_steps))

    def run(self, state, episodes: int):
        """Episodes until `episodes` are done; each ends with a return to zero, a checkpoint and
        a row of episodes.csv. The robot must be at zero with the target in place."""
        cmd, backends = self.cmd, self.backends
        self.state = state

        def going_on(state) -> bool:
            return int(state.episodes) < episodes and (
                cmd.max_env_steps is None or int(state.env_steps) < cmd.max_env_steps
            )

        while going_on(state):
            with collector_paused():
                state, row = self.episode(state)
            t0 = time.perf_counter()
            return_to_zero(backends.driver, cmd.safety)
            row["zero_seconds"] = time.perf_counter() - t0
            row["gc_s"] = collect_garbage()
            self.state = state = self.learned_state(state, row)
            stats = backends.driver.stats
            row.update(serial_retries=stats.retries, corrupt_replies=stats.corrupt_replies)
            # Logged before it is saved (as the trainer does): the history always reaches the
            # checkpoint, and a row past it (a crash in between) is dropped on resume.
            self.log(row)
            self.save(state, row["outcome"])
            if going_on(state):
                backends.rig.start_episode()
        return state

    def save(self, state, outcome: str) -> pathlib.Path:
        from ipk_jax import checkpoint

        meta = {"episodes": int(state.episodes), "env_steps": int(state.env_steps), "outcome": outcome}
        return checkpoint.save(
            self.run_dir / CHECKPOINTS, int(state.episodes), state, meta, keep=self.cmd.run.keep_checkpoints
        )

    def log(self, row: dict) -> None:
        self.pending = None
        self.rows.append(row)
        self.logger.log(row)
        if self.cmd.run.progress:
            print(
                f"episode {row['episode']}: return {row['episode_return']:8.2f}  task length "
                f"{row['task_length']:3d}  waypoints {row['waypoints']:2d}  ({row['outcome']})",
                flush=True,
            )


# ---------------------------------------------------------------------------------- session
def run_session(cmd: RealCommand, backends: Backends, run=None) -> SessionResult:
    """Calibrate (or load) the prior, then run the episodes of `cmd` on `backends`, in `run` (a
    locked RunDir; default: the command's, opened and locked here).

    Raises RealRunAborted after a fatal fault, Ctrl-C or any other error, with the motors
    stopped and the state saved (if any was learned yet)."""
    import jax

    from ipk_jax import checkpoint
    from ipk_jax.agents.registry import make_algo
    from ipk_jax.metrics_log import MetricsLogger
    from ipk_jax.robot.detection import calibrate_size
    from ipk_jax.rundir import find_prior

    run = run if run is not None else command_run_dir(cmd, f"real-{cmd.algo}-{cmd.env.mode}")
    run.write_json("config.json", cmd)
    driver = backends.driver
    loop: HostLoop | None = None
    logger = None
    calibration = None
    try:
        info = driver.hello()
        if cmd.run.progress:
            print(
                f"run directory: {run.path}\nmotor controller on {driver.port}: firmware {info.version}, "
                f"travel ±{info.travel:g}",
                flush=True,
            )
        return_to_zero(driver, cmd.safety)
        backends.rig.start_episode()

        detector = cmd.detector
        if cmd.size_distance is not None:
            frame = backends.camera.read(cmd.safety.frame_timeout_s)
            try:
                detector = calibrate_size(frame, cmd.size_distance, detector)
            except ValueError as err:
                raise TargetNotFound(f"size calibration: {err}") from None
            run.write_json("detector.json", detector)

        prior = find_prior(
            cmd.prior,
            lambda: calibrate_prior(cmd, backends, detector),
            resume=cmd.resume,
            init_from=cmd.init_from,
            progress=cmd.run.progress,
            source=f"camera {cmd.camera}, port {cmd.port}",
        )
        run.record_prior(prior)
        table, calibration = prior.table, prior.calibration
        if calibration is not None:
            backends.rig.start_episode()
        if cmd.calibrate_only:
            return SessionResult(run.path, None, [], calibration)

        algo = make_algo(cmd, OBS_SIZE, ACTION_SIZE, table)
        loop = HostLoop(cmd, backends, algo, detector, run.path, None)
        state = loop.init_state(cmd.run.seed)
        if cmd.resume is not None:
            state, _ = checkpoint.restore(run.path / CHECKPOINTS, state)
        elif cmd.init_from is not None:
            other, _ = checkpoint.restore(pathlib.Path(cmd.init_from) / CHECKPOINTS, init_template(cmd, state, table))
            state = state.replace(agent=other.agent, env_steps=other.env_steps)
        loop.state = state
        logger = MetricsLogger(
            run.path,
            name="episodes",
            resume=cmd.resume is not None,
            wandb=cmd.run.wandb,
            resume_step=int(state.env_steps) if cmd.resume is not None else None,
        )
        loop.logger = logger
        if cmd.run.progress:
            print(f"compiling {cmd.algo}'s act/observe...", flush=True)
        loop.warm_up(state)
        loop.start_learner(state)
        state = loop.run(state, cmd.episodes)
        if cmd.run.progress:
            returns = [r["episode_return"] for r in loop.rows]
            if returns:
                print(f"mean return {np.mean(returns):.2f} over {len(returns)} episodes; wrote {logger.csv_path}")
        return SessionResult(run.path, state, loop.rows, calibration, loop.periods)
    except (Exception, KeyboardInterrupt) as err:  # noqa: BLE001  any failure: stop, save, say why
        note = emergency_stop(driver)
        saved = None
        if loop is not None and loop.state is not None:
            try:
                try:  # the motors are stopped: the learner may finish what it was handed
                    state = loop.learned_state(loop.state)
                except (LearnerFailed, LearnerStalled) as learn_err:
                    state = loop.learned_so_far(loop.state)
                    note += f"; {learn_err}: saving what it learned up to env step {int(state.env_steps)}"
                if loop.pending is not None:
                    row = loop.pending
                    row["env_steps"] = int(state.env_steps)
                    if row["outcome"] == "aborted":  # cut short: it counts as an episode
                        state = state.replace(episodes=jax.numpy.int32(row["episode"] + 1))
                    row["note"] = describe(err)
                    if loop.logger is not None:
                        loop.log(row)
                saved = loop.save(state, "aborted")
            except BaseException as save_err:  # noqa: BLE001
                note += f"; saving the state FAILED: {save_err}"
        where = f"state saved at {saved}" if saved else "nothing learned yet, nothing saved"
        hint = f"; continue with --resume {run.path}" if saved else ""
        message = f"stopped: {describe(err)}. {note}; {where}{hint}"
        raise RealRunAborted(message, saved, isinstance(err, KeyboardInterrupt), err) from err
    finally:
        if loop is not None:
            loop.close_learner()
        if logger is not None:
            logger.close()


# the configs that shape each algorithm's learned state
LEARNER_SECTIONS = {
    "basic": (),
    "sac": ("sac", "sac_algo"),
    "mbpo": ("sac", "sac_algo", "ensemble", "mbpo"),
    "ipk": ("sac", "sac_algo", "ensemble", "mbpo", "ipk"),
}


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


def run_real(cmd: RealCommand, sim_env=None, setup: Callable[[Backends], None] | None = None) -> pathlib.Path:
    """`python -m ipk_jax.train real`: open the camera and the motor controller (or the
    simulated ones), run the session, and exit with a clear message on a fault (exit code 4,
    130 after Ctrl-C). Returns the run directory.

    `sim_env` (a ContinuumEnv) is the simulated robot of 'sim', to reuse its compiled step;
    `setup(backends)` runs once they are open (fault injection in tests)."""
    try:
        # a command built in code states its camera, port and episode count (the total to reach)
        cmd = resumed_command(cmd, None, {"real": RealCommand}, stated=("camera", "port", "episodes"))
        init_source(cmd)  # a bad --init-from stops here, before the run directory is made
        run_dir = command_run_dir(cmd, f"real-{cmd.algo}-{cmd.env.mode}")  # before the hardware is touched
    except ValueError as err:
        fail(err)
    try:
        with open_backends(cmd, sim_env) as backends:
            if setup is not None:
                setup(backends)
            result = run_session(cmd, backends, run_dir)
    except RealRunAborted as err:
        fail(err, EXIT_INTERRUPTED if err.interrupted else EXIT_FAULT)
    except RobotFault as err:  # opening the camera or the port
        fail(describe(err), EXIT_FAULT)
    finally:
        run_dir.unlock()  # the session is over, whichever way: `--resume` may take the run at once
    return result.run_dir


def main(argv: list[str] | None = None) -> None:
    import tyro

    from ipk_jax import compile_cache

    try:
        cmd = tyro.cli(RealCommand, args=argv)
        cmd = resumed_command(cmd, sys.argv[1:] if argv is None else argv, {"real": RealCommand})
    except ValueError as err:
        fail(err)
    compile_cache.configure_xla_flags(robot=True)  # synchronous dispatch for the learner (learner.py)
    compile_cache.enable()
    run_real(cmd)


if __name__ == "__main__":
    main()
