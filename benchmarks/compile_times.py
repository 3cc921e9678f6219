"""Wall time of the default `python -m ipk_jax.train sim` run and the compile seconds of every
program it builds: first with an empty persistent compilation cache, then again with the cache
the first run filled. Each run is a fresh process, so nothing is shared but the cache.

  python benchmarks/compile_times.py [--epochs 10] [--runs 2] [--out compile_times.json] [-- FLAG ...]

Flags after `--` go to `train sim` as they are (e.g. `-- --sac-algo.updates-per-step 1`). A
program's seconds are XLA's backend compile as JAX reports it (`jax.monitoring`'s
backend_compile_duration, per jitted function name); with the cache warm they are the time to
load the program from it. `cache_hits` counts the programs loaded rather than compiled.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time


def child(epochs: int, run_dir: str, events_out: str, flags: list[str]) -> None:
    """One default run in this process, recording every compile."""
    import jax

    events, hits = [], []

    def on_duration(event, seconds, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append({"program": kw.get("fun_name", "?"), "seconds": seconds})

    def on_event(event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            hits.append(1)

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)
    from ipk_jax.train import main

    t0 = time.perf_counter()
    main(["sim", "--train.epochs", str(epochs), "--run.dir", run_dir, "--run.no-progress", *flags])
    wall = time.perf_counter() - t0
    with open(events_out, "w") as f:
        json.dump(
            {"in_process_s": wall, "compiles": events, "cache_hits": len(hits), "device": jax.devices()[0].device_kind},
            f,
        )


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--epochs", type=int, default=10, help="train.epochs of each run (the default run: 10)")
    p.add_argument("--runs", type=int, default=2, help="runs one after another on the same cache (1st: cold)")
    p.add_argument("--cache", default=None, help="compile cache to start from (default: a fresh empty one)")
    p.add_argument("--out", default="compile_times.json")
    p.add_argument("--child", nargs=2, metavar=("RUN_DIR", "EVENTS"), help=argparse.SUPPRESS)
    args, flags = p.parse_known_args()
    flags = [f for f in flags if f != "--"]
    if args.child:
        return child(args.epochs, *args.child, flags)
    if args.epochs < 1 or args.runs < 1:
        p.error(f"--epochs and --runs must be >= 1, got {args.epochs} and {args.runs}")

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or os.path.join(tmp, "cache")
        for i in range(args.runs):
            run_dir, events = os.path.join(tmp, f"run{i}"), os.path.join(tmp, f"events{i}.json")
            env = {**os.environ, "IPK_JAX_CACHE": cache}
            t0 = time.perf_counter()
            subprocess.run(
                [sys.executable, __file__, "--epochs", str(args.epochs), "--child", run_dir, events, *flags],
                env=env,
                check=True,
                stdout=subprocess.DEVNULL,
            )
            wall = time.perf_counter() - t0
            row = json.loads(pathlib.Path(events).read_text())
            row.update(
                run=i + 1,
                cache="cold" if i == 0 and args.cache is None else "warm",
                wall_s=wall,
                compile_s=sum(e["seconds"] for e in row["compiles"]),
                programs=len(row["compiles"]),
            )
            rows.append(row)
            meta = {"device": rows[0]["device"], "epochs": args.epochs, "flags": flags, "cpu_count": os.cpu_count()}
            with open(args.out, "w") as f:  # every run as soon as it is measured
                json.dump({"meta": meta, "rows": rows}, f, indent=2)
            print(
                f"run {i + 1} ({row['cache']} cache): {wall:.1f} s wall, {row['programs']} programs, "
                f"{row['compile_s']:.1f} s compiling or loading them, {row['cache_hits']} from the cache",
                flush=True,
            )
            for e in sorted(row["compiles"], key=lambda e: -e["seconds"]):
                if e["seconds"] >= 0.5:
                    print(f"    {e['seconds']:7.1f} s  {e['program']}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
