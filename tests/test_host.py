"""The one host episode loop (`run_episode`) and its adapters: gymnasium episodes, the simulator's
episodes of a fixed policy (`EnvRunner`) and PILCO's held-action episodes, each pinned to the
outputs the separate loops they replaced gave on the same seeds (recorded on CPU: a changed key
schedule, reset seed or model-row rule moves them far beyond the tolerance)."""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipk_jax.agents.pilco.agent import PilcoAlgoConfig
from ipk_jax.agents.pilco.equations import PilcoConfig
from ipk_jax.loops.host import EnvRunner, gym_episode, run_episode
from ipk_jax.loops.pilco import GymPilco, SimPilco
from ipk_jax.priors import basic_action

TABLE = jnp.array([[0.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])  # the simulator's calibrated prior
REL = 1e-5


def counter(end: int, limit: int):
    """A toy env: the observation counts the steps, reward = the step's action, terminated at
    `end`, truncated at `limit`; info names the step."""
    state = {"t": 0}

    def reset():
        state["t"] = 0
        return 0

    def step(action):
        state["t"] += 1
        return state["t"], action, state["t"] == end, state["t"] == limit, {"t": state["t"]}

    return reset, step


def test_a_step_limit_stops_and_on_step_sees_every_step():
    seen, acted = [], []

    def act(obs, t):
        acted.append((obs, t))
        return 2.0

    result = run_episode(*counter(end=10, limit=20), act, max_steps=3, on_step=lambda *a: seen.append(a))
    assert result == (6.0, 3, "stopped", {"t": 3})
    assert seen == [(1, 2.0, 2.0), (2, 2.0, 4.0), (3, 2.0, 6.0)] and acted == [(0, 0), (1, 1), (2, 2)]
    assert run_episode(*counter(end=4, limit=20), act)[1:3] == (4, "terminated")
    assert run_episode(*counter(end=10, limit=5), act, max_steps=5)[1:3] == (5, "truncated")  # the env's end wins


def test_gym_episode_resets_with_its_seed():
    env = gymnasium.make("Pendulum-v1")
    act = lambda obs, t: np.asarray([np.sin(0.3 * t) * 2.0 - 0.1 * obs[2]], np.float32)
    seen = []
    total, steps, outcome = gym_episode(env, act, 6, 17, lambda *a: seen.append(a))
    assert (steps, outcome) == (17, "stopped") and total == pytest.approx(-66.54130219909383, rel=REL)
    assert [s for s, _, _ in seen] == list(range(1, 18)) and seen[-1][2] == total
    total, steps, outcome = gym_episode(env, act, 5)
    assert (steps, outcome) == (200, "truncated") and total == pytest.approx(-1526.7465667144668, rel=REL)


def test_env_runner_splits_its_key_every_step_and_names_the_outcome(env):
    runner = EnvRunner(env, lambda obs, k: basic_action(TABLE, obs, k))
    steps, watched, key, stats = [], [], jax.random.key(3), []
    for i in range(2):
        key, sub = jax.random.split(key)
        stats.append(
            runner.episode(sub, i, on_step=lambda: steps.append(1), watch=lambda s, r: watched.append(r), max_steps=6)
        )
    assert [(s.episode, s.task_length, s.waypoints, s.outcome) for s in stats] == [
        (0, 6, 3, "stopped"),
        (1, 6, 2, "stopped"),
    ]
    assert [s.episode_return for s in stats] == pytest.approx([24.279622316360474, 14.985935688018799], rel=REL)
    assert len(steps) == len(watched) == 12 and sum(watched[:6]) == pytest.approx(stats[0].episode_return)
    wild = EnvRunner(env, lambda obs, k: jax.random.uniform(k, (4,), minval=-1.0, maxval=1.0))
    lost = wild.episode(jax.random.key(1), 1)
    assert (lost.task_length, lost.waypoints, lost.outcome) == (33, 0, "lost")
    assert lost.episode_return == pytest.approx(-41.25994384288788, rel=REL)


def held_rows_chain(ep):
    """Each full PILCO step starts where the one before it ended."""
    np.testing.assert_array_equal(ep.x[1:], ep.x_next[:-1])
    assert ep.x.shape[0] == ep.u.shape[0] == ep.x_next.shape[0] and np.all(np.abs(ep.u) <= 1.0)


def test_pilco_episodes_hold_actions_and_keep_full_or_terminal_rows(env):
    # Gym: 23 env steps of 3-step holds, the last hold cut short by the episode's end (no row).
    gym = GymPilco(
        "Pendulum-v1", PilcoConfig(), PilcoAlgoConfig(capacity=400, episode_steps=23, action_repeat=3), seed=1
    )
    ep = gym.run_episode(None, jax.random.key(3))
    assert (ep.env_steps, ep.x.shape) == (23, (7, 3))
    assert ep.episode_return == pytest.approx(-205.64111168609367, rel=REL)
    held_rows_chain(ep)
    # Simulator: 7 env steps of 2-step holds; then random 3-step holds until the target is lost,
    # mid-hold (11 steps: 3 full rows and the terminal one) or at a hold's last step (9 steps: 3 rows).
    short = SimPilco(env, PilcoConfig(), PilcoAlgoConfig(episode_steps=7, action_repeat=2, capacity=64))
    ep = short.run_episode(None, jax.random.key(7))
    assert (ep.env_steps, ep.x.shape) == (7, (3, 6))
    assert ep.episode_return == pytest.approx(-22.920427799224854, rel=REL)
    held_rows_chain(ep)
    sim = SimPilco(env, PilcoConfig(), PilcoAlgoConfig(action_repeat=3, capacity=64))
    ends = [sim.run_episode(None, jax.random.key(s)) for s in (0, 1)]
    assert [(e.env_steps, e.x.shape[0]) for e in ends] == [(11, 4), (9, 3)]
    assert [e.episode_return for e in ends] == pytest.approx([-38.451554000377655, -60.09757709503174], rel=REL)
    for e in ends:
        held_rows_chain(e)
