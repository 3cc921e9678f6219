"""The real robot's host loop (docs/method.md §7): camera frame -> target detection -> observation
`[w, l, h, acc_1..4]` -> an algorithm's jitted `act` -> motor set-points over the serial link ->
the algorithm's jitted `observe` (store, learn), one episode per epoch of the one epoch loop
(`ipk_jax.experiment.run`, through `ipk_jax.robot.session`), with the safety rules of
`ipk_jax.robot.safety`. This module holds what is the robot's own: pacing, detection, the
episode and its safety, the actor/learner split; the run's records are the session's sink's.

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
"""

from __future__ import annotations

import collections
import contextlib
import functools
import gc
import time
from typing import Any

import numpy as np
from flax import struct

from ipk_jax.agents.base import learner_metrics, stack
from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE, EnvConfig
from ipk_jax.loops.epochs import EpochCut
from ipk_jax.loops.host import JittedAlgo
from ipk_jax.robot.backends import Backends
from ipk_jax.robot.command import RealCommand
from ipk_jax.robot.detection import DetectorConfig
from ipk_jax.robot.errors import EncoderOverRange, TargetNotFound
from ipk_jax.robot.learner import Learner, LearnerFailed, LearnerStalled
from ipk_jax.robot.safety import Halt, SafetyConfig, clear_watchdog, describe, emergency_stop, return_to_zero


@struct.dataclass
class RealState:
    """Everything a checkpoint holds: the algorithm's state (networks, optimisers, buffers), the
    key, and the counters."""

    agent: Any
    key: Any
    env_steps: Any  # int32
    episodes: Any  # int32, episodes completed (aborted ones included)
    start_env_steps: Any = 0  # int32, the env steps it began with (--init-from's run's): not this run's own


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


def _events_fn(cfg: EnvConfig, num_waypoints: int, w_prev, l_prev, w, l, h, visible, waypoint, t):
    from ipk_jax.envs.continuum import CameraReading, score_step

    seen = CameraReading(w=w, l=l, h=h, visible=visible)
    out, waypoint = score_step(cfg, w_prev, l_prev, seen, waypoint, t, num_waypoints)
    return out.reward, out.terminated, out.advance, out.finished, waypoint


def route_length(env: EnvConfig) -> int:
    """Waypoints of a target route of the env's route config (the final bonus comes at the last)."""
    import jax

    from ipk_jax.envs.routes import sample_route

    return int(jax.eval_shape(lambda k: sample_route(env.route, k), jax.random.key(0)).shape[0])


# -------------------------------------------------------------------------------------- loop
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
    """Episodes on the robot with the algorithm's jitted act/observe, one per `epoch`; `self.state` is
    always the latest state (what an episode cut short keeps, through `learned_state` when a
    learner thread learns).

    With `cmd.learner_thread` the loop only acts: each step's transition goes to a `Learner`,
    whose newest published state the next step acts with; between episodes (during the return to
    zero, then waiting, for `learner_wait_s` at most) it learns from the rest before the checkpoint."""

    def __init__(self, cmd: RealCommand, backends: Backends, algo, detector: DetectorConfig, halt: Halt):
        import jax

        self.cmd, self.backends, self.algo, self.detector, self.halt = cmd, backends, algo, detector, halt
        self.jitted = JittedAlgo(algo)
        self._events = jax.jit(functools.partial(_events_fn, cmd.env, route_length(cmd.env)))
        self.state = None
        self.pending: dict | None = None  # the row of the episode under way
        self.episodes_run = 0  # by this loop
        self.pacer = pacer_for(cmd)
        self.periods: list[float] = []  # every SET-to-SET interval of this loop's episodes
        self.learner: Learner | None = None

    def init_state(self, key):
        """A fresh state from `key` (the run's seed's)."""
        import jax
        import jax.numpy as jnp

        agent_key, key = jax.random.split(key)
        return RealState(
            agent=self.algo.init(agent_key),
            key=key,
            env_steps=jnp.int32(0),
            episodes=jnp.int32(0),
            start_env_steps=jnp.int32(0),
        )

    def warm_up(self, state) -> None:
        """Compile act/observe/events before the motors move (no compile pause mid-episode)."""
        import jax

        zeros = np.zeros(OBS_SIZE, np.float32)
        jax.block_until_ready(
            self.jitted.step(
                state.agent, state.key, int(state.env_steps), zeros, lambda action: (zeros, 0.0, False, False)
            )[:4]
        )
        jax.block_until_ready(self._events(0.0, 0.0, 0.0, 0.0, 0.0, True, 0, 1))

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
        if self.backends.rig.route is not None:  # the simulated rig's: the simulator can run the same routes
            row["route"] = self.backends.rig.route
        self.pending = row
        t_start = time.perf_counter()
        found = find_target(camera, self.detector, cmd.safety)
        reference = found.distance
        obs = np.array([found.w, found.l, 0.0, 0.0, 0.0, 0.0, 0.0], np.float32)
        setpoint = np.zeros(ACTION_SIZE)
        agent, key, env_steps = state.agent, state.key, int(state.env_steps)
        learner = self.learner
        updates_before = gradient_updates(agent if learner is None else learner.agent)
        waypoint, reached, errors, updates, backlog = 0, 0, [], [], 0
        advance_mode = cmd.env.target_motion == "advance"
        outcome = "truncated"
        self.pacer.start()
        for step in range(cmd.env.task_length):
            seen = {}

            def env_step(a):
                """Move the motors by `a`, read the camera: the task's reward and events on that frame
                (`ContinuumEnv.step`'s one definition); a centred target then moved on ('advance') and
                its new place read, for the next observation."""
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
                reward, terminated, advance, finished, next_waypoint = jax.device_get(
                    self._events(float(obs[0]), float(obs[1]), w, l, h, visible, waypoint, step + 1)
                )
                seen.update(w=w, l=l, h=h, advance=advance, finished=finished, waypoint=int(next_waypoint))
                moved_on = bool(advance) and advance_mode
                if moved_on:  # the next observation is of the target's next waypoint
                    self.backends.rig.advance_target()
                    after = detect(camera.read(cmd.safety.frame_timeout_s), self.detector, reference)
                    if after is not None:
                        w, l, h = after.w, after.l, after.h
                return np.array([w, l, h, *target], np.float32), reward, terminated, moved_on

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
            waypoint = seen["waypoint"]
            reached += int(seen["advance"])
            obs = next_obs
            if terminated:
                outcome = "finished" if seen["finished"] else "lost"
                break
        row.update(outcome=outcome, waypoints=reached)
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

    def epoch(self, state) -> tuple[Any, dict]:
        """One episode, its return to zero and the learner's catching up: (state, row). The robot
        must be at zero with the target in place. An error or an interrupt in it stops the motors
        (`halt`) and cuts the episode short: `EpochCut` carries what it did, to be kept."""
        cmd, backends = self.cmd, self.backends
        if self.episodes_run == 0:  # before the first episode's motors move: no compile pause mid-episode
            if cmd.run.progress:
                print(f"compiling {cmd.algo}'s act/observe...", flush=True)
            self.warm_up(state)
            self.start_learner(state)
        else:
            backends.rig.start_episode()
        self.episodes_run += 1
        self.state = state
        try:
            with collector_paused():
                state, row = self.episode(state)
            t0 = time.perf_counter()
            return_to_zero(backends.driver, cmd.safety)
            row["zero_seconds"] = time.perf_counter() - t0
            row["gc_s"] = collect_garbage()
            self.state = state = self.learned_state(state, row)
            stats = backends.driver.stats
            row.update(serial_retries=stats.retries, corrupt_replies=stats.corrupt_replies)
        except BaseException as err:  # noqa: BLE001  any failure: stop, keep the episode so far
            if self.pending is None:  # no episode begun: nothing to keep
                raise
            raise EpochCut(*self.cut(err), err) from err
        self.pending = None
        return state, row

    def cut(self, err: BaseException) -> tuple[Any, dict]:
        """The state and row of the episode under way, stopped by `err`: the motors stopped, what
        the learner was handed learned (or what a failed learner has), the episode counted."""
        import jax.numpy as jnp

        self.halt(err)
        row, state, self.pending = self.pending, self.state, None
        try:  # the motors are stopped: the learner may finish what it was handed
            state = self.learned_state(state)
        except (LearnerFailed, LearnerStalled) as learn_err:
            state = self.learned_so_far(state)
            self.halt.note += f"; {learn_err}: saving what it learned up to env step {int(state.env_steps)}"
        row["env_steps"] = int(state.env_steps)
        if row["outcome"] == "aborted":  # cut short: it counts as an episode
            state = state.replace(episodes=jnp.int32(row["episode"] + 1))
        row["note"] = describe(err)
        return state, row
