"""The paper's comparison on the simulator: the basic controller, SAC, MBPO, PILCO and IPK-MBPO (and
ablations) with the same env-step budget, several seeds each, figures drawn from the raw logs.

  python experiments/compare.py --mode distance --variants basic sac mbpo ipk [--epochs 10]
                                [--steps 1000] [--seeds 5] [--prior experiments/results/prior.json]
                                [--out experiments/results/DIR]
  python experiments/compare.py --plot-only --out experiments/results/DIR

With --state DIR the programs' states are checkpointed after each epoch (<state>/<program>), and
a rerun with the same --state and --out continues after the last saved epoch (so a run cut off by
a time limit loses at most one epoch).

Every variant is built by the one factory (`ipk_jax.agents.registry.make_algo`; PILCO from its own
configs, as `train sim --algo pilco` does) from a `sim` command with the variant's overrides
(VARIANTS below), so it is what `python -m ipk_jax.train sim` with the same flags trains. Every
run but PILCO's (variant x seed; seed k is `train sim --run.seed k`) is a member of the engine
(`ipk_jax.family`): the runs train in as few compiled programs as static shapes allow, and after
every epoch each run's policies are evaluated deterministically (4 episodes, routes drawn from its
seed and the epoch as `train sim` draws them; IPK: the fused controller and the actor alone).
Training returns leave out the episodes begun during the initial exploration. PILCO runs
host-side iterations one seed after another; its log is binned into the same epochs.

Writes <out>/<variant>/seed<k>.csv per run and, from all CSVs in <out>, PDF and 200-dpi PNG figures
(ipk_jax.plot: mean over seeds against env steps, bootstrap 95% band): eval_return (deterministic
evaluation; IPK-MBPO's actor alone beside it), eval_actor_return, task_length (evaluation),
train_return, kl (with −D0) and zeta (IPK variants), q_vs_mc, mc_return, and return_table.md.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

from ipk_jax import checkpoint, compile_cache

compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ipk_jax import family  # noqa: E402
from ipk_jax.commands import SimCommand  # noqa: E402
from ipk_jax.envs import ContinuumEnv, EnvConfig  # noqa: E402
from ipk_jax.experiment import Experiment, run  # noqa: E402
from ipk_jax.family import Member, with_overrides  # noqa: E402
from ipk_jax.loops.epochs import host_scalars  # noqa: E402
from ipk_jax.loops.host import calibration_fns  # noqa: E402
from ipk_jax.loops.pilco import SimPilco, per_epoch  # noqa: E402
from ipk_jax.loops.sim import TrainConfig  # noqa: E402
from ipk_jax.metrics_log import MetricsLogger  # noqa: E402
from ipk_jax.plot import mean_spread  # noqa: E402
from ipk_jax.priors import calibrate  # noqa: E402
from ipk_jax.records import atomic_write_text, rows_to_csv, to_jsonable  # noqa: E402
from ipk_jax.rundir import read_prior  # noqa: E402

# name -> (algo, {"section.field": value}) on top of the `sim` defaults.
VARIANTS = {
    "basic": ("basic", {}),
    "sac": ("sac", {}),
    "sac_g20": ("sac", {"sac_algo.updates_per_step": 20}),
    "sac_g20_ln": ("sac", {"sac_algo.updates_per_step": 20, "sac.critic_layer_norm": True}),
    "sac_ln": ("sac", {"sac.critic_layer_norm": True}),
    "sac_torch_init": ("sac", {"sac.weight_init": "torch"}),
    "mbpo": ("mbpo", {}),
    # The paper's rollouts (k = 20, real ratio 0.05): MBPO's default until measurement chose k = 5
    # and real ratio 0.5; long_comparison's and settings_probe's `mbpo*` runs used them.
    "mbpo_k20_rr005": ("mbpo", {"mbpo.rollout_length": 20, "mbpo.real_ratio": 0.05}),
    "mbpo_ln": ("mbpo", {"sac.critic_layer_norm": True, "mbpo.rollout_length": 20, "mbpo.real_ratio": 0.05}),
    "mbpo_g5_ln": (
        "mbpo",
        {
            "sac_algo.updates_per_step": 5,
            "sac.critic_layer_norm": True,
            "mbpo.rollout_length": 20,
            "mbpo.real_ratio": 0.05,
        },
    ),
    "mbpo_g20": (
        "mbpo",
        {
            "sac_algo.updates_per_step": 20,
            "sac.critic_layer_norm": False,
            "mbpo.rollout_length": 20,
            "mbpo.real_ratio": 0.05,
        },
    ),
    "mbpo_g5_ln_k5": (
        "mbpo",
        {
            "sac_algo.updates_per_step": 5,
            "sac.critic_layer_norm": True,
            "mbpo.rollout_length": 5,
            "mbpo.real_ratio": 0.05,
        },
    ),
    "mbpo_g5_ln_k1": (
        "mbpo",
        {
            "sac_algo.updates_per_step": 5,
            "sac.critic_layer_norm": True,
            "mbpo.rollout_length": 1,
            "mbpo.real_ratio": 0.05,
        },
    ),
    "mbpo_g5_ln_k5_rr05": (
        "mbpo",
        {
            "sac_algo.updates_per_step": 5,
            "sac.critic_layer_norm": True,
            "mbpo.rollout_length": 5,
            "mbpo.real_ratio": 0.5,
        },
    ),
    "mbpo_g1_k5": ("mbpo", {"sac_algo.updates_per_step": 1, "mbpo.rollout_length": 5, "mbpo.real_ratio": 0.05}),
    "ipk_ln": ("ipk", {"sac.critic_layer_norm": True}),
    "ipk_g5_ln": ("ipk", {"sac_algo.updates_per_step": 5, "sac.critic_layer_norm": True}),
    "ipk_g1": ("ipk", {"sac_algo.updates_per_step": 1}),
    "ipk": ("ipk", {}),
    "ipk_stored": ("ipk", {"ipk.kl_mode": "stored"}),
    "ipk_zeta1": ("ipk", {"ipk.zeta.zeta_rule": "fixed", "ipk.zeta.zeta_fixed": 1.0}),
    "pilco": ("pilco", {}),
}


def variant_command(name: str, args) -> SimCommand:
    """The `sim` command of a variant at the comparison's budget."""
    algo, overrides = VARIANTS[name]
    cmd = SimCommand(
        algo=algo,
        env=EnvConfig(mode=args.mode),
        train=TrainConfig(epochs=args.epochs, steps_per_epoch=args.steps, eval_episodes=args.eval_episodes),
    )
    cmd = with_overrides(cmd, {"sac_algo.replay_capacity": args.epochs * args.steps})
    return with_overrides(cmd, overrides)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", default="tracking", choices=("tracking", "distance"), help="Mode I or Mode II")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--steps", type=int, default=1000, help="env steps per epoch")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--eval-episodes", type=int, default=4, help="deterministic episodes per seed and epoch")
    p.add_argument("--variants", nargs="+", default=["basic", "sac", "mbpo", "ipk"], choices=list(VARIANTS))
    p.add_argument("--prior", type=pathlib.Path, default=None, help="prior.json of a calibration (default: calibrate)")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("experiments/results/compare"))
    p.add_argument("--plot-only", action="store_true", help="redraw the figures from the CSVs in --out")
    p.add_argument(
        "--state",
        type=pathlib.Path,
        default=None,
        help="checkpoint the programs' states here after every epoch (<state>/<program>); "
        "a later run with the same --state continues from the last epoch",
    )
    p.add_argument(
        "--only-seed",
        type=int,
        default=None,
        help="PILCO: run only this seed index (to run PILCO's seeds in parallel processes)",
    )
    args = p.parse_args()
    if args.plot_only:
        return plot(args.out, args.mode)
    if args.only_seed is not None and not 0 <= args.only_seed < args.seeds:
        p.error(f"--only-seed must be in [0, {args.seeds - 1}] (--seeds {args.seeds}), got {args.only_seed}")
    commands = {name: variant_command(name, args) for name in args.variants}  # bad values stop here

    env = ContinuumEnv(EnvConfig(mode=args.mode))
    if args.prior is not None:
        table = read_prior(args.prior)
    else:
        table = calibrate(*calibration_fns(env, jax.random.key(0))).table
    args.out.mkdir(parents=True, exist_ok=True)
    setup = {
        **{k: str(v) for k, v in vars(args).items()},
        "table": np.asarray(table).tolist(),
        "device": jax.devices()[0].device_kind,
    }
    atomic_write_text(args.out / f"setup-{'-'.join(args.variants)}.json", json.dumps(setup, indent=2))
    members = [Member(name, cmd, s) for name, cmd in commands.items() if cmd.algo != "pilco" for s in range(args.seeds)]
    if members:
        run_members(members, env, table, args)
    for cmd in commands.values():
        if cmd.algo == "pilco":
            run_pilco(cmd, env, args)
    plot(args.out, args.mode)


def run_members(members: list, env, table, args) -> None:
    """Every variant's seeds on the engine (`ipk_jax.family`), each run's epochs logged to
    <out>/<variant>/seed<k>.csv (`CompareSink`)."""
    programs = family.programs(members, table, env, "compare")
    for p in programs:
        print(f"{p.name}: {len(p.members)} runs of {sorted({m.variant for m in p.members})}", flush=True)
    saved = args.state is not None and any(checkpoint.latest_step(args.state / p.name) is not None for p in programs)
    family.compile_all(programs)
    experiment = Experiment("compare", family.runner(programs), args.epochs, 0, resume=saved)
    run(experiment, CompareSink(args, programs))


def setup_of(program) -> list:
    """What a saved program state was made for: each member's variant, seed and command."""
    return json.loads(json.dumps([[m.variant, m.seed, to_jsonable(m.cmd)] for m in program.members]))


class CompareSink:
    """The comparison's records (the sink of `ipk_jax.experiment.run`): per epoch each run's row in
    <out>/<variant>/seed<k>.csv and a line per variant; with --state every program's state after
    every epoch, restored when the same command runs again."""

    def __init__(self, args, programs):
        self.args, self.programs, self.loggers, self.t0 = args, programs, {}, time.perf_counter()

    def start(self, experiment, states):
        done = 0
        if experiment.resume:
            states, epochs = dict(states), set()
            for p in self.programs:
                states[p.name], meta = checkpoint.restore(self.args.state / p.name, states[p.name])
                if meta["setup"] != setup_of(p):
                    raise SystemExit(
                        f"--state {self.args.state}: {p.name}'s saved state is of another setup; use a fresh --state"
                    )
                epochs.add(meta["epoch"])
            if len(epochs) > 1:
                raise SystemExit(
                    f"--state {self.args.state}: the programs stopped at different epochs; use a fresh --state"
                )
            done = epochs.pop()
            print(f"continuing after epoch {done} from {self.args.state}", flush=True)
        self.loggers = {
            p.name: [
                MetricsLogger(
                    self.args.out / m.variant,
                    name=f"seed{m.seed}",
                    step_key="epoch",
                    resume=done > 0,
                    resume_step=done,
                    tensorboard=False,
                )
                for m in p.members
            ]
            for p in self.programs
        }
        return states

    def log(self, states, metrics: dict, seconds: float) -> None:
        rows = {}  # variant -> its runs' rows
        for p in self.programs:
            for i, (m, logger) in enumerate(zip(p.members, self.loggers[p.name])):
                row = host_scalars(jax.tree.map(lambda x: x[i], metrics[p.name]))
                logger.log(row)
                rows.setdefault(m.variant, []).append(row)
        for name, runs in rows.items():
            # the figures this variant has (a program holds every member's: SAC's ζ_bas is NaN)
            shown = {
                k: np.nanmean(values)
                for k in ("train_return", "eval_return", "eval_actor_return", "q_mean", "zeta_bas")
                if k in runs[0] and not np.isnan(values := np.asarray([r[k] for r in runs], float)).all()
            }
            print(
                f"{name:10s} epoch {int(runs[0]['epoch']):2d}  "
                + "  ".join(f"{k} {v:8.2f}" for k, v in shown.items())
                + f"  {time.perf_counter() - self.t0:6.0f} s",
                flush=True,
            )

    def save(self, states) -> bool:
        if self.args.state is None:
            return False
        e = family.epoch_of(states)
        for p in self.programs:
            checkpoint.save(self.args.state / p.name, e, states[p.name], {"epoch": e, "setup": setup_of(p)}, keep=1)
        return True

    def show(self, states) -> None:
        pass

    def where(self, states) -> str:
        return f"{self.args.state}/<program>"

    def keep(self, states, saved: bool, why: str) -> None:
        print(f"\n{why}: {'the states are in ' + str(self.args.state) if saved else 'no state saved'}", flush=True)

    def close(self) -> None:
        for loggers in self.loggers.values():
            for logger in loggers:
                logger.close()


def run_pilco(cmd: SimCommand, env, args) -> None:
    """PILCO's seeds one after another (or only --only-seed), each until the env-step budget is
    spent. The binned CSV is rewritten after every iteration with the epochs completed so far."""
    budget = args.epochs * args.steps
    for s, key in enumerate(jax.random.split(jax.random.key(2026), args.seeds)):
        if args.only_seed is not None and s != args.only_seed:
            continue
        runner = SimPilco(env, cmd.pilco, cmd.pilco_algo).runner(0)
        state, iterations, t0 = runner.init(key), [], time.perf_counter()
        raw = MetricsLogger(args.out / "pilco" / "iterations", name=f"seed{s}", tensorboard=False)
        while runner.env_steps_of(state) < budget:
            state, metrics = runner.epoch(state)
            iterations.append(metrics)
            raw.log(metrics)
            done = min(metrics["env_steps"] // args.steps, args.epochs)
            atomic_write_text(args.out / "pilco" / f"seed{s}.csv", rows_to_csv(per_epoch(iterations, args.steps, done)))
            print(
                f"pilco  seed {s} iteration {metrics['epoch']:3d}  env steps {metrics['env_steps']:6d}  "
                f"return {metrics['train_return']:8.2f}  {time.perf_counter() - t0:6.0f} s",
                flush=True,
            )
        raw.close()


def plot(out: pathlib.Path, mode: str = "tracking") -> None:
    """The paper's figures (PDF and PNG) from the raw per-seed CSVs: every seed's curve, the mean over
    seeds against env steps with a bootstrap 95% band (ipk_jax.plot), and return_table.md."""
    from ipk_jax.agents.ipk.equations import ZetaConfig
    from ipk_jax.plot import figure, find_runs, kl_line, series_for

    runs = {
        p.name: sorted(p.glob("seed*.csv")) for p in sorted(out.iterdir()) if p.is_dir() and list(p.glob("seed*.csv"))
    }
    groups, _ = find_runs([out])  # the same runs, keyed by their legend entries
    label = {"tracking": "Mode I", "distance": "Mode II"}[mode]
    ipk = {name: paths for name, paths in groups.items() if name.startswith("IPK-MBPO")}
    ret = "return (sum of rewards per episode)"

    def draw(name, series, ylabel, title, **kw):
        if series:
            figure(series, out / name, ylabel, title=f"{title} ({label})", raw=True, **kw)  # every seed's curve too

    draw("eval_return", series_for(groups, "eval_return"), f"evaluation {ret}", "deterministic evaluation")
    draw(
        "eval_actor_return",
        [(f"{n} (actor alone)", p, "eval_actor_return") for n, p in ipk.items()]
        + [(n, p, "eval_return") for n, p in ipk.items()],
        f"evaluation {ret}",
        "IPK-MBPO: fused and actor alone",
    )
    draw(
        "task_length",
        series_for(groups, "eval_task_length", actor=False),
        "evaluation task length (control steps)",
        "task length",
    )
    draw(
        "train_return",
        series_for(groups, "train_return", actor=False),
        f"training {ret}",
        "training episodes after the initial exploration",
    )
    # The variants run the default ζ rule's D0 (experiments/results/*/setup-*.json hold no other).
    draw(
        "kl",
        [(n, p, "kl") for n, p in ipk.items()],
        "KL(G_bas ‖ G_gau) per epoch (nats)",
        "IPK-MBPO: KL to the prior",
        hline=kl_line(ZetaConfig().d0),
    )
    draw("zeta", [(n, p, "zeta_bas") for n, p in ipk.items()], "ζ_bas (weight of the prior, 0 to 1)", "IPK-MBPO: ζ_bas")
    learners = {n: p for n, p in groups.items() if n not in ("Basic controller", "PILCO")}
    draw(
        "q_vs_mc",
        [(n, p, "eval_q0") for n, p in learners.items()],
        "Q(s₀, a₀) at evaluation starts (return units)",
        "critics' estimate at the evaluation starts",
    )
    draw(
        "mc_return",
        [(n, p, "eval_mc_return0") for n, p in learners.items()],
        "discounted return from s₀ (return units)",
        "what followed the evaluation starts",
    )
    atomic_write_text(
        out / "return_table.md", return_table(runs, "eval_return") + "\n" + return_table(runs, "train_return")
    )
    print((out / "return_table.md").read_text(), end="")
    print(f"wrote the figures and return_table.md in {out}")


def return_table(runs: dict, y: str) -> str:
    """Markdown table of `y` per epoch: mean over seeds (min-max), one column a variant."""
    stats = {name: mean_spread(paths, "epoch", y) for name, paths in runs.items()}
    stats = {name: s for name, s in stats.items() if s["n"]}
    epochs = sorted({int(x) for s in stats.values() for x in s["x"]})
    lines = [
        f"{y}, mean over seeds (min to max):",
        "",
        "| epoch | " + " | ".join(f"{n} (n={s['n']})" for n, s in stats.items()) + " |",
        "|---:|" + "---:|" * len(stats),
    ]
    for e in epochs:
        cells = []
        for s in stats.values():
            i = np.flatnonzero(s["x"] == e)
            cells.append(f"{s['mean'][i[0]]:.0f} ({s['min'][i[0]]:.0f} to {s['max'][i[0]]:.0f})" if len(i) else "")
        lines.append(f"| {e} | " + " | ".join(cells) + " |")
    lines.append("| mean | " + " | ".join(f"{np.nanmean(s['mean']):.0f}" for s in stats.values()) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
