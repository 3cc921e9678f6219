"""Batched sweeps of IPK-MBPO over D0, ζ and seeds, as one compiled program (SPEC §8).

  python -m ipk_jax.sweep --d0 -3 -2 -1.5 -1 --zeta-rule fixed --zeta 0.2 0.5 0.8 --seeds 3

The cross product of the values is stacked along one batch axis, `vmap`-ed through the trainer's
pure `init` and `epoch`, and sharded across all local devices with `jax.sharding` (pad to a
multiple of the device count). Writes one metrics CSV per configuration, a summary CSV and plots
of mean ± spread over seeds.
"""
from __future__ import annotations

import dataclasses
import itertools
import pathlib
import sys
import time

import tyro

from ipk_jax.train import SimCommand


@dataclasses.dataclass(frozen=True)
class SweepCommand:
    """Sweep IPK-MBPO's D0 and ζ over seeds in one vmapped, sharded program."""

    d0: tuple[float, ...] = (-1.5,)
    """Target divergences D0 to sweep."""
    zeta: tuple[float, ...] = (0.5,)
    """Fixed ζ_bas values to sweep (used when --zeta-rule fixed)."""
    zeta_rule: str = "dual"
    """ζ rule for every configuration: dual, tanh or fixed."""
    seeds: int = 2
    """Seeds per configuration."""
    sim: SimCommand = SimCommand()
    """Everything else, as for `python -m ipk_jax.train sim` (algo is ipk)."""

    def __post_init__(self):
        if self.seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        if not self.d0 or not self.zeta:
            raise ValueError("d0 and zeta need at least one value each")
        from ipk_jax.agents.ipk import ZETA_RULES

        if self.zeta_rule not in ZETA_RULES:
            raise ValueError(f"zeta_rule must be one of {list(ZETA_RULES)}, got {self.zeta_rule!r}")

    def effective_sim(self) -> SimCommand:
        """The run config every configuration shares: IPK, with this sweep's ζ rule."""
        zeta = dataclasses.replace(self.sim.ipk.zeta, zeta_rule=self.zeta_rule)
        return dataclasses.replace(self.sim, algo="ipk", ipk=dataclasses.replace(self.sim.ipk, zeta=zeta))

    def grid(self) -> list[dict]:
        zetas = self.zeta if self.zeta_rule == "fixed" else (None,)
        return [{"d0": d0, "zeta": z, "seed": s} for d0, z, s in itertools.product(self.d0, zetas, range(self.seeds))]


def config_name(point: dict) -> str:
    zeta = "" if point["zeta"] is None else f"_zeta{point['zeta']:g}"
    return f"d0{point['d0']:g}{zeta}"


def stack_params(algo, points: list[dict]):
    """The traced ζ parameters of every configuration, stacked along a leading axis."""
    import jax.numpy as jnp

    from ipk_jax.agents.ipk import ZetaParams

    base = ZetaParams.from_config(algo.config.zeta)
    d0 = jnp.asarray([p["d0"] for p in points], jnp.float32)
    zeta = jnp.asarray([base.zeta_fixed if p["zeta"] is None else p["zeta"] for p in points], jnp.float32)
    n = len(points)
    return base.replace(d0=d0, zeta_fixed=zeta, zeta_lr=jnp.full(n, base.zeta_lr), zeta_init=jnp.full(n, base.zeta_init))


def make_sweep(cmd: SweepCommand, table):
    """(trainer, batched init, batched epoch, sharding) for the sweep's grid."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.algos.factory import make_algo
    from ipk_jax.trainer import Trainer

    sim = cmd.effective_sim()
    env = ContinuumEnv(sim.env)
    algo = make_algo(sim, env.obs_size, env.action_size, table)
    trainer = Trainer(env, algo, sim.train)
    mesh = Mesh(jax.devices(), ("runs",))
    sharding = NamedSharding(mesh, PartitionSpec("runs"))
    init = jax.jit(jax.vmap(trainer.init), out_shardings=sharding)
    epoch = jax.jit(trainer.batched_epoch, out_shardings=(sharding, sharding))
    return trainer, init, epoch, sharding


def run_sweep(cmd: SweepCommand) -> pathlib.Path:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.run_loop import host_scalars
    from ipk_jax.rundir import MetricsLogger, RunDir, plot_mean_spread
    from ipk_jax.train import calibrated_prior

    sim = cmd.effective_sim()
    run = RunDir(sim.run.dir) if sim.run.dir else RunDir.create(sim.run.root, "sweep")
    run.write_json("config.json", cmd)
    points = cmd.grid()
    devices = jax.device_count()
    padded = points + [points[-1]] * (-len(points) % devices)  # whole shards; extra rows dropped
    print(f"run directory: {run.path}\n{len(points)} configurations on {devices} device(s)", flush=True)

    table = calibrated_prior(sim, ContinuumEnv(sim.env), run)
    trainer, init, epoch, sharding = make_sweep(cmd, table)
    keys = jnp.stack([jax.random.key(sim.run.seed + p["seed"]) for p in padded])
    params = stack_params(trainer.algo, padded)
    keys, params = jax.device_put((keys, params), sharding)
    print("compiling the batched training epoch...", flush=True)
    state = init(keys, params)
    loggers = [MetricsLogger(run.path / config_name(p) / f"seed{p['seed']}") for p in points]
    steps = sim.train.steps_per_epoch
    with tqdm(total=sim.train.epochs * steps, unit="step", desc=f"sweep x{len(points)}",
              disable=not sim.run.progress) as bar:
        for _ in range(sim.train.epochs):
            t0 = time.perf_counter()
            state, metrics = epoch(state)
            metrics = jax.device_get(metrics)
            elapsed = time.perf_counter() - t0
            for i, logger in enumerate(loggers):
                row = host_scalars(jax.tree.map(lambda x: x[i], metrics))
                row.update(points[i], steps_per_s=steps * len(points) / elapsed)
                row.pop("zeta") if row["zeta"] is None else None
                logger.log(row)
            bar.update(steps)
    for logger in loggers:
        logger.close()

    summary = []
    groups: dict[str, list] = {}
    for p, logger in zip(points, loggers):
        groups.setdefault(config_name(p), []).append(logger.csv_path)
        last = logger.rows[-1]
        summary.append({"config": config_name(p), **{k: v for k, v in p.items() if v is not None},
                        "final_train_return": last.get("train_return"), "final_kl": last.get("kl"),
                        "final_zeta_bas": last.get("zeta_bas"), "final_task_length": last.get("train_task_length")})
    run.write_csv("summary.csv", summary)
    for y in ("train_return", "kl", "zeta_bas", "train_task_length"):
        plot_mean_spread(groups, run.path / f"sweep_{y}.png", x="env_steps", y=y, title=f"{y}: mean, min-max over seeds")
    print(f"wrote {run.path / 'summary.csv'} and the sweep_*.png plots")
    return run.path


def main(argv: list[str] | None = None) -> None:
    from ipk_jax import compile_cache

    try:
        cmd = tyro.cli(SweepCommand, args=argv)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    compile_cache.enable()
    run_sweep(cmd)


if __name__ == "__main__":
    main()
