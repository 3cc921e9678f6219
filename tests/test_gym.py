"""Gymnasium wrappers: API conformance, registration, rendering, the vector env's autoreset and seeding.

Compiled programs (kept to the ones the rest of the suite builds or needs anyway): the single env's
`jit(env.step)` in Mode I (the same program as conftest's `step` fixture, so the persistent cache
shares it with tests/test_env.py) and the vector env's `jit(vmap(env.step_autoreset))` in Mode II
for BATCH envs. Resets compile in seconds. Mode II's reward is checked through the vector env, so no
single-env Mode II step is compiled.
"""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend when it is first imported; headless rendering needs EGL here.
os.environ.setdefault("MUJOCO_GL", "egl")

import importlib  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402

import gymnasium  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import BATCH  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402
from mujoco.rendering.classic import gl_context  # noqa: E402

from ipk_jax.commands import GymCommand  # noqa: E402
from ipk_jax.envs import EnvConfig  # noqa: E402
from ipk_jax.envs.gym_env import ENV_IDS, ContinuumGymEnv, ContinuumVectorEnv  # noqa: E402
from ipk_jax.loops.sim import TrainConfig  # noqa: E402

# conftest imports mujoco before this module can set MUJOCO_GL; if mujoco then chose a backend
# other than the one asked for (GLFW, which needs a display), choose again now. A no-op once
# MUJOCO_GL is set before mujoco's first import (conftest / CI).
_GL = os.environ["MUJOCO_GL"]
if _GL in ("egl", "osmesa") and not gl_context.GLContext.__module__.startswith(f"mujoco.{_GL}"):
    importlib.reload(gl_context)

TRACKING, DISTANCE = ENV_IDS  # "ipk_jax/ContinuumTracking-v0", "ipk_jax/ContinuumDistance-v0"
H, W = 720, 960


@pytest.fixture(scope="module")
def vec_env():
    """Mode II vector env of BATCH sub-environments, made through gymnasium's vector entry point."""
    envs = gymnasium.make_vec(DISTANCE, num_envs=BATCH, render_mode="rgb_array")
    yield envs
    envs.close()


def red_centroid(img, min_pixels=50):
    """Centroid (x, y) of strongly red pixels: the target sphere (rgba 1 0 0 1), lit or in shade."""
    rgb = img.astype(np.int32)
    red = (rgb[..., 0] > 60) & (rgb[..., 0] > 3 * rgb[..., 1]) & (rgb[..., 0] > 3 * rgb[..., 2])
    assert red.sum() >= min_pixels, f"only {red.sum()} red pixels"
    ys, xs = np.nonzero(red)
    return xs.mean(), ys.mean()


# ------------------------------------------------------------------------------ single env
def test_check_env_is_clean():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gymnasium.make(TRACKING)
        # Also makes the env again with render_mode="rgb_array", renders it, and closes twice.
        check_env(env.unwrapped)
        env.close()
    # Not a single warning of any kind (gymnasium's checker reports through UserWarning).
    assert not caught, [f"{w.category.__name__}: {w.message}" for w in caught]


def test_spaces():
    env = ContinuumGymEnv()
    obs_space, act_space = env.observation_space, env.action_space
    assert obs_space.shape == (7,) and obs_space.dtype == np.float32
    assert act_space.shape == (4,) and act_space.dtype == np.float32
    np.testing.assert_array_equal(act_space.low, -1.0)
    np.testing.assert_array_equal(act_space.high, 1.0)
    np.testing.assert_array_equal(obs_space.high[[0, 1]], [48.0, 36.0])  # the image's extent
    np.testing.assert_array_equal(obs_space.high[3:], env.config.motor_travel)
    assert obs_space.low[2] < -100 * env.config.route.view_distance < 0 < obs_space.high[2]


def test_make_both_ids_gives_modes_one_and_two():
    for env_id, mode, weight in ((TRACKING, "tracking", 0.0), (DISTANCE, "distance", 0.5)):
        env = gymnasium.make(env_id)
        assert env.unwrapped.config.mode == mode and env.unwrapped.config.distance_weight == weight
        obs, info = env.reset(seed=0)
        assert obs.shape == (7,) and obs.dtype == np.float32 and info == {}
        np.testing.assert_allclose(obs, 0.0, atol=1e-4)  # the target starts centred, h = 0, acc = 0
        env.close()
    # gymnasium imports the module named before the colon, which registers the ids.
    env = gymnasium.make("ipk_jax.envs.gym_env:" + DISTANCE)
    assert env.unwrapped.config.mode == "distance"
    # mode overrides the config's; the config's other fields are kept.
    env = gymnasium.make(DISTANCE, config=EnvConfig(task_length=50))
    assert env.unwrapped.config == EnvConfig(mode="distance", task_length=50)


def test_steps_seeding_reward_and_truncation():
    """Mode I: one seed gives one trajectory; the reward is the improvement in |w| + |l| (no h
    term); the env truncates itself at task_length."""
    env = ContinuumGymEnv(mode="tracking")

    def rollout(seed, steps=25):
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        out = [obs]
        for _ in range(steps):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
            assert set(info) == {"centred", "moved_on", "waypoint", "lost", "finished", "nonfinite", "tip_pos"}
            assert isinstance(info["waypoint"], int) and info["tip_pos"].shape == (3,)
            out.append((obs, reward, terminated, truncated, info))
            if terminated or truncated:
                break
        return out

    a, b = rollout(3), rollout(3)
    assert len(a) == len(b)
    np.testing.assert_array_equal(a[0], b[0])
    for (oa, ra, ta, ua, ia), (ob, rb, tb, ub, ib) in zip(a[1:], b[1:]):
        np.testing.assert_array_equal(oa, ob)
        assert (ra, ta, ua) == (rb, tb, ub) and ia["waypoint"] == ib["waypoint"]
        np.testing.assert_array_equal(ia["tip_pos"], ib["tip_pos"])

    # Mode I reward: (|w_prev| - |w|) + (|l_prev| - |l|) on plain steps, whatever h is.
    prev = a[0]
    checked, h_seen = 0, 0.0
    for obs, reward, terminated, _, info in a[1:]:
        if not (terminated or info["centred"]):
            expected = abs(prev[0]) - abs(obs[0]) + abs(prev[1]) - abs(obs[1])
            assert reward == pytest.approx(expected, abs=1e-4)
            checked += 1
            h_seen = max(h_seen, abs(obs[2]))
        prev = obs
    assert checked >= 5 and h_seen > 0.1

    # Truncation is reported by the env itself at task_length (no TimeLimit wrapper).
    env.reset(seed=1)
    env.state = env.state.replace(t=jnp.int32(env.config.task_length - 1))
    _, _, terminated, truncated, _ = env.step(np.zeros(4, np.float32))
    assert truncated and not terminated


def test_render_tip_camera_sees_the_target_centred_and_side_view():
    env = gymnasium.make(TRACKING, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    x, y = red_centroid(img)
    assert np.hypot(x - W / 2, y - H / 2) < 20, (x, y)
    env.close()
    env.close()  # closing twice is fine

    side = ContinuumGymEnv(render_mode="rgb_array", render_camera="side")
    side.reset(seed=0)
    view = side.render()
    assert view.shape == (H, W, 3) and view.dtype == np.uint8
    assert view.std() > 5 and not np.array_equal(view, img)
    red_centroid(view, min_pixels=10)  # the target is in the outside view too (smaller, farther)
    side.close()

    # Without a render mode, render() warns and returns None (gymnasium's convention).
    plain = ContinuumGymEnv()
    plain.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert plain.render() is None


def test_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match="render_mode.*rgb_array"):
        ContinuumGymEnv(render_mode="human")
    with pytest.raises(ValueError, match="render_camera.*tip.*side"):
        ContinuumGymEnv(render_camera="top")
    with pytest.raises(ValueError, match="env.mode"):
        ContinuumGymEnv(mode="chase")
    with pytest.raises(ValueError, match="render_camera"):
        ContinuumVectorEnv(BATCH, render_camera="top")
    with pytest.raises(ValueError, match="num_envs"):
        ContinuumVectorEnv(0)


# ------------------------------------------------------------------------------- vector env
@pytest.mark.slow  # the vector env's own batched step: about 60 s to compile on 2 cores
def test_vector_env_spaces_and_metadata(vec_env):
    envs = vec_env
    assert isinstance(envs.unwrapped, ContinuumVectorEnv) and envs.num_envs == BATCH
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert envs.unwrapped.config.mode == "distance"
    single = ContinuumGymEnv()
    assert envs.single_observation_space == single.observation_space
    assert envs.single_action_space == single.action_space
    assert envs.observation_space.shape == (BATCH, 7) and envs.action_space.shape == (BATCH, 4)


def run_vector(envs, seed, steps):
    obs, _ = envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    history = []
    for _ in range(steps):
        action = rng.uniform(-1, 1, (BATCH, 4)).astype(np.float32)
        nxt, reward, terminated, truncated, infos = envs.step(action)
        history.append((obs, action, nxt, reward, terminated, truncated, infos))
        obs = nxt
    return history


@pytest.mark.slow  # the vector env's own batched step: about 60 s to compile on 2 cores
def test_vector_env_one_seed_one_result_and_mode_two_reward_depends_on_h(vec_env):
    a = run_vector(vec_env, seed=7, steps=30)
    b = run_vector(vec_env, seed=7, steps=30)
    for (_, _, na, ra, ta, ua, _), (_, _, nb, rb, tb, ub, _) in zip(a, b):
        np.testing.assert_array_equal(na, nb)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(ua, ub)
    c = run_vector(vec_env, seed=8, steps=1)
    assert not np.array_equal(a[0][2], c[0][2])  # another seed, other routes
    assert len({tuple(o) for o in a[0][2]}) == BATCH  # sub-environments differ from each other

    # Mode II reward on plain steps: (|w_prev| - |w|) + (|l_prev| - |l|) - 0.5 |h|.
    checked, h_term = 0, 0.0
    for obs, _, nxt, reward, terminated, truncated, infos in a:
        plain = ~(terminated | truncated | infos["centred"])
        for i in np.flatnonzero(plain):
            o, n = obs[i], nxt[i]
            expected = abs(o[0]) - abs(n[0]) + abs(o[1]) - abs(n[1]) - 0.5 * abs(n[2])
            assert reward[i] == pytest.approx(expected, abs=1e-3)
            checked += 1
            h_term = max(h_term, 0.5 * abs(n[2]))
    assert checked >= BATCH * 5 and h_term > 0.1


@pytest.mark.slow  # the vector env's own batched step: about 60 s to compile on 2 cores
def test_vector_env_autoresets_in_the_same_step(vec_env):
    envs = vec_env
    obs, info = envs.reset(seed=11)
    assert obs.shape == (BATCH, 7) and obs.dtype == np.float32 and info == {}
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, *_ = envs.step(rng.uniform(-1, 1, (BATCH, 4)).astype(np.float32))
    # Bring half the batch to the last step of its episode, so those truncate on the next step.
    ending = np.arange(BATCH) % 2 == 0
    state = envs.unwrapped.state
    t = np.where(ending, envs.unwrapped.config.task_length - 1, np.asarray(state.t))
    envs.unwrapped.state = state.replace(t=jnp.asarray(t, jnp.int32))
    nxt, reward, terminated, truncated, infos = envs.step(rng.uniform(-1, 1, (BATCH, 4)).astype(np.float32))
    done = terminated | truncated
    assert reward.shape == (BATCH,) and done.dtype == bool
    assert np.all(done[ending]) and np.all(truncated[ending] | terminated[ending])
    # Reset sub-environments start a new episode at once: target centred, h = 0, acc = 0.
    np.testing.assert_allclose(nxt[done], 0.0, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(envs.unwrapped.state.t)[done], 0)
    # final_obs / final_info as gymnasium's SyncVectorEnv gives them in same-step mode.
    np.testing.assert_array_equal(infos["_final_obs"], done)
    np.testing.assert_array_equal(infos["_final_info"], done)
    for i in range(BATCH):
        if done[i]:
            final = infos["final_obs"][i]
            assert final.shape == (7,) and np.abs(final[3:]).max() > 0  # the old episode's motors
            assert np.all(infos["final_info"]["_waypoint"][done])
        else:
            assert infos["final_obs"][i] is None
    np.testing.assert_array_equal(infos["_centred"], ~done)
    assert infos["tip_pos"].shape == (BATCH, 3)
    # The episodes go on from there.
    nxt2, *_ = envs.step(np.zeros((BATCH, 4), np.float32))
    np.testing.assert_array_equal(np.asarray(envs.unwrapped.state.t)[done], 1)
    assert nxt2.shape == (BATCH, 7)


@pytest.mark.slow  # the vector env's own batched step: about 60 s to compile on 2 cores
def test_vector_env_renders_each_sub_environment(vec_env):
    vec_env.reset(seed=0)
    frames = vec_env.render()
    assert len(frames) == BATCH
    for img in frames[:2]:
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        x, y = red_centroid(img)
        assert np.hypot(x - W / 2, y - H / 2) < 20


def test_the_packages_own_ids_work_without_importing_their_module_first():
    # a fresh interpreter: nothing has imported ipk_jax.envs.gym_env, so gymnasium does not know the ids
    code = (
        "import sys; from ipk_jax.loops.host import make_gym_env; "
        "env = make_gym_env('ipk_jax/ContinuumTracking-v0', 0); "
        "print(env.spec.id, env.action_space.shape, 'ipk_jax.envs.gym_env' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["ipk_jax/ContinuumTracking-v0", "(4,)", "True"]


def test_gym_refuses_parallel_envs_it_would_ignore():
    with pytest.raises(ValueError, match=r"train\.num_envs=4: the gym host loop steps one env"):
        GymCommand(train=TrainConfig(num_envs=4))
