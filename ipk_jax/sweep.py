"""Batched sweeps of IPK-MBPO over D0, ζ and seeds, as one compiled program (docs/method.md §8).

  python -m ipk_jax.sweep --d0 -3 -2 -1.5 -1 --zeta-rule fixed --zeta 0.2 0.5 0.8 --seeds 3

The cross product of the values is stacked along one batch axis, `vmap`-ed through the trainer's
pure `init` and `epoch`, and sharded across all local devices with `jax.sharding` (pad to a
multiple of the device count). Writes one metrics CSV per configuration, a summary CSV and plots
of mean ± spread over seeds.

On the CPU the batch runs as a `lax.map` over vmapped chunks (`--chunk`): jaxlib 0.10's batched
Cholesky, which every MJX step calls, deadlocks XLA:CPU's thread pool once its batch is split
over the pool (benchmarks/xla_cpu_hang_repro.py). The chunks keep it on its inline path; a
compute-bound CPU loses no throughput by running them one after another.

With `--distributed` each of several processes (`jax.distributed`; SLURM and the other launchers
it detects, or --coordinator/--num-processes/--process-id) runs its share of the configurations
on its local devices; the run directory must be on a filesystem they share. Process 0 writes the
config, the prior, the summary and the plots; each process writes its configurations' CSVs.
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
        zetas = self.zeta if self.zeta_rule == "fixed" else (None,)
        return [{"d0": d0, "zeta": z, "seed": s} for d0, z, s in itertools.product(self.d0, zetas, range(self.seeds))]


def config_name(point: dict) -> str:
    zeta = "" if point["zeta"] is None else f"_zeta{point['zeta']:g}"
    return f"d0{point['d0']:g}{zeta}"


def stack_params(algo, points: list[dict]):
    """The traced ζ parameters of every configuration, stacked along a leading axis, as the
    `Knobs` that `Trainer.init` takes."""
    import jax
    import jax.numpy as jnp

    from ipk_jax.agents.base import Knobs
    from ipk_jax.agents.ipk.equations import ZetaParams

    base = ZetaParams.from_config(algo.config.zeta, algo.config.kl_mode)
    d0 = jnp.asarray([p["d0"] for p in points], jnp.float32)
    zeta = jnp.asarray([base.zeta_fixed if p["zeta"] is None else p["zeta"] for p in points], jnp.float32)
    stacked = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(points),) + x.shape), base)
    return Knobs(zeta=stacked.replace(d0=d0, zeta_fixed=zeta))


class SweepSettingsError(ValueError):
    """Settings this sweep cannot run with (the message names the field and the bound)."""


# jaxlib 0.10's batched CPU LAPACK kernels split a batch over the intra-op pool, and wait on it,
# from this cost (batch x floor(n^3 / 3)) on; see benchmarks/xla_cpu_hang_repro.py.
LAPACK_SPLIT_COST = 200_000


def lapack_inline_batch(n: int) -> int:
    """The most n x n matrices one batched CPU Cholesky runs inline: its chunks are
    max(ceil(batch / threads), ceil(LAPACK_SPLIT_COST / floor(n^3 / 3))), never fewer than the batch."""
    return max(1, -(-LAPACK_SPLIT_COST // max(1, n**3 // 3)))


def chunk_size(chunk: int, platform: str, nv: int, num_envs: int, per_device: int) -> int:
    """Configurations per vmapped chunk. `chunk` 0: all of them on a GPU/TPU, and on the CPU the
    most whose MJX batch (chunk x num_envs) stays on the Cholesky's inline path; a CPU batch past
    that path (which deadlocks) is refused."""
    if platform != "cpu":
        return chunk or per_device
    limit = lapack_inline_batch(nv)
    runs = min(chunk, per_device) if chunk else 1  # configurations in the largest chunk
    if runs * num_envs > limit:
        field = f"chunk={chunk}" if chunk else f"sim.train.num_envs={num_envs}"
        raise SweepSettingsError(
            f"{field}: on the CPU a chunk's MJX batch of {runs} x {num_envs} {nv}x{nv} Cholesky "
            f"factorisations would leave jaxlib's inline path (at most {limit} matrices), which deadlocks "
            f"(benchmarks/xla_cpu_hang_repro.py); chunk x sim.train.num_envs must be <= {limit}"
        )
    return chunk or min(per_device, limit // num_envs)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Runs as a (chunks, width) grid: `lax.map` over the chunks, each a vmap of `width` runs
    sharded over the local devices. Rows past the real runs repeat the last one and are dropped."""

    chunks: int
    width: int

    @classmethod
    def of(cls, runs: int, devices: int, chunk: int) -> "Layout":
        per_device = -(-runs // devices)
        chunks = -(-per_device // max(1, min(chunk, per_device)))
        return cls(chunks, devices * -(-per_device // chunks))  # equal chunks: the least padding

    @property
    def rows(self) -> int:
        return self.chunks * self.width

    def pad(self, runs: list) -> list:
        return runs + runs[-1:] * (self.rows - len(runs))

    def grid(self, tree):
        """Leading axis of `rows` -> (chunks, width)."""
        import jax

        return jax.tree.map(lambda x: x.reshape((self.chunks, self.width) + x.shape[1:]), tree)

    @staticmethod
    def flat(tree):
        import jax

        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)


def sweep_programs(trainer, layout: Layout, devices):
    """(init, epoch, sharding) of a sweep laid out as `layout` over `devices`: init(keys[, hparams])
    and epoch(state) take and give (chunks, width, ...) trees, sharded along width."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    if layout.width % len(devices):
        raise ValueError(f"sweep layout width {layout.width} is not a multiple of the {len(devices)} devices")
    sharding = NamedSharding(Mesh(devices, ("runs",)), PartitionSpec(None, "runs"))
    init = jax.jit(jax.vmap(jax.vmap(trainer.init)), out_shardings=sharding)
    epoch = jax.jit(lambda ts: jax.lax.map(trainer.batched_epoch, ts), out_shardings=(sharding, sharding))
    return init, epoch, sharding


def layout_for(runs: int, devices, chunk: int, nv: int, num_envs: int) -> Layout:
    """The layout of `runs` configurations on `devices` (see `chunk_size`)."""
    per_device = -(-runs // len(devices))
    return Layout.of(runs, len(devices), chunk_size(chunk, devices[0].platform, nv, num_envs, per_device))


def local_env(config):
    """The simulator with its MJX model and rest state on this process's first device: mjx.put_model
    and put_data pick jax.devices()[0], which under jax.distributed is process 0's device."""
    import jax
    import mujoco
    from mujoco import mjx

    from ipk_jax.envs import ContinuumEnv

    env = ContinuumEnv(config)
    if jax.process_count() > 1:
        m, device = env.robot.mj_model, jax.local_devices()[0]
        rest = mujoco.MjData(m)
        mujoco.mj_forward(m, rest)
        env.mjx_model, env._rest_data = mjx.put_model(m, device=device), mjx.put_data(m, rest, device=device)
    return env


def make_sweep(cmd: SweepCommand, table, layout: Layout):
    """(trainer, init, epoch, sharding) of the sweep's programs on this process's devices."""
    import jax

    from ipk_jax.agents.registry import make_algo
    from ipk_jax.loops.sim import Trainer

    sim = cmd.effective_sim()
    env = local_env(sim.env)
    trainer = Trainer(env, make_algo(sim, env.obs_size, env.action_size, table), sim.train)
    return (trainer, *sweep_programs(trainer, layout, jax.local_devices()))


def process_share(points: list, index: int, count: int) -> list:
    """Process `index`'s contiguous share of `points` (sizes differ by at most one)."""
    if len(points) < count:
        raise SweepSettingsError(
            f"{len(points)} configurations for {count} processes: use at most {len(points)} processes"
        )
    size, extra = divmod(len(points), count)
    start = index * size + min(index, extra)
    return points[start : start + size + (index < extra)]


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

    def __init__(self, run, points: list[dict], first: bool, wandb: bool, progress: bool):
        self.run, self.points, self.first, self.wandb, self.progress = run, points, first, wandb, progress
        self.loggers, self.bar, self.done = [], None, 0

    def start(self, experiment, state):
        from tqdm import tqdm

        from ipk_jax.metrics_log import MetricsLogger

        if self.first:
            self.run.write_json("config.json", experiment.cmd)
            self.run.record_prior(experiment.prior)
        self.loggers = [
            MetricsLogger(self.run.path / config_name(p) / f"seed{p['seed']}", wandb=self.wandb) for p in self.points
        ]
        self.steps = experiment.runner.steps_per_epoch
        self.bar = tqdm(
            total=experiment.epochs * self.steps,
            unit="step",
            desc=f"sweep x{len(self.points)}",
            disable=not self.progress,
        )
        return state

    def log(self, state, metrics: dict, seconds: float) -> None:
        import jax

        from ipk_jax.loops.epochs import host_scalars

        metrics = Layout.flat(metrics)
        for i, logger in enumerate(self.loggers):
            row = host_scalars(jax.tree.map(lambda x: x[i], metrics))
            row.update(self.points[i], steps_per_s=self.steps * len(self.points) / seconds)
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
        for logger in self.loggers:
            logger.close()
        if self.bar is not None:
            self.bar.close()


def run_sweep(cmd: SweepCommand) -> pathlib.Path:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax.experimental import multihost_utils

    from ipk_jax.agents.registry import resolve
    from ipk_jax.exits import INTERRUPTED
    from ipk_jax.experiment import Experiment, prior_of, run
    from ipk_jax.loops.epochs import EpochRunner
    from ipk_jax.rundir import Prior, RunDir, opened_run_dir

    sim = cmd.effective_sim()
    points = cmd.grid()
    mine = process_share(points, jax.process_index(), jax.process_count())
    # before anything compiles, on every process alike: a chunk the CPU cannot run stops here
    env = local_env(sim.env)
    layout = layout_for(len(mine), jax.local_devices(), cmd.chunk, env.mjx_model.nv, sim.train.num_envs)
    first = jax.process_index() == 0
    run_dir = opened_run_dir(sim, "sweep") if first else None
    prior = prior_of(sim, env) if first else None
    if jax.process_count() > 1:  # the others take process 0's directory and prior
        run_dir = RunDir(_broadcast_path(run_dir.path if first else None))
        table = _broadcast(None if prior is None else prior.table, 8).reshape(4, 2)
        prior = prior if first else Prior(table)
    trainer, init, epoch, sharding = make_sweep(cmd, prior.table, layout)
    print(
        f"run directory: {run_dir.path}\n{len(points)} configurations; process {jax.process_index()} of "
        f"{jax.process_count()} runs {len(mine)} on {jax.local_device_count()} device(s) as "
        f"{layout.chunks} chunk(s) of {layout.width}",
        flush=True,
    )
    padded = layout.pad(mine)
    keys = jnp.stack([jax.random.key(sim.run.seed + p["seed"]) for p in padded])
    keys, params = jax.device_put(layout.grid((keys, stack_params(trainer.algo, padded))), sharding)
    runner = EpochRunner(
        init=lambda key: init(keys, params),  # each configuration's own key, from its seed
        epoch=epoch,
        evaluate=None,
        epoch_of=lambda s: int(np.asarray(s.epoch).ravel()[0]),
        steps_per_epoch=sim.train.steps_per_epoch,
        loss_names=(),  # one configuration's NaN does not stop the others
        params_of=lambda s: None,
        env_steps_of=lambda s: int(np.asarray(s.env_steps).ravel()[0]),
        commit=False,  # the states are sharded across the local devices
    )
    recorded = dataclasses.replace(cmd, sim=resolve(sim))  # what ran
    experiment = Experiment("sweep", runner, sim.train.epochs, sim.run.seed, cmd=recorded, prior=prior)
    sink = SweepSink(run_dir, mine, first, wandb=sim.run.wandb, progress=sim.run.progress)
    print("compiling the batched training epoch...", flush=True)
    state = run(experiment, sink)
    if runner.epoch_of(state) < sim.train.epochs:  # Ctrl-C
        raise SystemExit(INTERRUPTED)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("ipk_jax.sweep: every configuration written")
    if first:
        write_summary(run_dir, points)
    return run_dir.path


def write_summary(run, points: list[dict]) -> None:
    """summary.csv and the sweep_<y> figures (the mean over seeds with its bootstrap 95% band), from
    every configuration's metrics CSV."""
    from ipk_jax.plot import LABELS, aligned, figure
    from ipk_jax.records import read_csv_rows

    summary = []
    groups: dict[str, list] = {}
    for p in points:
        csv_path = run.path / config_name(p) / f"seed{p['seed']}" / "metrics.csv"
        groups.setdefault(config_name(p), []).append(csv_path)
        last = read_csv_rows(csv_path)[-1]
        summary.append(
            {
                "config": config_name(p),
                **{k: v for k, v in p.items() if v is not None},
                "final_train_return": last.get("train_return"),
                "final_kl": last.get("kl"),
                "final_zeta_bas": last.get("zeta_bas"),
                "final_task_length": last.get("train_task_length"),
            }
        )
    run.write_csv("summary.csv", summary)
    for y in ("train_return", "kl", "zeta_bas", "train_task_length"):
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
    except (SweepSettingsError, UserError) as err:
        fail(err)


if __name__ == "__main__":
    main()
