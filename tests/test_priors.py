"""The inexplicit prior: calibration recovers the motors' image directions; the basic controller centres."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import BATCH

from ipk_jax.envs import model as robot_model
from ipk_jax.envs import project
from ipk_jax.loops.host import calibration_fns
from ipk_jax.priors import basic_action, calibrate, direction_table


def static_image_response(env, setpoint_value=0.5, settle_steps=400):
    """Ground truth from MuJoCo C: where the start-point target appears once the robot has
    settled with one motor at a positive set-point (no MJX, no env code on the path)."""
    robot = env.robot
    m = robot.mj_model
    d = mujoco.MjData(m)
    target = robot.rest_camera_pos - np.array([0.0, 0.0, env.config.route.view_distance])
    response = np.zeros((4, 2))
    for motor in range(4):
        mujoco.mj_resetData(m, d)
        setpoint = np.zeros(4)
        setpoint[motor] = setpoint_value
        d.ctrl[:] = robot_model.tendon_targets(robot, setpoint, env.config.motor_gain)
        for _ in range(settle_steps):
            mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)
        cam = robot.tip_camera
        w, l, _, visible = project(env.config.camera, d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3), target)
        assert bool(visible)
        response[motor] = [float(w), float(l)]
    return response


def test_calibration_recovers_the_models_true_signs(env):
    truth = direction_table(static_image_response(env))
    # The geometry: motors 1/3 bend about x (image moves in l), motors 2/4 about y (moves in w).
    assert np.all(truth[[0, 2], 0] == 0) and np.all(truth[[0, 2], 1] != 0)
    assert np.all(truth[[1, 3], 1] == 0) and np.all(truth[[1, 3], 0] != 0)
    result = calibrate(*calibration_fns(env, jax.random.key(0)))
    np.testing.assert_array_equal(result.table, truth)
    assert np.all(np.abs(result.response).max(axis=1) > 0.5)  # every motor moved the image


def test_calibration_steps_follow_the_mjx_env(env, reset, step):
    """Calibration steps MuJoCo C (no MJX step to compile); its observations are the MJX env's
    under the same actions, with the target held at the route's start."""
    key = jax.random.key(0)
    hold = jax.jit(lambda state: env.set_waypoint(state, 0))
    c_reset, c_step = calibration_fns(env, key)
    for motor in (0, 3):  # one motor of each section
        state, c_obs = reset(key), c_reset()
        np.testing.assert_allclose(c_obs[:2], np.asarray(state.obs[:2]), atol=1e-5)
        action = np.zeros(4, np.float32)
        action[motor] = 1.0
        for _ in range(5):
            state = hold(step(state, jnp.asarray(action))[0])
            c_obs = c_step(action)
            np.testing.assert_allclose(c_obs[:2], np.asarray(state.obs[:2]), rtol=1e-3, atol=1e-3)
            np.testing.assert_allclose(c_obs[3:], np.asarray(state.obs[3:]), atol=1e-6)  # the set-points
        assert np.abs(c_obs[:2]).max() > 0.05  # the image moved


def test_direction_table_keeps_the_dominant_axes():
    table = direction_table(np.array([[0.1, -3.0], [2.0, 0.2], [-1.0, 1.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(table, [[0, -1], [1, 0], [-1, 1], [0, 0]])


TABLE = jnp.array([[0.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])


@pytest.mark.parametrize("w,l", [(10.0, 0.0), (-4.0, 6.0), (3.0, -12.0), (-20.0, -20.0)])
def test_basic_action_pushes_the_image_towards_the_centre(w, l):
    obs = jnp.array([w, l, 0.0, 0, 0, 0, 0])
    for seed in range(6):
        a = basic_action(TABLE, obs, jax.random.key(seed))
        motion = np.asarray(TABLE).T @ np.asarray(a)  # predicted image motion (w, l)
        assert np.all(np.abs(np.asarray(a)) <= 1.0)
        for axis, value in enumerate((w, l)):
            if value != 0:
                assert np.sign(motion[axis]) == -np.sign(value)
        total = abs(w) + abs(l)
        expected = [min(1.0, 2 * abs(w) / total), min(1.0, 2 * abs(l) / total)]
        np.testing.assert_allclose(np.abs(motion), expected, atol=1e-6)
    # exactly one motor per image axis
    assert int(np.sum(np.asarray(a) != 0)) == int(w != 0) + int(l != 0)


def test_basic_action_is_zero_when_centred():
    a = basic_action(TABLE, jnp.zeros(7), jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(a), 0.0)


def share_of_steps_reducing_error(env, reset, step, table, trials=2, steps=40):
    """Run the basic controller from off-centre targets; the share of steps on which |w|+|l| fell
    while the target was off-centre (steps where it was centred and moved on are not counted).
    BATCH envs a trial, stepped one by one on the shared single-env step."""
    policy = jax.jit(jax.vmap(basic_action, in_axes=(None, 0, 0)))
    set_waypoint = jax.jit(env.set_waypoint)
    improved = counted = 0
    for trial in range(trials):
        states = [reset(k) for k in jax.random.split(jax.random.key(100 + trial), BATCH)]
        # start from an off-centre waypoint that is still inside the view
        for i, state in enumerate(states):
            radius = np.linalg.norm(np.asarray(state.route[:, :2] - state.route[:1, :2]), axis=-1)
            states[i] = set_waypoint(state, jnp.int32(np.argmax((radius > 0.25) & (radius < 0.6))))
        key = jax.random.key(200 + trial)
        error = np.abs(np.stack([np.asarray(s.obs[:2]) for s in states])).sum(-1)
        alive = np.ones(BATCH, bool)
        assert np.all(error > 4.0)
        for _ in range(steps):
            key, sub = jax.random.split(key)
            action = policy(table, jnp.stack([s.obs for s in states]), jax.random.split(sub, BATCH))
            out = [step(s, a) for s, a in zip(states, action)]
            states = [o[0] for o in out]
            new_error = np.abs(np.stack([np.asarray(o[1][:2]) for o in out])).sum(-1)
            centred = np.array([bool(o[5]["centred"]) for o in out])
            ended = np.array([bool(o[3]) or bool(o[4]) for o in out])
            mask = alive & (error > 2.0 * env.config.reward.centred) & ~centred
            improved += int(np.sum(mask & (new_error < error)))
            counted += int(np.sum(mask))
            alive &= ~ended
            error = new_error
    return improved / counted, counted


def test_basic_controller_reduces_the_image_error_on_most_steps(env, reset, step):
    table = jnp.asarray(calibrate(*calibration_fns(env, jax.random.key(1))).table)
    share, counted = share_of_steps_reducing_error(env, reset, step, table)
    assert counted > 100
    assert share > 0.6, f"the error fell on only {share:.0%} of {counted} steps"
    # The same rule with the prior's signs flipped drives the target away.
    flipped, counted = share_of_steps_reducing_error(env, reset, step, -table, trials=1)
    assert counted > 10 and flipped < 0.4
