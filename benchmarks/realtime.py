"""The robot loop in real time (docs/realtime.md): the simulated camera's render cost, the control
period with learning inline or in a learner thread, and learning with the split against the
lock-step loop.

    python benchmarks/realtime.py render
    python benchmarks/realtime.py gil
    python benchmarks/realtime.py timing --name after -- --algo ipk --realtime --max-env-steps 2000
    python benchmarks/realtime.py timing --name before -- --algo ipk --realtime --learner inline --max-env-steps 2000
    python benchmarks/realtime.py timing --name xla-default --xla-default -- --algo ipk --realtime --max-env-steps 2000
    python benchmarks/realtime.py compare --arms split --seeds 0 1 2 --steps 4000 &
    nice -n 19 python benchmarks/realtime.py compare --arms lockstep --seeds 0 1 2 --steps 4000

The flags after `--` are `train real`'s (`--camera sim --port sim`, the prior table and a large
episode count are added). Each run goes in-process through `open_backends` + `run_session`, so
the SET-to-SET periods of every step are at hand, not only each episode's percentiles. Results
(with the machine's load average before and after) go to benchmarks/results/realtime_*.json; a
`compare` run already there is not run again.

`timing` and `compare` set JAX up as `train real` does (synchronous CPU dispatch, XLA's pool
lowered to the learner's nice while it runs); `--xla-default` leaves both as JAX has them
(asynchronous dispatch, the pool at normal priority), the split as it was first measured.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import shutil
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from ipk_jax import compile_cache  # noqa: E402

compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PRIOR = ROOT / "experiments" / "results" / "prior.json"
# The same camera render in both. The lock-step arm may run at a low priority beside the other
# (see `compare`): a long serial timeout keeps its starved firmware thread from ending the run.
ARMS = {"split": ["--realtime"], "lockstep": ["--sim.fast-render", "--driver.timeout-s", "10"]}


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def quantiles(values) -> dict:
    v = np.asarray(values, float)
    return {"n": int(v.size), "p50": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


# ------------------------------------------------------------------------------------ render
def render(args) -> dict:
    """Frame time of the simulated camera, full and fast, and how far the detections move."""
    from ipk_jax.envs.gym_env import ContinuumGymEnv
    from ipk_jax.robot.camera import SimCamera
    from ipk_jax.robot.detection import detect
    from ipk_jax.robot.sim_world import SimWorld

    world = SimWorld(ContinuumGymEnv().jax_env, seed=0)
    full, fast = SimCamera(world), SimCamera(world, fast=True)
    rng = np.random.default_rng(0)
    times = {"full": [], "fast": []}
    diffs = []
    for i in range(args.poses):
        world.new_route()
        world.to_rest()
        goal = rng.uniform(-0.8, 0.8, 4)
        for _ in range(int(rng.integers(2, 8))):
            world.drive(goal)
        found = []
        for name, cam in (("full", full), ("fast", fast)):
            t0 = time.perf_counter()
            frame = cam.read(1.0)
            times[name].append(time.perf_counter() - t0)
            found.append(detect(frame))
        if found[0] is not None and found[1] is not None:
            diffs.append([abs(found[0].w - found[1].w), abs(found[0].l - found[1].l), abs(found[0].h - found[1].h)])
    d = np.asarray(diffs)
    return {
        "frame_s": {k: quantiles(v[2:]) for k, v in times.items()},  # the first reads set up the renderers
        "detected_in_both": len(diffs),
        "max_abs_diff": {"w": float(d[:, 0].max()), "l": float(d[:, 1].max()), "h": float(d[:, 2].max())},
    }


# -------------------------------------------------------------------------------------- gil
def gil(args) -> dict:
    """Whether a thread running compiled JAX code holds the GIL: the step time of a pure-Python
    loop alone and beside a thread of back-to-back jitted matrix products."""
    import threading

    import jax
    import jax.numpy as jnp

    @jax.jit
    def heavy(x):
        for _ in range(20):
            x = jnp.tanh(x @ x.T @ x)
        return x

    x = jnp.ones((600, 600)) / 600
    heavy(x).block_until_ready()

    def python_steps():
        out, end = [], time.perf_counter() + args.seconds
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            sum(range(2000))
            out.append(time.perf_counter() - t0)
        return out

    alone = python_steps()
    stop = threading.Event()
    calls = [0]

    def work():
        while not stop.is_set():
            heavy(x).block_until_ready()
            calls[0] += 1

    thread = threading.Thread(target=work)
    thread.start()
    beside = python_steps()
    stop.set()
    thread.join()
    t0 = time.perf_counter()
    heavy(x).block_until_ready()
    return {
        "python_step_s": {"alone": quantiles(alone), "beside_jitted_thread": quantiles(beside)},
        "jitted_calls_meanwhile": calls[0],
        "jitted_call_s": time.perf_counter() - t0,
        "load": load(),
    }


# ------------------------------------------------------------------------------------- runs
def thread_cpu_s() -> dict[str, float]:
    """CPU seconds of this process's living threads, by name and nice ("tf_XLAEigen@10")."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        name, fields = stat[stat.index("(") + 1 : stat.rindex(")")], stat[stat.rindex(")") + 2 :].split()
        key = f"{name}@{fields[16]}"
        out[key] = out.get(key, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def session(flags: list[str], run_dir: pathlib.Path) -> dict:
    """One `train real` session on the simulated robot; its rows, periods and learning figures."""
    import tyro

    from ipk_jax.robot.backends import open_backends
    from ipk_jax.robot.command import RealCommand
    from ipk_jax.robot.learner import Learner
    from ipk_jax.robot.runner import run_session

    if run_dir.exists():
        shutil.rmtree(run_dir)
    cmd = tyro.cli(
        RealCommand,
        args=[
            "--camera",
            "sim",
            "--port",
            "sim",
            "--episodes",
            "100000",
            "--prior.table",
            str(PRIOR),
            "--run.dir",
            str(run_dir),
            "--run.no-progress",
            *flags,
        ],
    )
    import jax

    before = load()
    cpu_before = thread_cpu_s()
    t0 = time.perf_counter()
    with open_backends(cmd) as backends:
        result = run_session(cmd, backends)
        physics = backends.world.physics_steps
        held = backends.firmware.held_steps
    rows = result.rows
    learned = sum(r.get("update_steps", 0) or 0 for r in rows)
    updates = sum(r.get("learner_updates", 0) for r in rows)
    cpu_after = thread_cpu_s()
    return {
        "flags": flags,
        "async_dispatch": bool(jax.config.read("jax_cpu_enable_async_dispatch")),
        "xla_pool_lowered": Learner.lower_pool,
        # CPU time of the threads still alive at the end (the learner's has ended), by name@nice at the
        # end (the learner has put XLA's pool back by then)
        "thread_cpu_s": {
            k: round(v - cpu_before.get(k, 0.0), 1) for k, v in cpu_after.items() if v - cpu_before.get(k, 0.0) >= 0.1
        },
        "load_before": before,
        "load_after": load(),
        "wall_s": time.perf_counter() - t0,
        "env_steps": int(result.state.env_steps),
        "episodes": len(rows),
        "period_s": quantiles(result.periods) if result.periods else None,
        "episode_p99_max_s": max(r["period_p99_s"] for r in rows),
        "episode_max_s": max(r["period_max_s"] for r in rows),
        # G achieved while the episodes ran: updates done during them per env step that learns
        "achieved_updates_per_step": updates / learned if learned else None,
        "learning_env_steps": learned,
        "updates_during_episodes": updates,
        "learner_wait_s": {
            "total": sum(r.get("learner_wait_s", 0.0) for r in rows),
            "max": max((r.get("learner_wait_s", 0.0) for r in rows), default=0.0),
        },
        "backlog_max": max((r.get("learner_backlog_max", 0) for r in rows), default=0),
        "physics_steps": physics,
        "held_steps": held,
        "returns": [r["episode_return"] for r in rows],
        "lengths": [r["task_length"] for r in rows],
        "row_env_steps": [r["env_steps"] for r in rows],
    }


def timing(args) -> dict:
    return session(args.flags, pathlib.Path(args.runs) / f"timing-{args.name}")


def window_mean(result: dict, start: int, end: int) -> float:
    """Mean return of the episodes that end within env steps (start, end]."""
    picked = [r for r, s in zip(result["returns"], result["row_env_steps"]) if start < s <= end]
    return float(np.mean(picked)) if picked else float("nan")


def compare(args) -> dict:
    """IPK-MBPO for `steps` env steps per seed, in each arm; one file per arm, so that the arms can
    run as separate processes (the lock-step one under `nice`, beside the real-time one)."""
    for arm in args.arms:
        out = RESULTS / f"realtime_compare_{arm}{args.tag}.json"
        done = json.loads(out.read_text()) if out.exists() else {}
        for seed in args.seeds:
            if str(seed) in done:
                continue
            flags = ["--algo", "ipk", "--max-env-steps", str(args.steps), "--run.seed", str(seed), *ARMS[arm]]
            result = session(flags, pathlib.Path(args.runs) / f"compare-{arm}-{seed}")
            # after each run (a stopped comparison goes on from there), merged with what other
            # processes running other seeds of the arm wrote meanwhile
            done = dict(json.loads(out.read_text()) if out.exists() else {}, **{str(seed): result})
            out.write_text(json.dumps(done, indent=1))
            print(arm, seed, summary_line(result, args.steps), flush=True)
    return {}


def summary_line(r: dict, steps: int) -> str:
    return (
        f"{r['env_steps']} steps, {r['episodes']} episodes, mean return {np.mean(r['returns']):.1f}, "
        f"last quarter {window_mean(r, 3 * steps // 4, 10**9):.1f}; load {r['load_before']} -> {r['load_after']}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("render")
    p.add_argument("--poses", type=int, default=40)
    p = sub.add_parser("gil")
    p.add_argument("--seconds", type=float, default=3.0)
    p = sub.add_parser("timing")
    p.add_argument("--name", required=True)
    p.add_argument("flags", nargs="*")
    p = sub.add_parser("compare")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--arms", nargs="+", choices=list(ARMS), default=list(ARMS))
    p.add_argument("--tag", default="", help="added to the result file's name (processes that run seeds side by side)")
    for p in sub.choices.values():
        p.add_argument("--runs", default="/tmp/ipk_realtime_runs", help="where the run directories go")
    for name in ("timing", "compare"):
        sub.choices[name].add_argument(
            "--xla-default",
            action="store_true",
            help="JAX's asynchronous CPU dispatch and XLA's pool at normal priority (not as `train real` sets them)",
        )
    args = parser.parse_args()
    if args.what in ("timing", "compare"):  # before anything starts JAX's backend
        if args.xla_default:
            from ipk_jax.robot.learner import Learner

            Learner.lower_pool = False
        else:
            compile_cache.configure_robot_dispatch()
    header = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    if args.what == "compare":
        compare(args)
        return
    result = dict(header, **{"render": render, "gil": gil, "timing": timing}[args.what](args))
    name = f"timing_{args.name}" if args.what == "timing" else args.what
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"realtime_{name}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k not in ("returns", "lengths", "row_env_steps")}, indent=1))


if __name__ == "__main__":
    main()
