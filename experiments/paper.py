"""The paper's whole simulation section in one run: every variant of the comparison, several
seeds, both modes, all in one compiled program (`ipk_jax.family`).

  python experiments/paper.py [--epochs 30] [--steps 1000] [--seeds 0 1 2 3 4] [--modes tracking distance]
                              [--variants ...] [--state runs/paper_state] [--time-limit SECONDS]
                              [--out experiments/results/paper]
  python experiments/paper.py --compile-only --out DIR     # start-up alone: DIR/startup.json
  python experiments/paper.py --plan SECONDS               # the pieces that fit calls of SECONDS
  python experiments/paper.py --report-only --out experiments/results/paper
  srun python experiments/paper.py --distributed ...       # over the processes of a SLURM allocation
  python experiments/paper.py --toy --epochs 2 --steps 60 --seeds 0 --variants sac ipk prior --out DIR
                                                           # the machinery on a small CPU (no results)

Every run is a member of one compiled program (`ipk_jax.family`): the variants are settings of one
learner, held as data, so the comparison traces and compiles once.

Variants (VARIANTS below; H̄ is SAC's target entropy, −2 the paper's, "_te4" −dim(A) = −4):
- basic: the paper's rule-based controller; prior: the prior as IPK-MBPO executes it at ζ_bas = 1,
  tanh(a_bas (1 + μ̂)) with μ̂ estimated from the `ipk` run's own exploration (its eval_prior_*
  columns, written as a variant of its own);
- sac, mbpo: each baseline at its own best settings (SAC: G = 1, no LayerNorm; MBPO: G = 5,
  LayerNorm, k = 5, real ratio 0.5), at H̄ = −2 and −4;
- sac_matched, mbpo_matched: the baseline with IPK-MBPO's learner exactly (its G, LayerNorm,
  network, batch, H̄; mbpo_matched also its model rollouts), read from IPK-MBPO's resolved
  settings, never copied;
- ipk (IPK-MBPO), ipk_te4, and the ablations ipk_stored (the KL frozen into the stored reward),
  ipk_zeta1 (ζ_bas fixed at 1), ipk_mbpo_rollouts (IPK-MBPO at MBPO's rollout length and real
  ratio: are IPK-MBPO's rollout settings good only with the prior?) and ipk_actor_rollouts (its
  model rollouts follow the actor alone, not the fused controller: does the actor alone stay below
  the prior because it learns only on the fused controller's states?). ipk_actor_rollouts is an
  experiment beside the comparison (report.BESIDE): it runs only when --variants names it.

After every epoch each run's deterministic policies are evaluated on `--eval-episodes` routes drawn
from its seed and the epoch (as `train sim` draws them): seed k of every variant sees the same
routes, so differences pair by seed. Writes <out>/<mode>/<variant>/seed<k>.csv (seed k is
`train sim --run.seed k`), <out>/<mode>/setup-<variant>.json (every resolved setting, the program
it ran in, the commit), <out>/timing.json (wall time, device, commit, compile and epoch seconds),
and the tables and figures of experiments/report.py.

A comparison too long for one sitting splits into pieces that each finish whole runs: `--seeds 0 1`
then `--seeds 2 3 4`, or one `--modes` at a time, into the same --out. Each piece writes its runs'
final CSVs; the report reads every complete run, and timing.json keeps each piece (its seeds,
modes, wall time, start-up, epoch seconds, device, commit and command). `--plan SECONDS` prints
the piece commands that fit calls of that length, from the timing.json in --out.

With --distributed the comparison runs over several processes (`jax.distributed`: SLURM and the other
launchers it detects, or --coordinator/--num-processes/--process-id), each on its own devices with
its share of the runs (`ipk_jax.family.process_share` of the runs ordered by seed), as
`python -m ipk_jax.sweep --distributed` does; every process writes its runs' CSVs into the same --out
(a shared file system), process 0 the timing and, when every process has finished, the report.

With --state DIR the program's state is saved after every --state-every epochs (and when
--time-limit stops the run early); the same command with the same --state continues after the
last saved epoch. The state is checked before anything compiles.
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
from ipk_jax.exits import fail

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


def variants(action_size: int, common: dict | None = None) -> dict[str, tuple[str, dict]]:
    """name -> (algo, {"section.field": value}) on top of the `sim` defaults and `common` (--set);
    the matched variants take IPK-MBPO's resolved learner (and rollouts) under `common` from
    `ipk_settings`."""
    te4 = {"sac.target_entropy": -float(action_size)}
    paper = {"sac.target_entropy": -2.0}
    from ipk_jax.agents.registry import MBPO_ROLLOUTS

    learner, rollouts = ipk_settings(MATCHED_LEARNER, common), ipk_settings(MATCHED_ROLLOUTS, common)
    mbpo_rollouts = {f"mbpo.{k}": v for k, v in MBPO_ROLLOUTS.items()}  # IPK-MBPO at MBPO's k and real ratio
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
        "ipk_mbpo_rollouts": ("ipk", {**paper, **mbpo_rollouts}),
        "ipk_actor_rollouts": ("ipk", {**paper, "ipk.rollout_policy": "actor"}),
    }


DERIVED = {"prior": ("ipk", "eval_prior_")}  # variant -> (the run it is read from, its columns' prefix)


def ipk_settings(fields: tuple[str, ...], common: dict | None = None) -> dict:
    """IPK-MBPO's resolved values of `fields` (its algorithm's defaults filled in) under the settings
    `common` (--set) that every variant takes."""
    from ipk_jax.agents.registry import make_algo
    from ipk_jax.commands import SimCommand
    from ipk_jax.envs.continuum import ACTION_SIZE, OBS_SIZE
    from ipk_jax.family import with_overrides

    cmd = with_overrides(SimCommand(algo="ipk"), common or {})
    algo = make_algo(cmd, OBS_SIZE, ACTION_SIZE, ((0.0, 1.0),) * 4)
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


class Parser(argparse.ArgumentParser):
    """argparse with the one-line errors of every ipk-jax command (`error: ...`, status 2), not
    its usage block."""

    def error(self, message):
        fail(message)


# --toy: networks, batches and model training small enough that the program compiles in seconds
TOY_SETTINGS = {
    "sac_algo.initial_exploration": 30,
    "sac_algo.learning_starts": 30,
    "sac.batch_size": 16,
    "sac.hidden": [16, 16],
    "mbpo.rollout_batch": 8,
    "mbpo.model_train_freq": 30,
    "ensemble.max_epochs": 1,
    "ensemble.hidden": [8],
    "ensemble.batch_size": 8,
}


def toy_env():
    """The tests' linear stand-in for the simulator (tests/toy.py: its interface, compiled in seconds)."""
    import importlib.util

    path = EXPERIMENTS.parent / "tests" / "toy.py"
    if not path.is_file():
        fail(f"--toy: {path} is missing (the toy env comes with the repository's tests)")
    toy = sys.modules.get("toy")  # the tests' own import of it, where they run this
    if toy is None or pathlib.Path(toy.__file__).resolve() != path.resolve():
        spec = importlib.util.spec_from_file_location("toy", path)
        toy = sys.modules["toy"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(toy)
    return toy.ToyEnv()


def parse(argv=None):
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--toy",
        action="store_true",
        help="run the machinery cheaply on a CPU: the tests' toy env (tests/toy.py) and tiny networks "
        "(TOY_SETTINGS, before --set's); its numbers mean nothing",
    )
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--steps", type=int, default=1000, help="env steps per epoch")
    p.add_argument(
        "--seeds", type=int, nargs="+", default=list(range(5)), help="the seeds to run (a piece: some of them)"
    )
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
    p.add_argument(
        "--compile-only",
        action="store_true",
        help="lower and compile everything a run would, train nothing; writes <out>/startup.json",
    )
    p.add_argument(
        "--plan",
        type=float,
        default=None,
        metavar="SECONDS",
        help="print the piece commands that fit calls of SECONDS, from <out>/timing.json",
    )
    p.add_argument(
        "--profile-epoch",
        type=int,
        default=None,
        metavar="N",
        help="trace epoch N (1-based) and its evaluation: the device time by part of the learner into timing.json",
    )
    p.add_argument("--list", action="store_true", help="print the variants and their settings")
    p.add_argument(
        "--distributed",
        action="store_true",
        help="run over several processes (jax.distributed), each its share of the runs; the coordinator is "
        "detected (SLURM, Open MPI, ...) unless --coordinator is given",
    )
    p.add_argument("--coordinator", default=None, help="host:port of process 0 (with --distributed and the two below)")
    p.add_argument("--num-processes", type=int, default=None, help="processes in the run (with --coordinator)")
    p.add_argument("--process-id", type=int, default=None, help="this process, 0 .. --num-processes - 1")
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    for name in ("epochs", "steps", "state_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if min(args.seeds) < 0 or len(set(args.seeds)) != len(args.seeds):
        p.error(f"--seeds: distinct seeds >= 0, got {args.seeds}")
    args.seeds = sorted(args.seeds)
    if args.plan is not None and not args.plan > 0:
        p.error(f"--plan must be > 0 seconds, got {args.plan}")
    if args.state is not None and args.state.exists() and not args.state.is_dir():
        p.error(f"--state {args.state}: not a directory (the program's saved state is a directory)")
    if args.profile_epoch is not None and not 1 <= args.profile_epoch <= args.epochs:
        p.error(f"--profile-epoch must be an epoch from 1 to --epochs {args.epochs}, got {args.profile_epoch}")
    if args.eval_episodes < 1:
        p.error(f"--eval-episodes must be >= 1 (the comparison is its evaluation), got {args.eval_episodes}")
    manual = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in manual) and (not args.distributed or None in manual):
        p.error("--coordinator, --num-processes and --process-id go together, with --distributed")
    if args.num_processes is not None and not 0 <= args.process_id < args.num_processes:
        p.error(f"--process-id must be in 0 .. {args.num_processes - 1}, got {args.process_id}")
    if args.time_limit is not None and not args.time_limit > 0:
        p.error(f"--time-limit must be > 0 seconds, got {args.time_limit}")
    known = variants(4)
    chosen = args.variants or [v for v in known if v not in beside()] + list(DERIVED)
    bad = [v for v in chosen if v not in known and v not in DERIVED]
    if bad:
        p.error(f"--variants: unknown {bad}; choose from {list(known) + list(DERIVED)}")
    for v in chosen:
        if v in DERIVED and DERIVED[v][0] not in chosen:
            p.error(f"--variants: {v} is read from the {DERIVED[v][0]} runs; add {DERIVED[v][0]}")
    args.variants = chosen
    args.common = dict(TOY_SETTINGS) if args.toy else {}
    for item in args.set:
        field, eq, value = item.partition("=")
        try:
            args.common[field] = json.loads(value) if eq else None
        except json.JSONDecodeError:
            p.error(f"--set {item}: the value after '=' must be JSON (a number, true/false, a string in quotes)")
        if not eq or field.count(".") < 1:
            p.error(f"--set {item}: write SECTION.FIELD=VALUE, e.g. sac_algo.initial_exploration=100")
    if not (args.report_only or args.plan) and not args.prior.is_file():
        p.error(f"--prior {args.prior}: no such file")
    return args


def members_of(args, action_size: int):
    """Every run of the comparison as a `family.Member` (variant x mode x seed)."""
    from ipk_jax.agents.registry import resolve
    from ipk_jax.commands import SimCommand
    from ipk_jax.envs.continuum import EnvConfig
    from ipk_jax.family import Member, with_overrides
    from ipk_jax.loops.sim import TrainConfig

    try:
        table = variants(action_size, args.common)
    except (AttributeError, TypeError, ValueError) as err:
        fail(f"--set {args.common}: {err}")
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
                fail(f"variant {name} with --set {args.common}: {err}")
            out += [Member(name, cmd, seed) for seed in args.seeds]
    return out


def program_setup(program) -> list:
    """What a saved program state was made for: each member's variant, mode, seed and command."""
    from ipk_jax.records import to_jsonable

    return [[m.variant, m.mode, m.seed, to_jsonable(m.cmd)] for m in program.members]


def setup_record(member, program, env, table, seeds: list[int], device: str, revision: str) -> dict:
    """Every resolved setting of a member's run, the program it ran in, device and commit."""
    import jax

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
        # what the program held as this run's data: its variant (real ratio, k, model buffer), G,
        # H̄, LayerNorm, ζ; the static settings above that its variant does not use are unused
        "held_as_data": to_jsonable(jax.tree.map(lambda x: x[program.members.index(member)], program.knobs)),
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
    t_start = time.perf_counter()
    args = parse(argv)
    if args.list:
        for name, (algo, overrides) in variants(4).items():
            print(f"{name:18s} {algo:6s} " + " ".join(f"{k}={v}" for k, v in overrides.items()))
        for name, (source, prefix) in DERIVED.items():
            print(f"{name:18s} {'':6s} the {source} runs' {prefix}* columns")
        return None
    if args.report_only:
        return report(args.out)
    if args.plan is not None:
        return print_plan(args)
    compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))
    import jax

    from ipk_jax.envs.continuum import ACTION_SIZE
    from ipk_jax.rundir import read_prior

    if args.distributed:  # before JAX starts its backends
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    import warnings

    from ipk_jax.agents.registry import SettingsWarning

    table = read_prior(args.prior)
    members = members_of(args, ACTION_SIZE)  # bad settings stop here, before anything is built or written
    with warnings.catch_warnings():  # the settings' warnings were given above: not again as the programs are built
        warnings.simplefilter("ignore", SettingsWarning)
        done = run(args, share(members), toy_env() if args.toy else env_of(members), table, t_start)
    if jax.process_count() > 1:  # the report reads every process's runs
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("experiments/paper.py: every run written")
    if done and jax.process_index() == 0:
        report(args.out)


def share(members: list) -> list:
    """This process's runs (all of them without jax.distributed): a contiguous share of the runs
    ordered by seed, so that every process holds whole seeds of every variant where the counts allow."""
    import jax

    from ipk_jax.family import process_share

    ordered = sorted(members, key=lambda m: m.seed)  # stable: modes and variants in order within a seed
    return process_share(ordered, jax.process_index(), jax.process_count())


def env_of(members: list):
    """The simulator every run shares, on this process's devices (`ipk_jax.family.local_env`): the
    runs' env settings, both modes in one env (the reward's distance weight is each run's state)."""
    from ipk_jax.envs import EnvConfig
    from ipk_jax.family import local_env

    return local_env(dataclasses.replace(members[0].cmd.env, mode=EnvConfig().mode))


def built_programs(members, env, table) -> list:
    """The members' programs (`ipk_jax.family.programs`; the paper's comparison is one), named after
    the process that runs them under jax.distributed."""
    import jax

    from ipk_jax import family

    stem = "comparison" if jax.process_count() == 1 else f"comparison_p{jax.process_index()}"
    return family.programs(members, table, env, stem)


def check_state(args, programs) -> bool:
    """Whether --state holds the programs' saved states to continue from, each checked whole (its
    arrays' checksums, its setup) before anything compiles; SystemExit names what is wrong."""
    from ipk_jax import checkpoint

    if args.state is None:
        return False
    epochs = {}
    for p in programs:
        saved = args.state / p.name
        if checkpoint.latest_step(saved) is None:
            continue
        try:
            meta = checkpoint.verify(saved)
        except checkpoint.CheckpointCorruptError as err:
            fail(f"--state {args.state}: {err}; use a fresh --state")
        if meta.get("setup") != json.loads(json.dumps(program_setup(p))):
            fail(f"--state {args.state}: {p.name}'s saved state is of another setup; use a fresh --state")
        epochs[p.name] = meta["epoch"]
    if epochs and (len(set(epochs.values())) > 1 or len(epochs) < len(programs)):
        fail(f"--state {args.state}: the programs stopped at different epochs ({epochs}); use a fresh --state")
    return bool(epochs)


def run(args, members, env, table, t_start: float) -> bool:
    """Train and evaluate every member (in one program, or as few as static shapes force) on `env`
    through `ipk_jax.experiment.run`, writing the CSVs, setups and timing.json into args.out
    (`ComparisonSink`); True when every epoch is done. With --compile-only: build, lower and
    compile, write <out>/startup.json, train nothing."""
    import jax

    from ipk_jax import family
    from ipk_jax.experiment import Experiment
    from ipk_jax.experiment import run as run_experiment
    from ipk_jax.records import atomic_write_text

    programs = built_programs(members, env, table)
    saved = check_state(args, programs)
    device, revision = jax.devices()[0].device_kind, commit()
    print(f"{len(members)} runs in {len(programs)} program(s) on {device} (commit {revision}):", flush=True)
    for p in programs:
        print(
            f"  {p.name}: {len(p.members)} runs of {sorted({m.variant for m in p.members})}"
            f"{' (masked G)' if p.masked_updates else ''}",
            flush=True,
        )
    t0 = time.perf_counter()
    built_s = t0 - t_start
    # modules exported by an earlier process with the same setup and code skip tracing
    compile_s = family.compile_all(
        programs, exported=compile_cache.enable(os.environ.get("IPK_JAX_CACHE")) / "exported"
    )
    startup = {
        "wall_s": time.perf_counter() - t_start,
        "build_s": built_s,
        "programs": compile_s,
        "device": device,
        "commit": revision,
        "cache": os.environ.get("IPK_JAX_CACHE") or str(compile_cache.DEFAULT_DIR),
        "members": len(members),
    }
    print(
        "lowered and compiled in "
        + ", ".join(f"{k}: lower {v['lower_s']:.0f} s, compile {v['compile_s']:.0f} s" for k, v in compile_s.items())
        + f" ({startup['wall_s']:.0f} s from the start)",
        flush=True,
    )
    first = jax.process_index() == 0  # under jax.distributed, process 0 writes what all share
    if args.compile_only:
        if first:
            args.out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(args.out / "startup.json", json.dumps(startup, indent=2) + "\n")
            print(f"wrote {args.out / 'startup.json'}", flush=True)
        return False
    sink = ComparisonSink(args, programs, env, table, device, revision)
    deadline = None if args.time_limit is None else t_start + args.time_limit
    runner = family.runner(programs)
    if args.profile_epoch is not None:
        runner = dataclasses.replace(runner, epoch=profiled(runner.epoch, args.profile_epoch, programs, sink))
    experiment = Experiment("paper", runner, args.epochs, 0, resume=saved, deadline=deadline)
    reached = family.epoch_of(run_experiment(experiment, sink))

    piece = {
        "seeds": args.seeds,
        "modes": args.modes,
        "variants": args.variants,
        "epochs": [sink.done, reached],
        "wall_s": time.perf_counter() - t_start,
        "startup": startup,
        "epoch_s": sink.epoch_s,
        "epoch_s_mean": float(np.mean(sink.epoch_s)) if sink.epoch_s else None,
        "state_save_s": float(np.sum(sink.state_s)) if sink.state_s else 0.0,
        "members": len(members),
        "processes": jax.process_count(),  # the figures above are process 0's, of its share of the runs
        "device": device,
        "commit": revision,
        "command": " ".join(["python", "experiments/paper.py"] + args.argv),
    }
    if sink.profile is not None:
        piece["profile"] = sink.profile
    if first:
        timing = record_piece(args.out / "timing.json", piece, args.epochs)
        atomic_write_text(args.out / "timing.json", json.dumps(timing, indent=2) + "\n")
    if reached < args.epochs:
        print(
            f"stopped before epoch {reached + 1}; the same command with --state {args.state} continues",
            flush=True,
        )
        return False
    print(f"this piece took {piece['wall_s']:.0f} s on {device}", flush=True)
    return True


def profiled(epoch, which: int, programs, sink):
    """The runner's `epoch` with epoch `which` (1-based) traced: its device time by part of the
    learner (`ipk_jax.profiling`), the training and the evaluation programs together, kept in
    `sink.profile` (timing.json's piece)."""
    import tempfile

    from ipk_jax import family, profiling

    def run(states):
        if family.epoch_of(states) + 1 != which:
            return epoch(states)
        parts = {}
        try:
            parts = profiling.program_parts(programs)
        except Exception as err:  # noqa: BLE001  (the kernels are then "unmapped"; the run goes on)
            print(f"the programs' text could not be read ({err!r}); kernels stay unmapped", flush=True)
        trace = pathlib.Path(tempfile.mkdtemp(prefix="paper_trace_"))
        out, summary = profiling.traced(lambda: epoch(states), trace, parts, programs[0].trainer.config.steps_per_epoch)
        sink.profile = {"epoch": which, **summary}
        parts_s = ", ".join(f"{k} {v['seconds']:.1f} s" for k, v in list(summary.get("by_part", {}).items())[:8])
        print(f"epoch {which} traced: {parts_s or summary}", flush=True)
        return out

    return run


def record_piece(path: pathlib.Path, piece: dict, epochs: int) -> dict:
    """timing.json with `piece` added: a piece of the same seeds, modes and variants continued
    (its epochs went on from a saved state) adds to that piece's record, another replaces it."""
    timing = json.loads(path.read_text()) if path.is_file() else {}
    pieces = timing.get("pieces", [])
    same = lambda q: (q["seeds"], q["modes"], q["variants"]) == (piece["seeds"], piece["modes"], piece["variants"])
    earlier = [q for q in pieces if same(q)]
    if earlier and piece["epochs"][0] > 0:  # continued from its own saved state: one piece in several calls
        piece = dict(piece, calls=earlier[0].get("calls", [earlier[0]]) + [dict(piece)])
        piece["wall_s"] = sum(c["wall_s"] for c in piece["calls"])
        piece["epochs"] = [piece["calls"][0]["epochs"][0], piece["epochs"][1]]
    pieces = [q for q in pieces if not same(q)] + [piece]
    return {
        "epochs": epochs,
        "complete": all(q["epochs"][1] == epochs for q in pieces),
        "wall_s": sum(q["wall_s"] for q in pieces),
        "pieces": pieces,
    }


def print_plan(args) -> None:
    """The piece commands that fit calls of args.plan seconds, estimated from the last timing.json
    in args.out: a piece's time is the start-up measured plus epochs x the epoch seconds measured,
    scaled by its share of the measured runs (width costs less than that on a GPU: an upper bound)."""
    path = args.out / "timing.json"
    if not path.is_file():
        fail(f"--plan needs a timing.json in --out {args.out} (run a piece first)")
    last = json.loads(path.read_text())["pieces"][-1]
    measured = [c for c in last.get("calls", [last]) if c.get("epoch_s_mean")]
    if not measured:
        fail(f"{path}: its last piece finished no epoch, so nothing to plan from")
    startup = max(c["startup"]["wall_s"] for c in measured)
    epoch_s = max(c["epoch_s_mean"] for c in measured)
    measured_runs = len(last["seeds"]) * len(last["modes"])
    for seeds_per in range(len(args.seeds), 0, -1):
        for modes in ([args.modes], [[m] for m in args.modes]):
            estimate = startup + args.epochs * epoch_s * seeds_per * len(modes[0]) / measured_runs
            if estimate <= args.plan:
                chunks = [args.seeds[i : i + seeds_per] for i in range(0, len(args.seeds), seeds_per)]
                print(
                    f"# {len(chunks) * len(modes)} piece(s) of about {estimate:.0f} s each (start-up {startup:.0f} s, "
                    f"{epoch_s:.1f} s an epoch for {last['members']} runs on {last['device']})"
                )
                for chunk in chunks:
                    for mode in modes:
                        print(
                            f"python experiments/paper.py --epochs {args.epochs} --seeds {' '.join(map(str, chunk))} "
                            f"--modes {' '.join(mode)} --out {args.out}"
                        )
                return
    fail(f"no piece of one seed and one mode fits {args.plan:.0f} s (startup {startup:.0f} s)")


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
        self.profile = None  # the traced epoch's summary (--profile-epoch)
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
            # a setup per variant and mode, by the process that runs its first seed
            for m in {(m.variant, m.mode): m for m in p.members if m.seed == args.seeds[0]}.values():
                path = args.out / m.mode / f"setup-{m.variant}.json"
                record = setup_record(m, p, self.env, self.table, args.seeds, self.device, self.revision)
                if path.is_file():  # another piece's seeds ran before: the record names them all
                    record["seeds"] = sorted(set(record["seeds"]) | set(json.loads(path.read_text()).get("seeds", [])))
                atomic_write_text(path, json.dumps(record, indent=2) + "\n")
        written = {(m.variant, m.mode) for p in self.programs for m in p.members if m.seed == args.seeds[0]}
        for name in args.variants:
            if name in DERIVED:
                source, prefix = DERIVED[name]
                for mode in [mode for mode in args.modes if (source, mode) in written]:
                    src = json.loads((args.out / mode / f"setup-{source}.json").read_text())
                    src.update(variant=name, derived_from={"variant": source, "columns": prefix + "*"})
                    atomic_write_text(args.out / mode / f"setup-{name}.json", json.dumps(src, indent=2) + "\n")
        if experiment.resume:  # checked whole, setups included, by `check_state` before compiling
            states, epochs = dict(states), set()
            for p in self.programs:
                states[p.name], meta = checkpoint.restore(args.state / p.name, states[p.name])
                epochs.add(meta["epoch"])
            self.done = epochs.pop()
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
                # a run's own columns: no actor_/prior_ evaluations where its own run has none
                log.log(host_scalars(p.reported(i, jax.tree.map(lambda x: x[i], metrics[p.name]))))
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
        from ipk_jax import family

        e, args = family.epoch_of(states), self.args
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
        from ipk_jax import family

        return f"{self.args.state}/<program>/{family.epoch_of(states)}"

    def keep(self, states, saved: bool, why: str) -> None:
        import jax

        from ipk_jax import family

        # An epoch cut short may have taken (donated) the buffers of the states before it.
        intact = not any(x.is_deleted() for x in jax.tree.leaves(states))
        if not saved and self.args.state is not None and intact:
            self.state_s.append(save_states(self.programs, states, self.args.state, family.epoch_of(states)))
            saved = True
        if saved:
            print(f"\n{why}: the states after epoch {family.epoch_of(states)} are in {self.args.state}", flush=True)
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


def report_module():
    """experiments/report.py, imported from beside this file."""
    sys.path.insert(0, str(EXPERIMENTS))
    import report as paper_report

    return paper_report


def beside() -> tuple[str, ...]:
    """The variants run only when --variants names them: experiments beside the comparison."""
    return report_module().BESIDE


def report(out: pathlib.Path) -> None:
    """The tables and figures (experiments/report.py) from the CSVs in `out`."""
    report_module().write_report(out)


if __name__ == "__main__":
    main()
