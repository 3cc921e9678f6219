"""Env steps per second of a full IPK-MBPO training epoch (G SAC updates per step, model training
and rollouts included), for one configuration and for vmapped sweeps of many, on the default
JAX device. Prints each sweep's cost over one run; the ratios are measured in the same process.

  python benchmarks/train_sps.py [--sweep 16 64] [--steps 500] [--updates 20] [--chunk 0] [--out train_sps.json]
                                 [--profile DIR]

The sweeps are laid out as `python -m ipk_jax.sweep` lays them out (`ipk_jax.family.build`): one
vmap of every configuration, whose training step runs in equal chunks where the CPU's MJX batch
would leave jaxlib's inline Cholesky (`family.ChunkedSteps`). `--layouts steps chunks` measures
each sweep that way and also as the engine laid it out before (`--layouts chunks`: a `lax.map` of
whole epochs over vmapped chunks of at most that many configurations, `family.Layout.of`), in the
same run. Every row is written to --out as soon as it is measured. The timed epoch is the second one: the first includes
the basic controller's exploration (--explore steps, no updates) and is excluded with the compile.

With --profile DIR each row runs one more epoch, traced (`jax.profiler`, a trace per row under
DIR), and gets the device's busy fraction (the union of its ops' spans over that epoch's wall
time) and its top ops by total time, printed too: what a sweep spends its time on, and how much
of the epoch the device sits idle waiting on the host.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import platform
import time

from ipk_jax import compile_cache

compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ipk_jax.agents.base import Knobs  # noqa: E402
from ipk_jax.agents.ensemble import EnsembleConfig  # noqa: E402
from ipk_jax.agents.ipk.equations import ZetaParams  # noqa: E402
from ipk_jax.agents.mbpo.agent import MBPOConfig  # noqa: E402
from ipk_jax.agents.registry import make_algo  # noqa: E402
from ipk_jax.agents.sac.agent import SACAlgoConfig  # noqa: E402
from ipk_jax.commands import SimCommand  # noqa: E402
from ipk_jax.envs import ContinuumEnv  # noqa: E402
from ipk_jax.family import ChunkedSteps, Layout, block_limit, laid_out  # noqa: E402
from ipk_jax.loops.sim import TrainConfig, Trainer  # noqa: E402
from ipk_jax.rundir import read_prior  # noqa: E402

# the simulator's calibrated prior, as the comparisons use it
TABLE = read_prior(pathlib.Path(__file__).parents[1] / "experiments" / "results" / "prior.json")


def make_trainer(args) -> Trainer:
    """IPK-MBPO through the one factory, as `train sim` builds it, at the benchmark's sizes."""
    cmd = SimCommand(
        algo="ipk",
        sac_algo=SACAlgoConfig(
            replay_capacity=100_000,
            initial_exploration=args.explore,
            learning_starts=args.explore,
            updates_per_step=args.updates,
        ),
        ensemble=EnsembleConfig(max_epochs=args.model_epochs),
        mbpo=MBPOConfig(model_train_freq=args.model_freq, rollout_batch=args.rollout_batch),
        train=TrainConfig(steps_per_epoch=args.steps, num_envs=1, eval_episodes=0),
    )
    env = ContinuumEnv(cmd.env)
    return Trainer(env, make_algo(cmd, env.obs_size, env.action_size, TABLE), cmd.train)


def time_epochs(init, epoch, args_init, trace_dir: pathlib.Path | None = None, updates_per_step: int = 1) -> dict:
    t0 = time.perf_counter()
    state = init(*args_init)
    state, m = epoch(state)  # compile + exploration epoch
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, m = epoch(state)
    jax.block_until_ready(m)
    row = {
        "first_epoch_s": first,
        "timed_epoch_s": time.perf_counter() - t0,
        "updates_in_timed_epoch": float(np.mean(np.asarray(m["update_steps"]))),
    }
    if trace_dir is not None:  # one more epoch, traced (the profiler's overhead stays out of the timing)
        jax.profiler.start_trace(trace_dir)
        t0 = time.perf_counter()
        jax.block_until_ready(epoch(state))
        traced = time.perf_counter() - t0
        jax.profiler.stop_trace()
        row.update(traced_epoch_s=traced, **trace_summary(trace_dir, traced))
        # every kernel of the epoch (env steps and model training too) per SAC update of a configuration
        row["kernels_per_update"] = row["kernels"] / max(row["updates_in_timed_epoch"] * updates_per_step, 1.0)
    return row


def trace_summary(trace_dir: pathlib.Path, wall_s: float, top: int = 12) -> dict:
    """The device's busy fraction and top ops (total seconds, calls) from the profile in
    `trace_dir` (its .xplane.pb, read by `jax.profiler.ProfileData`, which parses a trace of
    millions of kernels in seconds): the kernels on the lines of the planes named after an
    accelerator (/device:GPU:0, ...: its "Stream" lines, else all but "XLA Modules", which spans
    whole programs). A CPU profile has no such planes: its top spans are the host's and there is
    no busy fraction."""
    path = max(trace_dir.rglob("*.xplane.pb"), key=os.path.getmtime)
    profile = jax.profiler.ProfileData.from_file(str(path))  # held: its planes are views into it
    planes = list(profile.planes)
    device = [pl for pl in planes if pl.name.startswith("/device:") and "CPU" not in pl.name]
    lines = [ln for pl in (device or planes) for ln in pl.lines]
    if device:
        lines = [ln for ln in lines if ln.name.startswith("Stream")] or [ln for ln in lines if ln.name != "XLA Modules"]
    totals, calls, spans = collections.Counter(), collections.Counter(), []
    for ln in lines:
        for e in ln.events:
            totals[e.name] += e.duration_ns * 1e-9
            calls[e.name] += 1
            spans.append((e.start_ns, e.start_ns + e.duration_ns))
    busy, end = 0.0, -1.0  # union of the spans, in ns
    for start, stop in sorted(spans):
        busy += max(0.0, stop - max(start, end))
        end = max(end, stop)
    return {
        "trace": str(path),
        "device_busy_fraction": busy * 1e-9 / wall_s if device else None,
        "kernels": sum(calls.values()),
        "top_ops": [{"op": n, "seconds": s, "calls": calls[n]} for n, s in totals.most_common(top)],
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweep", type=int, nargs="*", default=[16], help="configurations of each vmapped sweep")
    p.add_argument("--steps", type=int, default=500, help="env steps per epoch")
    p.add_argument("--explore", type=int, default=250, help="basic-controller exploration steps")
    p.add_argument("--updates", type=int, default=20, help="G: SAC updates per env step")
    p.add_argument("--rollout-batch", type=int, default=2000)
    p.add_argument("--model-epochs", type=int, default=20)
    p.add_argument("--model-freq", type=int, default=250, help="env steps between model trainings")
    p.add_argument(
        "--chunk",
        type=int,
        default=0,
        help="configurations per vmapped chunk (0: all on a GPU, the inline-Cholesky limit on the CPU)",
    )
    p.add_argument(
        "--layouts",
        nargs="+",
        default=["steps"],
        choices=["steps", "chunks"],
        help="steps: the engine's (one vmap, the training step chunked on the CPU); chunks: whole epochs over chunks",
    )
    p.add_argument("--out", default="train_sps.json")
    p.add_argument(
        "--profile",
        type=pathlib.Path,
        default=None,
        help="trace each row's timed epoch into this folder and summarise its top ops",
    )
    args = p.parse_args()
    if args.model_freq < 1 or args.steps % args.model_freq:  # else the timed epoch may train no model
        p.error(f"--model-freq must be a divisor of --steps ({args.steps}), got {args.model_freq}")
    if any(n < 1 for n in args.sweep) or args.chunk < 0:
        p.error(f"--sweep sizes must be >= 1 and --chunk >= 0, got {args.sweep} and {args.chunk}")

    trainer = make_trainer(args)
    devices = jax.local_devices()
    device = devices[0].device_kind
    meta = {
        "device": device,
        "devices": len(devices),
        "platform": platform.platform(),
        "jax": jax.__version__,
        "args": vars(args),
    }
    rows = []

    def record(row):
        row["env_steps_per_s"] = row["configs"] * args.steps / row["timed_epoch_s"]
        if rows:
            row["cost_vs_one"] = row["timed_epoch_s"] / rows[0]["timed_epoch_s"]
        rows.append(row)
        print(
            f"{row['configs']} configuration(s): epoch {row['timed_epoch_s']:.2f} s, first epoch (compile) "
            f"{row['first_epoch_s']:.1f} s" + (f", {row['cost_vs_one']:.2f}x one run" if len(rows) > 1 else ""),
            flush=True,
        )
        if "top_ops" in row:
            busy = row["device_busy_fraction"]
            print(f"  device busy {busy:.0%} of the epoch" if busy is not None else "  (no device lanes in the trace)")
            for op in row["top_ops"]:
                print(f"  {op['seconds']:8.3f} s {op['calls']:8d} calls  {op['op'][:100]}")
        with open(args.out, "w") as f:  # every row as soon as it is measured
            json.dump({"meta": meta, "rows": rows}, f, indent=2, default=str)

    base = ZetaParams.from_config(trainer.algo.config.zeta, trainer.algo.config.kl_mode)
    trace = (lambda name: args.profile / name) if args.profile else (lambda name: None)
    record(
        dict(
            time_epochs(jax.jit(trainer.init), jax.jit(trainer.epoch), (jax.random.key(0),), trace("x1"), args.updates),
            configs=1,
        )
    )
    limit = block_limit(trainer.env, trainer.config.num_envs, args.chunk, devices)
    for n in args.sweep:
        for how in args.layouts:
            swept = trainer
            if how == "chunks":  # whole epochs as a lax.map over vmapped chunks
                layout = Layout.of(n, len(devices), limit)
            else:  # one vmap; the CPU's training step in chunks where its MJX batch needs them
                layout = Layout.of(n, len(devices), n)
                if -(-n // len(devices)) > limit:
                    swept = Trainer(ChunkedSteps(trainer.env, limit), trainer.algo, trainer.config)
            init, epoch, _, sharding = laid_out(swept, layout, devices)
            keys = jax.random.split(jax.random.key(1), layout.rows)
            params = Knobs(
                zeta=jax.tree.map(lambda x: jnp.full((layout.rows,), x), base).replace(
                    d0=jnp.linspace(-3.0, -1.0, layout.rows)
                )
            )
            steps = ""
            if swept is not trainer:  # ChunkedSteps' equal chunks
                chunks = -(-layout.width // limit)
                steps = f", its training step in {chunks} chunks of {-(-layout.width // chunks)}"
            print(
                f"sweep of {n}: {layout.chunks} chunk(s) of {layout.width} ({layout.rows - n} padding){steps}",
                flush=True,
            )
            args_init = jax.device_put(layout.grid((keys, params)), sharding)
            record(
                dict(
                    time_epochs(init, epoch, args_init, trace(f"x{n}{how}"), args.updates),
                    configs=n,
                    layout=how,
                    chunks=layout.chunks,
                    width=layout.width,
                    step_chunk=getattr(swept.env, "chunk", None),
                )
            )

    print(
        f"\ndevice: {device} x{len(devices)}   epoch: {args.steps} env steps, G={args.updates}, "
        f"model training every {args.model_freq} steps"
    )
    print(
        f"{'configs':>8s} {'epoch s':>9s} {'env steps/s (all configs)':>26s} {'vs one run':>11s} "
        f"{'first epoch s (compile)':>24s}"
    )
    for r in rows:
        print(
            f"{r['configs']:8d} {r['timed_epoch_s']:9.2f} {r['env_steps_per_s']:26.1f} "
            f"{r.get('cost_vs_one', 1.0):10.2f}x {r['first_epoch_s']:24.1f}"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
