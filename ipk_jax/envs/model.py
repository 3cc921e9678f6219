"""Loading the continuum robot's MJCF and the constants the environment needs from it."""

from __future__ import annotations

import dataclasses
import pathlib

import mujoco
import numpy as np

ASSET = pathlib.Path(__file__).resolve().parents[2] / "assets" / "continuum.xml"
NUM_MOTORS = 4


def asset_path() -> pathlib.Path:
    """The MJCF file: `assets/continuum.xml` in a source checkout, else the copy in the package."""
    if ASSET.exists():
        return ASSET
    packaged = pathlib.Path(__file__).resolve().parent / "continuum.xml"
    if packaged.exists():
        return packaged
    raise FileNotFoundError(f"continuum robot model not found at {ASSET} or {packaged}")


@dataclasses.dataclass(frozen=True)
class RobotModel:
    """A compiled MuJoCo model plus what the environment reads off it once, on the host."""

    mj_model: mujoco.MjModel
    tendon_rest_length: np.ndarray  # (8,) tendon lengths of the straight, hanging robot
    actuator_motor: np.ndarray  # (8,) which motor drives each tendon actuator
    actuator_sign: np.ndarray  # (8,) -1 for the tendon a positive motor command winds, +1 for the one it releases
    tip_body: int
    tip_camera: int
    tip_site: int
    target_mocap: int
    base_pos: np.ndarray  # (3,) world position of the robot's base
    rest_camera_pos: np.ndarray  # (3,) tip camera position at rest


def load(timestep: float | None = None, path: str | pathlib.Path | None = None) -> RobotModel:
    """Compile the MJCF (optionally overriding its timestep) and read off the rest state."""
    m = mujoco.MjModel.from_xml_path(str(path or asset_path()))
    if timestep is not None:
        m.opt.timestep = timestep
    if m.nu != 2 * NUM_MOTORS:
        raise ValueError(f"expected {2 * NUM_MOTORS} tendon actuators (4 antagonistic pairs), got {m.nu}")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    motor = np.zeros(m.nu, dtype=np.int32)
    sign = np.zeros(m.nu, dtype=np.float32)
    for i in range(m.nu):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i)  # "m<k>p" or "m<k>n"
        motor[i] = int(name[1]) - 1
        sign[i] = -1.0 if name[2] == "p" else 1.0
    cam = m.camera("tip").id
    return RobotModel(
        mj_model=m,
        tendon_rest_length=d.ten_length.astype(np.float32).copy(),
        actuator_motor=motor,
        actuator_sign=sign,
        tip_body=int(m.cam_bodyid[cam]),
        tip_camera=cam,
        tip_site=m.site("tip").id,
        target_mocap=int(m.body_mocapid[m.body("target").id]),
        base_pos=d.xpos[m.body("base").id].copy(),
        rest_camera_pos=d.cam_xpos[cam].copy(),
    )


def tendon_targets(robot: RobotModel, setpoint, motor_gain: float):
    """Servo target length of each tendon: motor i winds its '+' tendon by gain x set-point and
    releases its '-' tendon by as much (an antagonistic pair on one pulley)."""
    return robot.tendon_rest_length + robot.actuator_sign * motor_gain * setpoint[..., robot.actuator_motor]
