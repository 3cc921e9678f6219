"""The simulated robot and target that stand in for hardware: one `ContinuumEnv` state that the
simulated firmware moves (motor set-points -> the env's jitted step) and the simulated camera
renders. Thread-safe: the firmware runs in its own thread."""
from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
import numpy as np

from ipk_jax.envs import ContinuumEnv, project


class SimWorld:
    """The robot (MJX physics through the env's jitted step) and the target on its route.

    Motor set-points reach their commanded value at the env's speed: at most `action_scale`
    per control step, the action limit of the simulator (so one host step is always reached).
    The target behaves as in the simulator: when the robot centres it, it moves on to its next
    waypoint; `hold_target(True)` pins it where it is (calibration).
    """

    def __init__(self, env: ContinuumEnv, seed: int = 0):
        self.env = env
        self.lock = threading.RLock()
        self._key = jax.random.key(seed)
        self._pin = jax.jit(env.set_waypoint)
        self._truth = jax.jit(self._truth_fn)
        self._held: int | None = None
        self.physics_steps = 0
        self.routes = 0
        self.state = env.jit_reset(self._next_key())

    def _next_key(self) -> jax.Array:
        self._key, key = jax.random.split(self._key)
        return key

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
            state, *_ = self.env.jit_step(self.state, jnp.asarray(action, jnp.float32))
            if self._held is not None:
                state = self._pin(state, self._held)
            self.state = state
            self.physics_steps += 1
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

    def hold_target(self, hold: bool) -> None:
        with self.lock:
            self._held = int(self.state.waypoint) if hold else None

    def _truth_fn(self, state):
        pos, mat = self.env.camera_pose(state.data)
        target = state.data.mocap_pos[self.env.robot.target_mocap]
        w, l, distance, visible = project(self.env.config.camera, pos, mat, target)
        return w, l, distance, visible

    def truth(self) -> dict:
        """The JAX pinhole projection of the target in the current state (unclipped)."""
        with self.lock:
            w, l, distance, visible = jax.device_get(self._truth(self.state))
        return {"w": float(w), "l": float(l), "distance": float(distance), "visible": bool(visible)}

    def snapshot(self) -> dict:
        """What a renderer needs, copied under the lock."""
        with self.lock:
            data = self.state.data
            return {k: np.asarray(getattr(data, k)) for k in ("qpos", "qvel", "mocap_pos", "mocap_quat")}
