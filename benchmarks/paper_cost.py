"""What an epoch of the paper's comparison computes as one program, against the sum of each
variant's own program at the same seeds, and what its epoch costs on this CPU, before and after
the one program computed only what each run uses (`ipk_jax.agents.slices`).

  python benchmarks/paper_cost.py --before DIR [--out benchmarks/results/paper_cost_cpu.json]
                                  [--parts cost epoch] [--epochs 3]

DIR holds the base commit's code (`git archive ff6bfa0 ipk_jax experiments benchmarks assets
pyproject.toml | tar -x -C DIR`, as benchmarks/gpu_all.sh's bench part makes its .before/); each
measurement runs in a process of its own with that code or this checkout's on its path.

cost: the whole comparison (every variant, seeds 0-4, both modes, 1000 steps an epoch, 4
evaluation episodes: experiments/paper.py's defaults), its epoch and evaluation traced and lowered,
not compiled (lowering is what is cheap on this CPU: compiling the comparison takes minutes). Two
counts of each: XLA's cost analysis of the lowered module (`Lowered.cost_analysis()`: flops and bytes
accessed of the HLO before XLA's optimisation passes, so bytes count every op's operands, unfused),
which counts each loop's body once whatever its trip count (an epoch's 1000 steps count as one, the
G updates of a step's scan as one); and the floating-point work with every static loop counted by
its trip count (`loop_flops`, read from the jaxpr: a dot_general 2·M·N·K a batch element, an
elementwise op one an element; a while_loop whose count is data, the model's early stopping and the
MJX solver, counted once, as XLA counts it). The one program (the base commit's and this
checkout's) against each variant's own program (`ipk_jax.family.build` of that variant's members
alone, which holds only that variant's parts: the same in both codes).

epoch: a reduced comparison (every variant, seed 0, one mode, 50-step epochs, a smaller SAC batch
and rollout batch, see REDUCED and SIZES) compiled and run: the seconds of each epoch after the first (the first holds
the compile and the exploration), the evaluation included, with the base commit's code and this
checkout's, one after the other in this run.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
REDUCED = [
    "--seeds",
    "0",
    "--modes",
    "tracking",
    "--steps",
    "50",
    "--eval-episodes",
    "1",
    "--set",
    "sac_algo.initial_exploration=50",
    "sac_algo.learning_starts=50",
    "mbpo.model_train_freq=50",
    "mbpo.rollout_batch=400",
    "sac_algo.replay_capacity=1000",
]
SIZES = {"sac.batch_size": 64}
"""Set on every run of the reduced comparison after its variant's settings (the matched variants
read IPK-MBPO's batch from its defaults in the base commit, ignoring --set): a smaller SAC batch
for this CPU, every variant's alike."""
ELEMENTWISE = {
    "add", "sub", "mul", "div", "max", "min", "neg", "abs", "sign", "pow", "integer_pow", "sqrt", "rsqrt",
    "exp", "exp2", "log", "log1p", "tanh", "logistic", "erf", "erf_inv", "sin", "cos", "atan2", "square",
    "reduce_sum", "reduce_max", "reduce_min", "cumsum", "select_n", "clamp", "expm1", "rem", "floor", "ceil",
    "round", "nextafter", "lgamma", "digamma",
}  # fmt: skip


def loop_flops(jaxpr, cond_share: float) -> float:
    """Floating-point work of a (closed) jaxpr with every scan counted by its length: dot_general at
    2·M·N·K per batch element, the elementwise ops above one an element of their output (reductions
    of their input); a while_loop's body and cond once. A cond left in a family program has a
    predicate shared by its runs, the step count's (under vmap a run's own predicate becomes a
    select, counted whole): the model's training every model_train_freq steps, the accuracy estimate
    once; its costlier branch counts `cond_share` of the times, the other the rest."""
    import numpy as np
    from jax.extend import core

    def size(aval) -> float:
        return float(np.prod(aval.shape)) if hasattr(aval, "shape") else 1.0

    def walk(jx) -> float:
        total = 0.0
        for eqn in jx.eqns:
            name = eqn.primitive.name
            if name == "dot_general":
                (contract, _), _ = eqn.params["dimension_numbers"]
                k = np.prod([eqn.invars[0].aval.shape[d] for d in contract]) if contract else 1
                total += 2.0 * size(eqn.outvars[0].aval) * float(k)
            elif name in ELEMENTWISE:
                avals = [v.aval for v in (eqn.invars if name.startswith(("reduce", "cum")) else eqn.outvars)]
                total += max(size(a) for a in avals)
            elif name == "scan":
                total += eqn.params["length"] * walk(eqn.params["jaxpr"].jaxpr)
            elif name == "cond":
                costs = sorted(walk(b.jaxpr) for b in eqn.params["branches"])
                total += cond_share * costs[-1] + (1.0 - cond_share) * costs[0]
            else:  # jit, while, custom_jvp/vjp, remat, ...: every sub-jaxpr once
                for value in eqn.params.values():
                    for sub in value if isinstance(value, (tuple, list)) else (value,):
                        if isinstance(sub, core.ClosedJaxpr):
                            total += walk(sub.jaxpr)
                        elif isinstance(sub, core.Jaxpr):
                            total += walk(sub)
        return total

    return walk(jaxpr.jaxpr if hasattr(jaxpr, "jaxpr") else jaxpr)


def shapes(program):
    """The program's initial state as shapes (placed as it runs) and its evaluation keys."""
    import jax

    start = program.placed((program.keys, program.knobs))
    state = jax.tree.map(
        lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=program.sharding),
        jax.eval_shape(program.init, *start),
    )
    return state, program.placed(program.eval_keys(0))


def program_cost(program) -> dict:
    """XLA's cost analysis of the lowered epoch and evaluation, and their `loop_flops`."""
    state, keys = shapes(program)
    cond_share = 1.0 / program.trainer.algo.mbpo.model_train_freq
    out = {"members": len(program.members), "rows": program.layout.rows}
    for name, fn, args in (("epoch", program.epoch, (state,)), ("evaluate", program.evaluate, (state, keys))):
        t0 = time.perf_counter()
        traced = fn.trace(*args)
        cost = traced.lower().cost_analysis()
        out[name] = {
            "xla_flops": float(cost["flops"]),
            "xla_bytes": float(cost["bytes accessed"]),
            "loop_flops": loop_flops(traced.jaxpr, cond_share),
            "lower_s": time.perf_counter() - t0,
        }
        print(f"  {program.name} {name}: {out[name]}", flush=True)
    return out


def comparison(argv: list[str], sizes: dict | None = None):
    """(paper module, members, env, table) of experiments/paper.py with `argv`, every run's command
    with `sizes` set last."""
    sys.path.insert(0, str(pathlib.Path.cwd() / "experiments"))
    import paper

    from ipk_jax.envs import ContinuumEnv, EnvConfig
    from ipk_jax.envs.continuum import ACTION_SIZE
    from ipk_jax.family import Member, with_overrides
    from ipk_jax.rundir import read_prior

    args = paper.parse(argv)
    members = [
        Member(m.variant, with_overrides(m.cmd, sizes or {}), m.seed) for m in paper.members_of(args, ACTION_SIZE)
    ]
    return paper, members, ContinuumEnv(EnvConfig()), read_prior(args.prior)


def cost_worker(separate: bool) -> dict:
    from ipk_jax import family

    paper, members, env, table = comparison([])
    [one] = paper.built_programs(members, env, table)
    record = {"one_program": program_cost(one)}
    if separate:
        record["separate"] = {}
        for variant in dict.fromkeys(m.variant for m in members):
            [own] = family.programs([m for m in members if m.variant == variant], table, env, variant)
            record["separate"][variant] = program_cost(own)
    return record


def epoch_worker(epochs: int) -> dict:
    import jax

    from ipk_jax import compile_cache, family

    compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))
    paper, members, env, table = comparison(REDUCED + ["--epochs", str(epochs)], SIZES)
    programs = paper.built_programs(members, env, table)
    t0 = time.perf_counter()
    startup = family.compile_all(programs)
    record = {"compile_s": time.perf_counter() - t0, "startup": startup, "epoch_s": [], "evaluate_s": []}
    record["layout"] = {p.name: [p.layout.chunks, p.layout.width] for p in programs}
    states = {p.name: p.start() for p in programs}
    for e in range(epochs):
        t0 = time.perf_counter()
        for p in programs:
            states[p.name], metrics = p.epoch(states[p.name])
            jax.block_until_ready(metrics)
        t1 = time.perf_counter()
        for p in programs:
            jax.block_until_ready(p.evaluate(states[p.name], p.placed(p.eval_keys(e))))
        record["epoch_s"].append(t1 - t0)
        record["evaluate_s"].append(time.perf_counter() - t1)
        print(f"  epoch {e + 1}: {t1 - t0:.1f} s, evaluation {record['evaluate_s'][-1]:.1f} s", flush=True)
    return record


def tail_worker() -> dict:
    """What the model's early stopping costs where a batch of runs trains as long as its slowest
    (`ensemble.train` under vmap, the base commit's program): from the record's `model_epochs`
    (the last training of each epoch; taken for the epoch's every training) and one model epoch's
    flops at the comparison's sizes (XLA's cost analysis of one gradient step and of the hold-out
    loss, lowered), the flops of the epochs the runs that had stopped went on computing, per epoch
    of the record, against the epoch's flops (the one program's `loop_flops` without the model's
    training, which it counts once, plus the training's epochs as the batch runs them)."""
    import csv
    import math

    import jax
    import jax.numpy as jnp
    import numpy as np

    from ipk_jax.agents import ensemble

    paper, members, env, table = comparison([])
    [one] = paper.built_programs(members, env, table)
    algo = one.trainer.algo
    config, batch = algo.ens_config, algo.ens_config.batch_size
    capacity = one.members[0].cmd.sac_algo.replay_capacity
    obs, act = env.obs_size, env.action_size
    state = ensemble.init(config, jax.random.key(0), obs, act)
    x = jnp.zeros((config.members, batch, obs + act))
    y = jnp.zeros((config.members, batch, obs + 1))
    optimizer = ensemble._optimizer(config)

    def grad_step(params, opt_state):
        (_, nll), grads = jax.value_and_grad(lambda p: ensemble.loss_fn(config, p, x, y), has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return jax.tree.map(jnp.add, params, updates), opt_state, nll

    h = ensemble.holdout_rows(config, capacity)
    hold = jnp.zeros((h, obs + act)), jnp.zeros((h, obs + 1)), jnp.ones((h,), bool)
    step_flops = jax.jit(grad_step).lower(state.params, state.opt_state).cost_analysis()["flops"]
    hold_flops = (
        jax.jit(lambda p, *a: ensemble.holdout_mse(config, p, *a)).lower(state.params, *hold).cost_analysis()["flops"]
    )
    model_runs = [m for m, u in zip(one.members, one.uses) if u.model]
    epochs = {}  # record epoch -> each model run's model epochs
    for m in model_runs:
        path = pathlib.Path("experiments/results/paper") / m.mode / m.variant / f"seed{m.seed}.csv"
        if path.is_file():
            for row in csv.DictReader(open(path)):
                epochs.setdefault(int(float(row["epoch"])), []).append(float(row["model_epochs"]))
    freq, steps, explore = (
        algo.mbpo.model_train_freq,
        one.trainer.config.steps_per_epoch,
        algo.sac_algo.initial_exploration,
    )
    per_epoch = []
    for e, es in sorted(epochs.items()):
        es = np.asarray(es)
        trainings = [
            t for t in range((e - 1) * steps + 1, e * steps + 1) if t >= explore and (t % freq == 0 or t == explore)
        ]
        work = 0.0
        for t in trainings:  # rows t: the hold-out min(max(0.2 t, 1), max_holdout), the rest trains
            n_train = t - min(max(math.floor(config.holdout_ratio * t), 1), config.max_holdout)
            work += -(-n_train // batch) * step_flops + hold_flops  # one model epoch of one run
        extra = float(np.sum(es.max() - es)) * work
        # this change's batched-until-one-trains-on (a GPU's): the stopped runs compute until the second slowest stops
        second = np.sort(es)[-2] if len(es) > 1 else es.max()
        extra_together = float(np.sum(np.clip(second - es, 0, None))) * work
        per_epoch.append(
            {
                "epoch": e,
                "runs": len(es),
                "max": float(es.max()),
                "mean": float(es.mean()),
                "trainings": len(trainings),
                "extra_flops": extra,
                "extra_flops_together_1": extra_together,
                "batched_flops": float(len(es) * es.max()) * work,
                "own_flops": float(es.sum()) * work,
            }
        )
    return {
        "grad_step_flops": step_flops,
        "holdout_flops": hold_flops,
        "model_runs": len(model_runs),
        "per_epoch": per_epoch,
    }


def worker(code: pathlib.Path, part: str, extra: list[str]) -> dict:
    """`part` measured in a process of its own with the code in `code` on its path."""
    out = pathlib.Path(f"/tmp/paper_cost_{os.getpid()}_{part}.json")
    env = dict(os.environ, PYTHONPATH=str(code), IPK_JAX_COMMIT=str(code))
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--worker", part, "--worker-out", str(out), *extra]
    print(f"{part} with {code}: {' '.join(cmd)}", flush=True)
    subprocess.run(cmd, cwd=code, env=env, check=True)
    return json.loads(out.read_text())


def total(record: dict, count: str) -> float:
    return sum(record[fn][count] for fn in ("epoch", "evaluate"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--before", type=pathlib.Path, help="the base commit's code (see above)")
    p.add_argument("--out", type=pathlib.Path, default=ROOT / "benchmarks" / "results" / "paper_cost_cpu.json")
    p.add_argument("--parts", nargs="+", default=["cost", "tail", "epoch"], choices=["cost", "tail", "epoch"])
    p.add_argument("--epochs", type=int, default=3, help="epochs of the reduced comparison (the first not timed)")
    p.add_argument("--worker", choices=["cost", "cost-one", "tail", "epoch"], help=argparse.SUPPRESS)
    p.add_argument("--worker-out", type=pathlib.Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        if args.worker == "epoch":
            record = epoch_worker(args.epochs)
        elif args.worker == "tail":
            record = tail_worker()
        else:
            record = cost_worker(separate=args.worker == "cost")
        args.worker_out.write_text(json.dumps(record, indent=2))
        return
    if args.before is None or not (args.before / "ipk_jax").is_dir():
        p.error(f"--before {args.before}: the base commit's code is not there (see the docstring)")
    if args.epochs < 2:
        p.error(f"--epochs must be >= 2 (the first is not timed), got {args.epochs}")
    record = json.loads(args.out.read_text()) if args.out.is_file() else {}
    record.update(
        command="python benchmarks/paper_cost.py " + " ".join(sys.argv[1:] if argv is None else argv),
        platform=platform.platform(),
        cpus=os.cpu_count(),
        before_code=str(args.before),
        after_code=str(ROOT),
    )

    def write():
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")

    if "cost" in args.parts:
        after = worker(ROOT, "cost", [])
        before = worker(args.before, "cost-one", [])
        separate = after["separate"]
        for count in ("xla_flops", "xla_bytes", "loop_flops"):
            sep = sum(total(r, count) for r in separate.values())
            record[f"separate_programs_{count}"] = sep
            record[f"one_program_{count}_before"] = total(before["one_program"], count)
            record[f"one_program_{count}"] = total(after["one_program"], count)
            record[f"one_vs_separate_{count}_before"] = total(before["one_program"], count) / sep
            record[f"one_vs_separate_{count}"] = total(after["one_program"], count) / sep
        # the headline fields: the work with loops counted by their trip counts (see the docstring)
        record["one_program_flops"] = record["one_program_loop_flops"]
        record["one_program_flops_before"] = record["one_program_loop_flops_before"]
        record["separate_programs_flops"] = record["separate_programs_loop_flops"]
        record["bytes"] = {
            "one_program": record["one_program_xla_bytes"],
            "one_program_before": record["one_program_xla_bytes_before"],
            "separate_programs": record["separate_programs_xla_bytes"],
        }
        record["cost"] = {"before": before, "after": after}
        write()
    if "tail" in args.parts:
        tail = worker(ROOT, "tail", [])
        # the epoch without the model's training (counted once in loop_flops), then with it as batched
        base = record["cost"]["after"]["one_program"]["epoch"]["loop_flops"] if "cost" in record else None
        for row in tail["per_epoch"]:
            if base is not None:
                row["share_of_epoch"] = row["extra_flops"] / (base + row["batched_flops"])
                row["share_of_epoch_together_1"] = row["extra_flops_together_1"] / (base + row["batched_flops"])
        for key in ("share_of_epoch", "share_of_epoch_together_1"):
            shares = [r[key] for r in tail["per_epoch"] if key in r]
            tail[f"mean_{key}"] = sum(shares) / len(shares) if shares else None
            tail[f"max_{key}"] = max(shares) if shares else None
        record["model_tail"] = tail
        write()
    if "epoch" in args.parts:
        extra = ["--epochs", str(args.epochs)]
        before = worker(args.before, "epoch", extra)
        after = worker(ROOT, "epoch", extra)
        mean = lambda r: sum(r["epoch_s"][1:]) / len(r["epoch_s"][1:])
        mean_eval = lambda r: sum(r["evaluate_s"][1:]) / len(r["evaluate_s"][1:])
        record.update(
            epoch_s_before=mean(before),
            epoch_s_after=mean(after),
            epoch_speedup=mean(before) / mean(after),
            evaluate_s_before=mean_eval(before),
            evaluate_s_after=mean_eval(after),
            epoch_with_evaluation_speedup=(mean(before) + mean_eval(before)) / (mean(after) + mean_eval(after)),
            reduced_comparison=" ".join(REDUCED + extra) + f" and on every run {SIZES}",
            epoch={"before": before, "after": after},
            load_average=os.getloadavg(),
        )
        write()
    print(json.dumps({k: v for k, v in record.items() if not isinstance(v, dict)}, indent=2))


if __name__ == "__main__":
    main()
