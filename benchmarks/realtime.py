"""The robot loop in real time (docs/realtime.md): the simulated camera's render cost, the control
period with learning inline or in a learner thread, and learning with the split against the
lock-step loop.

    python benchmarks/realtime.py render
    python benchmarks/realtime.py gil
    python benchmarks/realtime.py inversion --hogs 2 --seconds 15
    python benchmarks/realtime.py timing --name after -- --algo ipk --realtime --max-env-steps 2000
    python benchmarks/realtime.py timing --name before -- --algo ipk --realtime --learner inline --max-env-steps 2000
    python benchmarks/realtime.py timing --name xla-default --xla-default -- --algo ipk --realtime --max-env-steps 2000
    python benchmarks/realtime.py timing --name gc-default --gc-default -- --algo ipk --realtime --max-env-steps 2000
    python benchmarks/realtime.py compare --arms split --seeds 0 1 2 --steps 4000 &
    nice -n 19 python benchmarks/realtime.py compare --arms lockstep --seeds 0 1 2 --steps 4000

The flags after `--` are `train real`'s (`--camera sim --port sim`, the prior table and a large
episode count are added). Each run goes in-process through `open_backends` + `ipk_jax.robot.session.run_session`, so
the SET-to-SET periods of every step are at hand, not only each episode's percentiles. Results
(with the machine's load average before and after) go to benchmarks/results/realtime_*.json; a
`compare` run already there is not run again.

`timing` and `compare` set JAX up as `train real` does (synchronous CPU dispatch, XLA's pool
lowered to the learner's nice while it runs); `--xla-default` leaves both as JAX has them
(asynchronous dispatch, the pool at normal priority), the split as it was first measured.
`--gc-default` leaves Python's garbage collector on during the episodes (`train real` pauses it
then and collects after each return to zero). Every `timing` result counts the collections by
generation, gives the frame reads and the read-to-SET work of the steps, and lists each
SET-to-SET interval over 1.05 periods with the collection time inside it and its step's frame
read, work and lead (`StepTrace`).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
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


# -------------------------------------------------------------------------------- inversion
def inversion(args) -> dict:
    """Whether a learner thread below the actor can hold the actor up through the GIL: a periodic
    Python step (the actor, at the process's nice) beside a thread that alternates jitted matrix
    products (the GIL released) with calls of a jitted function of 400 small arrays (the GIL held
    while they are flattened and dispatched), with that thread at nice +0 and at +10, alone and
    beside `hogs` busy processes at normal priority (other jobs on the host)."""
    import threading

    import jax
    import jax.numpy as jnp

    from ipk_jax.robot.learner import Learner, lower_xla_pool

    @jax.jit
    def heavy(x):
        for _ in range(10):
            x = jnp.tanh(x @ x.T @ x)
        return x

    many = jax.jit(lambda tree: jax.tree.map(lambda a: a + 1, tree))
    x, tree = jnp.ones((400, 400)) / 400, {str(i): jnp.zeros(4) for i in range(400)}
    heavy(x).block_until_ready()
    jax.block_until_ready(many(tree))
    period = 0.05

    def actor_steps() -> list[float]:
        """Each step's lateness: from when it was due to when its work was done."""
        late, due, end = [], time.monotonic(), time.monotonic() + args.seconds
        while due < end:
            due += period
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            sum(range(20000))
            late.append(time.monotonic() - due)
        return late

    def measured(nice: int) -> dict:
        stop, calls = threading.Event(), [0]

        def learner():  # as `Learner` runs: the thread and, unless --xla-default, XLA's pool at its nice
            mine = os.getpriority(os.PRIO_PROCESS, 0) + nice
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), mine)
            if Learner.lower_pool:
                lower_xla_pool(mine)
            t = tree
            while not stop.is_set():
                heavy(x).block_until_ready()
                for _ in range(5):
                    t = many(t)
                jax.block_until_ready(t)
                calls[0] += 1

        thread = threading.Thread(target=learner)
        thread.start()
        late = actor_steps()
        stop.set()
        thread.join()
        return {"actor_late_s": quantiles(late), "learner_rounds": calls[0]}

    out = {"load_before": load()}
    for nice in (0, 10):  # +0 first: XLA's pool, lowered with the learner, may not be raised again
        for hogs in sorted({0, args.hogs}):
            with busy_processes(hogs):
                out[f"hogs{hogs}_learner_nice+{nice}"] = measured(nice)
    out["load_after"] = load()
    return out


@contextlib.contextmanager
def busy_processes(n: int):
    """`n` busy Python processes at normal priority meanwhile: the other jobs a robot's host has."""
    import subprocess
    import sys

    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for proc in procs:
            proc.kill()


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


class StepTrace:
    """What each control step of the robot loop spent, while installed: Python's garbage
    collections (generation, start, seconds), and per SET its time, the step's read-to-SET work
    and the lead it had (`Pacer`), and each camera read's start and seconds. A long SET-to-SET
    interval is then matched with the collections inside it (a collection holds the GIL, so it
    stops the actor whichever thread started it) and with the frame wait of its step."""

    def __init__(self):
        from ipk_jax.robot.runner import Pacer

        self.collections: list[tuple[int, float, float]] = []
        self.episodes: list[list[tuple[float, float, float]]] = []  # per SET: (time, work, lead)
        self.reads: list[tuple[float, float]] = []
        self._started: float | None = None
        self._lead = 0.0
        self._pacer = Pacer
        self._patched = {name: getattr(Pacer, name) for name in ("start", "before_read", "before_set")}
        trace, patched = self, self._patched

        def start(pacer):
            patched["start"](pacer)
            trace.episodes.append([])

        def before_read(pacer):
            trace._lead = pacer.lead
            patched["before_read"](pacer)

        def before_set(pacer):
            worked = pacer._read_at is not None
            patched["before_set"](pacer)
            trace.episodes[-1].append((pacer._last_set, pacer.work[-1] if worked else 0.0, trace._lead))

        Pacer.start, Pacer.before_read, Pacer.before_set = start, before_read, before_set
        gc.callbacks.append(self._callback)

    def camera(self, camera):
        """`camera` with its reads timed."""
        trace = self

        class Timed:
            def read(self, timeout_s):
                t0 = time.monotonic()
                try:
                    return camera.read(timeout_s)
                finally:
                    trace.reads.append((t0, time.monotonic() - t0))

            def __getattr__(self, name):
                return getattr(camera, name)

        return Timed()

    def _callback(self, phase: str, info: dict) -> None:
        now = time.monotonic()
        if phase == "start":
            self._started = now
        elif self._started is not None:
            self.collections.append((info["generation"], self._started, now - self._started))

    def close(self) -> None:
        gc.callbacks.remove(self._callback)
        for name, fn in self._patched.items():
            setattr(self._pacer, name, fn)

    def summary(self, long_s: float) -> dict:
        """Collections by generation (count, total, max seconds; those that started between an
        episode's first and last SET apart); the frame reads and read-to-SET work of the episodes'
        steps; and each SET-to-SET interval longer than `long_s` (within an episode) with the
        collection time inside it, its step's frame read, work and lead."""
        spans = [(sets[0][0], sets[-1][0]) for sets in self.episodes if sets]

        def in_episodes(t):
            return any(a <= t <= b for a, b in spans)

        by_gen = {}
        for gen in (0, 1, 2):
            d = [s for g, _, s in self.collections if g == gen]
            inside = [s for g, t, s in self.collections if g == gen and in_episodes(t)]
            by_gen[str(gen)] = {
                "n": len(d),
                "total_s": round(sum(d), 4),
                "max_s": round(max(d, default=0.0), 4),
                "n_in_episodes": len(inside),
                "max_in_episodes_s": round(max(inside, default=0.0), 4),
            }
        long = []
        for (a, _, _), (b, work, lead) in ((x, y) for sets in self.episodes for x, y in zip(sets, sets[1:])):
            if b - a > long_s:
                inside = [(g, s) for g, t, s in self.collections if t < b and t + s > a]
                read = sum(s for t, s in self.reads if a < t < b)
                long.append(
                    {
                        "interval_s": round(b - a, 4),
                        "gc_s": round(sum(s for _, s in inside), 4),
                        "gc_generations": sorted({g for g, _ in inside}),
                        "frame_read_s": round(read, 4),
                        "work_s": round(work, 4),
                        "lead_s": round(lead, 4),
                    }
                )
        steps = [step for sets in self.episodes for step in sets[1:]]
        return {
            "by_generation": by_gen,
            "frame_read_s": quantiles([s for t, s in self.reads if in_episodes(t)]) if spans else None,
            "work_s": quantiles([w for _, w, _ in steps]) if steps else None,
            "long_intervals": long,
            "long_with_gen2": sum(2 in x["gc_generations"] for x in long),
        }


def session(flags: list[str], run_dir: pathlib.Path) -> dict:
    """One `train real` session on the simulated robot; its rows, periods and learning figures."""
    import tyro

    from ipk_jax.robot import runner
    from ipk_jax.robot.backends import open_backends
    from ipk_jax.robot.command import RealCommand
    from ipk_jax.robot.learner import Learner
    from ipk_jax.robot.session import run_session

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
    trace = StepTrace()
    try:
        with open_backends(cmd) as backends:
            backends.camera = trace.camera(backends.camera)
            result = run_session(cmd, backends)
            physics = backends.world.physics_steps
            held = backends.firmware.held_steps
    finally:
        trace.close()
    rows = result.rows
    learned = sum(r.get("update_steps", 0) or 0 for r in rows)
    updates = sum(r.get("learner_updates", 0) for r in rows)
    cpu_after = thread_cpu_s()
    return {
        "flags": flags,
        "async_dispatch": bool(jax.config.read("jax_cpu_enable_async_dispatch")),
        "xla_pool_lowered": Learner.lower_pool,
        "learner_nice": cmd.learner_nice,
        "collector_paused_in_episodes": runner.collector_paused is not contextlib.nullcontext,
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
        "steps": trace.summary(long_s=1.05 * cmd.control_period_s),
        "physics_steps": physics,
        "held_steps": held,
        "returns": [r["episode_return"] for r in rows],
        "lengths": [r["task_length"] for r in rows],
        "row_env_steps": [r["env_steps"] for r in rows],
    }


def timing(args) -> dict:
    with busy_processes(args.hogs):
        return dict(session(args.flags, pathlib.Path(args.runs) / f"timing-{args.name}"), hogs=args.hogs)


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
            seeded = ["--run.seed", str(seed), *ARMS[arm], *args.flags]
            flags = ["--algo", "ipk", "--max-env-steps", str(args.steps), *seeded]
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
    p = sub.add_parser("inversion")
    p.add_argument("--hogs", type=int, default=2)
    p.add_argument("--seconds", type=float, default=3.0)
    p = sub.add_parser("timing")
    p.add_argument("--name", required=True)
    p.add_argument("--hogs", type=int, default=0, help="busy processes beside the run (a loaded host)")
    p.add_argument("flags", nargs="*")
    p = sub.add_parser("compare")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--arms", nargs="+", choices=list(ARMS), default=list(ARMS))
    p.add_argument("--tag", default="", help="added to the result file's name (processes that run seeds side by side)")
    p.add_argument("flags", nargs="*", help="more of `train real`'s flags, after `--`")
    for p in sub.choices.values():
        p.add_argument("--runs", default="/tmp/ipk_realtime_runs", help="where the run directories go")
    for name in ("timing", "compare", "inversion"):
        sub.choices[name].add_argument(
            "--xla-default",
            action="store_true",
            help="JAX's asynchronous CPU dispatch and XLA's pool at normal priority (not as `train real` sets them)",
        )
    for name in ("timing", "compare"):
        sub.choices[name].add_argument(
            "--gc-default",
            action="store_true",
            help="Python's garbage collector left on during episodes (not as `train real` runs them)",
        )
    args = parser.parse_args()
    if getattr(args, "gc_default", False):
        from ipk_jax.robot import runner

        runner.collector_paused = contextlib.nullcontext
    if args.what in ("timing", "compare", "inversion"):  # before anything starts JAX's backend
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
    result = dict(header, **{"render": render, "gil": gil, "inversion": inversion, "timing": timing}[args.what](args))
    name = f"timing_{args.name}" if args.what == "timing" else args.what
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"realtime_{name}.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k not in ("returns", "lengths", "row_env_steps")}, indent=1))


if __name__ == "__main__":
    main()
