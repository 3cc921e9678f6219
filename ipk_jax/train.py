"""Command line.

  python -m ipk_jax.train sim                         IPK-MBPO (the paper's method) on the simulator
  python -m ipk_jax.train sim --algo basic            the basic controller on the simulator
  python -m ipk_jax.train sim --algo sac|mbpo         the baselines, trained end to end in JAX (MJX envs)
  python -m ipk_jax.train gym --env Pendulum-v1       SAC through the host loop on a gymnasium env
  ... --resume RUN_DIR                                continue a run from its last checkpoint

Every component has its own config dataclass; `--help` on a subcommand lists every field.
Errors in what was asked (a bad setting, an unknown env id, a run that cannot be resumed) stop
with one line on stderr and exit status 2 before anything is written; a diverged run exits 3,
Ctrl-C 130 (with the command that continues the run).
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time
from typing import Any, Literal, NoReturn

import tyro

from ipk_jax import compile_cache

compile_cache.configure_xla_flags()  # before anything starts the JAX backend

from ipk_jax.agents.ensemble import EnsembleConfig  # noqa: E402
from ipk_jax.agents.sac.equations import SACConfig
from ipk_jax.agents.ipk.agent import IPKConfig
from ipk_jax.agents.pilco.equations import PilcoConfig  # noqa: E402
from ipk_jax.agents.mbpo.agent import MBPOConfig
from ipk_jax.agents.pilco.agent import PilcoAlgoConfig  # noqa: E402
from ipk_jax.agents.sac.agent import SACAlgoConfig
from ipk_jax.envs.continuum import EnvConfig
from ipk_jax.robot.runner import RealCommand  # noqa: E402
from ipk_jax.loops.sim import TrainConfig  # noqa: E402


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
    """Where a run writes and how it reports."""

    seed: int = 0
    """Seed of every random draw of the run."""
    root: pathlib.Path = pathlib.Path("runs")
    """Run directories are created under this folder."""
    dir: pathlib.Path | None = None
    """Exact run directory (default: <root>/<algo>-<env>-<timestamp>)."""
    progress: bool = True
    """Show a progress bar."""
    episodes: int = 3
    """Episodes to run (basic controller only)."""
    overwrite: bool = False
    """Let a fresh run use a --run.dir that already holds a run, removing that run's files
    (config, metrics, TensorBoard events, checkpoints) first. Without it such a directory is refused."""

    def __post_init__(self):
        if self.episodes < 1:
            raise ValueError(f"run.episodes must be >= 1, got {self.episodes}")


@dataclasses.dataclass(frozen=True)
class SimCommand:
    """Train or run a controller on the simulated continuum robot (MJX)."""

    algo: Literal["ipk", "basic", "sac", "mbpo", "pilco"] = "ipk"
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
    only --train.epochs (default: the saved count) and --run.progress may be given; a flag that
    would change any other saved setting is refused."""


@dataclasses.dataclass(frozen=True)
class GymCommand:
    """Train on a gymnasium environment through the host loop (the env is stepped in Python)."""

    env: str = "Pendulum-v1"
    """Gymnasium id of an env with Box observation and action spaces."""
    algo: Literal["sac", "mbpo", "pilco"] = "sac"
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
    only --train.epochs (default: the saved count) and --run.progress may be given; a flag that
    would change any other saved setting is refused. The run goes on at an episode boundary:
    the gymnasium env's internal state is not saved, so the episode under way at the checkpoint
    is cut off there and a fresh one starts."""


COMMANDS = {"sim": SimCommand, "gym": GymCommand, "real": RealCommand}
COMMAND_NAMES = {cls: name for name, cls in COMMANDS.items()}

# The settings `--resume` takes from the command line, per command; every other one comes from
# the run's config.json, and a flag that would change one of those is refused (it would be ignored).
RESUME_SAFE = {
    "sim": ("train.epochs", "run.progress"),
    "gym": ("train.epochs", "run.progress"),
    "real": ("episodes", "camera", "port", "run.progress"),
}
# Per command: the setting that counts the run's length, its name in the checkpoint's metadata,
# and the CSV that holds the run's history.
RUN_LENGTH = {
    "sim": ("train.epochs", "epoch", "metrics.csv"),
    "gym": ("train.epochs", "epoch", "metrics.csv"),
    "real": ("episodes", "episodes", "episodes.csv"),
}


def from_jsonable(cls, data: Any):
    """Rebuild a (nested) config dataclass from its JSON form; ValueError for a field `cls` does not
    have, or a plain value where `cls` has a nested config (the config of another command)."""
    if dataclasses.is_dataclass(cls) and isinstance(data, dict):
        hints = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for name, value in data.items():
            if name not in hints:
                raise ValueError(f"saved config has an unknown field {cls.__name__}.{name}")
            default = getattr(cls(), name) if name in hints else None
            field_cls = type(default) if dataclasses.is_dataclass(default) else None
            if field_cls is not None:
                if not isinstance(value, dict):
                    raise ValueError(f"saved config has {value!r} for {cls.__name__}.{name}, a group of settings")
                kwargs[name] = from_jsonable(field_cls, value)
            elif isinstance(value, list):
                kwargs[name] = tuple(value)
            elif isinstance(default, pathlib.Path) or (name in ("root", "dir", "resume") and value is not None):
                kwargs[name] = pathlib.Path(value)
            else:
                kwargs[name] = value
        return cls(**kwargs)
    return data


def leaf_settings(config, prefix: str = "") -> dict[str, Any]:
    """Dotted names (as in the flags, with '_') and values of a config's settings, nested ones included."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update(leaf_settings(value, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = value
    return out


def with_settings(config, values: dict[str, Any]):
    """`config` with the dotted settings in `values` replaced."""
    top, nested = {}, {}
    for name, value in values.items():
        head, _, rest = name.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            top[head] = value
    for head, sub in nested.items():
        top[head] = with_settings(getattr(config, head), sub)
    return dataclasses.replace(config, **top)


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def given_settings(cmd, argv: list[str] | None) -> set[str]:
    """Settings of `cmd` that were asked for: those named by a flag in `argv`, and those that
    differ from the command's defaults (all a command built in code can show)."""
    values = leaf_settings(cmd)
    given = {name for name, default in leaf_settings(type(cmd)()).items() if values[name] != default}
    for token in argv or ():
        if not token.startswith("--"):
            continue
        name = token[2:].split("=", 1)[0].replace("-", "_")
        head, dot, last = name.rpartition(".")
        if name in values:
            given.add(name)
        elif last.startswith("no_") and head + dot + last[3:] in values:  # --run.no-progress
            given.add(head + dot + last[3:])
    given.discard("resume")
    return given


def saved_command(path: pathlib.Path) -> tuple[str, Any]:
    """(command name, command) of the run in `path`, read from its config.json; ValueError when
    there is none or it is no command's."""
    config = path / "config.json"
    if not config.is_file():
        raise ValueError(f"--resume {path}: not a run directory (no config.json)")
    try:
        saved = json.loads(config.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"--resume {path}: config.json is unreadable ({err})") from None
    if isinstance(saved, dict):
        saved.pop("resume", None)
        saved.pop("init_from", None)  # where a real run's state first came from; a resume takes its own
        for name, cls in COMMANDS.items():
            try:
                return name, from_jsonable(cls, saved)
            except (ValueError, TypeError):  # another command's fields, or values it refuses
                continue
    raise ValueError(f"--resume {path}: config.json is not the config of a {' / '.join(COMMANDS)} run")


def saved_run(path: pathlib.Path, name: str):
    """The saved command of the run in `path`, which must be a run of command `name`."""
    saved_name, old = saved_command(path)
    if saved_name != name:
        raise ValueError(f"--resume {path}: that is a `{saved_name}` run, not a `{name}` one; continue it with "
                         f"`python -m ipk_jax.train {saved_name} --resume {path}`")
    return old


def resumed_command(cmd, argv: list[str] | None = None):
    """The command `--resume` runs: the run's saved one, with the settings of RESUME_SAFE that
    were given (`argv`: the command line, see `given_settings`). Raises ValueError, before
    anything is written, for a run of another command, a flag that would change another saved
    setting, a run with no checkpoint, nothing left to run, or a missing history."""
    from ipk_jax import checkpoint
    from ipk_jax.rundir import read_csv_rows

    path = pathlib.Path(cmd.resume)
    name = COMMAND_NAMES[type(cmd)]
    old = saved_run(path, name)
    new, was = leaf_settings(cmd), leaf_settings(old)
    changed = sorted(s for s in given_settings(cmd, argv) if new[s] != was[s])
    refused = [s for s in changed if s not in RESUME_SAFE[name]]
    if refused:
        shown = ", ".join(f"{flag(s)} {new[s]!r} (the run has {was[s]!r})" for s in refused)
        raise ValueError(f"--resume {path}: {shown}: a resumed run keeps its saved settings, only "
                         f"{', '.join(flag(s) for s in RESUME_SAFE[name])} may be given; start a new run to change others")
    merged = dataclasses.replace(with_settings(old, {s: new[s] for s in changed}), resume=path)

    ckpt_dir = path / "checkpoints"
    if not checkpoint.all_steps(ckpt_dir):
        raise ValueError(f"--resume {path}: no checkpoint in that run directory (it stopped before its first "
                         "was saved); nothing to resume, start a new run")
    try:
        meta = checkpoint.read_metadata(ckpt_dir)
    except checkpoint.CheckpointCorruptError as err:
        raise ValueError(f"--resume {path}: {err}") from None
    length, counter, history = RUN_LENGTH[name]
    done, total, unit = int(meta.get(counter, 0)), leaf_settings(merged)[length], length.rpartition(".")[2]
    if done >= total:
        raise ValueError(f"--resume {path}: the run has done {done} of its {total} {unit}; pass "
                         f"{flag(length)} N with N > {done} to go on")
    # Every finished epoch (episode) is logged before it is saved, so the history reaches the checkpoint.
    env_steps = int(meta.get("env_steps", 0))
    csv = path / history
    logged = [r.get("env_steps", 0) for r in read_csv_rows(csv)] if csv.is_file() else []
    if env_steps > 0 and max(logged, default=0) < env_steps:
        what = f"ends at env step {max(logged)}" if logged else ("is empty" if csv.is_file() else "is missing")
        raise ValueError(f"--resume {path}: {history} {what}, but the checkpoint is at env step {env_steps} "
                         f"(after {done} {unit}); resuming would lose that history. Put the file back, or start a new run")
    return merged


def run_basic(cmd: SimCommand) -> pathlib.Path:
    """Calibrate the prior on the simulator, then run the basic controller; returns the run dir."""
    import jax
    import numpy as np
    from tqdm import tqdm

    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.priors import basic_action, calibrate
    from ipk_jax.rollout import EnvRunner, calibration_fns

    run = opened_run_dir(cmd, f"basic-sim-{cmd.env.mode}")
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


def opened_run_dir(cmd, name: str):
    """The command's run directory, locked by this process (see `ipk_jax.loops.epochs.open_run_dir`);
    a directory that is busy or (for a fresh run) not empty stops with exit 2 and the reason."""
    from ipk_jax.loops.epochs import open_run_dir

    try:
        return open_run_dir(cmd.run.root, cmd.run.dir, getattr(cmd, "resume", None), name,
                            overwrite=cmd.run.overwrite)
    except ValueError as err:
        fail(err)


def fail(err, code: int = 2) -> NoReturn:
    """Stop with one line on stderr (a user's error: exit status 2)."""
    print(f"error: {err}", file=sys.stderr, flush=True)
    raise SystemExit(code) from None


EXIT_INTERRUPTED = 130


def stop_interrupted(cmd, run_path: pathlib.Path) -> NoReturn:
    """After Ctrl-C: say so and how to go on (exit status 130)."""
    from ipk_jax import checkpoint

    if checkpoint.all_steps(run_path / "checkpoints"):
        how = f"continue with: python -m ipk_jax.train {COMMAND_NAMES[type(cmd)]} --resume {run_path}"
    else:
        how = f"no checkpoint was saved in {run_path}, so there is nothing to resume"
    print(f"interrupted; {how}", file=sys.stderr, flush=True)
    raise SystemExit(EXIT_INTERRUPTED)


def checked_gym_env(cmd: GymCommand):
    """The gymnasium env of `cmd`, made (and its spaces checked) before the run directory exists;
    an id that cannot be made stops with exit 2."""
    from ipk_jax.loops.host import make_gym_env

    try:
        return make_gym_env(cmd.env, cmd.run.seed)
    except (ValueError, ImportError, AttributeError) as err:  # a registered id whose module or entry point is missing
        fail(err if isinstance(err, ValueError) else f"--env {cmd.env!r}: cannot be made ({type(err).__name__}: {err})")


def make_algo(cmd, obs_size: int, action_size: int, table=None):
    """The algorithm a command asks for (`table`: the calibrated prior, for ipk)."""
    from ipk_jax.agents import registry as factory

    return factory.make_algo(cmd, obs_size, action_size, table)


def calibrated_prior(cmd: SimCommand, env, run) -> "np.ndarray":
    """The prior table: calibrated on the simulator (saved to prior.json), or read back on resume."""
    import jax
    import numpy as np

    from ipk_jax.priors import calibrate
    from ipk_jax.rollout import calibration_fns

    path = run.path / "prior.json"
    if cmd.resume is not None and path.exists():
        return np.asarray(json.loads(path.read_text())["table"], np.float32)
    print("calibrating the prior (compiles the env step, cached after the first run)...", flush=True)
    key = jax.random.fold_in(jax.random.key(cmd.run.seed), 1)
    calibration = calibrate(*calibration_fns(env, key), drive_steps=cmd.prior.drive_steps, threshold=cmd.prior.threshold)
    run.write_json("prior.json", {"table": calibration.table, "response": calibration.response})
    print(f"prior (motor image directions, w l):\n{calibration.table}", flush=True)
    return calibration.table


def sim_epoch_runner(cmd: SimCommand, run=None):
    """The jitted trainer for `sim --algo ipk|sac|mbpo`, wrapped for the host epoch loop."""
    import jax

    from ipk_jax.envs import ContinuumEnv
    from ipk_jax.loops.epochs import EpochRunner
    from ipk_jax.loops.sim import Trainer

    env = ContinuumEnv(cmd.env)
    if cmd.algo == "pilco":  # host-side iterations (fit, optimise, one episode), not a jitted epoch
        from ipk_jax.agents.pilco.agent import sim_runner

        return sim_runner(env, cmd.pilco, cmd.pilco_algo, cmd.train.eval_episodes)
    table = calibrated_prior(cmd, env, run) if cmd.algo == "ipk" else None
    trainer = Trainer(env, make_algo(cmd, env.obs_size, env.action_size, table), cmd.train)
    return EpochRunner(
        init=jax.jit(trainer.init),
        epoch=jax.jit(trainer.epoch),
        evaluate=jax.jit(trainer.evaluate) if cmd.train.eval_episodes else None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=cmd.train.steps_per_epoch,
        params_of=lambda s: s.agent.sac,
    )


def gym_epoch_runner(cmd: GymCommand, env):
    """The host-loop trainer on `env` (`checked_gym_env(cmd)`)."""
    from ipk_jax.loops.host import HostTrainer
    from ipk_jax.loops.epochs import EpochRunner

    if cmd.algo == "pilco":
        from ipk_jax.agents.pilco.agent import gym_runner

        env.close()  # PILCO makes its own
        return gym_runner(cmd.env, cmd.pilco, cmd.pilco_algo, cmd.run.seed, cmd.train.eval_episodes)
    algo = make_algo(cmd, env.observation_space.shape[0], env.action_space.shape[0])
    trainer = HostTrainer(env, algo, cmd.train.steps_per_epoch, cmd.train.eval_episodes, cmd.run.seed)
    return EpochRunner(
        init=trainer.init,
        epoch=trainer.epoch,
        evaluate=trainer.evaluate if cmd.train.eval_episodes else None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=cmd.train.steps_per_epoch,
        params_of=lambda s: s.agent.sac,
    )


def run_training(cmd) -> pathlib.Path:
    """Train `cmd` (resumed already, see `resumed_command`); returns the run dir."""
    from ipk_jax.loops.epochs import run_epochs

    sim = isinstance(cmd, SimCommand)
    name = f"{cmd.algo}-sim-{cmd.env.mode}" if sim else f"{cmd.algo}-{cmd.env}"
    gym_env = None if sim else checked_gym_env(cmd)
    run = opened_run_dir(cmd, name)
    run.write_json("config.json", cmd)
    print(f"run directory: {run.path}", flush=True)
    try:
        runner = sim_epoch_runner(cmd, run) if sim else gym_epoch_runner(cmd, gym_env)
        if sim:
            print("compiling the training epoch (cached after the first run)...", flush=True)
        state = run_epochs(runner, run, cmd.train.epochs, cmd.run.seed, resume=cmd.resume is not None,
                           progress=cmd.run.progress, desc=name)
    except KeyboardInterrupt:  # while building or compiling, before the epoch loop takes over
        state = None
    finally:
        run.unlock()  # the run is over, whichever way: `--resume` may take it at once
    if state is None or runner.epoch_of(state) < cmd.train.epochs:  # run_epochs returns early only after Ctrl-C
        stop_interrupted(cmd, run.path)
    print(f"wrote {run.path / 'metrics.csv'} and {run.path / 'returns.png'}")
    return run.path


def main(argv: list[str] | None = None) -> None:
    try:
        cmd = tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv)
        if cmd.resume is not None:
            cmd = resumed_command(cmd, sys.argv[1:] if argv is None else argv)
        from ipk_jax.agents.registry import derive

        cmd = derive(cmd)  # values that follow others, checked before anything compiles
    except ValueError as err:  # config validation: say which field is wrong, before any compiling
        fail(err)
    compile_cache.enable()
    from ipk_jax.loops.epochs import TrainingDiverged

    try:
        if isinstance(cmd, RealCommand):
            from ipk_jax.robot.runner import run_real

            run_real(cmd)
        elif isinstance(cmd, SimCommand) and cmd.algo == "basic":
            run_basic(cmd)
        else:
            run_training(cmd)
    except TrainingDiverged as err:
        fail(err, 3)
    except KeyboardInterrupt:  # before a run directory was made, or in a basic run (no checkpoints)
        print("interrupted", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_INTERRUPTED) from None


class _CallableModule(type(sys)):
    """`ipk_jax.train(...)` is the Python API's train (ipk_jax/api.py): the package's attribute
    `train` is this module once it is imported, so the module itself answers the call."""

    def __call__(self, *args, **kwargs):
        from ipk_jax import api

        return api.train(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule


if __name__ == "__main__":
    main()
