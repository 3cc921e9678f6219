"""Control and physics steps per second of the continuum robot: MuJoCo C vs MJX (jit + scan + vmap).

One control step = `control_dt` (0.2 s) of simulated time = `substeps` physics steps.
Usage: python benchmarks/env_sps.py [--batches 1 16 64 256 1024] [--control-steps 10] [--out env_sps.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

from ipk_jax import compile_cache

compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import jax  # noqa: E402
import mujoco  # noqa: E402
import mujoco.rollout  # noqa: E402
import numpy as np  # noqa: E402

from ipk_jax.envs import ContinuumEnv, EnvConfig  # noqa: E402
from ipk_jax.envs import model as robot_model  # noqa: E402


def random_controls(robot, config, rng, batch, control_steps):
    """Tendon servo targets from random actions (the same motor logic as the env)."""
    setpoint = np.zeros((batch, 4))
    ctrl = np.zeros((batch, control_steps, robot.mj_model.nu))
    for t in range(control_steps):
        a = rng.uniform(-1, 1, (batch, 4))
        setpoint = np.clip(setpoint + config.action_scale * a, -config.motor_travel, config.motor_travel)
        ctrl[:, t] = robot_model.tendon_targets(robot, setpoint, config.motor_gain)
    return ctrl


def bench_mujoco_c(config: EnvConfig, control_steps: int) -> dict:
    """One thread, a plain mj_step loop."""
    robot = robot_model.load(timestep=config.timestep)
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    ctrl = random_controls(robot, config, np.random.default_rng(0), 1, control_steps)[0]
    start = time.perf_counter()
    for t in range(control_steps):
        d.ctrl[:] = ctrl[t]
        for _ in range(config.substeps):
            mujoco.mj_step(m, d)
    elapsed = time.perf_counter() - start
    return {"backend": "mujoco C, 1 thread", "batch": 1, "seconds": elapsed, "control_steps": control_steps}


def bench_mujoco_rollout(config: EnvConfig, batch: int, control_steps: int) -> dict:
    """`mujoco.rollout` over a batch, one MjData per CPU thread."""
    robot = robot_model.load(timestep=config.timestep)
    m = robot.mj_model
    threads = os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(threads)]
    ctrl = random_controls(robot, config, np.random.default_rng(0), batch, control_steps)
    ctrl = np.repeat(ctrl, config.substeps, axis=1)  # hold each control for its substeps
    d = mujoco.MjData(m)
    size = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0 = np.zeros(size)
    mujoco.mj_getState(m, d, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    initial = np.tile(state0, (batch, 1))
    mujoco.rollout.rollout(m, datas, initial, ctrl[:, :2])  # warm the thread pool
    start = time.perf_counter()
    mujoco.rollout.rollout(m, datas, initial, ctrl)
    elapsed = time.perf_counter() - start
    return {
        "backend": f"mujoco.rollout, {threads} threads",
        "batch": batch,
        "seconds": elapsed,
        "control_steps": control_steps,
    }


def bench_mjx(env: ContinuumEnv, batch: int, control_steps: int) -> dict:
    """The env's control step (substeps in a scan), vmapped over the batch, scanned over time."""

    def rollout(states, actions):
        def body(s, a):
            s, obs, *_ = jax.vmap(env.step)(s, a)
            return s, obs[:, 0]

        return jax.lax.scan(body, states, actions)

    keys = jax.random.split(jax.random.key(0), batch)
    states = jax.jit(jax.vmap(env.reset))(keys)
    actions = jax.random.uniform(jax.random.key(1), (control_steps, batch, 4), minval=-1, maxval=1)
    start = time.perf_counter()
    compiled = jax.jit(rollout).lower(states, actions).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(states, actions))  # first run, excluded
    start = time.perf_counter()
    out = compiled(states, actions)
    jax.block_until_ready(out)
    elapsed = time.perf_counter() - start
    return {
        "backend": "MJX jit+scan+vmap",
        "batch": batch,
        "seconds": elapsed,
        "control_steps": control_steps,
        "compile_s": compile_s,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256, 1024])
    parser.add_argument("--control-steps", type=int, default=10, help="control steps timed per MJX batch")
    parser.add_argument("--c-control-steps", type=int, default=300, help="control steps timed for MuJoCo C")
    parser.add_argument("--out", default="env_sps.json")
    args = parser.parse_args()
    config = EnvConfig()
    env = ContinuumEnv(config)
    rows = [bench_mujoco_c(config, args.c_control_steps)]
    rows += [bench_mujoco_rollout(config, b, max(2, args.c_control_steps // b)) for b in args.batches if b > 1]
    for b in args.batches:
        rows.append(bench_mjx(env, b, args.control_steps))
        print(f"  MJX batch {b}: done ({rows[-1]['seconds']:.2f} s, compile {rows[-1]['compile_s']:.1f} s)", flush=True)
    for r in rows:
        r["control_steps_per_s"] = r["batch"] * r["control_steps"] / r["seconds"]
        r["physics_steps_per_s"] = r["control_steps_per_s"] * config.substeps
    base = rows[0]["physics_steps_per_s"]
    print(
        f"\n{'backend':28s} {'batch':>6s} {'control/s':>11s} {'physics/s':>11s} {'vs C 1 thread':>14s} {'compile s':>10s}"
    )
    for r in rows:
        comp = f"{r['compile_s']:10.1f}" if "compile_s" in r else f"{'':>10s}"
        print(
            f"{r['backend']:28s} {r['batch']:6d} {r['control_steps_per_s']:11.1f} {r['physics_steps_per_s']:11.0f} "
            f"{r['physics_steps_per_s'] / base:14.2f} {comp}"
        )
    meta = {
        "device": jax.devices()[0].device_kind,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "substeps": config.substeps,
        "timestep": config.timestep,
    }
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
