"""The simulated robot: physics agreement, timestep accuracy, projection, rewards, routes, batching."""

from __future__ import annotations

import pathlib
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import BATCH

from ipk_jax.envs import CameraConfig, EnvConfig, RewardConfig, RouteConfig, project, sample_route
from ipk_jax.envs import model as robot_model
from ipk_jax.envs.continuum import CameraReading, reward_and_events

ROOT = pathlib.Path(__file__).resolve().parents[1]
LINK = 0.12


def smooth_actions(key, steps, scale=1.0):
    """A random but smooth open-loop action sequence that bends the robot both ways."""
    knots = jax.random.uniform(key, (steps // 25 + 2, 4), minval=-scale, maxval=scale)
    t = np.linspace(0, knots.shape[0] - 1, steps)
    return np.stack([np.interp(t, np.arange(knots.shape[0]), np.asarray(knots[:, i])) for i in range(4)], -1)


def mujoco_c_tip_trajectory(config: EnvConfig, actions, substeps=None, timestep=None):
    """The environment's motor logic replayed on MuJoCo C (float64), returning tip positions."""
    substeps = substeps or config.substeps
    robot = robot_model.load(timestep=timestep or config.timestep)
    m = robot.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    setpoint = np.zeros(4)
    tips = []
    for a in actions:
        setpoint = np.clip(
            setpoint + config.action_scale * np.clip(a, -1, 1), -config.motor_travel, config.motor_travel
        )
        d.ctrl[:] = robot_model.tendon_targets(robot, setpoint, config.motor_gain)
        for _ in range(substeps):
            mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
        tips.append(d.site_xpos[robot.tip_site].copy())
    return np.array(tips)


def test_asset_is_what_the_generator_writes():
    sys.path.insert(0, str(ROOT / "assets"))
    import make_continuum

    assert (ROOT / "assets" / "continuum.xml").read_text() == make_continuum.continuum_xml()


def test_model_structure(env):
    m = env.robot.mj_model
    assert m.njnt == 40 and m.nu == 8 and m.ntendon == 8
    assert all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
    assert np.all(m.jnt_stiffness == 0.5) and np.all(m.dof_damping == 1.0)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    cam = env.robot.tip_camera
    assert m.cam_fovy[cam] == 45.0 and tuple(m.cam_resolution[cam]) == (960, 720)
    assert m.opt.timestep == pytest.approx(0.2 / env.config.substeps)


def test_mjx_matches_mujoco_c_over_an_episode(env, reset, step):
    actions = smooth_actions(jax.random.key(3), env.config.task_length)
    expected = mujoco_c_tip_trajectory(env.config, actions)
    state = reset(jax.random.key(0))
    tips = []
    for a in actions:
        state, *_, info = step(state, jnp.asarray(a, jnp.float32))
        tips.append(np.asarray(info["tip_pos"]))
    tips = np.array(tips)
    assert np.ptp(expected, axis=0).max() > 0.3, "the episode should move the tip substantially"
    np.testing.assert_array_less(np.abs(tips - expected).max(), 1e-4 * LINK)


def test_substeps_keep_tip_within_two_percent_of_fine_reference():
    config = EnvConfig()
    actions = smooth_actions(jax.random.key(4), config.task_length)
    coarse = mujoco_c_tip_trajectory(config, actions)
    fine = mujoco_c_tip_trajectory(config, actions, substeps=4 * config.substeps, timestep=config.timestep / 4)
    rest = fine[0] * 0 + mujoco_c_tip_trajectory(config, np.zeros((1, 4)))[0]
    excursion = np.linalg.norm(fine - rest, axis=1).max()
    error = np.linalg.norm(coarse - fine, axis=1).max()
    assert excursion > 0.3
    assert error / excursion < 0.02, f"tip error {error:.4f} is {100 * error / excursion:.2f}% of the excursion"


# ---------------------------------------------------------------------------------- projection
CAM = CameraConfig()
EYE = jnp.eye(3)


def test_target_on_camera_axis_projects_to_centre():
    w, l, dist, visible = project(CAM, jnp.zeros(3), EYE, jnp.array([0.0, 0.0, -2.0]))
    assert bool(visible) and float(w) == 0.0 and float(l) == 0.0 and float(dist) == pytest.approx(2.0)


@pytest.mark.parametrize("offset,depth", [(0.3, 2.0), (-0.5, 1.0), (0.1, 3.0)])
def test_projection_signs_and_magnitudes(offset, depth):
    k = CAM.pixel_scale * CAM.focal_px
    w, l, _, _ = project(CAM, jnp.zeros(3), EYE, jnp.array([offset, 0.0, -depth]))
    assert float(w) == pytest.approx(k * offset / depth, rel=1e-5) and abs(float(l)) < 1e-6
    # camera +y is image-up, and image rows (l) grow downwards
    w, l, _, _ = project(CAM, jnp.zeros(3), EYE, jnp.array([0.0, offset, -depth]))
    assert float(l) == pytest.approx(-k * offset / depth, rel=1e-5) and abs(float(w)) < 1e-6


def test_projection_of_image_edge_matches_field_of_view():
    # A point at half the vertical field of view lands on the top edge of the image: l = -36.
    y = np.tan(np.radians(22.5))
    _, l, _, _ = project(CAM, jnp.zeros(3), EYE, jnp.array([0.0, y, -1.0]))
    assert float(l) == pytest.approx(-0.5 * CAM.height * CAM.pixel_scale, rel=1e-5)


def test_projection_follows_camera_pose():
    # Turn the camera 90 degrees about z: its +x axis is the world's +y.
    rot = jnp.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pos = jnp.array([1.0, 2.0, 3.0])
    w, l, _, visible = project(CAM, pos, rot, pos + jnp.array([0.0, 0.2, -2.0]))
    assert bool(visible) and float(w) > 0 and abs(float(l)) < 1e-6


def test_target_behind_camera_is_not_visible():
    _, _, _, visible = project(CAM, jnp.zeros(3), EYE, jnp.array([0.1, 0.0, 1.0]))
    assert not bool(visible)


# ------------------------------------------------------------------------------------- rewards
def reading(w, l, h=0.0, visible=True):
    return CameraReading(w=jnp.float32(w), l=jnp.float32(l), h=jnp.float32(h), visible=jnp.bool_(visible))


TRACK = EnvConfig()
DIST = EnvConfig(mode="distance")


def test_raw_reward_is_improvement_in_w_and_l_minus_distance_term():
    out = reward_and_events(TRACK, 10.0, -8.0, reading(7.0, -5.0, h=4.0), 3, 92)
    assert float(out.reward) == pytest.approx(3.0 + 3.0) and not bool(out.terminated)
    out = reward_and_events(DIST, 10.0, -8.0, reading(7.0, -5.0, h=4.0), 3, 92)
    assert float(out.reward) == pytest.approx(6.0 - 0.5 * 4.0)


def test_not_visible_ends_episode_with_penalty():
    out = reward_and_events(TRACK, 10.0, 5.0, reading(0.0, 0.0, visible=False), 3, 92)
    assert bool(out.terminated) and bool(out.lost) and not bool(out.advance)
    assert float(out.reward) == pytest.approx(-10.0)


@pytest.mark.parametrize("w,l", [(30.0, 0.0), (-31.0, 3.0), (4.0, 30.0)])
def test_out_of_view_ends_episode_with_penalty(w, l):
    out = reward_and_events(TRACK, 20.0, 3.0, reading(w, l), 3, 92)
    assert bool(out.terminated) and bool(out.lost)
    assert float(out.reward) == pytest.approx(20.0 - abs(w) + 3.0 - abs(l) - 10.0)


def test_centred_target_advances_with_bonus():
    out = reward_and_events(TRACK, 3.0, 3.0, reading(1.5, -2.0), 3, 92)
    assert bool(out.advance) and not bool(out.terminated)
    assert float(out.reward) == pytest.approx(1.5 + 1.0 + 10.0)


def test_last_waypoint_centred_ends_with_final_bonus():
    out = reward_and_events(TRACK, 3.0, 3.0, reading(0.0, 0.0), 91, 92)
    assert bool(out.finished) and bool(out.terminated) and not bool(out.advance)
    assert float(out.reward) == pytest.approx(6.0 + 10.0 + 100.0)


def test_centring_in_the_env_moves_the_target_on(env, reset, step):
    state = reset(jax.random.key(1))
    assert abs(float(state.obs[0])) < 1e-3 and abs(float(state.obs[1])) < 1e-3  # starts under the tip
    state, obs, reward, terminated, truncated, info = step(state, jnp.zeros(4))
    assert int(state.waypoint) == 1 and bool(info["centred"]) and float(reward) == pytest.approx(10.0, abs=1e-2)
    assert not bool(terminated) and not bool(truncated)


# -------------------------------------------------------------------------------------- routes
def test_routes_have_the_reference_shape_and_stay_in_the_workspace_shell(env):
    cfg = RouteConfig()
    keys = jax.random.split(jax.random.key(0), 64)
    routes = np.asarray(jax.vmap(lambda k: sample_route(cfg, k))(keys))
    assert routes.shape == (64, 92, 3) and cfg.num_waypoints == 92
    np.testing.assert_allclose(routes[:, 0], 0.0, atol=1e-7)  # starts under the tip
    assert np.linalg.norm(routes[:, -1, :2], axis=-1).max() < 0.05  # ends back under it
    radius = np.linalg.norm(routes[..., :2], axis=-1)
    assert radius.max() < cfg.max_radius and radius.max() > 0.5 * cfg.max_radius
    np.testing.assert_allclose(routes[..., 2], cfg.height(radius), atol=1e-5)
    # The shell between two spheres centred on the base: inner radius where a route point sits
    # at max_radius on its sphere, outer radius at the start point straight below the tip.
    start = env.robot.rest_camera_pos - np.array([0.0, 0.0, cfg.view_distance])
    base = env.robot.base_pos
    dist = np.linalg.norm(start + routes - base, axis=-1)
    inner = np.hypot(cfg.max_radius, base[2] - start[2] - cfg.height(cfg.max_radius))
    outer = base[2] - start[2]
    assert dist.min() >= inner - 1e-5 and dist.max() <= outer + 1e-5
    assert not np.allclose(routes[0], routes[1])


def test_reset_puts_the_target_under_the_tip_at_the_view_distance(env, reset):
    state = reset(jax.random.key(2))
    np.testing.assert_allclose(np.asarray(state.obs), 0.0, atol=1e-4)
    assert float(state.ref_distance) == pytest.approx(2.6, abs=1e-4)
    target = np.asarray(state.data.mocap_pos[env.robot.target_mocap])
    np.testing.assert_allclose(target, np.asarray(state.route[0]), atol=1e-6)


# ------------------------------------------------------------------------- batching & seeding
def run_single(reset, step, key, actions):
    state = reset(key)
    out = []
    for a in actions:
        state, obs, reward, *_ = step(state, a)
        out.append((np.asarray(obs), float(reward)))
    return out


@pytest.mark.slow  # compiles the batched MJX step; by default tests/test_trainer.py builds the trainer's batched step (test_the_simulators_epoch_builds_with_the_toys_metrics_and_an_inline_cholesky) and the env tests here step it one by one
def test_batch_of_envs_equals_single_envs(reset, step, batch_reset, batch_step):
    keys = jax.random.split(jax.random.key(5), BATCH)
    actions = jax.random.uniform(jax.random.key(6), (10, BATCH, 4), minval=-1, maxval=1)
    states = batch_reset(keys)
    batch_obs = []
    for a in actions:
        states, obs, reward, *_ = batch_step(states, a)
        batch_obs.append((np.asarray(obs), np.asarray(reward)))
    for i in range(BATCH):
        single = run_single(reset, step, keys[i], actions[:, i])
        for t, (obs, reward) in enumerate(single):
            np.testing.assert_allclose(batch_obs[t][0][i], obs, atol=1e-3)
            assert batch_obs[t][1][i] == pytest.approx(reward, abs=1e-3)


def test_one_key_gives_one_trajectory(reset, step):
    actions = jnp.asarray(smooth_actions(jax.random.key(7), 15))
    a = run_single(reset, step, jax.random.key(11), actions)
    b = run_single(reset, step, jax.random.key(11), actions)
    c = run_single(reset, step, jax.random.key(12), actions)
    assert all(np.array_equal(x[0], y[0]) and x[1] == y[1] for x, y in zip(a, b))
    assert np.asarray(reset(jax.random.key(11)).route).tolist() != np.asarray(reset(jax.random.key(12)).route).tolist()
    assert any(not np.array_equal(x[0], y[0]) for x, y in zip(a, c))


def test_env_stays_finite_under_extreme_actions(reset, step):
    """BATCH envs one by one, on the shared single-env step (no batched program to compile)."""
    states = [reset(k) for k in jax.random.split(jax.random.key(8), BATCH)]
    key = jax.random.key(9)
    for t in range(60):
        key, sub = jax.random.split(key)
        # bang-bang: every motor at +-1, switching at random
        actions = jnp.sign(jax.random.uniform(sub, (BATCH, 4), minval=-1, maxval=1))
        for i in range(BATCH):
            states[i], obs, reward, terminated, truncated, info = step(states[i], actions[i])
            assert np.all(np.isfinite(np.asarray(obs))) and np.isfinite(float(reward))
            assert not bool(info["nonfinite"])
    assert all(np.all(np.isfinite(np.asarray(s.data.qpos))) for s in states)


# --------------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"mode": "hover"}, "env.mode"),
        ({"task_length": 0}, "env.task_length"),
        ({"substeps": 0}, "env.substeps"),
        ({"substeps": 1}, "env.substeps"),
        ({"motor_gain": -1.0}, "env.motor_gain"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        EnvConfig(**kwargs)


def test_bad_camera_route_and_reward_config_names_the_field():
    with pytest.raises(ValueError, match=r"reward\.centred"):
        RewardConfig(centred=40.0)
    with pytest.raises(ValueError, match=r"camera\.fovy_deg"):
        CameraConfig(fovy_deg=200.0)
    with pytest.raises(ValueError, match=r"route\.max_radius"):
        RouteConfig(max_radius=3.0)
