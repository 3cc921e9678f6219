"""The simulated continuum robot: MJX model, pure-JAX environment, gymnasium wrappers."""

import contextlib
import io

# MJX prints a notice at import when its optional Warp backend is absent; it is not used here.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

from ipk_jax.envs.camera import CameraConfig, project
from ipk_jax.envs.continuum import ACTION_SIZE, MODES, OBS_SIZE, ContinuumEnv, EnvConfig, EnvState, RewardConfig
from ipk_jax.envs.routes import RouteConfig, sample_route

__all__ = [
    "ACTION_SIZE",
    "MODES",
    "OBS_SIZE",
    "CameraConfig",
    "ContinuumEnv",
    "EnvConfig",
    "EnvState",
    "RewardConfig",
    "RouteConfig",
    "project",
    "sample_route",
]
