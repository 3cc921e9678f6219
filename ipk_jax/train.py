"""Command line: `python -m ipk_jax.train sim --algo basic` (more algorithms slot in behind `--algo`).

Every component has its own config dataclass (env, prior, run); `--help` lists every field.
"""
from __future__ import annotations

import dataclasses
import pathlib
import sys
import time
from typing import Literal

import tyro

from ipk_jax.envs.continuum import EnvConfig

ALGOS = ("basic",)


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """Calibration of the prior: which way each motor moves the target image."""

    drive_steps: int = 5
    """Control steps each motor is driven '+' during calibration."""
    threshold: float = 0.3
    """An image axis counts for a motor if it carries this fraction of the motor's largest response."""

    def __post_init__(self):
        if self.drive_steps < 1:
            raise ValueError(f"prior.drive_steps must be >= 1, got {self.drive_steps}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"prior.threshold must be in (0, 1), got {self.threshold}")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Where and how long a run goes."""

    seed: int = 0
    """Seed of every random draw of the run."""
    episodes: int = 3
    """Episodes to run (basic controller)."""
    root: pathlib.Path = pathlib.Path("runs")
    """Run directories are created under this folder."""
    dir: pathlib.Path | None = None
    """Exact run directory (default: <root>/<algo>-sim-<timestamp>)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self):
        if self.episodes < 1:
            raise ValueError(f"run.episodes must be >= 1, got {self.episodes}")


@dataclasses.dataclass(frozen=True)
class SimCommand:
    """Run a controller on the simulated continuum robot (MJX)."""

    algo: Literal["basic"] = "basic"
    """Algorithm: basic (the rule-based prior controller)."""
    env: EnvConfig = EnvConfig()
    prior: PriorConfig = PriorConfig()
    run: RunConfig = RunConfig()

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")


COMMANDS = {"sim": SimCommand}


def run_sim(cmd: SimCommand) -> pathlib.Path:
    """Calibrate the prior on the simulator, then run the basic controller; returns the run dir."""
    from ipk_jax import compile_cache

    compile_cache.enable()
    import jax
    import numpy as np
    from tqdm import tqdm

    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.priors import basic_action, calibrate
    from ipk_jax.rollout import EnvRunner, calibration_fns
    from ipk_jax.rundir import RunDir

    run = RunDir(cmd.run.dir) if cmd.run.dir else RunDir.create(cmd.run.root, f"{cmd.algo}-sim")
    run.write_json("config.json", cmd)
    key = jax.random.key(cmd.run.seed)
    calib_key, key = jax.random.split(key)

    env = ContinuumEnv(cmd.env)
    print(f"run directory: {run.path}\ncompiling the environment step (cached after the first run)...", flush=True)
    t0 = time.perf_counter()
    calibration = calibrate(*calibration_fns(env, calib_key), drive_steps=cmd.prior.drive_steps, threshold=cmd.prior.threshold)
    print(f"calibrated the prior in {time.perf_counter() - t0:.1f} s:\n{calibration.table}", flush=True)
    run.write_json("prior.json", {"table": calibration.table, "response": calibration.response})

    table = jax.numpy.asarray(calibration.table)
    runner = EnvRunner(env, lambda obs, k: basic_action(table, obs, k))
    rows = []
    total_steps = cmd.run.episodes * cmd.env.task_length
    with tqdm(total=total_steps, disable=not cmd.run.progress, unit="step", desc="basic") as bar:
        for episode in range(cmd.run.episodes):
            key, sub = jax.random.split(key)
            stats = runner.episode(sub, episode, on_step=lambda: bar.update(1))
            rows.append(dataclasses.asdict(stats))
            run.write_csv("episodes.csv", rows)
            bar.set_postfix(ret=f"{stats.episode_return:.1f}", len=stats.task_length)
            tqdm.write(
                f"episode {episode}: return {stats.episode_return:8.2f}  task length {stats.task_length:3d}  "
                f"waypoints {stats.waypoints:2d}  ({stats.outcome})"
            )
    returns = np.array([r["episode_return"] for r in rows])
    lengths = np.array([r["task_length"] for r in rows])
    print(f"mean return {returns.mean():.2f} ± {returns.std():.2f}, mean task length {lengths.mean():.1f}")
    print(f"wrote {run.path / 'episodes.csv'}")
    return run.path


def main(argv: list[str] | None = None) -> None:
    try:
        cmd = tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv)
    except ValueError as err:  # config validation: say which field is wrong, before any compiling
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    run_sim(cmd)


if __name__ == "__main__":
    main()
