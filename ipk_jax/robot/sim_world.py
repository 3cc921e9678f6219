"""The simulated robot and target that stand in for hardware: one `ContinuumEnv` state that the
simulated firmware moves (motor set-points -> the env's jitted step) and the simulated camera
renders. Thread-safe: the firmware runs in its own thread."""

from __future__ import annotations

import functools
import threading

import jax
import jax.numpy as jnp
import numpy as np

from ipk_jax.envs import ContinuumEnv, project


@functools.lru_cache(maxsize=8)
def _programs(env: ContinuumEnv):
    """Jitted helpers, once per env (worlds on the same env share their compiled programs)."""

    def truth(state):
        pos, mat = env.camera_pose(state.data)
        target = state.data.mocap_pos[env.robot.target_mocap]
        return project(env.config.camera, pos, mat, target)

    def place(state, position):
        data = state.data
        return state.replace(data=data.replace(mocap_pos=data.mocap_pos.at[env.robot.target_mocap].set(position)))

    def keep_target(before, after):
        """`after`, the env's step from `before`, with the target where the world keeps it: with
        'advance' on its waypoint until the host moves it on (the env's step moved it on when
        its exact projection was centred); with 'clock' where the step's clock put it."""
        if env.config.target_motion == "clock":
            return after
        return place(after, env.target_position(before)).replace(waypoint=before.waypoint, reached=before.reached)

    return jax.jit(env.set_waypoint), jax.jit(truth), jax.jit(place), jax.jit(keep_target), jax.jit(env.advance_target)


def route_key(seed: int, route: int) -> jax.Array:
    """The key `SimWorld(env, seed)` draws its `route`-th route from (0: its first state's; r: the
    one `new_route` draws when `routes` becomes r), so the simulator can run on a run's routes."""
    key = jax.random.key(seed)
    for _ in range(route + 1):
        key, sub = jax.random.split(key)
    return sub


class SimWorld:
    """The robot (MJX physics through the env's jitted step) and the target on its route.

    Motor set-points reach their commanded value at the env's speed: at most `action_scale`
    per control step, the action limit of the simulator (so one host step is always reached).
    A control step is the env's physics (its own compiled step, whose reward and waypoint logic
    the world leaves out): the reward and the waypoints are the host loop's, as the camera shows
    them. The target moves as the env's
    `target_motion` says: 'clock', along its route on the world's own clock (its control steps
    since the route began, held steps included); 'advance', only when the host says so
    (`advance_target`, after it has scored the frame that centred it), as a rig that shows the next
    waypoint on command. `hold_target(True)` pins it where it is (calibration).
    """

    def __init__(self, env: ContinuumEnv, seed: int = 0):
        self.env = env
        self.lock = threading.RLock()
        self._seed, self._draws = seed, 0
        self._pin, self._truth, self._place, self._keep_target, self._advance = _programs(env)
        self._held: int | None = None
        self.physics_steps = 0
        self.routes = 0
        self.version = 0  # counts every change of the state (what a streaming camera renders anew)
        self.state = env.jit_reset(self._next_key())
        # Compile (or load) the programs here, not in the firmware thread on its first command.
        jax.block_until_ready(self._step(self.state, jnp.zeros(4, jnp.float32)))
        jax.block_until_ready(self._pin(self.state, 0))
        if env.config.target_motion == "advance":
            jax.block_until_ready(self._advance(self.state))

    def _step(self, state, action):
        """One control step of the physics: the env's own (compiled) step, its reward and waypoint
        logic left to the host (`keep_target`)."""
        return self._keep_target(state, self.env.jit_step(state, action)[0])

    def _next_key(self) -> jax.Array:
        self._draws += 1
        return route_key(self._seed, self._draws - 1)

    @property
    def setpoint(self) -> np.ndarray:
        with self.lock:
            return np.asarray(self.state.setpoint, dtype=np.float64)

    def drive(self, targets) -> np.ndarray:
        """One control step of physics with the motors moving towards `targets`; returns the
        set-points reached."""
        cfg = self.env.config
        with self.lock:
            current = np.asarray(self.state.setpoint, dtype=np.float64)
            action = np.clip((np.asarray(targets, np.float64) - current) / cfg.action_scale, -1.0, 1.0)
            state = self._step(self.state, jnp.asarray(action, jnp.float32))
            if self._held is not None:
                state = self._pin(state, self._held)
            self.state = state
            self.physics_steps += 1
            self.version += 1
            return np.asarray(state.setpoint, dtype=np.float64)

    def home(self, settle_steps: int = 10, tolerance: float = 1e-6) -> np.ndarray:
        """Ramp every motor to 0 at full speed, then let the robot settle for `settle_steps`."""
        travel = self.env.config.motor_travel
        max_ramp = int(np.ceil(2 * travel / self.env.config.action_scale)) + 2
        for _ in range(max_ramp):
            if np.max(np.abs(self.setpoint)) <= tolerance:
                break
            self.drive(np.zeros(4))
        for _ in range(settle_steps):
            self.drive(np.zeros(4))
        return self.setpoint

    def to_rest(self) -> None:
        """Put the robot at rest (straight, still, motors at 0); the target stays where it is."""
        with self.lock:
            rest = self.env.jit_reset(route_key(self._seed, 0)).data  # the robot at rest: any route's
            data = rest.replace(mocap_pos=self.state.data.mocap_pos, mocap_quat=self.state.data.mocap_quat)
            self.state = self.state.replace(data=data, setpoint=jnp.zeros_like(self.state.setpoint))
            self.version += 1

    def new_route(self) -> None:
        """A fresh target route; the target goes to its start (under the resting tip). The robot
        stays as it is."""
        with self.lock:
            fresh = self.env.jit_reset(self._next_key())
            data = self.state.data.replace(mocap_pos=fresh.data.mocap_pos)
            self.state = fresh.replace(data=data, setpoint=self.state.setpoint)
            if self._held is not None:
                self._held = 0
            self.routes += 1
            self.version += 1

    def hold_target(self, hold: bool) -> None:
        with self.lock:
            self._held = int(self.state.waypoint) if hold else None

    def advance_target(self) -> None:
        """'advance': the target on to its next waypoint (the host centred it)."""
        with self.lock:
            if self._held is None:
                self.state = self._advance(self.state)
                self.version += 1

    def move_target(self, waypoint: int) -> None:
        """Put the target at waypoint `waypoint` of its route."""
        with self.lock:
            self.state = self._pin(self.state, int(waypoint))
            if self._held is not None:
                self._held = int(waypoint)
            self.version += 1

    def place_target(self, position) -> None:
        """Put the target at a world position (off its route; tests)."""
        with self.lock:
            self.state = self._place(self.state, jnp.asarray(position, jnp.float32))
            self.version += 1

    def truth(self) -> dict:
        """The JAX pinhole projection of the target in the current state (unclipped)."""
        with self.lock:
            w, l, distance, visible = jax.device_get(self._truth(self.state))
        return {"w": float(w), "l": float(l), "distance": float(distance), "visible": bool(visible)}

    def snapshot(self) -> dict:
        """What a renderer needs, copied under the lock, and the state's `version`."""
        with self.lock:
            data = self.state.data
            snap = {k: np.asarray(getattr(data, k)) for k in ("qpos", "qvel", "mocap_pos", "mocap_quat")}
            return dict(snap, version=self.version)
