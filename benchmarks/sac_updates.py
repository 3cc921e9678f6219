"""SAC gradient updates per second: this project (JAX) vs sbx (Stable-Baselines-Jax) vs SB3 (PyTorch).

Same problem for every contender: obs dim 7, action dim 4 (the continuum robot), batch 256,
actor and twin critics 2x256 ReLU MLPs, Adam lr 3e-4, learned temperature (target entropy
-action_dim), polyak tau 0.005, a replay buffer filled with the same random transitions.

Contenders (one "update" = one critic + actor + temperature + target step):

* ``ours update_many G``: one jitted call scans G updates (``sac.equations.update_many``), each
  sampling its batch on device from a filled ``ipk_jax.replay`` buffer (as the trainer does);
  the state is donated.
* ``ours update x1``: one jitted call = one ``replay.sample`` + one ``sac.equations.update``.
* ``jnp.dot, one update's shapes``: the CPU's matmul roofline for this update. Every
  ``dot_general`` of one ``sac.equations.update`` (read from its jaxpr: forward, input-gradient and
  weight-gradient products of actor and twin critics) replayed with the same shapes and
  dimension numbers on fresh operands, nothing else; G jitted calls per timing call.
* ``jnp.dot 1024x1024x1024``: one large square matmul per call, what the CPU's matmuls reach
  at a size that suits them (its "updates/s" are matmuls/s; only its GFLOP/s compare).
* ``sbx SAC train(G)``: ``sbx.SAC.train(gradient_steps=G, batch_size=256)``; it draws the
  G*256 rows from its SB3 numpy replay buffer on the host, then runs one jitted fori_loop.
* ``SB3 SAC train(G)``: ``stable_baselines3.SAC.train(gradient_steps=G, batch_size=256)`` on
  PyTorch CPU with ``torch.get_num_threads()`` left at its default (reported); the "vs SB3"
  ratios are against this row. A second row runs the same model with 1 torch thread: on a
  loaded machine torch's default (one OpenMP thread per core) can stall badly.

Method: every contender is warmed up (the first call is timed and reported: for the JAX ones
it is trace + XLA compile + one execution), then the number of calls per timing sample is
calibrated to about ``--sample-seconds``; the repeats are interleaved round-robin across the
contenders (so a burst of load from other processes hits all of them alike) and the median
updates/s of each is reported, with ratios against SB3 and against ours (update_many).
Only the ratios are meaningful on a shared machine.

FLOPs: XLA's count for one update (``jax.jit(update).lower(...).compile().cost_analysis()``)
and the matmul FLOPs from the dot shapes (2·M·N·K per product, which is nearly all of it).
GFLOP/s = matmul FLOPs per update × updates/s for the update and for the dot replay alike, so
"of the update's dots" (``of_dot_roofline``) = dot-replay time / update time: how close the update
runs to what this CPU's matmuls alone do at its shapes, the rest being everything else
(elementwise work, sampling, Adam); "of the square dot" (``of_square_dot``) compares with the
1024³ matmul's GFLOP/s.

The JAX contenders run with the project's XLA CPU flags (``compile_cache.configure_xla_flags``)
but WITHOUT the persistent compilation cache, so the first-call time is a real compile.

Installing the optional contenders (benchmark-only, not runtime dependencies): see
``benchmarks/requirements-bench.txt``. Those pins (torch 2.13.0+cpu, stable-baselines3 2.9.2,
sbx-rl 0.28.0) install into the project's own venv without touching its pinned
jax/jaxlib/flax/optax/distrax (sbx-rl 0.28.0 accepts jax 0.10.2 / flax 0.12.8 and runs on
them), so sbx runs in-process; no separate venv is needed. A contender whose package is
missing is reported as "skipped: not installed", never with a number.

Usage: python benchmarks/sac_updates.py [--num-updates 20] [--buffer-size 100000]
       [--repeats 7] [--sample-seconds 1.0] [--only ours sbx sb3] [--xla-default-flags]
       [--out sac_updates.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import statistics
import sys
import time
from typing import Callable

from ipk_jax import compile_cache

# The trainer's XLA flags (set before jax starts); the persistent cache stays off.
if "--xla-default-flags" not in sys.argv:
    compile_cache.configure_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ipk_jax import replay  # noqa: E402
from ipk_jax.agents.base import Transition  # noqa: E402
from ipk_jax.agents.sac import equations as sac_lib  # noqa: E402
from ipk_jax.agents.sac.equations import SACConfig  # noqa: E402

OBS_DIM, ACTION_DIM, BATCH = 7, 4, 256
HIDDEN = (256, 256)
SQUARE = 1024  # the square matmul that shows this CPU's matmul throughput
LR = 3e-4


class Skipped(Exception):
    """A contender that cannot run here (e.g. its package is not installed)."""


def random_transitions(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        "action": rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32),
        "reward": rng.standard_normal(n, dtype=np.float32),
        "next_obs": rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        "done": (rng.uniform(size=n) < 0.01).astype(np.float32),
    }


# --------------------------------------------------------------------------- roofline


def make_bench_sac():
    return sac_lib.SAC(
        SACConfig(
            actor_lr=LR,
            critic_lr=LR,
            alpha_lr=LR,
            hidden=HIDDEN,
            activation="relu",
            batch_size=BATCH,
            target_entropy=-float(ACTION_DIM),
        ),
        OBS_DIM,
        ACTION_DIM,
    )


def _update_args(sac, data):
    batch = Transition(**{k: jnp.asarray(v[:BATCH]) for k, v in data.items()})
    return sac_lib.init(sac, jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(1)


def update_dots(sac, data) -> list[tuple[tuple, tuple, tuple]]:
    """(lhs shape, rhs shape, dimension_numbers) of every dot_general in one SAC update."""
    from jax.extend import core as jcore

    def walk(jaxpr, out):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                out.append((eqn.invars[0].aval.shape, eqn.invars[1].aval.shape, eqn.params["dimension_numbers"]))
            for param in eqn.params.values():  # nested jaxprs: pjit, custom_jvp, cond, scan ...
                for sub in param if isinstance(param, (list, tuple)) else (param,):
                    if isinstance(sub, (jcore.Jaxpr, jcore.ClosedJaxpr)):
                        walk(getattr(sub, "jaxpr", sub), out)
        return out

    return walk(jax.make_jaxpr(functools.partial(sac_lib.update, sac))(*_update_args(sac, data)).jaxpr, [])


def dot_flops(dots) -> int:
    """2·(batch)·M·N·K summed over the products."""
    total = 0
    for lhs, rhs, ((lc, _), (lb, _)) in dots:
        contract = math.prod(lhs[i] for i in lc)
        total += 2 * math.prod(lhs) * math.prod(rhs) // contract // math.prod(lhs[i] for i in lb)
    return total


def xla_update_flops(sac, data) -> float:
    """XLA's FLOP count of one compiled SAC update (no sampling)."""
    cost = jax.jit(functools.partial(sac_lib.update, sac)).lower(*_update_args(sac, data)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost  # older jax: one dict per program
    return float(cost["flops"])


def setup_dots(dots, num_updates: int):
    """The update's dot_generals alone, each on its own operands (so none is merged away)."""
    rng = np.random.default_rng(0)
    operands = [
        (
            jnp.asarray(rng.standard_normal(lhs, dtype=np.float32)),
            jnp.asarray(rng.standard_normal(rhs, dtype=np.float32)),
        )
        for lhs, rhs, _ in dots
    ]
    dims = [d for _, _, d in dots]

    @jax.jit
    def one_update(operands):
        return [jax.lax.dot_general(a, b, d) for (a, b), d in zip(operands, dims)]

    def run(n: int) -> None:
        for _ in range(n * num_updates):
            out = one_update(operands)
        jax.block_until_ready(out)

    return run, num_updates, {"dots_per_update": len(dots), "flops_per_update": dot_flops(dots)}


def setup_square_dot(n: int):
    """One n x n x n float32 matmul per call: what this CPU's matmuls reach at a friendly size."""
    rng = np.random.default_rng(0)
    a, b = (jnp.asarray(rng.standard_normal((n, n), dtype=np.float32)) for _ in range(2))
    dot = jax.jit(jnp.dot)

    def run(calls: int) -> None:
        for _ in range(calls):
            out = dot(a, b)
        jax.block_until_ready(out)

    return run, 1, {"flops_per_update": 2 * n**3}


# --------------------------------------------------------------------------- contenders
# Each setup returns (run, updates_per_call, info): run(n) performs n calls and returns once
# all their work is finished.


def setup_ours(data: dict[str, np.ndarray], num_updates: int | None):
    """num_updates=None: one sample + update per jitted call; else update_many(G) per call."""
    sac = make_bench_sac()
    capacity = len(data["obs"])
    rows = Transition(**{k: jnp.asarray(v) for k, v in data.items()})
    buf = replay.init(jax.tree_util.tree_map(lambda x: x[0], rows), capacity)
    buf = jax.jit(replay.insert)(buf, rows)

    if num_updates is None:

        def step(state, buf, key):
            key, sample_key, update_key = jax.random.split(key, 3)
            state, metrics = sac_lib.update(sac, state, replay.sample(buf, sample_key, BATCH), update_key)
            return state, metrics, key

        per_call = 1
    else:

        def step(state, buf, key):
            key, sub = jax.random.split(key)
            state, metrics = sac_lib.update_many(sac, state, lambda k: replay.sample(buf, k, BATCH), sub, num_updates)
            return state, metrics, key

        per_call = num_updates

    step = jax.jit(step, donate_argnums=0)
    carry = {"state": sac_lib.init(sac, jax.random.PRNGKey(0)), "key": jax.random.PRNGKey(1)}

    def run(n: int) -> None:
        state, key = carry["state"], carry["key"]
        for _ in range(n):
            state, metrics, key = step(state, buf, key)
        jax.block_until_ready((state, metrics))
        carry["state"], carry["key"] = state, key

    return run, per_call, {"buffer_size": int(buf.size)}


def _gym_env():
    import gymnasium as gym
    from gymnasium import spaces

    class DummyRobotEnv(gym.Env):
        """Only the continuum robot's spaces; never stepped during the benchmark."""

        observation_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(OBS_DIM, np.float32), {}

        def step(self, action):
            return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}

    return DummyRobotEnv()


def _fill_sb3_buffer(rb, data: dict[str, np.ndarray]) -> None:
    n = len(data["obs"])
    if rb.buffer_size != n or rb.n_envs != 1:
        raise RuntimeError(f"unexpected SB3 buffer shape {rb.buffer_size}x{rb.n_envs}")
    rb.observations[:] = data["obs"][:, None]
    rb.next_observations[:] = data["next_obs"][:, None]
    rb.actions[:] = data["action"][:, None]
    rb.rewards[:] = data["reward"][:, None]
    rb.dones[:] = data["done"][:, None]
    rb.timeouts[:] = 0.0
    rb.full, rb.pos = True, 0


def _import(module: str):
    try:
        return __import__(module)
    except ImportError as e:  # ModuleNotFoundError, or a broken dependency underneath
        raise Skipped(f"skipped: not installed ({type(e).__name__}: {e})") from None


def _sb3_style_run(model, num_updates: int):
    def run(n: int) -> None:
        for _ in range(n):
            model.train(gradient_steps=num_updates, batch_size=BATCH)
        # sbx: train() ends with .item() on its losses, so its jitted work is done here.

    return run


def setup_sbx(data: dict[str, np.ndarray], num_updates: int):
    sbx = _import("sbx")
    from stable_baselines3.common.logger import Logger

    model = sbx.SAC(
        "MlpPolicy",
        _gym_env(),
        learning_rate=LR,
        buffer_size=len(data["obs"]),
        learning_starts=0,
        batch_size=BATCH,
        tau=0.005,
        gamma=0.99,
        ent_coef="auto",
        policy_kwargs={"net_arch": list(HIDDEN)},
        seed=0,
        verbose=0,
    )
    _fill_sb3_buffer(model.replay_buffer, data)
    model.set_logger(Logger(None, []))
    import importlib.metadata as md

    return _sb3_style_run(model, num_updates), num_updates, {"sbx_version": md.version("sbx-rl")}


_TORCH_DEFAULT_THREADS: list[int] = []  # torch.get_num_threads() before this script touched it


def setup_sb3(data: dict[str, np.ndarray], num_updates: int, threads: int | None = None):
    """threads=None: torch's default intra-op threads (what SB3 users get); else that many."""
    torch = _import("torch")
    sb3 = _import("stable_baselines3")
    from stable_baselines3.common.logger import Logger

    if not _TORCH_DEFAULT_THREADS:
        _TORCH_DEFAULT_THREADS.append(torch.get_num_threads())
    n_threads = _TORCH_DEFAULT_THREADS[0] if threads is None else threads
    torch.set_num_threads(n_threads)
    model = sb3.SAC(
        "MlpPolicy",
        _gym_env(),
        learning_rate=LR,
        buffer_size=len(data["obs"]),
        learning_starts=0,
        batch_size=BATCH,
        tau=0.005,
        gamma=0.99,
        ent_coef="auto",
        policy_kwargs={"net_arch": list(HIDDEN)},
        seed=0,
        verbose=0,
        device="cpu",
    )
    _fill_sb3_buffer(model.replay_buffer, data)
    model.set_logger(Logger(None, []))
    train = _sb3_style_run(model, num_updates)

    def run(n: int) -> None:
        torch.set_num_threads(n_threads)  # the torch setting is per process: re-assert it
        train(n)

    info = {
        "torch_version": torch.__version__,
        "torch_num_threads": n_threads,
        "torch_num_threads_is_default": threads is None,
        "sb3_version": sb3.__version__,
    }
    return run, num_updates, info


# --------------------------------------------------------------------------- timing


def time_call(run: Callable[[int], None], n: int) -> float:
    start = time.perf_counter()
    run(n)
    return time.perf_counter() - start


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--num-updates", type=int, default=20, help="G: updates per call")
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--repeats", type=int, default=7, help="timing samples per contender")
    p.add_argument("--sample-seconds", type=float, default=1.0, help="target length of one sample")
    p.add_argument(
        "--max-seconds",
        type=float,
        default=420.0,
        help="stop starting new timing rounds past this wall time (keeps the run bounded)",
    )
    p.add_argument("--warmup-calls", type=int, default=3, help="untimed calls after the first")
    p.add_argument("--only", nargs="*", choices=["ours", "sbx", "sb3"], default=None)
    p.add_argument(
        "--xla-default-flags",
        action="store_true",
        help="keep XLA's own CPU flags instead of the project's (read before jax starts)",
    )
    p.add_argument("--out", default="sac_updates.json")
    args = p.parse_args(argv)
    G = args.num_updates
    wanted = set(args.only or ["ours", "sbx", "sb3"])

    t_start = time.perf_counter()
    data = random_transitions(args.buffer_size)
    flops = {}
    if "ours" in wanted:
        dots = update_dots(make_bench_sac(), data)
        flops = {
            "xla_flops_per_update": xla_update_flops(make_bench_sac(), data),
            "dot_flops_per_update": dot_flops(dots),
            "dots_per_update": len(dots),
        }
        print(
            f"[flops] one update: {flops['xla_flops_per_update'] / 1e6:.1f} MFLOP (XLA cost analysis), "
            f"{flops['dot_flops_per_update'] / 1e6:.1f} MFLOP in its {len(dots)} dot_generals",
            flush=True,
        )
    dots_name, square_name = "jnp.dot, one update's shapes", f"jnp.dot {SQUARE}x{SQUARE}x{SQUARE}"
    contenders = [
        ("ours", f"ours update_many G={G}", lambda: setup_ours(data, G)),
        ("ours", "ours update x1 per call", lambda: setup_ours(data, None)),
        ("ours", dots_name, lambda: setup_dots(dots, G)),
        ("ours", square_name, lambda: setup_square_dot(SQUARE)),
        ("sbx", f"sbx SAC train(G={G})", lambda: setup_sbx(data, G)),
        ("sb3", f"SB3 SAC train(G={G}), torch CPU", lambda: setup_sb3(data, G)),
        ("sb3", f"SB3 SAC train(G={G}), torch 1 thread", lambda: setup_sb3(data, G, threads=1)),
    ]
    results: dict[str, dict] = {}
    live: list[tuple[str, Callable[[int], None], int]] = []
    for group, name, setup in contenders:
        if group not in wanted:
            continue
        res = results[name] = {"status": "ok"}
        try:
            t0 = time.perf_counter()
            run, per_call, info = setup()
            res["setup_s"] = time.perf_counter() - t0
            res["first_call_s"] = time_call(run, 1)  # JAX: trace + compile + 1 execution
            run(args.warmup_calls)
            per_call_s = min(time_call(run, 1) for _ in range(3))
            n_calls = max(1, math.ceil(args.sample_seconds / per_call_s))
            res.update(info, updates_per_call=per_call, calls_per_sample=n_calls)
            live.append((name, run, n_calls))
            print(f"[setup] {name}: first call {res['first_call_s']:.2f} s, {n_calls} calls/sample", flush=True)
        except Skipped as e:
            res["status"] = str(e)
            print(f"[setup] {name}: {e}", flush=True)
        except Exception as e:  # noqa: BLE001 - report, never a fake number
            res["status"] = f"failed: {type(e).__name__}: {e}"
            print(f"[setup] {name}: {res['status']}", flush=True)

    samples: dict[str, list[float]] = {name: [] for name, _, _ in live}
    for r in range(args.repeats):
        if r > 0 and time.perf_counter() - t_start > args.max_seconds:
            print(f"[time] stopping after {r} rounds: past --max-seconds {args.max_seconds}")
            break
        for name, run, n_calls in live:
            dt = time_call(run, n_calls)
            samples[name].append(n_calls * results[name]["updates_per_call"] / dt)
        print(f"[time] round {r + 1}/{args.repeats} done", flush=True)
    for name, s in samples.items():
        results[name].update(updates_per_s=statistics.median(s), samples_updates_per_s=s)

    ours_name, sb3_name = f"ours update_many G={G}", f"SB3 SAC train(G={G}), torch CPU"

    def ratio(name: str, base: str):
        a, b = results[name].get("updates_per_s"), results.get(base, {}).get("updates_per_s")
        return a / b if a and b else None

    for name in results:
        results[name]["ratio_vs_sb3"] = ratio(name, sb3_name)
        results[name]["ratio_vs_ours"] = ratio(name, ours_name)
        if name.startswith(("ours", "jnp.dot")) and results[name].get("updates_per_s"):
            per_update = results[name].get("flops_per_update", flops["dot_flops_per_update"])
            results[name]["gflop_per_s"] = results[name]["updates_per_s"] * per_update / 1e9

    def gflop_ratio(name: str, base: str):
        a, b = results[name].get("gflop_per_s"), results.get(base, {}).get("gflop_per_s")
        return a / b if a and b else None

    for name in results:
        if "gflop_per_s" in results[name]:
            results[name]["of_dot_roofline"] = gflop_ratio(name, dots_name)
            results[name]["of_square_dot"] = gflop_ratio(name, square_name)

    fmt = lambda x, f: "n/a" if x is None else format(x, f)  # noqa: E731
    print()
    rounds = min((len(s) for s in samples.values()), default=0)
    print(
        f"SAC updates/s: batch {BATCH}, {len(HIDDEN)}x{HIDDEN[0]} ReLU, obs {OBS_DIM}, "
        f"act {ACTION_DIM}, buffer {args.buffer_size}, median of {rounds} interleaved rounds"
    )
    header = f"{'contender':<34} {'updates/s':>10} {'min..max':>17} {'vs SB3':>7} {'vs ours':>8} {'1st call s':>10}"
    print(header)
    print("-" * len(header))
    for name, res in results.items():
        if res["status"] != "ok":
            print(f"{name:<34} {res['status']}")
            continue
        s = res["samples_updates_per_s"]
        print(
            f"{name:<34} {res['updates_per_s']:>10.0f} {f'{min(s):.0f}..{max(s):.0f}':>17} "
            f"{fmt(res['ratio_vs_sb3'], '.2f'):>7} {fmt(res['ratio_vs_ours'], '.2f'):>8} "
            f"{res['first_call_s']:>10.2f}"
        )
    if flops:
        print(
            f"\nroofline: matmul GFLOP/s ({flops['dot_flops_per_update'] / 1e6:.1f} MFLOP per update x updates/s; "
            f"the square dot: 2 n^3 per call), as a share of the update's dots alone and of the square dot"
        )
        for name, res in results.items():
            if "gflop_per_s" in res:
                print(
                    f"{name:<34} {res['gflop_per_s']:>7.1f} GFLOP/s  {fmt(res['of_dot_roofline'], '.0%'):>5} of "
                    f"the update's dots  {fmt(res['of_square_dot'], '.0%'):>5} of the square dot"
                )
    sb3_res = results.get(sb3_name, {})
    if "torch_num_threads" in sb3_res:
        print(
            f"SB3 row: torch.get_num_threads() = {sb3_res['torch_num_threads']} (torch's default, "
            "not set); ratios 'vs SB3' are against that row"
        )

    out = {
        "config": {
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "batch_size": BATCH,
            "hidden": list(HIDDEN),
            "activation": "relu",
            "lr": LR,
            "num_updates_per_call": G,
            "buffer_size": args.buffer_size,
            "repeats": args.repeats,
            "rounds_done": rounds,
            "sample_seconds": args.sample_seconds,
            **flops,
        },
        "machine": {
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "cpu_count": os.cpu_count(),
            "jax": jax.__version__,
            "jax_backend": jax.default_backend(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "persistent_compile_cache": jax.config.jax_compilation_cache_dir,
        },
        "results": results,
    }
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
