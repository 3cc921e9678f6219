"""Batched sweeps of IPK-MBPO over D0, ζ and seeds, as one compiled program (docs/method.md §8).

  python -m ipk_jax.sweep --d0 -3 -2 -1.5 -1 --zeta-rule fixed --zeta 0.2 0.5 0.8 --seeds 3
  python -m ipk_jax.sweep --d0 -3 -2 -1.5 -1 -0.5 --fixed-zeta 0.2 0.5 0.8 --seeds 5   # both, one program

A front end of the engine for many runs (`ipk_jax.family`): every configuration (D0, ζ, seed) is
a member, IPK-MBPO's command with `ipk.zeta.d0` and `ipk.zeta.zeta_fixed` replaced, and the
members run as one program laid out over the local devices (on the CPU a `lax.map` over vmapped
chunks, `--chunk`, that keeps jaxlib's batched Cholesky on its inline path: see
`ipk_jax.family`). After every epoch each run's deterministic policies (the fused controller, the
actor alone, the prior) are evaluated on `sim.train.eval_episodes` routes drawn from its seed and
the epoch, as `train sim` and experiments/paper.py draw them, so seed k pairs with the comparison's
seed k. Writes one metrics CSV per configuration, a summary CSV and plots of mean ± spread over
seeds.

With `--distributed` each of several processes (`jax.distributed`; SLURM and the other launchers
it detects, or --coordinator/--num-processes/--process-id) runs the members of its share of the
configurations on its local devices; the run directory must be on a filesystem they share.
Process 0 writes the config, the prior, the summary and the plots; each process writes its
configurations' CSVs.
"""

from __future__ import annotations

import dataclasses
import itertools
import pathlib

import tyro

from ipk_jax.commands import SimCommand


@dataclasses.dataclass(frozen=True)
class SweepCommand:
    """Sweep IPK-MBPO's D0 and ζ over seeds in one vmapped, sharded program."""

    d0: tuple[float, ...] = (-1.5,)
    """Target divergences D0 to sweep."""
    zeta: tuple[float, ...] = (0.5,)
    """Fixed ζ_bas values to sweep (used when --zeta-rule fixed)."""
    zeta_rule: str = "dual"
    """ζ rule for every configuration: dual, tanh or fixed."""
    fixed_zeta: tuple[float, ...] = ()
    """Fixed ζ_bas values run beside the rule's configurations, in the same program, at the D0 of
    --sim.ipk.zeta.d0 (which enters the reward, r − ζ_bas (KL + D0)); not with --zeta-rule fixed."""
    seeds: int = 2
    """Seeds per configuration."""
    chunk: int = 0
    """Configurations vmapped together per device; more run as a lax.map over chunks. 0: all of
    them on a GPU or TPU, and on the CPU the most whose MJX batch jaxlib's Cholesky runs inline."""
    distributed: bool = False
    """Run over several processes with jax.distributed (each its share of the configurations);
    the coordinator is detected (SLURM, Open MPI, ...) unless --coordinator is given."""
    coordinator: str | None = None
    """host:port of process 0's coordinator (with --distributed; also set the two below)."""
    num_processes: int | None = None
    """Processes in the run (with --coordinator)."""
    process_id: int | None = None
    """This process's index, 0 .. num_processes - 1 (with --coordinator)."""
    sim: SimCommand = SimCommand()
    """Everything else, as for `python -m ipk_jax.train sim` (algo is ipk)."""

    def __post_init__(self):
        if self.seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        if self.chunk < 0:
            raise ValueError(f"chunk must be >= 0 (0: automatic), got {self.chunk}")
        manual = (self.coordinator, self.num_processes, self.process_id)
        if any(v is not None for v in manual) and (not self.distributed or None in manual):
            raise ValueError("coordinator, num_processes and process_id go together, with distributed")
        if self.num_processes is not None and not 0 <= self.process_id < self.num_processes:
            raise ValueError(f"process_id must be in 0 .. {self.num_processes - 1}, got {self.process_id}")
        if not self.d0 or not self.zeta:
            raise ValueError("d0 and zeta need at least one value each")
        if self.fixed_zeta and self.zeta_rule == "fixed":
            raise ValueError("fixed_zeta goes beside the dual or tanh rule; with zeta_rule fixed, sweep --zeta")
        # settings of `sim` a sweep would ignore are refused, not dropped
        if self.sim.algo != "ipk":
            raise ValueError(
                f"sim.algo={self.sim.algo!r}: a sweep trains IPK-MBPO over D0 and zeta; leave sim.algo at 'ipk'"
            )
        if self.sim.resume is not None:
            raise ValueError("sim.resume: a sweep does not resume; run it again into a new --sim.run.dir")
        from ipk_jax.agents.ipk.equations import ZETA_RULES

        if self.zeta_rule not in ZETA_RULES:
            raise ValueError(f"zeta_rule must be one of {list(ZETA_RULES)}, got {self.zeta_rule!r}")

    def effective_sim(self) -> SimCommand:
        """The run config every configuration shares: IPK, with this sweep's ζ rule."""
        zeta = dataclasses.replace(self.sim.ipk.zeta, zeta_rule=self.zeta_rule)
        return dataclasses.replace(self.sim, algo="ipk", ipk=dataclasses.replace(self.sim.ipk, zeta=zeta))

    def grid(self) -> list[dict]:
        """Every configuration and seed: {"d0", "zeta" (None: the rule's own ζ_bas), "seed"}."""
        zetas = self.zeta if self.zeta_rule == "fixed" else (None,)
        points = itertools.product(self.d0, zetas, range(self.seeds))
        beside = itertools.product((self.sim.ipk.zeta.d0,), self.fixed_zeta, range(self.seeds))
        return [{"d0": d0, "zeta": z, "seed": s} for d0, z, s in [*points, *beside]]


def config_name(point: dict) -> str:
    zeta = "" if point["zeta"] is None else f"_zeta{point['zeta']:g}"
    return f"d0{point['d0']:g}{zeta}"


def members_of(cmd: SweepCommand, points: list[dict]) -> list:
    """The configurations as `ipk_jax.family.Member`s: IPK-MBPO with the point's D0 (and fixed ζ),
    seeded `sim.run.seed + seed`, evaluated as `sim.train.eval_episodes` says."""
    from ipk_jax.family import Member, with_overrides

    sim = cmd.effective_sim()
    members = []
    for p in points:
        zeta = {} if p["zeta"] is None else {"ipk.zeta.zeta_rule": "fixed", "ipk.zeta.zeta_fixed": p["zeta"]}
        cmd_p = with_overrides(sim, {"ipk.zeta.d0": p["d0"], **zeta})
        members.append(Member(config_name(p), cmd_p, sim.run.seed + p["seed"]))
    return members


def _broadcast(value, size: int):
    """Process 0's `value` (a float32 array of `size` numbers), on every process."""
    import numpy as np
    from jax.experimental import multihost_utils

    raw = np.zeros(size, np.float32) if value is None else np.asarray(value, np.float32).ravel()
    return np.asarray(multihost_utils.broadcast_one_to_all(raw))


def _broadcast_path(path: pathlib.Path | None) -> pathlib.Path:
    """Process 0's path, on every process."""
    import numpy as np

    raw = np.zeros(4096, np.float32)
    if path is not None:
        encoded = str(path).encode()
        raw[: len(encoded)] = np.frombuffer(encoded, np.uint8)
    raw = _broadcast(raw, 4096).astype(np.uint8)
    return pathlib.Path(bytes(raw[raw > 0]).decode())


class SweepSink:
    """A sweep's records (the sink of `ipk_jax.experiment.run`): process 0 writes the config (the
    sweep with its resolved run config) and the prior; each process writes its configurations'
    metrics rows, <dir>/<config>/seed<k>/metrics.csv. A sweep keeps no checkpoints."""

    def __init__(self, run, programs, point_of: dict, first: bool, wandb: bool, progress: bool):
        self.run, self.programs, self.point_of = run, programs, point_of
        self.first, self.wandb, self.progress = first, wandb, progress
        self.loggers, self.bar, self.done = {}, None, 0

    def start(self, experiment, state):
        from tqdm import tqdm

        from ipk_jax.metrics_log import MetricsLogger

        if self.first:
            self.run.write_json("config.json", experiment.cmd)
            self.run.record_prior(experiment.prior)
        self.loggers = {
            p.name: [
                MetricsLogger(self.run.path / m.variant / f"seed{self.point_of[m]['seed']}", wandb=self.wandb)
                for m in p.members
            ]
            for p in self.programs
        }
        self.steps = experiment.runner.steps_per_epoch
        self.bar = tqdm(
            total=experiment.epochs * self.steps,
            unit="step",
            desc=f"sweep x{len(self.point_of)}",
            disable=not self.progress,
        )
        return state

    def log(self, state, metrics: dict, seconds: float) -> None:
        import jax

        from ipk_jax.loops.epochs import host_scalars

        for p in self.programs:
            for i, (m, logger) in enumerate(zip(p.members, self.loggers[p.name])):
                row = host_scalars(jax.tree.map(lambda x: x[i], metrics[p.name]))
                row.update(self.point_of[m], steps_per_s=self.steps * len(self.point_of) / seconds)
                row.pop("zeta") if row["zeta"] is None else None
                logger.log(row)
        self.done += 1

    def save(self, state) -> bool:
        return False

    def show(self, state) -> None:
        self.bar.update(self.steps)

    def where(self, state) -> str:
        return "not saved (a sweep keeps no checkpoints)"

    def keep(self, state, saved: bool, why: str) -> None:
        print(f"\n{why} after epoch {self.done}: its rows are written; a sweep keeps no checkpoints", flush=True)

    def close(self) -> None:
        for loggers in self.loggers.values():
            for logger in loggers:
                logger.close()
        if self.bar is not None:
            self.bar.close()


def run_sweep(cmd: SweepCommand) -> pathlib.Path:
    import jax
    from jax.experimental import multihost_utils

    from ipk_jax import family
    from ipk_jax.agents.registry import resolve
    from ipk_jax.exits import INTERRUPTED
    from ipk_jax.experiment import Experiment, prior_of, run
    from ipk_jax.rundir import Prior, RunDir, opened_run_dir

    sim = cmd.effective_sim()
    points = cmd.grid()
    mine = family.process_share(points, jax.process_index(), jax.process_count())
    members = members_of(cmd, mine)
    # before anything is written, on every process alike: a chunk the CPU cannot run stops here
    env = family.local_env(sim.env)
    layout = family.env_layout(len(members), env, sim.train.num_envs, cmd.chunk)
    first = jax.process_index() == 0
    run_dir = opened_run_dir(sim, "sweep") if first else None
    prior = prior_of(sim, env) if first else None
    if jax.process_count() > 1:  # the others take process 0's directory and prior
        run_dir = RunDir(_broadcast_path(run_dir.path if first else None))
        table = _broadcast(None if prior is None else prior.table, 8).reshape(4, 2)
        prior = prior if first else Prior(table)
    programs = family.programs(members, prior.table, env, "sweep", cmd.chunk)
    print(
        f"run directory: {run_dir.path}\n{len(points)} configurations; process {jax.process_index()} of "
        f"{jax.process_count()} runs {len(mine)} on {jax.local_device_count()} device(s) as "
        f"{layout.chunks} chunk(s) of {layout.width}",
        flush=True,
    )
    family.compile_all(programs)
    recorded = dataclasses.replace(cmd, sim=resolve(sim))  # what ran
    runner = family.runner(programs)
    experiment = Experiment("sweep", runner, sim.train.epochs, sim.run.seed, cmd=recorded, prior=prior)
    point_of = dict(zip(members, mine))
    sink = SweepSink(run_dir, programs, point_of, first, wandb=sim.run.wandb, progress=sim.run.progress)
    state = run(experiment, sink)
    if runner.epoch_of(state) < sim.train.epochs:  # Ctrl-C
        raise SystemExit(INTERRUPTED)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("ipk_jax.sweep: every configuration written")
    if first:
        write_summary(run_dir, points, cmd.zeta_rule)
    return run_dir.path


EVALUATIONS = ("eval_return", "eval_actor_return", "eval_prior_return")  # fused, actor alone, prior


def write_summary(run, points: list[dict], rule: str) -> None:
    """summary.csv (a row per configuration and seed: its D0, ζ rule, the last epoch's figures, and
    per evaluation the final return and the area under the curve, the mean over epochs) and the
    sweep_<y> figures (the mean over seeds with its bootstrap 95% band), from every configuration's
    metrics CSV."""
    import numpy as np

    from ipk_jax.plot import LABELS, aligned, figure
    from ipk_jax.records import read_csv_rows

    summary = []
    groups: dict[str, list] = {}
    for p in points:
        csv_path = run.path / config_name(p) / f"seed{p['seed']}" / "metrics.csv"
        groups.setdefault(config_name(p), []).append(csv_path)
        rows = read_csv_rows(csv_path)
        last = rows[-1]
        evaluated = {}
        for y in EVALUATIONS:
            values = [float(r[y]) for r in rows if r.get(y) not in (None, "")]
            evaluated[f"final_{y}"] = values[-1] if values else None
            evaluated[f"auc_{y}"] = float(np.mean(values)) if values else None
        zetas = [float(r["zeta_bas"]) for r in rows if r.get("zeta_bas") not in (None, "")]
        summary.append(
            {
                "config": config_name(p),
                "d0": p["d0"],
                "zeta_rule": rule if p["zeta"] is None else "fixed",
                "zeta": p["zeta"],  # empty: the rule's own ζ_bas
                "seed": p["seed"],
                "epochs": len(rows),
                **evaluated,
                "final_train_return": last.get("train_return"),
                "final_kl": last.get("kl"),
                "final_zeta_bas": last.get("zeta_bas"),
                "mean_zeta_bas": float(np.mean(zetas)) if zetas else None,
                "final_task_length": last.get("train_task_length"),
            }
        )
    run.write_csv("summary.csv", summary)
    for y in (*EVALUATIONS, "train_return", "kl", "zeta_bas", "train_task_length"):
        if all(aligned(paths, y) is None for paths in groups.values()):  # e.g. no episode ended yet
            print(f"note: no configuration logged a {y}, so there is no sweep_{y} figure")
            continue
        figure(
            [(name, paths, y) for name, paths in groups.items()],
            run.path / f"sweep_{y}",
            LABELS.get(y, y),
            title=f"{y}: mean over seeds, bootstrap 95% band",
        )
    print(f"wrote {run.path / 'summary.csv'} and the sweep_*.png / .pdf figures")


def main(argv: list[str] | None = None) -> None:
    from ipk_jax import compile_cache
    from ipk_jax.exits import UserError, fail
    from ipk_jax.family import LayoutError

    try:
        cmd = tyro.cli(SweepCommand, args=argv)
    except ValueError as err:
        fail(err)
    compile_cache.enable()
    if cmd.distributed:
        import jax

        jax.distributed.initialize(cmd.coordinator, cmd.num_processes, cmd.process_id)
    try:
        run_sweep(cmd)
    except (LayoutError, UserError) as err:
        fail(err)


if __name__ == "__main__":
    main()
