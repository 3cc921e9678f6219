"""The simulated continuum robot: MJX model, pure-JAX environment, gymnasium wrappers."""
from ipk_jax.envs.camera import CameraConfig, project
from ipk_jax.envs.continuum import ACTION_SIZE, MODES, OBS_SIZE, ContinuumEnv, EnvConfig, EnvState, RewardConfig
from ipk_jax.envs.routes import RouteConfig, sample_route

__all__ = [
    "ACTION_SIZE", "MODES", "OBS_SIZE", "CameraConfig", "ContinuumEnv", "EnvConfig", "EnvState",
    "RewardConfig", "RouteConfig", "project", "sample_route",
]
