"""PILCO for the paper's comparison, as a variant beside experiments/paper.py's.

  python experiments/pilco_runs.py [--seeds 0 1 2] [--modes tracking distance] [--epochs 30]
                                   [--eval-episodes 4] [--out experiments/results/paper]
                                   [--set pilco.horizon=10 ...]

PILCO is a host loop (GP fit, analytic policy optimisation, one real episode), not a member of the
compiled comparison, so it runs here, one (mode, seed) after another; run pieces side by side with
different --seeds or --modes into the same --out. One epoch is one PILCO iteration: the first is
`pilco_algo.initial_episodes` random episodes, each later one fits the GP, improves the policy and
runs one real episode of at most env.task_length (300) env steps, so PILCO's env steps per epoch
are at most 300 where the other variants' are 1000 (the env_steps column says how many).

After epoch e (0-based) of seed k the policy is evaluated deterministically on the routes of
`ipk_jax.experiment.eval_key(k, e)`, exactly as the other variants (`SimPilco.evaluate`: the same
start states and waypoints, the same columns), so its rows pair with theirs by seed and epoch.

Writes <out>/<mode>/pilco/seed<k>.csv (epoch, env_steps, eval_return, eval_completion_rate,
eval_episode_returns, ... and PILCO's own diagnostics, iteration_s and eval_s: the seconds of the
iteration and of its evaluation), <out>/<mode>/setup-pilco.json (the resolved command, seeds,
device, commit) and <out>/pilco_timing.json (per run: seconds per iteration, where they went).

Measured on the 2-core development CPU (shared), `--seeds 1 --modes distance --epochs 6`: 54 s for
iteration 0 (one random episode; the env's and the evaluation's compiles), 84 s for iterations 1
and 2 (the exact GP's, then FITC's, fit and policy optimisation compiled), then 35–47 s (fit
19–31 s: 300 Adam steps of FITC on the growing data; optimisation 7–11 s; evaluation, 4 episodes
of 300 host-stepped env steps, 4–7 s). The GP fit dominates once compiled, and grows with the rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np

EXPERIMENTS = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(EXPERIMENTS))
from paper import MODES, commit  # noqa: E402  (the comparison's modes and commit record)

from ipk_jax import compile_cache  # noqa: E402


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--epochs", type=int, default=30, help="PILCO iterations (one evaluation after each)")
    p.add_argument("--eval-episodes", type=int, default=4, help="as experiments/paper.py's")
    p.add_argument("--out", type=pathlib.Path, default=EXPERIMENTS / "results" / "paper")
    p.add_argument("--set", nargs="+", default=[], metavar="SECTION.FIELD=JSON", help="e.g. pilco.horizon=10")
    args = p.parse_args(argv)
    if args.epochs < 1 or args.eval_episodes < 1:
        p.error("--epochs and --eval-episodes must be >= 1")
    args.common = {}
    for item in args.set:
        field, eq, value = item.partition("=")
        if not eq or "." not in field:
            p.error(f"--set {item}: write SECTION.FIELD=VALUE, e.g. pilco.horizon=10")
        args.common[field] = json.loads(value)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    return args


def command(args, mode: str, seed: int):
    """`train sim --algo pilco` in `mode` with `seed`, resolved, with --set on top."""
    from ipk_jax.agents.registry import resolve
    from ipk_jax.commands import RunConfig, SimCommand
    from ipk_jax.envs.continuum import EnvConfig
    from ipk_jax.family import with_overrides
    from ipk_jax.loops.sim import TrainConfig

    cmd = SimCommand(
        algo="pilco",
        env=EnvConfig(mode=mode),
        train=TrainConfig(epochs=args.epochs, eval_episodes=args.eval_episodes),
        run=RunConfig(seed=seed, progress=False),
    )
    return resolve(with_overrides(cmd, args.common))


class CsvSink:
    """The records of one run (the sink of `ipk_jax.experiment.run`): a row per epoch in
    <folder>/seed<k>.csv, the iteration's seconds; no checkpoints (a run is minutes to hours, and
    a stopped one is run again)."""

    def __init__(self, folder: pathlib.Path, seed: int):
        self.folder, self.seed = folder, seed
        self.seconds: list[float] = []
        self.rows: list[dict] = []

    def start(self, experiment, state):
        from ipk_jax.metrics_log import MetricsLogger

        self.logger = MetricsLogger(self.folder, name=f"seed{self.seed}", step_key="epoch", tensorboard=False)
        self.name = experiment.name
        return state

    def log(self, state, metrics: dict, seconds: float) -> None:
        from ipk_jax.loops.epochs import host_scalars

        self.seconds.append(seconds)
        row = host_scalars({**metrics, "iteration_s": seconds})
        self.rows.append(row)
        self.logger.log(row)

    def save(self, state) -> bool:
        return False

    def show(self, state) -> None:
        r = self.rows[-1]
        print(
            f"{self.name} seed {self.seed} epoch {int(r['epoch'])}: eval {r['eval_return']:.1f}, "
            f"env steps {int(r['env_steps'])}, {r['iteration_s']:.1f} s (fit {r.get('fit_seconds', 0):.1f}, "
            f"optimise {r.get('optimise_seconds', 0):.1f}, evaluation {r['eval_s']:.1f})",
            flush=True,
        )

    def where(self, state) -> str:
        return "nowhere (PILCO runs keep no checkpoints)"

    def keep(self, state, saved: bool, why: str) -> None:
        print(f"{why}: {len(self.rows)} epochs are in {self.folder}/seed{self.seed}.csv", flush=True)

    def close(self) -> None:
        if hasattr(self, "logger"):
            self.logger.close()


def timed(evaluate):
    """`evaluate` with its seconds in the row (eval_s): what the evaluation adds to an iteration."""

    def run(state, key):
        t0 = time.perf_counter()
        return {**evaluate(state, key), "eval_s": time.perf_counter() - t0}

    return run


def run_one(args, mode: str, seed: int, device: str, revision: str) -> dict:
    from ipk_jax.experiment import Experiment, made_env, sim_epoch_runner
    from ipk_jax.experiment import run as run_experiment
    from ipk_jax.records import atomic_write_text, to_jsonable

    cmd = command(args, mode, seed)
    folder = args.out / mode / "pilco"
    folder.mkdir(parents=True, exist_ok=True)
    path = args.out / mode / "setup-pilco.json"
    seeds = sorted({seed, *(json.loads(path.read_text()).get("seeds", []) if path.is_file() else [])})
    setup = {
        "variant": "pilco",
        "mode": mode,
        "seeds": seeds,
        "epoch": "one PILCO iteration (the first: random episodes)",
        "command": to_jsonable(cmd),
        "device": device,
        "commit": revision,
    }
    atomic_write_text(path, json.dumps(setup, indent=2) + "\n")
    runner = sim_epoch_runner(cmd, made_env(cmd))
    runner = dataclasses.replace(runner, evaluate=timed(runner.evaluate))
    sink = CsvSink(folder, seed)
    t0 = time.perf_counter()
    run_experiment(Experiment(f"pilco-{mode}", runner, cmd.train.epochs, seed), sink)
    later = sink.rows[1:]  # iteration 0 is random episodes only: no fit, no optimisation
    mean = lambda k: float(np.mean([r[k] for r in later])) if later else None  # noqa: E731
    return {
        "mode": mode,
        "seed": seed,
        "epochs": len(sink.rows),
        "wall_s": time.perf_counter() - t0,
        "iteration_s": sink.seconds,
        "iteration_s_mean_after_first": mean("iteration_s"),
        "fit_s_mean": mean("fit_seconds"),
        "optimise_s_mean": mean("optimise_seconds"),
        "eval_s_mean": mean("eval_s"),
    }


def main(argv=None) -> None:
    args = parse(argv)
    compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))
    import jax

    from ipk_jax.records import atomic_write_text

    device = f"{jax.devices()[0].device_kind} ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
    revision = commit()
    path = args.out / "pilco_timing.json"
    timing = json.loads(path.read_text()) if path.is_file() else {"runs": []}
    for mode in args.modes:
        for seed in args.seeds:
            got = run_one(args, mode, seed, device, revision)
            timing["runs"] = [r for r in timing["runs"] if (r["mode"], r["seed"]) != (mode, seed)] + [
                {**got, "device": device, "commit": revision, "command": " ".join(["python", __file__, *args.argv])}
            ]
            atomic_write_text(path, json.dumps(timing, indent=2) + "\n")
            print(
                f"pilco {mode} seed {seed}: {got['epochs']} iterations in {got['wall_s']:.0f} s; after the first "
                f"{got['iteration_s_mean_after_first'] or 0:.1f} s each (fit {got['fit_s_mean'] or 0:.1f}, "
                f"optimise {got['optimise_s_mean'] or 0:.1f}, evaluation {got['eval_s_mean'] or 0:.1f})",
                flush=True,
            )


if __name__ == "__main__":
    main()
