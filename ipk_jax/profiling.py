"""Where a compiled program's device time goes: a `jax.profiler` trace's kernels, each summed
under the part of the learner it belongs to. The parts are the code's named scopes
(`jax.named_scope`: act, env, observe, tuples, model, ...), read from the `op_name` metadata of
each kernel's HLO instruction in the compiled program's text (`parts_by_op`). Used by
experiments/paper.py --profile-epoch and benchmarks/paper_profile.py."""

from __future__ import annotations

import collections
import os
import pathlib
import re

import jax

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


def program_text(fn) -> str:
    """The optimised HLO text of a compiled function (or of an `ipk_jax.exported.Compiled`)."""
    return getattr(fn, "compiled", fn).as_text()


def program_parts(programs) -> dict[str, str]:
    """`parts_by_op` of every compiled epoch and evaluation of `ipk_jax.family` programs."""
    parts = {}
    for p in programs:
        for fn in (p.epoch, p.evaluate):
            if fn is not None:
                parts.update(parts_by_op(program_text(fn)))
    return parts


def traced(fn, trace_dir: pathlib.Path, parts: dict[str, str], steps: int):
    """`fn()` run under the profiler, its result ready; returns (result, `summary` of its kernels).
    A trace that cannot be read gives {"error": ...}, not an exception: `fn`'s result (which may
    have consumed donated arguments) is never lost to the profile."""
    import time

    jax.profiler.start_trace(str(trace_dir))
    t0 = time.perf_counter()
    try:
        out = jax.block_until_ready(fn())
        wall = time.perf_counter() - t0
    finally:
        jax.profiler.stop_trace()
    try:
        return out, summary(kernel_events(trace_dir), parts, wall, steps)
    except Exception as err:  # noqa: BLE001  (a profile is a diagnostic; the run goes on)
        return out, {"error": repr(err), "wall_s": wall}
