"""Gymnasium front ends to the pure-JAX continuum robot (docs/method.md §1-§3).

- `ContinuumGymEnv`: one environment, `gymnasium.Env` API, numpy in and out, jitted JAX step inside.
- `ContinuumVectorEnv`: a batch of environments as one `jax.vmap`-ed, jitted `step_autoreset`,
  `gymnasium.vector.VectorEnv` API with same-step autoreset.

Importing this module registers the gymnasium ids

- ``ipk_jax/ContinuumTracking-v0``: Mode I, ``mode="tracking"``;
- ``ipk_jax/ContinuumDistance-v0``: Mode II, ``mode="distance"`` (tracking + distance keeping),

both with a vector entry point, so::

    import gymnasium
    import ipk_jax.envs.gym_env  # noqa: F401  (registers the ids)

    env = gymnasium.make("ipk_jax/ContinuumTracking-v0", render_mode="rgb_array")
    envs = gymnasium.make_vec("ipk_jax/ContinuumDistance-v0", num_envs=8)  # a ContinuumVectorEnv

or, without the import, ``gymnasium.make("ipk_jax.envs.gym_env:ipk_jax/ContinuumTracking-v0")``.
Both accept ``config=EnvConfig(...)`` and ``mode=...`` (mode wins over ``config.mode``).

Episodes are truncated by the environment itself after ``config.task_length`` steps (no
``TimeLimit`` wrapper is needed or registered).

Rendering (``render_mode="rgb_array"``) copies the JAX state into a host ``mujoco.MjData`` and
draws it with ``mujoco.Renderer``; headless machines need an offscreen GL backend chosen *before*
``mujoco`` is first imported, e.g. ``MUJOCO_GL=egl`` (see ``.ci/render-deps.txt``).

Compiled programs: the jitted reset/step of one `EnvConfig` are built once per process and shared by
every instance with an equal config. The first build compiles the MJX step (a minute or two on a
small CPU); enable the persistent compilation cache (`ipk_jax.compile_cache.enable()`) before
creating environments to load it from disk in later processes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE, ContinuumEnv, EnvConfig, EnvState

RENDER_MODES = ("rgb_array",)
RENDER_CAMERAS = ("tip", "side")
ENV_IDS = {"ipk_jax/ContinuumTracking-v0": "tracking", "ipk_jax/ContinuumDistance-v0": "distance"}
ENTRY_POINT = "ipk_jax.envs.gym_env:ContinuumGymEnv"
VECTOR_ENTRY_POINT = "ipk_jax.envs.gym_env:ContinuumVectorEnv"


# ------------------------------------------------------------------------------ shared pieces
def _resolve_config(config: EnvConfig | None, mode: str | None) -> EnvConfig:
    if config is None:
        config = EnvConfig()
    elif not isinstance(config, EnvConfig):
        raise TypeError(f"config must be an EnvConfig or None, got {type(config).__name__}")
    if mode is not None:
        config = dataclasses.replace(config, mode=mode)  # EnvConfig validates the mode
    return config


def _check_render_args(render_mode: str | None, render_camera: str) -> None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")
    if render_camera not in RENDER_CAMERAS:
        raise ValueError(f"render_camera must be one of {RENDER_CAMERAS}, got {render_camera!r}")


@functools.lru_cache(maxsize=8)
def _jax_env(config: EnvConfig) -> ContinuumEnv:
    """One `ContinuumEnv` per config and process (the MJX model is constant)."""
    from ipk_jax import compile_cache

    compile_cache.configure_xla_flags()  # before this process's first env starts JAX; harmless after
    return ContinuumEnv(config)


@functools.lru_cache(maxsize=8)
def _single_fns(config: EnvConfig):
    """`(reset, step)` jitted once per config; the same programs as `jax.jit(env.reset/step)`."""
    env = _jax_env(config)
    return env.jit_reset, env.jit_step


@functools.lru_cache(maxsize=8)
def _batch_fns(config: EnvConfig):
    """`(reset, step_autoreset)` over a leading batch axis, jitted once per config (any batch size)."""
    env = _jax_env(config)
    return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step_autoreset))


def _key_from(rng: np.random.Generator) -> jax.Array:
    """A JAX (threefry) key drawn from a numpy generator: one seed, one key sequence."""
    return jax.random.wrap_key_data(jnp.asarray(rng.integers(0, 2**32, size=2, dtype=np.uint32)))


def observation_bounds(env: ContinuumEnv) -> tuple[np.ndarray, np.ndarray]:
    """Finite bounds of `[w, l, h, acc_1..acc_4]` for the env's model and config.

    `w, l` are clipped to the image extent and `acc` (the motor set-points) to the motor travel by
    the env itself. `h = 100 (d - d_ref)` is bounded by geometry: `d >= 0`, `d_ref` is the reset
    (rest) distance, the camera stays within the straight chain's length `L` of the base and route
    points within `|start - base|` of it (the workspace shell's outer radius, docs/method.md §4), so
    `d <= L + |start - base|`. A 1% margin covers float32 rounding.
    """
    cfg = env.config
    half_w, half_l = cfg.camera.half_extent
    robot = env.robot
    ref = cfg.route.view_distance
    chain = float(np.linalg.norm(robot.rest_camera_pos - robot.base_pos))
    start = robot.rest_camera_pos - np.array([0.0, 0.0, ref])
    outer = float(np.linalg.norm(start - robot.base_pos))
    h_low, h_high = -100.0 * ref * 1.01, 100.0 * (chain + outer - ref) * 1.01
    travel = cfg.motor_travel
    low = np.array([-half_w, -half_l, h_low] + [-travel] * ACTION_SIZE, dtype=np.float32)
    high = np.array([half_w, half_l, h_high] + [travel] * ACTION_SIZE, dtype=np.float32)
    return low, high


def _observation_space(env: ContinuumEnv) -> spaces.Box:
    low, high = observation_bounds(env)
    return spaces.Box(low=low, high=high, shape=(OBS_SIZE,), dtype=np.float32)


def _action_space() -> spaces.Box:
    return spaces.Box(low=-1.0, high=1.0, shape=(ACTION_SIZE,), dtype=np.float32)


def _host_info(info: dict) -> dict[str, Any]:
    """JAX info of one env -> python scalars and fresh numpy arrays."""
    out = {}
    for k, v in jax.device_get(info).items():
        v = np.asarray(v)
        out[k] = v.item() if v.ndim == 0 else np.array(v)
    return out


class _SceneRenderer:
    """Draws an `EnvState` (or one member of a batch of them) with MuJoCo's offscreen renderer."""

    def __init__(self, env: ContinuumEnv, camera: str):
        self._model = env.robot.mj_model
        self._data = mujoco.MjData(self._model)
        self._camera = env.robot.tip_camera if camera == "tip" else self._model.camera(camera).id
        self._width, self._height = env.config.camera.width, env.config.camera.height
        self._renderer: mujoco.Renderer | None = None

    def render(self, data, index: int | None = None) -> np.ndarray:
        pick = (lambda x: np.asarray(x)) if index is None else (lambda x: np.asarray(x[index]))
        d = self._data
        d.qpos[:] = pick(data.qpos)
        d.qvel[:] = pick(data.qvel)
        d.mocap_pos[:] = pick(data.mocap_pos)
        d.mocap_quat[:] = pick(data.mocap_quat)
        mujoco.mj_forward(self._model, d)
        if self._renderer is None:  # created lazily: it needs a GL context
            self._renderer = mujoco.Renderer(self._model, height=self._height, width=self._width)
        self._renderer.update_scene(d, camera=self._camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


# ------------------------------------------------------------------------------- single env
class ContinuumGymEnv(gymnasium.Env):
    """The continuum robot task as a `gymnasium.Env` (observation 7 float32, action 4 in [-1, 1]).

    Args:
        config: the task; `EnvConfig()` if None.
        mode: "tracking" (Mode I) or "distance" (Mode II); overrides `config.mode` when given.
        render_mode: None or "rgb_array" (960x720 RGB uint8 frames).
        render_camera: "tip" (the robot's tip camera, what the controller sees) or "side" (an
            outside view of the whole robot).

    Info of `step`: `centred` (a waypoint counted), `moved_on` (the target then jumped to its next
    waypoint: `advance` only), `lost`, `finished`, `nonfinite` (bools), `waypoint` (int, waypoints
    counted this episode) and `tip_pos` (3 float32). `reset` info is empty.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 5}

    def __init__(
        self,
        config: EnvConfig | None = None,
        mode: str | None = None,
        render_mode: str | None = None,
        render_camera: str = "tip",
    ):
        _check_render_args(render_mode, render_camera)
        self.config = _resolve_config(config, mode)
        self.jax_env = _jax_env(self.config)
        self._reset_fn, self._step_fn = _single_fns(self.config)
        self.render_mode = render_mode
        self.render_camera = render_camera
        self.metadata = dict(self.metadata, render_fps=1.0 / self.config.control_dt)
        self.observation_space = _observation_space(self.jax_env)
        self.action_space = _action_space()
        self.state: EnvState | None = None
        self._scene: _SceneRenderer | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options:
            raise ValueError(f"reset options are not supported, got {sorted(options)}")
        self.state = self._reset_fn(_key_from(self.np_random))
        return np.array(self.state.obs, dtype=np.float32), {}

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32).reshape(ACTION_SIZE)
        self.state, obs, reward, terminated, truncated, info = self._step_fn(self.state, jnp.asarray(action))
        return (
            np.array(obs, dtype=np.float32),
            float(reward),
            bool(terminated),
            bool(truncated),
            _host_info(info),
        )

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; create the env with render_mode='rgb_array'")
            return None
        if self.state is None:
            raise RuntimeError("call reset() before render()")
        if self._scene is None:
            self._scene = _SceneRenderer(self.jax_env, self.render_camera)
        return self._scene.render(self.state.data)

    def close(self):
        if self._scene is not None:
            self._scene.close()
            self._scene = None


# ------------------------------------------------------------------------------- vector env
class ContinuumVectorEnv(VectorEnv):
    """`num_envs` copies of the task stepped as one jitted `vmap(env.step_autoreset)`.

    Autoreset is `AutoresetMode.SAME_STEP`, as gymnasium's `SyncVectorEnv` does it: where a
    sub-environment terminates or truncates, the returned observation is already the first one of
    its next episode, and the infos hold
    `final_obs` (object array, the ending observation, None elsewhere) and `final_info` (the ending
    step's info), with masks `_final_obs`, `_final_info`. The top-level step infos (`centred`,
    `waypoint`, `lost`, `finished`, `nonfinite`, `tip_pos`, each with its `_key` mask) belong to the
    sub-environments that did not reset; a reset one's top-level info is its (empty) reset info.

    New episodes draw their keys from the state's own JAX key, so `reset(seed=s)` fixes everything
    that follows.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": list(RENDER_MODES), "render_fps": 5}

    def __init__(
        self,
        num_envs: int,
        config: EnvConfig | None = None,
        mode: str | None = None,
        render_mode: str | None = None,
        render_camera: str = "tip",
    ):
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        _check_render_args(render_mode, render_camera)
        self.num_envs = int(num_envs)
        self.config = _resolve_config(config, mode)
        self.jax_env = _jax_env(self.config)
        self._reset_fn, self._step_fn = _batch_fns(self.config)
        self.render_mode = render_mode
        self.render_camera = render_camera
        self.metadata = dict(self.metadata, render_fps=1.0 / self.config.control_dt)
        self.single_observation_space = _observation_space(self.jax_env)
        self.single_action_space = _action_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.state: EnvState | None = None
        self._scene: _SceneRenderer | None = None

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        """Reset all sub-environments (or those in `options["reset_mask"]`).

        `seed`: an int seeds the whole batch (one key, split per sub-environment); a list of
        `num_envs` ints seeds each sub-environment on its own.
        """
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(f"unsupported reset options {sorted(options)}; only 'reset_mask' is supported")
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed list must have num_envs={self.num_envs} entries, got {len(seed)}")
            super().reset(seed=seed[0])
            keys = jnp.stack([_key_from(np.random.default_rng(s)) for s in seed])
        else:
            super().reset(seed=seed)
            keys = jax.random.split(_key_from(self.np_random), self.num_envs)
        fresh = self._reset_fn(keys)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must have shape ({self.num_envs},), got {mask.shape}")
            if self.state is None:
                raise RuntimeError("reset_mask needs a previous full reset()")
            m = jnp.asarray(mask)
            fresh = jax.tree.map(
                lambda new, old: jnp.where(m.reshape(m.shape + (1,) * (new.ndim - 1)), new, old), fresh, self.state
            )
        self.state = fresh
        return np.array(self.state.obs, dtype=np.float32), {}

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, ACTION_SIZE)
        self.state, obs, reward, terminated, truncated, info = self._step_fn(self.state, jnp.asarray(actions))
        obs, reward, terminated, truncated, info = jax.device_get((obs, reward, terminated, truncated, info))
        terminated = np.array(terminated, dtype=bool)
        truncated = np.array(truncated, dtype=bool)
        done = terminated | truncated
        final_obs = np.asarray(info.pop("final_obs"), dtype=np.float32)
        step_info = {k: np.array(v) for k, v in info.items()}

        infos: dict[str, Any] = {}
        for k, v in step_info.items():
            infos[k], infos[f"_{k}"] = v, ~done
        if done.any():
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = final_obs[i].copy()
            final_info: dict[str, Any] = {}
            for k, v in step_info.items():
                final_info[k], final_info[f"_{k}"] = v.copy(), done.copy()
            infos["final_obs"], infos["_final_obs"] = final, done.copy()
            infos["final_info"], infos["_final_info"] = final_info, done.copy()
        return np.array(obs, dtype=np.float32), np.array(reward, dtype=np.float32), terminated, truncated, infos

    def render(self):
        """One frame per sub-environment (a tuple), or None without a render_mode."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; create the env with render_mode='rgb_array'")
            return None
        if self.state is None:
            raise RuntimeError("call reset() before render()")
        if self._scene is None:
            self._scene = _SceneRenderer(self.jax_env, self.render_camera)
        return tuple(self._scene.render(self.state.data, i) for i in range(self.num_envs))

    def close_extras(self, **kwargs):
        if self._scene is not None:
            self._scene.close()
            self._scene = None


# ----------------------------------------------------------------------------- registration
def register_envs() -> None:
    """Register the gymnasium ids (idempotent; called when this module is imported)."""
    for env_id, mode in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=ENTRY_POINT,
            vector_entry_point=VECTOR_ENTRY_POINT,
            kwargs={"mode": mode},
        )


register_envs()
