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
import collections
import json
import os
import pathlib
import re
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

SCOPES = (
    "act",
    "env",
    "observe",
    "tuples",
    "model",
    "model_train",
    "model_rollout",
    "model_error",
    "sac",
    "sample",
    "critic",
    "actor",
    "prior_kl",
    "evaluate",
)
INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?op_name=\"([^\"]*)\"")


def part_of(op_name: str) -> str:
    """The chain of named scopes in an op_name ("observe/sac/critic"); "other" where there is none."""
    chain = [t for t in op_name.split("/") if t in SCOPES]
    return "/".join(dict.fromkeys(chain)) or "other"


def parts_by_op(hlo_text: str) -> dict[str, str]:
    """Instruction name (dots as underscores, as kernels are named) -> its part."""
    out = {}
    for line in hlo_text.splitlines():
        m = INSTRUCTION.match(line)
        if m:
            out[m.group(1).replace(".", "_")] = part_of(m.group(2))
    return out


def kernel_events(trace_dir: pathlib.Path):
    """(name, hlo_op, hlo_module, start_ns, duration_ns) of every kernel on the device's streams."""
    import jax

    path = max(trace_dir.rglob("*.xplane.pb"), key=os.path.getmtime)
    profile = jax.profiler.ProfileData.from_file(str(path))
    device = [pl for pl in profile.planes if pl.name.startswith("/device:") and "CPU" not in pl.name]
    if not device:  # a CPU profile: XLA's thunks on the host threads
        lines = [ln for pl in profile.planes if pl.name == "/host:CPU" for ln in pl.lines if ln.name != "python"]
    else:
        lines = [ln for pl in device for ln in pl.lines]
        lines = [ln for ln in lines if ln.name.startswith("Stream")] or [ln for ln in lines if ln.name != "XLA Modules"]
    for ln in lines:
        for e in ln.events:
            stats = dict(e.stats)
            if not device and "hlo_op" not in stats:
                continue
            yield e.name, stats.get("hlo_op", e.name), stats.get("hlo_module", ""), e.start_ns, e.duration_ns


def summary(events, parts: dict[str, str], wall_s: float, steps: int, top: int = 20) -> dict:
    seconds, kernels, by_op, spans = collections.Counter(), collections.Counter(), collections.Counter(), []
    op_part = {}
    for name, op, module, start, duration in events:
        key = str(op).replace(".", "_")
        part = parts.get(key) or parts.get(str(name).replace(".", "_")) or "unmapped"
        seconds[part] += duration * 1e-9
        kernels[part] += 1
        by_op[key] += duration * 1e-9
        op_part[key] = part
        spans.append((start, start + duration))
    busy, end = 0.0, -1.0
    for start, stop in sorted(spans):
        busy += max(0.0, stop - max(start, end))
        end = max(end, stop)
    total = sum(seconds.values())
    return {
        "wall_s": wall_s,
        "kernel_s": total,
        "busy_s": busy * 1e-9,
        "device_busy_fraction": busy * 1e-9 / wall_s,
        "kernels": sum(kernels.values()),
        "kernels_per_env_step": sum(kernels.values()) / steps,
        "by_part": {
            p: {
                "seconds": s,
                "share": s / max(total, 1e-12),
                "kernels": kernels[p],
                "kernels_per_env_step": kernels[p] / steps,
            }
            for p, s in seconds.most_common()
        },
        "top_kernels": [{"op": op, "part": op_part[op], "seconds": s} for op, s in by_op.most_common(top)],
    }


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
    parts = {}
    for q in programs:
        for fn in (q.epoch, q.evaluate):
            if fn is not None:
                parts.update(parts_by_op(fn.as_text()))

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
        jax.profiler.start_trace(str(trace / name))
        wall = fn(args.timed_epochs)
        jax.profiler.stop_trace()
        t0 = time.perf_counter()
        record["traced"][name] = summary(kernel_events(trace / name), parts, wall, piece.steps)
        record["traced"][name]["parse_s"] = time.perf_counter() - t0
        write()
        print(name, json.dumps(record["traced"][name]["by_part"], indent=1), flush=True)
    return record


if __name__ == "__main__":
    main()
