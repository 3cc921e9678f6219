"""Forward kinematics of the robot's serial hinge chain, for the tip camera's pose.

`mjx.step` leaves body poses at the start of its last substep; recomputing them with
`mjx.kinematics` doubles the compile time of the env step on CPU. The chain from the base to the
tip is a plain product of rotations, so computing just that is cheap and exact.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class Chain:
    """Constants of the body chain from the world to one body (read once from the model)."""

    body_pos: np.ndarray  # (B, 3) each body's offset in its parent frame
    body_mat: np.ndarray  # (B, 3, 3) each body's fixed rotation in its parent frame
    joint_qpos: np.ndarray  # (B, J) qpos index of each hinge on the body, -1 for none
    joint_axis: np.ndarray  # (B, J, 3) hinge axes in the body frame


def chain_to(m: mujoco.MjModel, body: int) -> Chain:
    """The chain from the world to `body`; raises if a joint on it is not a hinge at the body origin."""
    path = []
    while body > 0:
        path.append(body)
        body = int(m.body_parentid[body])
    path.reverse()
    max_joints = max(int(m.body_jntnum[b]) for b in path)
    qpos_index = -np.ones((len(path), max(max_joints, 1)), dtype=np.int32)
    axis = np.zeros((len(path), max(max_joints, 1), 3))
    mats = np.zeros((len(path), 3, 3))
    for i, b in enumerate(path):
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, m.body_quat[b])
        mats[i] = mat.reshape(3, 3)
        for k in range(int(m.body_jntnum[b])):
            j = int(m.body_jntadr[b]) + k
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or np.any(m.jnt_pos[j] != 0):
                raise ValueError(f"body {b}: chain kinematics needs hinges at the body origin (joint {j})")
            qpos_index[i, k] = m.jnt_qposadr[j]
            axis[i, k] = m.jnt_axis[j]
    return Chain(m.body_pos[path].copy(), mats, qpos_index, axis)


def _axis_angle(axis, angle):
    """Rotation matrix about a unit axis (Rodrigues)."""
    x, y, z = axis
    k = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def body_pose(chain: Chain, qpos: jnp.ndarray):
    """World position and rotation matrix of the chain's last body for joint positions `qpos`."""
    pos = jnp.zeros(3, qpos.dtype)
    mat = jnp.eye(3, dtype=qpos.dtype)
    for i in range(chain.body_pos.shape[0]):
        pos = pos + mat @ chain.body_pos[i]
        mat = mat @ chain.body_mat[i]
        for k in range(chain.joint_qpos.shape[1]):
            if chain.joint_qpos[i, k] >= 0:
                mat = mat @ _axis_angle(chain.joint_axis[i, k], qpos[chain.joint_qpos[i, k]])
    return pos, mat
