"""The simulated continuum robot as a pure-JAX environment (docs/method.md §2-§4).

`reset(key)` and `step(state, action)` are pure, jittable and vmappable: one MJX model, a batch of
`EnvState`s. One control step is `config.control_dt` seconds of simulated time, run as
`config.substeps` MJX steps inside a `lax.scan`.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from ipk_jax.envs import kinematics
from ipk_jax.envs import model as robot_model
from ipk_jax.envs.camera import CameraConfig, project
from ipk_jax.envs.routes import RouteConfig, sample_route

MODES = ("tracking", "distance")
TARGET_MOTIONS = ("advance", "clock")
OBS_SIZE = 7  # [w, l, h, acc_1..acc_4]
ACTION_SIZE = robot_model.NUM_MOTORS
# Coarser physics steps were measured to leave the tip more than 2% off a fine-timestep reference.
MAX_TIMESTEP = 0.1


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Reward shaping constants (paper's reward table)."""

    distance_weight: float | None = None
    """c_h, weight of |h| in the raw reward; None takes the mode's value (0 tracking, 0.5 distance)."""
    out_of_view: float = 30.0
    """The episode ends when |w| or |l| reaches this."""
    centred: float = 2.0
    """The target counts as centred when |w| and |l| are both within this."""
    centred_bonus: float = 10.0
    """Added when the target is centred; the target then advances to its next waypoint."""
    failure_penalty: float = 10.0
    """Subtracted when the target leaves the view or goes behind the camera (episode ends)."""
    final_bonus: float = 100.0
    """Added when the last waypoint is centred (episode ends)."""

    def __post_init__(self):
        if self.distance_weight is not None and self.distance_weight < 0:
            raise ValueError(f"reward.distance_weight must be >= 0 or None, got {self.distance_weight}")
        if not 0 < self.centred < self.out_of_view:
            raise ValueError(
                f"reward.centred must be in (0, reward.out_of_view={self.out_of_view}), got {self.centred}"
            )


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The simulated robot task. Mode I is `tracking`, Mode II `distance` (tracking + distance keeping)."""

    mode: Literal["tracking", "distance"] = "tracking"
    """Task: 'tracking' (Mode I) or 'distance' (Mode II, also hold the camera-target distance)."""
    task_length: int = 300
    """Control steps before truncation."""
    control_dt: float = 0.2
    """Simulated seconds per control step."""
    substeps: int = 4
    """MJX steps per control step; the physics timestep is control_dt / substeps. At 4 (0.05 s)
    the tip stays within 0.7% of a 4x finer-timestep reference over an episode."""
    motor_gain: float = 0.05
    """Tendon length wound per unit of motor set-point."""
    motor_travel: float = 1.5
    """Motor set-points are clipped to [-motor_travel, motor_travel]."""
    action_scale: float = 0.1
    """Each step adds action_scale x action to the motor set-points."""
    target_motion: Literal["advance", "clock"] = "advance"
    """How the target moves along its route (docs/method.md §3): 'advance' (the paper's
    simulator) jumps it to its next waypoint when the robot centres it; 'clock' (the paper's robot,
    a looping video on a screen) plays the route at `target_rate` whatever the robot does, each
    waypoint counted (+10) the first step it is centred while the target is on it."""
    target_rate: float = 1.0 / 3.0
    """'clock': waypoints the target moves on per control step. The default plays the 92-waypoint
    route in 273 steps, inside the 300-step episode, at about the pace IPK-MBPO keeps in 'advance'
    (it finishes the route); the choice is measured in docs/robot.md, "How the target moves"."""
    reward: RewardConfig = RewardConfig()
    camera: CameraConfig = CameraConfig()
    route: RouteConfig = RouteConfig()

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"env.mode must be one of {MODES}, got {self.mode!r}")
        if self.task_length < 1:
            raise ValueError(f"env.task_length must be >= 1, got {self.task_length}")
        if self.control_dt <= 0:
            raise ValueError(f"env.control_dt must be > 0, got {self.control_dt}")
        if self.substeps < 1:
            raise ValueError(f"env.substeps must be >= 1, got {self.substeps}")
        if self.control_dt / self.substeps > MAX_TIMESTEP:
            raise ValueError(
                f"env.substeps={self.substeps} gives a physics timestep of {self.control_dt / self.substeps:g} s; "
                f"use at most {MAX_TIMESTEP} s (substeps >= {self.control_dt / MAX_TIMESTEP:g})"
            )
        if self.target_motion not in TARGET_MOTIONS:
            raise ValueError(f"env.target_motion must be one of {TARGET_MOTIONS}, got {self.target_motion!r}")
        if not self.target_rate > 0:
            raise ValueError(f"env.target_rate must be > 0 (waypoints per control step), got {self.target_rate}")
        for name in ("motor_gain", "motor_travel", "action_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"env.{name} must be > 0, got {getattr(self, name)}")

    @property
    def timestep(self) -> float:
        return self.control_dt / self.substeps

    @property
    def distance_weight(self) -> float:
        if self.reward.distance_weight is not None:
            return self.reward.distance_weight
        return 0.5 if self.mode == "distance" else 0.0


@struct.dataclass
class EnvState:
    """Everything that changes during an episode."""

    data: mjx.Data
    setpoint: jax.Array  # (4,) motor set-points = accumulated 0.1*a (clipped to the travel)
    route: jax.Array  # (N, 3) waypoints in world coordinates
    waypoint: jax.Array  # int32: 'advance', the target's waypoint; 'clock', the first waypoint not yet counted
    reached: jax.Array  # int32, waypoints counted (centred) this episode, the route's last not included
    obs: jax.Array  # (7,) the last observation
    ref_distance: jax.Array  # camera-target distance at reset
    t: jax.Array  # int32, control steps taken this episode
    key: jax.Array  # for the next automatic reset
    distance_weight: jax.Array  # c_h of the reward (EnvConfig.distance_weight): state, so both modes share a program


@struct.dataclass
class CameraReading:
    """What the tip camera and the motors report after a step, before reward logic."""

    w: jax.Array
    l: jax.Array
    h: jax.Array
    visible: jax.Array


class ContinuumEnv:
    """Pure functional environment; the instance only holds the (constant) model."""

    obs_size = OBS_SIZE
    action_size = ACTION_SIZE

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config
        self.robot = robot_model.load(timestep=config.timestep)
        m = self.robot.mj_model
        self.mjx_model = mjx.put_model(m)
        rest = mujoco.MjData(m)
        mujoco.mj_forward(m, rest)
        self._rest_data = mjx.put_data(m, rest)
        # Routes start `view_distance` straight below the resting tip camera.
        self._route_origin = jnp.asarray(self.robot.rest_camera_pos - np.array([0.0, 0.0, config.route.view_distance]))
        self._chain = kinematics.chain_to(m, self.robot.tip_body)
        self._tip_site_local = jnp.asarray(m.site_pos[self.robot.tip_site])
        self._cam_local_pos = jnp.asarray(m.cam_pos[self.robot.tip_camera])
        cam_local_mat = np.zeros(9)
        mujoco.mju_quat2Mat(cam_local_mat, m.cam_quat[self.robot.tip_camera])
        self._cam_local_mat = jnp.asarray(cam_local_mat.reshape(3, 3))
        # Host loops (gym wrapper, calibration, episode runner) share these, so each compiles once.
        self.jit_reset = jax.jit(self.reset)
        self.jit_step = jax.jit(self.step)

    # ----------------------------------------------------------------------------------- reset
    def reset(self, key: jax.Array) -> EnvState:
        """The robot at rest and a fresh route drawn from `key`; the target at its first waypoint."""
        route_key, next_key = jax.random.split(key)
        route = self._route_origin + sample_route(self.config.route, route_key)
        data = self._place_target(self._rest_data, route[0])
        setpoint = jnp.zeros(ACTION_SIZE)
        seen = self._observe(data, route[0], jnp.float32(0.0))
        ref = self._distance(data, route[0])
        obs = self._obs_vector(seen.w, seen.l, jnp.float32(0.0), setpoint)
        return EnvState(
            data=data,
            setpoint=setpoint,
            route=route,
            waypoint=jnp.int32(0),
            reached=jnp.int32(0),
            obs=obs,
            ref_distance=ref,
            t=jnp.int32(0),
            key=next_key,
            distance_weight=jnp.float32(self.config.distance_weight),
        )

    # ------------------------------------------------------------------------------------ step
    def step(self, state: EnvState, action: jax.Array):
        """One control step. Returns `(state, obs, reward, terminated, truncated, info)`.

        The one definition of a step (docs/method.md §3), which the robot's loop follows too: the
        robot moves (and, with 'clock', the target with it, on its clock); the reward and events
        are computed on the observation of that state; then, with 'advance', a centred target
        moves on to its next waypoint before the next observation."""
        cfg = self.config
        num_waypoints = state.route.shape[0]
        moved, finite = self.move_robot(state, action)
        seen = self._observe(moved.data, self.target_position(moved), state.ref_distance)
        outcome, waypoint = score_step(
            cfg, state.obs[0], state.obs[1], seen, state.waypoint, moved.t, num_waypoints, state.distance_weight
        )
        moved = moved.replace(waypoint=waypoint, reached=state.reached + outcome.advance)
        after = seen  # 'clock': the target moved within the step, the scored observation is the next
        if cfg.target_motion == "advance":
            moved = moved.replace(data=self._place_target(moved.data, self.target_position(moved)))
            after = self._observe(moved.data, self.target_position(moved), state.ref_distance)
        obs = self._obs_vector(after.w, after.l, after.h, moved.setpoint)

        reward = jnp.where(finite, outcome.reward, -cfg.reward.failure_penalty)
        terminated = outcome.terminated | ~finite
        obs = jnp.where(finite, obs, self._obs_vector(0.0, 0.0, 0.0, jnp.zeros(ACTION_SIZE)))
        truncated = (moved.t >= cfg.task_length) & ~terminated
        new_state = self.finite_or_rest(moved, finite).replace(obs=obs)
        data = new_state.data
        info = {
            "centred": outcome.advance,
            "moved_on": outcome.advance & (cfg.target_motion == "advance"),
            "waypoint": new_state.reached,
            "lost": outcome.lost,
            "finished": outcome.finished,
            "nonfinite": ~finite,
            "tip_pos": self.tip_position(data),
        }
        return new_state, obs, reward.astype(jnp.float32), terminated, truncated, info

    def move_robot(self, state: EnvState, action: jax.Array) -> tuple[EnvState, jax.Array]:
        """The physics of one control step: the motors' set-points moved by `action`, the MJX
        substeps, `t` counted; with 'clock' the target goes on along its route meanwhile. No reward,
        no waypoint logic (`step` adds them). Returns (state, whether the physics stayed finite)."""
        cfg = self.config
        setpoint, ctrl = self.control(state.setpoint, action)
        data = state.data.replace(ctrl=ctrl.astype(state.data.ctrl.dtype))

        def substep(d, _):
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(substep, data, None, length=cfg.substeps)
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        moved = state.replace(data=data, setpoint=setpoint, t=state.t + 1)
        if cfg.target_motion == "clock":
            moved = moved.replace(data=self._place_target(data, self.target_position(moved)))
        return moved, finite

    def finite_or_rest(self, state: EnvState, finite) -> EnvState:
        """`state`, or where its physics went non-finite the robot at rest (the target where it
        is), so a bad step cannot poison a batch; the episode ends there (`step`)."""
        rest = self._place_target(self._rest_data, self.target_position(state))
        data = jax.tree.map(lambda bad, good: jnp.where(finite, bad, good), state.data, rest)
        return state.replace(data=data, setpoint=jnp.where(finite, state.setpoint, 0.0))

    def target_position(self, state: EnvState) -> jax.Array:
        """Where the target is: 'advance', its waypoint; 'clock', between the two waypoints its
        clock is between (the route played as a continuous path)."""
        if self.config.target_motion == "advance":
            return state.route[state.waypoint]
        return clock_position(self.config.target_rate, state.t, state.route)

    def advance_target(self, state: EnvState) -> EnvState:
        """'advance': the target moved on to its next waypoint (what `step` does on a centring; the
        robot's host loop asks its simulated world for it)."""
        return self.set_waypoint(state, jnp.minimum(state.waypoint + 1, state.route.shape[0] - 1)).replace(
            reached=state.reached + 1
        )

    def control(self, setpoint, action):
        """(next set-point, tendon servo targets) of an action in [-1, 1] (clipped) from
        `setpoint`: the motors' law of `step`, also for host loops that step the model in MuJoCo C."""
        cfg = self.config
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        setpoint = jnp.clip(setpoint + cfg.action_scale * action, -cfg.motor_travel, cfg.motor_travel)
        return setpoint, robot_model.tendon_targets(self.robot, setpoint, cfg.motor_gain)

    def step_autoreset(self, state: EnvState, action: jax.Array):
        """`step`, then a reset (from the state's own key) where the episode ended.

        The returned obs is the first observation of the new episode; `info["final_obs"]` keeps the
        last observation of the old one, for the transition that ended it.
        """
        # the jitted step and reset: a program that also evaluates (`ipk_jax.loops.sim.Trainer`)
        # traces the MJX step once, its second use served by JAX's trace cache
        state, obs, reward, terminated, truncated, info = self.jit_step(state, action)
        done = terminated | truncated
        fresh = self.jit_reset(state.key).replace(distance_weight=state.distance_weight)
        state = jax.tree.map(lambda new, old: jnp.where(done, new, old), fresh, state)
        info = dict(info, final_obs=obs)
        return state, state.obs, reward, terminated, truncated, info

    def set_waypoint(self, state: EnvState, index) -> EnvState:
        """Move the target to waypoint `index` of the state's route and observe it (used to start
        from an off-centre target)."""
        index = jnp.asarray(index, jnp.int32)
        target = state.route[index]
        data = self._place_target(state.data, target)
        seen = self._observe(data, target, state.ref_distance)
        return state.replace(data=data, waypoint=index, obs=self._obs_vector(seen.w, seen.l, seen.h, state.setpoint))

    # -------------------------------------------------------------------------------- helpers
    def camera_pose(self, data: mjx.Data):
        """World position and rotation matrix of the tip camera for the data's current qpos."""
        return self.camera_pose_at(data.qpos)

    def camera_pose_at(self, qpos):
        """World position and rotation matrix of the tip camera at joint positions `qpos`."""
        body_pos, body_mat = kinematics.body_pose(self._chain, qpos)
        return body_pos + body_mat @ self._cam_local_pos, body_mat @ self._cam_local_mat

    def tip_position(self, data: mjx.Data):
        """World position of the tip site for the data's current qpos."""
        body_pos, body_mat = kinematics.body_pose(self._chain, data.qpos)
        return body_pos + body_mat @ self._tip_site_local

    def _distance(self, data, target):
        cam_pos, _ = self.camera_pose(data)
        return jnp.linalg.norm(target - cam_pos)

    def _observe(self, data, target, ref_distance) -> CameraReading:
        return self.observe_at(data.qpos, target, ref_distance)

    def observe_at(self, qpos, target, ref_distance) -> CameraReading:
        """What the tip camera reports of `target` at joint positions `qpos` (the observation's
        w, l and h); also for host loops that step the model in MuJoCo C (the prior's calibration)."""
        cam_pos, cam_mat = self.camera_pose_at(qpos)
        w, l, distance, visible = project(self.config.camera, cam_pos, cam_mat, target)
        # A real camera cannot report a target outside its image: clip to the image's extent.
        half_w, half_l = self.config.camera.half_extent
        return CameraReading(
            w=jnp.clip(w, -half_w, half_w),
            l=jnp.clip(l, -half_l, half_l),
            h=100.0 * (distance - ref_distance),
            visible=visible,
        )

    def _place_target(self, data, target):
        return data.replace(mocap_pos=data.mocap_pos.at[self.robot.target_mocap].set(target))

    @staticmethod
    def _obs_vector(w, l, h, setpoint):
        return jnp.concatenate([jnp.stack([w, l, h]).astype(jnp.float32), setpoint.astype(jnp.float32)])


@struct.dataclass
class StepOutcome:
    reward: jax.Array
    terminated: jax.Array
    advance: jax.Array  # a waypoint not yet counted centred: counted ('advance': the target moves on)
    lost: jax.Array  # target behind the camera or out of view
    finished: jax.Array  # last waypoint centred


def clock_index(rate, t, num_waypoints):
    """'clock': the waypoint the target is on after `t` control steps of its route."""
    return jnp.minimum(jnp.floor(t * rate), num_waypoints - 1).astype(jnp.int32)


def clock_position(rate, t, route):
    """'clock': the target's position after `t` control steps, along the straight segments between
    its route's waypoints (held at the last)."""
    s = jnp.clip(t * rate, 0.0, route.shape[0] - 1.0)
    i = jnp.minimum(jnp.floor(s).astype(jnp.int32), route.shape[0] - 2)
    frac = s - i
    return route[i] * (1.0 - frac) + route[i + 1] * frac


def target_waypoint(cfg: EnvConfig, waypoint, t, num_waypoints):
    """The waypoint the target is on after `t` control steps of its route: 'advance', the state's
    `waypoint`; 'clock', where its clock is."""
    if cfg.target_motion == "advance":
        return waypoint
    return clock_index(cfg.target_rate, t, num_waypoints)


def score_step(cfg: EnvConfig, w_prev, l_prev, seen: CameraReading, waypoint, t, num_waypoints, distance_weight=None):
    """A step's reward and events on `seen` (the observation of the state it produced, at control
    step `t` of the episode), and the state's `waypoint` after it: the one scoring of both the
    simulator (`ContinuumEnv.step`) and the robot's loop. Returns (StepOutcome, waypoint)."""
    index = target_waypoint(cfg, waypoint, t, num_waypoints)
    outcome = reward_and_events(
        cfg, w_prev, l_prev, seen, index, num_waypoints, distance_weight, countable=index >= waypoint
    )
    return outcome, jnp.where(outcome.advance, jnp.minimum(index + 1, num_waypoints - 1), waypoint)


def reward_and_events(
    cfg: EnvConfig, w_prev, l_prev, seen: CameraReading, waypoint, num_waypoints, distance_weight=None, countable=True
) -> StepOutcome:
    """Raw reward and the special cases of the paper's reward table (docs/method.md §3); `distance_weight`
    (c_h, possibly traced) defaults to the config's. `waypoint` is the one the target is on;
    `countable`: it has not been counted yet (always, with 'advance'; with 'clock' a waypoint
    counts once), so centring it earns the bonus and moves the count on."""
    rc = cfg.reward
    distance_weight = cfg.distance_weight if distance_weight is None else distance_weight
    not_visible = ~seen.visible
    w = jnp.where(not_visible, w_prev, seen.w)
    l = jnp.where(not_visible, l_prev, seen.l)
    reward = (jnp.abs(w_prev) - jnp.abs(w)) + (jnp.abs(l_prev) - jnp.abs(l)) - distance_weight * jnp.abs(seen.h)
    out_of_view = ~not_visible & ((jnp.abs(w) >= rc.out_of_view) | (jnp.abs(l) >= rc.out_of_view))
    lost = not_visible | out_of_view
    centred = ~lost & (jnp.abs(w) <= rc.centred) & (jnp.abs(l) <= rc.centred) & countable
    finished = centred & (waypoint >= num_waypoints - 1)
    reward = reward - rc.failure_penalty * lost + rc.centred_bonus * centred + rc.final_bonus * finished
    return StepOutcome(
        reward=reward, terminated=lost | finished, advance=centred & ~finished, lost=lost, finished=finished
    )
