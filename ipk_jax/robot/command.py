"""The real robot's command: the task, the hardware's configs (detector, driver, safety, the
simulated stand-ins of 'sim') and the learner's, for `python -m ipk_jax.train real`."""

from __future__ import annotations

import dataclasses
import pathlib
from typing import ClassVar, Literal

from ipk_jax.agents.ensemble import EnsembleConfig
from ipk_jax.agents.ipk.agent import IPKConfig
from ipk_jax.agents.mbpo.agent import MBPOConfig
from ipk_jax.agents.registry import RealAlgo, offered
from ipk_jax.agents.sac.agent import SACAlgoConfig
from ipk_jax.agents.sac.equations import SACConfig
from ipk_jax.commands import PriorConfig, RunConfig
from ipk_jax.envs.continuum import EnvConfig
from ipk_jax.robot.detection import DetectorConfig
from ipk_jax.robot.driver import DriverConfig
from ipk_jax.robot.safety import SafetyConfig

SIM = "sim"


@dataclasses.dataclass(frozen=True)
class SimBackendConfig:
    """The simulated hardware of `--camera sim --port sim`."""

    settle_steps: int = 10
    """Control steps the simulated firmware lets the robot settle after a return to zero."""
    watchdog_s: float = 0.0
    """Simulated firmware watchdog (0: off)."""
    fast_render: bool = False
    """Render the simulated camera without shadows, reflections and skybox (about 4x faster);
    --realtime renders so whatever this says."""


@dataclasses.dataclass(frozen=True)
class RealCommand:
    """Run a controller on the real robot: camera + serial motor controller (or their simulated
    stand-ins with --camera sim --port sim)."""

    camera: str = SIM
    """'sim' (the simulator's tip camera), a device index ('0') or a video file / stream URL."""
    port: str = SIM
    """'sim' (the simulated firmware on a pseudo-terminal) or a serial device / pyserial URL."""
    algo: RealAlgo = "basic"
    """Algorithm: basic (the prior's rule), sac, mbpo or ipk (IPK-MBPO)."""
    episodes: int = 3
    """Episodes to run (in total, counting those of a resumed run)."""
    max_env_steps: int | None = None
    """Also stop after the episode that brings this run's env steps (over its resumes; an
    --init-from run's source's not counted) to this many."""
    control_period_s: float = 0.2
    """Hardware and --realtime: wall-clock time from one SET to the next (the paper's 0.2 s step);
    each step's frame is read just before its SET, as late as the recent steps' work allows (at
    least half a period after the previous SET). The lock-step simulator waits for nothing."""
    realtime: bool = False
    """With --camera sim --port sim: run the simulated robot in wall-clock time (one control step
    of physics per control period, the motors holding their last set-point and the target going
    on while the host is busy), so a slow host shows as it would on hardware. Default: lock-step
    (one control step per SET, however long the host takes), deterministic for tests."""
    learner: Literal["auto", "inline", "thread"] = "auto"
    """Where the algorithm learns: inline (each step's `observe` between its frame and the next
    SET, as in training on the simulator) or thread (a learner thread consumes the transitions
    from a queue while the control loop acts with its newest parameters: `ipk_jax.robot.learner`).
    auto: thread on a robot in real time (hardware, --realtime) for a learning algorithm, else inline."""
    learner_nice: int = 0
    """How many nice levels below the control loop the learner thread (and XLA's pool while it
    runs) works, 0 to 19. 0 (the default): at the loop's own priority. A learner below the loop
    is also below every other job on the host, and while they starve it, it holds up the loop
    whenever it is stopped holding Python's GIL (docs/realtime.md, "Python's garbage collector, and other jobs on the host")."""
    size_distance: float | None = None
    """Measure the detector's size calibration at the start, with the robot at zero and the
    target at this known distance (default: use --detector.calib-radius-px/calib-distance)."""
    calibrate_only: bool = False
    """Only run the prior's calibration (writes prior.json) and stop."""
    env: EnvConfig = EnvConfig()
    """Task: mode, task length, reward constants, action scale and motor travel (also the
    simulated robot's, with 'sim')."""
    detector: DetectorConfig = DetectorConfig()
    driver: DriverConfig = DriverConfig()
    safety: SafetyConfig = SafetyConfig()
    prior: PriorConfig = PriorConfig()
    sac: SACConfig = SACConfig()
    sac_algo: SACAlgoConfig = SACAlgoConfig()
    ensemble: EnsembleConfig = EnsembleConfig()
    mbpo: MBPOConfig = MBPOConfig(epoch_length=1000)
    ipk: IPKConfig = IPKConfig()
    sim: SimBackendConfig = SimBackendConfig()
    run: RunConfig = RunConfig()
    resume: pathlib.Path | None = None
    """Continue the run in this directory from its last checkpoint. Its saved config is used:
    only --camera, --port, --episodes (default: the saved count), --run.progress and --run.wandb may be given;
    a flag that would change any other saved setting is refused."""
    init_from: pathlib.Path | None = None
    """Start a new run from the learned state (networks, buffers, G_bas's accuracy estimate, env
    steps) and the prior of this run directory: a real run (e.g. Mode II from a Mode I run, as
    the paper did) or a simulator run (`train sim`, same --algo and learner settings)."""

    resume_safe: ClassVar[tuple[str, ...]] = (
        "episodes",
        "max_env_steps",
        "camera",
        "port",
        "realtime",
        "learner",
        "learner_nice",
        "run.progress",
        "run.wandb",
    )
    run_length: ClassVar[tuple[str, str, str]] = ("episodes", "episodes", "episodes.csv")
    prior_algos: ClassVar[tuple[str, ...]] = offered(RealAlgo)  # every robot run calibrates (or reads) one

    def __post_init__(self):
        if (self.camera == SIM) != (self.port == SIM):
            raise ValueError(
                "--camera sim and --port sim go together (the simulated camera shows the "
                "robot that the simulated firmware moves)"
            )
        if not self.camera or not self.port:
            raise ValueError("--camera and --port must not be empty")
        if self.algo not in offered(RealAlgo):
            raise ValueError(f"--algo {self.algo!r}: unknown, choose one of {offered(RealAlgo)}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.max_env_steps is not None and self.max_env_steps < 1:
            raise ValueError(f"max_env_steps must be >= 1, got {self.max_env_steps}")
        if self.control_period_s < 0:
            raise ValueError(f"control_period_s must be >= 0, got {self.control_period_s}")
        if self.size_distance is not None and self.size_distance <= 0:
            raise ValueError(f"size_distance must be > 0, got {self.size_distance}")
        if self.resume is not None and self.init_from is not None:
            raise ValueError("--resume and --init-from exclude each other")
        if self.resume is None:  # a resumed run's task is its saved one: checked once merged (`session.checked`)
            self.check_target_motion()
        if self.realtime and not self.simulated:
            raise ValueError("--realtime is for the simulated robot (--camera sim --port sim); hardware always is")
        if self.realtime and self.control_period_s <= 0:
            raise ValueError("--realtime needs a control period: control_period_s must be > 0")
        if self.learner not in ("auto", "inline", "thread"):
            raise ValueError(f"--learner {self.learner!r}: choose auto, inline or thread")
        if not 0 <= self.learner_nice <= 19:
            raise ValueError(f"--learner-nice {self.learner_nice}: must be between 0 and 19")

    def check_target_motion(self) -> None:
        """ValueError where the rig cannot move the target as the task says: a hardware target
        (the paper's looping video) moves on its own clock, not on the host's command."""
        if not self.simulated and self.env.target_motion != "clock":
            raise ValueError(
                f"--env.target-motion {self.env.target_motion}: a hardware target (the paper's looping "
                "video) moves on its own clock, not on the host's command; use --env.target-motion clock "
                "(advance is the simulated rig's, --camera sim --port sim)"
            )

    @property
    def simulated(self) -> bool:
        return self.camera == SIM

    @property
    def lock_step(self) -> bool:
        """The simulated robot steps once per SET: the loop has no period to keep."""
        return self.simulated and not self.realtime

    @property
    def learner_thread(self) -> bool:
        """Whether a learner thread learns (see `learner`)."""
        if self.learner == "auto":
            return not self.lock_step and self.algo != "basic"
        return self.learner == "thread"
