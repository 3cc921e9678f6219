"""The commands of the simulator and gymnasium entry points, and the configs every command shares
(the prior's calibration, the run directory). The real robot's command, which adds the hardware's
configs, is `ipk_jax.robot.command.RealCommand`; keeping it there means a simulator-only entry
point (`ipk_jax.sweep`) loads no robot code.

Each command says which settings a resumed run takes from the new command line (`resume_safe`;
every other comes from the run's config.json) and what counts the run's length (`run_length`);
`ipk_jax.resume.resumed_command` applies them.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import ClassVar

from ipk_jax.agents.ensemble import EnsembleConfig
from ipk_jax.agents.ipk.agent import IPKConfig
from ipk_jax.agents.mbpo.agent import MBPOConfig
from ipk_jax.agents.pilco.agent import PilcoAlgoConfig
from ipk_jax.agents.pilco.equations import PilcoConfig
from ipk_jax.agents.registry import GymAlgo, SimAlgo
from ipk_jax.agents.sac.agent import SACAlgoConfig
from ipk_jax.agents.sac.equations import SACConfig
from ipk_jax.envs.continuum import EnvConfig
from ipk_jax.loops.sim import TrainConfig


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """Calibration of the prior: which way each motor moves the target image."""

    drive_steps: int = 5
    """Control steps each motor is driven '+' during calibration."""
    threshold: float = 0.3
    """An image axis counts for a motor if it carries this fraction of the motor's largest response."""
    magnitude: float = 1.0
    """Action magnitude of the calibration drive."""
    table: pathlib.Path | None = None
    """Use the 4x2 table of this prior.json instead of calibrating."""

    def __post_init__(self):
        if self.drive_steps < 1:
            raise ValueError(f"prior.drive_steps must be >= 1, got {self.drive_steps}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"prior.threshold must be in (0, 1), got {self.threshold}")
        if not 0.0 < self.magnitude <= 1.0:
            raise ValueError(f"prior.magnitude must be in (0, 1], got {self.magnitude}")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Where a run writes and how it reports."""

    seed: int = 0
    """Seed of every random draw of the run."""
    root: pathlib.Path = pathlib.Path("runs")
    """Run directories are created under this folder."""
    dir: pathlib.Path | None = None
    """Exact run directory (default: <root>/<algo>-<env>-<timestamp>)."""
    progress: bool = True
    """Show a progress bar (the real robot: a line per episode)."""
    episodes: int = 3
    """Episodes to run (the basic controller on the simulator only)."""
    overwrite: bool = False
    """Let a fresh run use a --run.dir that already holds a run, removing that run's files
    (config, metrics, TensorBoard events, checkpoints) first. Without it such a directory is refused."""
    keep_checkpoints: int = 3
    """Checkpoints kept (the newest)."""
    wandb: bool = False
    """Also log each epoch's metrics (and the run's settings) to Weights & Biases, project
    ipk-jax, one W&B run per run directory (a resumed run continues it); needs `pip install wandb`."""

    def __post_init__(self):
        if self.wandb:
            import importlib.util

            if importlib.util.find_spec("wandb") is None:
                raise ValueError("run.wandb: wandb is not installed; `pip install wandb`, or leave run.wandb off")
        if self.episodes < 1:
            raise ValueError(f"run.episodes must be >= 1, got {self.episodes}")
        if self.keep_checkpoints < 1:
            raise ValueError(f"run.keep_checkpoints must be >= 1, got {self.keep_checkpoints}")


@dataclasses.dataclass(frozen=True)
class SimCommand:
    """Train or run a controller on the simulated continuum robot (MJX)."""

    algo: SimAlgo = "ipk"
    """Algorithm: ipk (IPK-MBPO, the paper's method), basic (the rule-based prior controller), sac,
    mbpo or pilco."""
    env: EnvConfig = EnvConfig()
    prior: PriorConfig = PriorConfig()
    sac: SACConfig = SACConfig()
    sac_algo: SACAlgoConfig = SACAlgoConfig()
    ensemble: EnsembleConfig = EnsembleConfig()
    mbpo: MBPOConfig = MBPOConfig()
    ipk: IPKConfig = IPKConfig()
    pilco: PilcoConfig = PilcoConfig()
    pilco_algo: PilcoAlgoConfig = PilcoAlgoConfig()
    train: TrainConfig = TrainConfig()
    run: RunConfig = RunConfig()
    resume: pathlib.Path | None = None
    """Continue the run in this directory from its last checkpoint. Its saved config is used:
    only --train.epochs (default: the saved count), --run.progress and --run.wandb may be given; a flag that
    would change any other saved setting is refused."""

    # every algorithm but PILCO a variant of one learner, so one program runs the whole
    # comparison (`ipk_jax.agents.registry.make_algo`, `ipk_jax.family`)
    one_learner: ClassVar[bool] = True
    resume_safe: ClassVar[tuple[str, ...]] = ("train.epochs", "run.progress", "run.wandb")
    # the setting that counts the run's length, its name in the checkpoints' metadata, its history
    run_length: ClassVar[tuple[str, str, str]] = ("train.epochs", "epoch", "metrics.csv")
    # the algorithms whose runs act on a prior.json of their own: `--resume` refuses a run without it
    prior_algos: ClassVar[tuple[str, ...]] = ("ipk",)


@dataclasses.dataclass(frozen=True)
class GymCommand:
    """Train on a gymnasium environment through the host loop (the env is stepped in Python)."""

    env: str = "Pendulum-v1"
    """Gymnasium id of an env with Box observation and action spaces."""
    algo: GymAlgo = "sac"
    """Algorithm: sac, mbpo or pilco."""
    sac: SACConfig = SACConfig()
    sac_algo: SACAlgoConfig = SACAlgoConfig(updates_per_step=1, initial_exploration=1000, learning_starts=1000)
    ensemble: EnsembleConfig = EnsembleConfig()
    mbpo: MBPOConfig = MBPOConfig()
    pilco: PilcoConfig = PilcoConfig()
    pilco_algo: PilcoAlgoConfig = PilcoAlgoConfig()
    train: TrainConfig = TrainConfig(epochs=15, steps_per_epoch=1000, eval_episodes=5)
    run: RunConfig = RunConfig()
    resume: pathlib.Path | None = None
    """Continue the run in this directory from its last checkpoint. Its saved config is used:
    only --train.epochs (default: the saved count), --run.progress and --run.wandb may be given; a flag that
    would change any other saved setting is refused. The run goes on at an episode boundary:
    the gymnasium env's internal state is not saved, so the episode under way at the checkpoint
    is cut off there and a fresh one starts."""

    resume_safe: ClassVar[tuple[str, ...]] = SimCommand.resume_safe
    run_length: ClassVar[tuple[str, str, str]] = SimCommand.run_length
    prior_algos: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        if self.train.num_envs != 1:
            raise ValueError(
                f"train.num_envs={self.train.num_envs}: the gym host loop steps one env, so "
                f"train.num_envs must be 1 (parallel robots: `train sim --train.num-envs N`)"
            )
