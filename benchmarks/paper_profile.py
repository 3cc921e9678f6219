"""Where an epoch of the paper's comparison goes on the device: the program experiments/paper.py
runs, compiled as it compiles it, timed epoch by epoch, then one epoch and its evaluation traced
(`jax.profiler`) and every kernel's time summed by the part of the learner it belongs to.

  python benchmarks/paper_profile.py [--out F.json] [--timed-epochs 2] [--trace DIR | --no-trace]
                                     [experiments/paper.py's options: --seeds --modes --variants
                                      --steps --set ...]

The parts are the named scopes of the code (`jax.named_scope`: act, env, observe, tuples, model,
model_train, model_rollout, sac, sample, critic, actor, prior_kl, evaluate); a kernel's part is
read from the `op_name` metadata of its HLO instruction in the compiled program's text. Writes F
(default paper_profile.json) after every step, so a run cut short keeps what it measured: the
start-up, each epoch's and evaluation's seconds, the device's busy fraction over the traced
epoch, kernels per env step, seconds and kernels by part, the top kernels with their parts, and
the device's peak memory.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("paper_profile.json"))
    p.add_argument("--timed-epochs", type=int, default=2, help="epochs timed before the traced one")
    p.add_argument(
        "--trace", type=pathlib.Path, default=None, help="where the trace goes (default: a temporary folder)"
    )
    p.add_argument("--no-trace", action="store_true")
    args, rest = p.parse_known_args(argv)

    import jax
    import paper

    from ipk_jax import compile_cache, family
    from ipk_jax.envs import ContinuumEnv, EnvConfig
    from ipk_jax.envs.continuum import ACTION_SIZE
    from ipk_jax.profiling import program_parts, traced
    from ipk_jax.records import atomic_write_text
    from ipk_jax.rundir import read_prior

    t_start = time.perf_counter()
    piece = paper.parse(rest)
    compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))
    members = paper.members_of(piece, ACTION_SIZE)
    programs = paper.built_programs(members, ContinuumEnv(EnvConfig()), read_prior(piece.prior))
    record = {
        "device": jax.devices()[0].device_kind,
        "commit": paper.commit(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "members": len(members),
        "programs": {q.name: len(q.members) for q in programs},
        "steps_per_epoch": piece.steps,
        "argv": list(sys.argv[1:] if argv is None else argv),
    }

    def write():
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps(record, indent=2) + "\n")

    record["startup"] = family.compile_all(programs)
    record["startup_s"] = time.perf_counter() - t_start
    write()
    print(f"compiled in {record['startup_s']:.0f} s", flush=True)
    parts = program_parts(programs)

    states = {q.name: q.start() for q in programs}
    record["epochs"] = []

    def train(index: int) -> float:
        t0 = time.perf_counter()
        for q in programs:
            states[q.name], metrics = q.epoch(states[q.name])
            jax.block_until_ready(metrics)
        return time.perf_counter() - t0

    def evaluate(index: int) -> float:
        t0 = time.perf_counter()
        for q in programs:
            if q.evaluate is not None:
                jax.block_until_ready(q.evaluate(states[q.name], q.placed(q.eval_keys(index))))
        return time.perf_counter() - t0

    for e in range(args.timed_epochs):
        record["epochs"].append({"epoch": e + 1, "epoch_s": train(e), "evaluate_s": evaluate(e)})
        print(record["epochs"][-1], flush=True)
        write()
    stats = jax.devices()[0].memory_stats() or {}
    record["peak_bytes_in_use"] = stats.get("peak_bytes_in_use")
    write()
    if args.no_trace:
        return record
    trace = args.trace or pathlib.Path(tempfile.mkdtemp(prefix="paper_profile_"))
    record["traced"] = {}
    for name, fn in (("epoch", train), ("evaluate", evaluate)):  # one trace each: their modules share a name
        t0 = time.perf_counter()
        _, record["traced"][name] = traced(lambda: fn(args.timed_epochs), trace / name, parts, piece.steps)
        record["traced"][name]["parse_s"] = time.perf_counter() - t0 - record["traced"][name]["wall_s"]
        write()
        print(name, json.dumps(record["traced"][name]["by_part"], indent=1), flush=True)
    return record


if __name__ == "__main__":
    main()
