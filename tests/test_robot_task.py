"""The robot's loop does the simulator's task: `train real --camera sim --port sim` stepped beside
`ContinuumEnv.step` from the same reset, with the same actions, agrees step by step in reward and
waypoints (the one definition of a step, docs/method.md §3), in both target motions; the detected h
against the exact one along a route; a closed-loop basic-controller episode against the
simulator's (slow).

Tolerances come from detection (tests/test_robot.py, stated there): |Δw|, |Δl| ≤ 0.1 a frame, so a
Mode I reward `(|w_prev| - |w|) + (|l_prev| - |l|)` differs by at most 4 x 0.1; a centring decided on
a detection within 0.1 of the threshold could go either way (none does on these routes: the
waypoint counts agree exactly).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax.commands import PriorConfig, RunConfig
from ipk_jax.envs import ContinuumEnv
from ipk_jax.robot.backends import open_backends
from ipk_jax.robot.command import RealCommand, SimBackendConfig
from ipk_jax.robot.driver import DriverConfig
from ipk_jax.robot.runner import HostLoop
from ipk_jax.robot.safety import Halt, return_to_zero

TABLE = ((0.0, 1.0), (-1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))  # the simulator's calibrated prior
WL_TOLERANCE = 0.1  # |Δw|, |Δl| of a detection (tests/test_robot.py)
STEPS = 45


@dataclasses.dataclass(frozen=True)
class Replay:
    """An open-loop 'algorithm': step i's action is `actions[i]`; it learns nothing and records
    what each step handed to `observe` (reward, next observation, whether the target moved on)."""

    actions: np.ndarray  # (T, 4)

    def init(self, key, knobs=None):
        t = self.actions.shape[0]
        return {"reward": jnp.zeros(t), "next_obs": jnp.zeros((t, 7)), "moved_on": jnp.zeros(t)}

    def act(self, state, obs, key, env_steps):
        return jnp.asarray(self.actions)[env_steps][None], {}

    def eval_act(self, state, obs, key):
        return self.act(state, obs, key, 0)[0]

    def observe(self, state, transition, key, env_steps):
        i = env_steps - 1
        moved_on = jnp.zeros(1) if transition.moved_on is None else transition.moved_on
        state = {
            "reward": state["reward"].at[i].set(transition.reward[0]),
            "next_obs": state["next_obs"].at[i].set(transition.next_obs[0]),
            "moved_on": state["moved_on"].at[i].set(moved_on[0]),
        }
        return state, {"updated": jnp.float32(0.0)}


def simulator_episode(env: ContinuumEnv, state, key, steps: int):
    """The basic controller on the simulator from `state`: its actions and each step's reward,
    waypoints counted so far and whether the target moved on, up to the episode's end."""
    from ipk_jax.priors.basic import basic_action

    table = jnp.asarray(TABLE, jnp.float32)
    act = jax.jit(basic_action)
    rows = []
    for _ in range(steps):
        key, k = jax.random.split(key)
        action = act(table, state.obs, k)
        state, _, reward, terminated, truncated, info = env.jit_step(state, action)
        rows.append((np.asarray(action), float(reward), int(info["waypoint"]), bool(info["moved_on"])))
        if terminated or truncated:
            break
    actions, rewards, waypoints, moved_on = (np.asarray(c) for c in zip(*rows))
    return actions, rewards, waypoints, moved_on


def loop_beside_simulator(env: ContinuumEnv, tmp_path, seed: int = 0, steps: int = STEPS, closed_loop: bool = False):
    """One episode of the simulator's basic controller from the world's reset, and one of the robot's
    loop (firmware -> pty -> driver -> render -> detection) from the same reset: the simulator's
    actions replayed open loop, or (`closed_loop`) the basic controller acting on the loop's own
    detections. Both sides' per-step rewards and waypoint counts."""
    from ipk_jax.agents.basic import BasicAlgo

    cmd = RealCommand(
        env=dataclasses.replace(env.config, task_length=steps),
        driver=DriverConfig(timeout_s=0.3, min_interval_s=0.0),
        prior=PriorConfig(table=None),
        run=RunConfig(dir=tmp_path / "run", seed=seed, progress=False),
        sim=SimBackendConfig(fast_render=closed_loop),
    )
    with open_backends(cmd, env) as backends:
        backends.driver.hello()
        return_to_zero(backends.driver, cmd.safety)
        backends.rig.start_episode()
        start = backends.world.state  # the simulator's reset: the robot at rest, the route's first waypoint
        actions, rewards, waypoints, moved_on = simulator_episode(env, start, jax.random.key(seed), steps)
        algo = BasicAlgo(TABLE, 7, 4) if closed_loop else Replay(actions)
        loop = HostLoop(cmd, backends, algo, cmd.detector, Halt(backends.driver, cmd.safety))
        state = loop.init_state(jax.random.key(seed))
        state, row = loop.episode(state)
    got = jax.device_get(state.agent)
    n = row["task_length"]
    loop_side = (got["reward"][:n], got["moved_on"][:n] > 0.5) if not closed_loop else None
    return {"sim": (rewards, waypoints, moved_on), "loop": loop_side, "row": row}


# 'clock' compiles an env step of its own (a minute on a small CPU): slow
@pytest.mark.parametrize("motion", ["advance", pytest.param("clock", marks=pytest.mark.slow)])
def test_the_loop_scores_each_step_as_the_simulator_does(env, tmp_path, motion):
    task_env = env if motion == "advance" else ContinuumEnv(dataclasses.replace(env.config, target_motion=motion))
    out = loop_beside_simulator(task_env, tmp_path)
    sim_r, sim_wp, sim_moved = out["sim"]
    loop_r, loop_moved = out["loop"]
    row = out["row"]
    assert row["task_length"] == len(sim_r), "the loop's episode ended where the simulator's did not"
    assert sim_wp[-1] >= 2, "the route must hold at least two centrings"
    assert row["waypoints"] == sim_wp[-1]
    if motion == "advance":  # the target moved on exactly where the simulator's did
        np.testing.assert_array_equal(loop_moved, sim_moved)
    else:
        assert not sim_moved.any() and not loop_moved.any()
    print(
        f"\n{motion}: simulator {sim_r.sum():.2f}, loop {loop_r.sum():.2f} over {len(sim_r)} steps, {sim_wp[-1]} waypoints"
    )
    np.testing.assert_allclose(loop_r, sim_r, atol=4 * WL_TOLERANCE)


@pytest.mark.slow  # two 300-step episodes rendered and detected
def test_the_basic_controller_on_the_loop_scores_as_on_the_simulator(env, tmp_path):
    sim, loop = [], []
    for seed in (0, 1):
        out = loop_beside_simulator(
            env, tmp_path / str(seed), seed=seed, steps=env.config.task_length, closed_loop=True
        )
        sim.append(out["sim"][0].sum())
        loop.append(out["row"]["episode_return"])
    print(f"\nbasic controller: simulator {np.round(sim, 1)}, loop {np.round(loop, 1)}")
    assert abs(np.mean(loop) - np.mean(sim)) <= 0.15 * np.mean(sim)


@pytest.mark.parametrize("fast", [False, True], ids=["full_render", "fast_render"])
def test_detected_h_follows_the_exact_one_along_a_route(env, fast):
    """h as the loop reads it (relative to the distance detected at the episode's start) against
    the simulator's exact h, along the basic controller's episodes on two routes (Mode II's reward
    weighs |h| by 0.5)."""
    from ipk_jax.priors.basic import basic_action
    from ipk_jax.robot.camera import SimCamera
    from ipk_jax.robot.detection import detect
    from ipk_jax.robot.sim_world import SimWorld

    world = SimWorld(env, seed=11)
    camera = SimCamera(world, fast=fast)
    act = jax.jit(basic_action)
    table = jnp.asarray(TABLE, jnp.float32)
    key, errors = jax.random.key(1), []
    try:
        for _ in range(2):
            world.to_rest()
            world.new_route()
            state, start = world.state, world.truth()
            reference = detect(camera.read(1.0)).distance
            for _ in range(30):
                key, k = jax.random.split(key)
                state, *_ = env.jit_step(state, act(table, state.obs, k))
                with world.lock:
                    world.state, world.version = state, world.version + 1
                truth, found = world.truth(), detect(camera.read(1.0), reference_distance=reference)
                if truth["visible"] and found is not None:
                    errors.append(found.h - 100 * (truth["distance"] - start["distance"]))
    finally:
        camera.close()
    e = np.asarray(errors)
    print(
        f"\nh error over {len(e)} frames: mean {e.mean():+.3f}, mean |.| {np.abs(e).mean():.3f}, max |.| {np.abs(e).max():.3f}"
    )
    assert len(e) >= 40
    assert abs(e.mean()) <= 0.3 and np.abs(e).mean() <= 0.3 and np.abs(e).max() <= 1.0


def test_route_key_gives_the_simulated_rigs_routes(env):
    """`experiments/robot_loop.py` runs the simulator on a loop run's routes from `route_key`."""
    from ipk_jax.robot.sim_world import SimWorld, route_key

    world = SimWorld(env, seed=7)
    for _ in range(3):
        world.new_route()
    np.testing.assert_array_equal(world.state.route, env.jit_reset(route_key(7, world.routes)).route)
    assert not np.array_equal(world.state.route, env.jit_reset(route_key(7, world.routes - 1)).route)
