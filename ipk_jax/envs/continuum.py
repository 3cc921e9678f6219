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
    waypoint: jax.Array  # int32, index of the current target waypoint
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
            obs=obs,
            ref_distance=ref,
            t=jnp.int32(0),
            key=next_key,
            distance_weight=jnp.float32(self.config.distance_weight),
        )

    # ------------------------------------------------------------------------------------ step
    def step(self, state: EnvState, action: jax.Array):
        """One control step. Returns `(state, obs, reward, terminated, truncated, info)`."""
        cfg = self.config
        setpoint, ctrl = self.control(state.setpoint, action)
        data = state.data.replace(ctrl=ctrl.astype(state.data.ctrl.dtype))

        def substep(d, _):
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(substep, data, None, length=cfg.substeps)

        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        target = state.route[state.waypoint]
        seen = self._observe(data, target, state.ref_distance)
        outcome = reward_and_events(
            cfg, state.obs[0], state.obs[1], seen, state.waypoint, state.route.shape[0], state.distance_weight
        )

        # A centred target moves on to the next waypoint before the next observation.
        waypoint = jnp.where(outcome.advance, jnp.minimum(state.waypoint + 1, state.route.shape[0] - 1), state.waypoint)
        new_target = state.route[waypoint]
        data = self._place_target(data, new_target)
        moved = self._observe(data, new_target, state.ref_distance)
        obs = self._obs_vector(moved.w, moved.l, moved.h, setpoint)

        # A state that went non-finite ends its episode and is replaced by the rest state, so it
        # cannot poison a batch.
        reward = jnp.where(finite, outcome.reward, -cfg.reward.failure_penalty)
        terminated = outcome.terminated | ~finite
        data = jax.tree.map(
            lambda bad, good: jnp.where(finite, bad, good), data, self._place_target(self._rest_data, new_target)
        )
        obs = jnp.where(finite, obs, self._obs_vector(0.0, 0.0, 0.0, jnp.zeros(ACTION_SIZE)))
        setpoint = jnp.where(finite, setpoint, 0.0)

        t = state.t + 1
        truncated = (t >= cfg.task_length) & ~terminated
        new_state = state.replace(data=data, setpoint=setpoint, waypoint=waypoint, obs=obs, t=t)
        info = {
            "centred": outcome.advance,
            "waypoint": waypoint,
            "lost": outcome.lost,
            "finished": outcome.finished,
            "nonfinite": ~finite,
            "tip_pos": self.tip_position(data),
        }
        return new_state, obs, reward.astype(jnp.float32), terminated, truncated, info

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
    advance: jax.Array  # target centred: move on to the next waypoint
    lost: jax.Array  # target behind the camera or out of view
    finished: jax.Array  # last waypoint centred


def reward_and_events(
    cfg: EnvConfig, w_prev, l_prev, seen: CameraReading, waypoint, num_waypoints, distance_weight=None
) -> StepOutcome:
    """Raw reward and the special cases of the paper's reward table (docs/method.md §3); `distance_weight`
    (c_h, possibly traced) defaults to the config's."""
    rc = cfg.reward
    distance_weight = cfg.distance_weight if distance_weight is None else distance_weight
    not_visible = ~seen.visible
    w = jnp.where(not_visible, w_prev, seen.w)
    l = jnp.where(not_visible, l_prev, seen.l)
    reward = (jnp.abs(w_prev) - jnp.abs(w)) + (jnp.abs(l_prev) - jnp.abs(l)) - distance_weight * jnp.abs(seen.h)
    out_of_view = ~not_visible & ((jnp.abs(w) >= rc.out_of_view) | (jnp.abs(l) >= rc.out_of_view))
    lost = not_visible | out_of_view
    centred = ~lost & (jnp.abs(w) <= rc.centred) & (jnp.abs(l) <= rc.centred)
    finished = centred & (waypoint >= num_waypoints - 1)
    reward = reward - rc.failure_penalty * lost + rc.centred_bonus * centred + rc.final_bonus * finished
    return StepOutcome(
        reward=reward, terminated=lost | finished, advance=centred & ~finished, lost=lost, finished=finished
    )
