"""The paper's whole simulation section in one run: every variant of the comparison, several
seeds, both modes, each algorithm family one compiled program (`ipk_jax.family`).

  python experiments/paper.py [--epochs 30] [--steps 1000] [--seeds 5] [--modes tracking distance]
                              [--variants ...] [--state runs/paper_state] [--time-limit SECONDS]
                              [--out experiments/results/paper]
  python experiments/paper.py --report-only --out experiments/results/paper

Variants (VARIANTS below; H̄ is SAC's target entropy, −2 the paper's, "_te4" −dim(A) = −4):
- basic: the paper's rule-based controller; prior: the prior as IPK-MBPO executes it at ζ_bas = 1,
  tanh(a_bas (1 + μ̂)) with μ̂ estimated from the `ipk` run's own exploration (its eval_prior_*
  columns, written as a variant of its own);
- sac, mbpo: each baseline at its own best settings (SAC: G = 1, no LayerNorm; MBPO: G = 5,
  LayerNorm, k = 5, real ratio 0.5), at H̄ = −2 and −4;
- sac_matched, mbpo_matched: the baseline with IPK-MBPO's learner exactly (its G, LayerNorm,
  network, batch, H̄; mbpo_matched also its model rollouts), read from IPK-MBPO's resolved
  settings, never copied;
- ipk (IPK-MBPO), ipk_te4, and the ablations ipk_stored (the KL frozen into the stored reward) and
  ipk_zeta1 (ζ_bas fixed at 1).

After every epoch each run's deterministic policies are evaluated on `--eval-episodes` routes drawn
from its seed and the epoch (as `train sim` draws them): seed k of every variant sees the same
routes, so differences pair by seed. Writes <out>/<mode>/<variant>/seed<k>.csv (seed k is
`train sim --run.seed k`), <out>/<mode>/setup-<variant>.json (every resolved setting, the program
it ran in, the commit), <out>/timing.json (wall time, device, commit, compile and epoch seconds),
and the tables and figures of experiments/report.py.

With --state DIR the programs' states are saved after every --state-every epochs (and when
--time-limit stops the run early); the same command with the same --state continues after the
last saved epoch, so two shorter runs can finish the comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

from ipk_jax import compile_cache

EXPERIMENTS = pathlib.Path(__file__).resolve().parent
MODES = ("tracking", "distance")
MATCHED_LEARNER = (
    "sac_algo.updates_per_step",
    "sac.critic_layer_norm",
    "sac.target_entropy",
    "sac.hidden",
    "sac.batch_size",
    "sac.activation",
    "sac.weight_init",
)
MATCHED_ROLLOUTS = ("mbpo.rollout_length", "mbpo.real_ratio")


def variants(action_size: int) -> dict[str, tuple[str, dict]]:
    """name -> (algo, {"section.field": value}) on top of the `sim` defaults; the matched variants
    take IPK-MBPO's resolved learner (and rollouts) from `ipk_settings`."""
    te4 = {"sac.target_entropy": -float(action_size)}
    paper = {"sac.target_entropy": -2.0}
    learner, rollouts = ipk_settings(MATCHED_LEARNER), ipk_settings(MATCHED_ROLLOUTS)
    matched_te4 = {**learner, **te4}
    return {
        "basic": ("basic", {}),
        "sac": ("sac", paper),
        "sac_te4": ("sac", te4),
        "sac_matched": ("sac", learner),
        "sac_matched_te4": ("sac", matched_te4),
        "mbpo": ("mbpo", paper),
        "mbpo_te4": ("mbpo", te4),
        "mbpo_matched": ("mbpo", {**learner, **rollouts}),
        "mbpo_matched_te4": ("mbpo", {**matched_te4, **rollouts}),
        "ipk": ("ipk", paper),
        "ipk_te4": ("ipk", te4),
        "ipk_stored": ("ipk", {**paper, "ipk.kl_mode": "stored"}),
        "ipk_zeta1": ("ipk", {**paper, "ipk.zeta.zeta_rule": "fixed", "ipk.zeta.zeta_fixed": 1.0}),
    }


DERIVED = {"prior": ("ipk", "eval_prior_")}  # variant -> (the run it is read from, its columns' prefix)


def ipk_settings(fields: tuple[str, ...]) -> dict:
    """IPK-MBPO's resolved values of `fields` (its algorithm's defaults filled in)."""
    from ipk_jax.agents.registry import make_algo
    from ipk_jax.commands import SimCommand
    from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE

    algo = make_algo(SimCommand(algo="ipk"), OBS_SIZE, ACTION_SIZE, ((0.0, 1.0),) * 4)
    sections = {"sac": algo.sac_config, "sac_algo": algo.sac_algo, "mbpo": algo.mbpo}
    return {f: getattr(sections[f.split(".")[0]], f.split(".")[1]) for f in fields}


def commit() -> str:
    """The commit that runs (IPK_JAX_COMMIT where the checkout has no .git), '+dirty' if edited."""
    if os.environ.get("IPK_JAX_COMMIT"):
        return os.environ["IPK_JAX_COMMIT"]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=EXPERIMENTS
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, cwd=EXPERIMENTS
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--steps", type=int, default=1000, help="env steps per epoch")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--variants", nargs="+", default=None, help="default: all (see --list)")
    p.add_argument("--eval-episodes", type=int, default=4, help="deterministic episodes per run and epoch")
    p.add_argument(
        "--prior",
        type=pathlib.Path,
        default=EXPERIMENTS / "results" / "prior.json",
        help="prior.json of the simulator's calibration",
    )
    p.add_argument("--out", type=pathlib.Path, default=EXPERIMENTS / "results" / "paper")
    p.add_argument("--state", type=pathlib.Path, default=None, help="save and continue the programs' states here")
    p.add_argument("--state-every", type=int, default=1, help="epochs between saved states (with --state)")
    p.add_argument(
        "--time-limit",
        type=float,
        default=None,
        help="stop (state saved) before an epoch that would end past this many seconds",
    )
    p.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="SECTION.FIELD=JSON",
        help="settings for every variant before its own (e.g. sac_algo.initial_exploration=100)",
    )
    p.add_argument("--report-only", action="store_true", help="redraw the tables and figures from the CSVs in --out")
    p.add_argument("--list", action="store_true", help="print the variants and their settings")
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    for name in ("epochs", "steps", "seeds", "state_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.eval_episodes < 1:
        p.error(f"--eval-episodes must be >= 1 (the comparison is its evaluation), got {args.eval_episodes}")
    if args.time_limit is not None and not args.time_limit > 0:
        p.error(f"--time-limit must be > 0 seconds, got {args.time_limit}")
    known = variants(4)
    chosen = args.variants or list(known) + list(DERIVED)
    bad = [v for v in chosen if v not in known and v not in DERIVED]
    if bad:
        p.error(f"--variants: unknown {bad}; choose from {list(known) + list(DERIVED)}")
    for v in chosen:
        if v in DERIVED and DERIVED[v][0] not in chosen:
            p.error(f"--variants: {v} is read from the {DERIVED[v][0]} runs; add {DERIVED[v][0]}")
    args.variants = chosen
    args.common = {}
    for item in args.set:
        field, eq, value = item.partition("=")
        try:
            args.common[field] = json.loads(value) if eq else None
        except json.JSONDecodeError:
            p.error(f"--set {item}: the value after '=' must be JSON (a number, true/false, a string in quotes)")
        if not eq or field.count(".") < 1:
            p.error(f"--set {item}: write SECTION.FIELD=VALUE, e.g. sac_algo.initial_exploration=100")
    if not args.report_only and not args.prior.is_file():
        p.error(f"--prior {args.prior}: no such file")
    return args


def members_of(args, action_size: int):
    """Every run of the comparison as a `family.Member` (variant x mode x seed)."""
    from ipk_jax.agents.registry import resolve
    from ipk_jax.commands import SimCommand
    from ipk_jax.envs.continuum import EnvConfig
    from ipk_jax.family import Member, with_overrides
    from ipk_jax.loops.sim import TrainConfig

    table = variants(action_size)
    out = []
    for mode in args.modes:
        for name in args.variants:
            if name in DERIVED:
                continue
            algo, overrides = table[name]
            cmd = SimCommand(
                algo=algo,
                env=EnvConfig(mode=mode),
                train=TrainConfig(epochs=args.epochs, steps_per_epoch=args.steps, eval_episodes=args.eval_episodes),
            )
            # the buffer holds the whole run (as the default 1M does), sized to it
            try:
                cmd = with_overrides(
                    cmd, {"sac_algo.replay_capacity": args.epochs * args.steps, **args.common, **overrides}
                )
                resolve(cmd)  # the rules across configs
            except (AttributeError, TypeError, ValueError) as err:
                raise SystemExit(f"error: variant {name} with --set {args.common}: {err}") from None
            out += [Member(name, cmd, seed) for seed in range(args.seeds)]
    return out


def program_setup(program) -> list:
    """What a saved program state was made for: each member's variant, mode, seed and command."""
    from ipk_jax.records import to_jsonable

    return [[m.variant, m.mode, m.seed, to_jsonable(m.cmd)] for m in program.members]


def setup_record(member, program, env, table, seeds: int, device: str, revision: str) -> dict:
    """Every resolved setting of a member's run, the program it ran in, device and commit."""
    from ipk_jax.agents.registry import resolve
    from ipk_jax.family import own_trainer
    from ipk_jax.records import to_jsonable

    algo = own_trainer(member, env, table).algo
    resolved = {
        f.name: to_jsonable(getattr(algo, f.name))
        for f in dataclasses.fields(algo)
        if f.name not in ("table", "obs_size", "action_size", "masked_updates")
    }
    return {
        "variant": member.variant,
        "mode": member.mode,
        "seeds": seeds,
        "command": to_jsonable(resolve(member.cmd)),
        "algorithm": {"name": member.cmd.algo, **resolved},
        "program": {
            "name": program.name,
            "members": len(program.members),
            "masked_updates": program.masked_updates,
            "variants": sorted({m.variant for m in program.members}),
        },
        "device": device,
        "commit": revision,
    }


def main(argv=None):
    args = parse(argv)
    if args.list:
        for name, (algo, overrides) in variants(4).items():
            print(f"{name:18s} {algo:6s} " + " ".join(f"{k}={v}" for k, v in overrides.items()))
        for name, (source, prefix) in DERIVED.items():
            print(f"{name:18s} {'':6s} the {source} runs' {prefix}* columns")
        return None
    if args.report_only:
        return report(args.out)
    compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))
    from ipk_jax.envs import ContinuumEnv, EnvConfig
    from ipk_jax.envs.continuum import ACTION_SIZE
    from ipk_jax.rundir import read_prior

    t_start = time.perf_counter()
    table = read_prior(args.prior)
    members = members_of(args, ACTION_SIZE)  # bad settings stop here, before anything is built or written
    # both modes in one env: the reward's distance weight is each run's state
    if run(args, members, ContinuumEnv(EnvConfig()), table, t_start):
        report(args.out)


def run(args, members, env, table, t_start: float) -> bool:
    """Train and evaluate every member (grouped into family programs) on `env` through
    `ipk_jax.experiment.run`, writing the CSVs, setups and timing.json into args.out
    (`ComparisonSink`); True when every epoch is done."""
    import jax

    from ipk_jax import checkpoint, family
    from ipk_jax.experiment import Experiment
    from ipk_jax.experiment import run as run_experiment
    from ipk_jax.records import atomic_write_text

    groups = family.group(members)
    programs = [family.build(g, table, env, f"{g[0].cmd.algo}{i}") for i, g in enumerate(groups)]
    device, revision = jax.devices()[0].device_kind, commit()
    print(f"{len(members)} runs in {len(programs)} programs on {device} (commit {revision}):", flush=True)
    for p in programs:
        print(
            f"  {p.name}: {len(p.members)} runs of {sorted({m.variant for m in p.members})}"
            f"{' (masked G)' if p.masked_updates else ''}",
            flush=True,
        )
    sink = ComparisonSink(args, programs, env, table, device, revision)
    t0 = time.perf_counter()
    compile_s = family.compile_all(programs)
    print(
        "compiled in "
        + ", ".join(f"{k} {v:.0f} s" for k, v in compile_s.items())
        + f" ({time.perf_counter() - t0:.0f} s wall)",
        flush=True,
    )
    saved = args.state is not None and any(checkpoint.latest_step(args.state / p.name) is not None for p in programs)
    deadline = None if args.time_limit is None else t_start + args.time_limit
    experiment = Experiment("paper", programs_runner(programs), args.epochs, 0, resume=saved, deadline=deadline)
    reached = programs_epoch(run_experiment(experiment, sink))

    timing_path = args.out / "timing.json"
    runs = json.loads(timing_path.read_text())["runs"] if sink.done and timing_path.is_file() else []
    runs.append(
        {
            "epochs": [sink.done, reached],
            "wall_s": time.perf_counter() - t_start,
            "compile_s": compile_s,
            "epoch_s_mean": float(np.mean(sink.epoch_s)) if sink.epoch_s else None,
            "epoch_s_first": sink.epoch_s[0] if sink.epoch_s else None,
            "state_save_s": float(np.sum(sink.state_s)) if sink.state_s else 0.0,
            "device": device,
            "commit": revision,
        }
    )
    timing = {
        "wall_s": sum(r["wall_s"] for r in runs),
        "device": device,
        "commit": revision,
        "complete": reached == args.epochs,
        "epochs_done": reached,
        "runs_in_one_call": len(runs) == 1,
        "members": len(members),
        "programs": {p.name: len(p.members) for p in programs},
        "command": " ".join(["python", "experiments/paper.py"] + args.argv),
        "runs": runs,
    }
    atomic_write_text(timing_path, json.dumps(timing, indent=2) + "\n")
    if reached < args.epochs:
        print(
            f"stopped before epoch {reached + 1}; the same command with --state {args.state} continues",
            flush=True,
        )
        return False
    print(f"the comparison took {timing['wall_s']:.0f} s on {device}", flush=True)
    return True


def programs_epoch(states) -> int:
    """Epochs done in the programs' states (they move together)."""
    return int(np.asarray(next(iter(states.values())).epoch).ravel()[0])


def programs_runner(programs):
    """Every program as one `EpochRunner` over the dict of their states: an epoch runs each
    program's epoch and then its evaluation, dispatched one after another so the device runs them
    back to back. The evaluation routes of epoch e are each member's `eval_key(seed, e)`, as
    `train sim` draws them."""
    from ipk_jax.loops.epochs import EpochRunner

    def epoch(states):
        e = programs_epoch(states)
        new, metrics = {}, {}
        for p in programs:
            new[p.name], trained = p.epoch(states[p.name])
            metrics[p.name] = {**trained, **p.evaluate(new[p.name], p.eval_keys(e))}
        return new, metrics

    return EpochRunner(
        init=lambda key: {p.name: p.init(p.keys, p.knobs) for p in programs},  # each member's own key
        epoch=epoch,
        evaluate=None,  # in `epoch`, with each member's keys
        epoch_of=programs_epoch,
        steps_per_epoch=1,
        loss_names=(),  # one member's NaN does not stop the comparison
        params_of=lambda states: None,
        env_steps_of=lambda states: 0,
        commit=False,
    )


class ComparisonSink:
    """The comparison's records (the sink of `ipk_jax.experiment.run`): setup-<variant>.json per
    mode when it starts; per epoch each member's row in <out>/<mode>/<variant>/seed<k>.csv and
    the derived variants' rows; with --state the programs' states every --state-every epochs and
    when the run stops early, restored when the same command runs again."""

    def __init__(self, args, programs, env, table, device: str, revision: str):
        self.args, self.programs = args, programs
        self.env, self.table, self.device, self.revision = env, table, device, revision
        self.done = 0  # the epochs done when this run started
        self.epoch_s, self.state_s, self.last = [], [], {}
        self.loggers, self.derived, self.bar = {}, {}, None

    def start(self, experiment, states):
        from tqdm import tqdm

        from ipk_jax import checkpoint
        from ipk_jax.metrics_log import MetricsLogger
        from ipk_jax.records import atomic_write_text

        args = self.args
        for mode in args.modes:
            (args.out / mode).mkdir(parents=True, exist_ok=True)
        for p in self.programs:
            for m in {(m.variant, m.mode): m for m in p.members}.values():
                record = setup_record(m, p, self.env, self.table, args.seeds, self.device, self.revision)
                atomic_write_text(args.out / m.mode / f"setup-{m.variant}.json", json.dumps(record, indent=2) + "\n")
        for name in args.variants:
            if name in DERIVED:
                source, prefix = DERIVED[name]
                for mode in args.modes:
                    src = json.loads((args.out / mode / f"setup-{source}.json").read_text())
                    src.update(variant=name, derived_from={"variant": source, "columns": prefix + "*"})
                    atomic_write_text(args.out / mode / f"setup-{name}.json", json.dumps(src, indent=2) + "\n")
        if experiment.resume:
            states = dict(states)
            starts = set()
            for p in self.programs:
                saved = args.state / p.name
                if checkpoint.latest_step(saved) is None:
                    starts.add(0)
                    continue
                states[p.name], meta = checkpoint.restore(saved, states[p.name])
                if meta["setup"] != json.loads(json.dumps(program_setup(p))):
                    raise SystemExit(
                        f"--state {args.state}: {p.name}'s saved state is of another setup; use a fresh --state"
                    )
                starts.add(meta["epoch"])
            if len(starts) > 1:
                raise SystemExit(
                    f"--state {args.state}: the programs stopped at different epochs ({sorted(starts)}); "
                    f"use a fresh --state"
                )
            self.done = starts.pop()
            print(f"continuing after epoch {self.done} from {args.state}", flush=True)

        def logger(m, variant):
            return MetricsLogger(
                args.out / m.mode / variant,
                name=f"seed{m.seed}",
                step_key="epoch",
                resume=self.done > 0,
                resume_step=self.done,
                tensorboard=False,
            )

        self.loggers = {p.name: [logger(m, m.variant) for m in p.members] for p in self.programs}
        self.derived = {
            p.name: [
                (i, logger(m, name), prefix)
                for i, m in enumerate(p.members)
                for name, (source, prefix) in DERIVED.items()
                if name in args.variants and m.variant == source
            ]
            for p in self.programs
        }
        total = sum(len(p.members) for p in self.programs)
        self.bar = tqdm(total=args.epochs, initial=self.done, unit="epoch", desc=f"paper x{total}", dynamic_ncols=True)
        return states

    def log(self, states, metrics: dict, seconds: float) -> None:
        import jax

        from ipk_jax.loops.epochs import host_scalars

        self.epoch_s.append(seconds)
        self.last = metrics
        for p in self.programs:
            for i, log in enumerate(self.loggers[p.name]):
                log.log(host_scalars(jax.tree.map(lambda x: x[i], metrics[p.name])))
            for i, log, prefix in self.derived[p.name]:
                row = host_scalars(jax.tree.map(lambda x: x[i], metrics[p.name]))
                log.log(
                    {
                        "epoch": row["epoch"],
                        "env_steps": row["env_steps"],
                        **{"eval_" + k[len(prefix) :]: v for k, v in row.items() if k.startswith(prefix)},
                    }
                )

    def save(self, states) -> bool:
        e, args = programs_epoch(states), self.args
        if args.state is None or (e % args.state_every and e != args.epochs):
            return False
        self.state_s.append(save_states(self.programs, states, args.state, e))
        return True

    def show(self, states) -> None:
        self.bar.update(1)
        self.bar.set_postfix_str(
            "  ".join(f"{p.name} {np.nanmean(np.asarray(self.last[p.name]['eval_return'])):.0f}" for p in self.programs)
            + f"  {self.epoch_s[-1]:.1f} s/epoch"
        )

    def where(self, states) -> str:
        return f"{self.args.state}/<program>/{programs_epoch(states)}"

    def keep(self, states, saved: bool, why: str) -> None:
        import jax

        # An epoch cut short may have taken (donated) the buffers of the states before it.
        intact = not any(x.is_deleted() for x in jax.tree.leaves(states))
        if not saved and self.args.state is not None and intact:
            self.state_s.append(save_states(self.programs, states, self.args.state, programs_epoch(states)))
            saved = True
        if saved:
            print(f"\n{why}: the states after epoch {programs_epoch(states)} are in {self.args.state}", flush=True)
        else:
            print(f"\n{why}: nothing newer than the states already in --state {self.args.state} is saved", flush=True)

    def close(self) -> None:
        for logs in list(self.loggers.values()) + [[log for _, log, _ in d] for d in self.derived.values()]:
            for log in logs:
                log.close()
        if self.bar is not None:
            self.bar.close()


def save_states(programs, states, root: pathlib.Path, epoch: int) -> float:
    """Every program's state after `epoch`, under root/<program>; returns the seconds it took."""
    from ipk_jax import checkpoint

    t0 = time.perf_counter()
    for p in programs:
        checkpoint.save(root / p.name, epoch, states[p.name], {"epoch": epoch, "setup": program_setup(p)}, keep=1)
    return time.perf_counter() - t0


def report(out: pathlib.Path) -> None:
    """The tables and figures (experiments/report.py) from the CSVs in `out`."""
    sys.path.insert(0, str(EXPERIMENTS))
    import report as paper_report

    paper_report.write_report(out)


if __name__ == "__main__":
    main()
