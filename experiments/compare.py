"""The paper's comparison on the simulator (Mode I): basic controller, SAC, MBPO, PILCO and IPK-MBPO
with the same env-step budget, several seeds each, figures drawn from the raw logs.

  python experiments/compare.py [--epochs 10] [--steps 1000] [--seeds 3]
                                [--algos basic sac mbpo pilco ipk] [--prior runs/.../prior.json]
                                [--out experiments/results]

The jitted trainers (basic, SAC, MBPO, IPK-MBPO) run their seeds vmapped in one program. PILCO
runs host-side iterations (fit the GP, optimise the policy, one real episode) one seed after
another until the budget is spent; its per-iteration log is kept in <out>/pilco/iterations/ and
binned into the same 1000-step epochs (episodes that ended in each) for the figures.

Writes <out>/<algo>/seed<k>.csv per run, <out>/return.png, task_length.png, kl.png, zeta.png
with mean and min-max band over seeds, and <out>/return_table.md (mean and min-max per epoch). No rescaling: the curves are the logged per-epoch means.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

from ipk_jax import compile_cache

compile_cache.enable(os.environ.get("IPK_JAX_CACHE"))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from ipk_jax.agents.ensemble import EnsembleConfig  # noqa: E402
from ipk_jax.agents.pilco import PilcoConfig  # noqa: E402
from ipk_jax.agents.sac import SACConfig  # noqa: E402
from ipk_jax.algos.basic import BasicAlgo  # noqa: E402
from ipk_jax.algos.ipk import IPKAlgo, IPKConfig  # noqa: E402
from ipk_jax.algos.mbpo import MBPOAlgo, MBPOConfig  # noqa: E402
from ipk_jax.algos.pilco import PilcoAlgoConfig, SimPilco, per_epoch  # noqa: E402
from ipk_jax.algos.sac import SACAlgo, SACAlgoConfig  # noqa: E402
from ipk_jax.envs import ContinuumEnv, EnvConfig  # noqa: E402
from ipk_jax.priors import calibrate  # noqa: E402
from ipk_jax.rollout import calibration_fns  # noqa: E402
from ipk_jax.run_loop import host_scalars  # noqa: E402
from ipk_jax.rundir import MetricsLogger, atomic_write_text, mean_spread, plot_mean_spread, rows_to_csv  # noqa: E402
from ipk_jax.trainer import TrainConfig, Trainer  # noqa: E402

ALGOS = ("basic", "sac", "mbpo", "pilco", "ipk")


def make_algo(name, table, env, args):
    sac, base = SACConfig(), SACAlgoConfig(updates_per_step=args.updates, replay_capacity=args.epochs * args.steps)
    mbpo = MBPOConfig(rollout_batch=args.rollout_batch, epoch_length=args.steps)
    if name == "basic":
        return BasicAlgo(table, env.obs_size, env.action_size)
    if name == "sac":
        return SACAlgo(sac, base, env.obs_size, env.action_size)
    if name == "mbpo":
        return MBPOAlgo(sac, base, EnsembleConfig(), mbpo, env.obs_size, env.action_size)
    return IPKAlgo(sac, base, EnsembleConfig(), mbpo, IPKConfig(), table, env.obs_size, env.action_size)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--steps", type=int, default=1000, help="env steps per epoch")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--updates", type=int, default=20, help="G: SAC updates per env step")
    p.add_argument("--rollout-batch", type=int, default=2000)
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    p.add_argument("--prior", type=pathlib.Path, default=None, help="prior.json of a calibration (default: calibrate)")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("experiments/results"))
    p.add_argument("--plot-only", action="store_true", help="redraw the figures from the CSVs in --out")
    p.add_argument("--only-seed", type=int, default=None,
                   help="PILCO: run only this seed index (to run PILCO's seeds in parallel processes)")
    args = p.parse_args()
    if args.plot_only:
        return plot(args.out)
    if args.only_seed is not None and not 0 <= args.only_seed < args.seeds:
        p.error(f"--only-seed must be in [0, {args.seeds - 1}] (--seeds {args.seeds}), got {args.only_seed}")

    env = ContinuumEnv(EnvConfig())
    if args.prior is not None:
        table = np.asarray(json.loads(args.prior.read_text())["table"], np.float32)
    else:
        table = calibrate(*calibration_fns(env, jax.random.key(0))).table
    table = tuple(tuple(float(x) for x in row) for row in table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "setup.json").write_text(json.dumps({**{k: str(v) for k, v in vars(args).items()}, "table": table,
                                                     "device": jax.devices()[0].device_kind}, indent=2))
    for name in args.algos:
        if name == "pilco":
            run_pilco(env, args)
            continue
        trainer = Trainer(env, make_algo(name, table, env, args), TrainConfig(steps_per_epoch=args.steps, eval_episodes=0))
        init, epoch = jax.jit(jax.vmap(trainer.init)), jax.jit(trainer.batched_epoch)
        state = init(jax.random.split(jax.random.key(2026), args.seeds))
        loggers = [MetricsLogger(args.out / name, name=f"seed{s}", tensorboard=False) for s in range(args.seeds)]
        t0 = time.perf_counter()
        for e in range(args.epochs):
            state, metrics = epoch(state)
            metrics = jax.device_get(metrics)
            for s, logger in enumerate(loggers):
                logger.log(host_scalars(jax.tree.map(lambda x: x[s], metrics)))
            ret = np.asarray(metrics["train_return"])
            print(f"{name:6s} epoch {e + 1:2d}  return {np.nanmean(ret):8.2f} (seeds {np.round(ret, 1).tolist()})  "
                  f"{time.perf_counter() - t0:6.0f} s", flush=True)
        for logger in loggers:
            logger.close()
    plot(args.out)


def run_pilco(env, args) -> None:
    """PILCO's seeds one after another (or only --only-seed), each until the env-step budget is
    spent. The binned CSV is rewritten after every iteration with the epochs completed so far."""
    budget = args.epochs * args.steps
    for s, key in enumerate(jax.random.split(jax.random.key(2026), args.seeds)):
        if args.only_seed is not None and s != args.only_seed:
            continue
        runner = SimPilco(env, PilcoConfig(), PilcoAlgoConfig()).runner(0)
        state, iterations, t0 = runner.init(key), [], time.perf_counter()
        raw = MetricsLogger(args.out / "pilco" / "iterations", name=f"seed{s}", tensorboard=False)
        while runner.env_steps_of(state) < budget:
            state, metrics = runner.epoch(state)
            iterations.append(metrics)
            raw.log(metrics)
            done = min(metrics["env_steps"] // args.steps, args.epochs)
            atomic_write_text(args.out / "pilco" / f"seed{s}.csv", rows_to_csv(per_epoch(iterations, args.steps, done)))
            print(f"pilco  seed {s} iteration {metrics['epoch']:3d}  env steps {metrics['env_steps']:6d}  "
                  f"return {metrics['train_return']:8.2f}  {time.perf_counter() - t0:6.0f} s", flush=True)
        raw.close()


def plot(out: pathlib.Path) -> None:
    """The paper's three figures from the raw per-seed CSVs: mean line, min-max band."""
    runs = {name: sorted((out / name).glob("seed*.csv")) for name in ALGOS if (out / name).exists()}
    plot_mean_spread(runs, out / "return.png", x="epoch", y="train_return", title="return per epoch (Mode I)")
    plot_mean_spread(runs, out / "task_length.png", x="epoch", y="train_task_length", title="task length per epoch")
    if "ipk" in runs:
        plot_mean_spread({"KL": runs["ipk"]}, out / "kl.png", x="epoch", y="kl", title="IPK: mean KL per epoch")
        plot_mean_spread({"zeta_bas": runs["ipk"]}, out / "zeta.png", x="epoch", y="zeta_bas", title="IPK: zeta_bas per epoch")
    atomic_write_text(out / "return_table.md", return_table(runs))
    print((out / "return_table.md").read_text(), end="")
    print(f"wrote the figures and return_table.md in {out}")


def return_table(runs: dict) -> str:
    """Markdown table of the training return per epoch: mean over seeds (min-max), one column an algo."""
    stats = {name: mean_spread(paths, "epoch", "train_return") for name, paths in runs.items()}
    stats = {name: s for name, s in stats.items() if s["n"]}
    epochs = sorted({int(x) for s in stats.values() for x in s["x"]})
    lines = ["| epoch | " + " | ".join(f"{n} (n={s['n']})" for n, s in stats.items()) + " |",
             "|---:|" + "---:|" * len(stats)]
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
