"""One way through a training run: resolve the command (`ipk_jax.agents.registry.resolve`), find
its prior (`prior_of`: measured or read, returned, not written), build the experiment (`build`:
env, algorithm, epoch and evaluation functions; writes nothing), then `run(experiment, sink)`: the
epoch loop, which hands every record (the command, the prior, each epoch's metrics, checkpoints
and figures) to its sink. The command line, the Python API (`ipk_jax.runs.run_training`), the
sweep (`ipk_jax.sweep`) and the comparison (`experiments/paper.py`) run through `run`; each has
its own sink (`ipk_jax.sink.RunSink` for one run directory).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from typing import Any, Callable, Protocol

import jax

from ipk_jax.commands import SimCommand
from ipk_jax.loops.epochs import EpochCut, EpochRunner, TrainingDiverged, bad_metric, first_nonfinite
from ipk_jax.robot.command import RealCommand
from ipk_jax.stops import Terminated, seconds_left, stop_point, stop_signals


@dataclasses.dataclass
class Experiment:
    """What `run` runs: a trainer's epoch functions and how far to take them."""

    name: str  # the run's name: its directory's stem, its progress bar's and figure's label
    runner: EpochRunner
    epochs: int  # run until this many epochs are done
    seed: int  # the state's key, and the evaluation routes' (`eval_key`)
    resume: bool = False  # go on from the sink's last saved state
    cmd: Any = None  # the resolved command, as the sink records it
    prior: Any = None  # the `ipk_jax.rundir.Prior` it acts on, recorded by the sink
    deadline: float | None = None  # time.perf_counter() by which the last epoch begun must end
    until: Callable[[Any], bool] | None = None  # also stop before an epoch once this holds of the state

    def done(self, state) -> bool:
        """Whether `state` ends the run: its epochs done, or `until` holds of it."""
        return self.runner.epoch_of(state) >= self.epochs or (self.until is not None and self.until(state))


class Sink(Protocol):
    """Where `run` puts a run's records. Called in this order: `start` once; per epoch `log`, then
    `save`, then `show`; `where` in the message of a diverged epoch; `keep` when the run stops early
    (Ctrl-C, a signal, the deadline); `close` always."""

    def start(self, experiment: Experiment, state: Any) -> Any:
        """Record the command and the prior; return the state to go on from (a resumed run's)."""

    def log(self, state: Any, metrics: dict, seconds: float) -> None:
        """One epoch's metrics (host values, the evaluation's merged in), `seconds` it took."""

    def save(self, state: Any) -> bool:
        """Save the state after an epoch where this sink keeps one; whether it did."""

    def show(self, state: Any) -> None:
        """Progress and figures after an epoch."""

    def where(self, state: Any) -> str:
        """Where a saved state is kept."""

    def keep(self, state: Any, saved: bool, why: str) -> None:
        """The run stops at `state` (saved already if `saved`): save it, say so."""

    def close(self) -> None: ...


def eval_key(seed: int, epoch_index: int) -> jax.Array:
    """The key of the evaluation routes after epoch `epoch_index` (0-based) of the run of `seed`:
    every variant with that seed sees the same routes, so evaluations pair by seed."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), 0x5EED), epoch_index)


def run(experiment: Experiment, sink: Sink) -> Any:
    """Run (or continue) the experiment's epochs, evaluating after each and handing each epoch's
    records to `sink`; returns the last state.

    Stops with `TrainingDiverged` on a NaN/Inf loss or parameter; the last good state is the one
    the sink saved last (every finished epoch that `sink.save` keeps; a resumed state is verified
    here), so nothing is saved then. On Ctrl-C, or before an epoch that would end past the
    deadline, returns the last finished epoch, saved through `sink.keep`; on SIGTERM or SIGHUP does
    the same, then raises `Terminated` for the caller's exit status. A stop signal is acted on at
    the loop's stop points (`ipk_jax.stops`): before an epoch, after it (the epoch is dropped), between
    the parts of an epoch dispatched in parts (`ipk_jax.loops.sim.PartedEpoch`), and once an
    epoch's records are written (its metrics row, checkpoint, figure: the save in flight finishes,
    and the run stops as at the epoch's end); a runner that may be cut anywhere
    (`EpochRunner.cut_anywhere`: a robot's) is cut at once. An epoch cut short but kept
    (`EpochCut`: a robot's episode) is logged and saved as a finished one first; a fault that cut
    it is raised then.
    """
    runner = experiment.runner
    state = runner.init(jax.random.key(experiment.seed))
    if runner.commit:
        state = jax.device_put(state, jax.devices()[0])
    stop_point()  # a stop signal that came while the run was built: nothing recorded yet
    state = sink.start(experiment, state)
    if experiment.resume:
        problem = first_nonfinite(runner.params_of(state), "params")
        if problem:  # saved so by an older version; resuming would only stop again
            raise TrainingDiverged(
                f"{problem} is NaN/Inf in the checkpoint of epoch {runner.epoch_of(state)} "
                f"({sink.where(state)}); not resuming from it"
            )
    # Whether `good` is saved: a restored state was verified, and each epoch `sink.save` keeps is
    # saved before it becomes `good`. Such a state is never saved again.
    good, good_saved = state, experiment.resume
    finished = None  # an epoch logged whose save is not done yet
    last = None  # the last epoch's seconds
    with stop_signals() as stops:  # Ctrl-C, SIGTERM, SIGHUP
        try:
            for epoch in range(runner.epoch_of(state), experiment.epochs):
                stops.check()
                if experiment.until is not None and experiment.until(state):
                    break
                if experiment.deadline is not None and last is not None:
                    if time.perf_counter() + last > experiment.deadline:
                        with stops.held():
                            sink.keep(good, good_saved, "stopped at the time limit")
                        return good
                t0 = time.perf_counter()
                expect_epoch(stops, None if last is None else t0 + last)
                try:
                    with stops.cuttable() if runner.cut_anywhere else contextlib.nullcontext():
                        (state, metrics), cause = runner.epoch(state), None
                except EpochCut as cut:
                    state, metrics, cause = cut.state, cut.metrics, cut.cause
                    if isinstance(cause, KeyboardInterrupt):  # taken: the cut epoch is kept, then the run stops
                        stops.take()
                if cause is None:
                    stops.check()  # a stop signal during the epoch drops it
                metrics = jax.device_get(metrics)
                problem = bad_metric(metrics, runner.loss_names) or first_nonfinite(runner.params_of(state), "params")
                if problem:
                    where = (
                        f"last good state (epoch {runner.epoch_of(good)}) is {sink.where(good)}"
                        if good_saved
                        else "no epoch finished before it, nothing saved"
                    )
                    raise TrainingDiverged(f"{problem} became NaN/Inf in epoch {epoch + 1}; stopped, {where}")
                if runner.evaluate is not None:
                    stops.expect(lambda: "the epoch's evaluation under way ends, then the epoch is dropped")
                    metrics.update(jax.device_get(runner.evaluate(state, eval_key(experiment.seed, epoch))))
                    if cause is None:
                        stops.check()
                last = time.perf_counter() - t0
                # A stop signal from here waits until the epoch's records are written: the run stops
                # as at an epoch boundary, never in the middle of a save (orbax's threads included).
                stops.expect(lambda: "the epoch just finished is being saved, then the run stops")
                with stops.held():
                    sink.log(state, metrics, last)
                    finished = state  # logged: an interrupt raised in the save keeps this epoch (saved again)
                    saved = sink.save(state)
                    good, good_saved, finished = state, saved, None
                    sink.show(state)
                if cause is not None:  # the cut epoch is kept: now stop as its cause asks
                    raise cause
        except KeyboardInterrupt as err:
            stops.take()
            if finished is not None:  # raised in its save: the half-written copy is gone, write it whole
                good, good_saved = finished, False
            with stops.held():
                sink.keep(good, good_saved, "interrupted")
            if isinstance(err, Terminated):
                raise
            return good
        finally:
            with stops.held():
                sink.close()
    return state


def expect_epoch(stops, ends: float | None) -> None:
    """What a stop signal's line says while an epoch runs that is expected to end at `ends`
    (`time.perf_counter()`; None: not known, the first). A runner dispatched in parts says its own."""
    if ends is None:
        stops.expect(lambda: "the epoch under way (the first: compiled first) is dropped once it ends")
    else:
        stops.expect(lambda: f"the epoch under way ends in {seconds_left(ends)} and is dropped")


# ------------------------------------------------------------------- a `sim` or `gym` command


def run_name(cmd) -> str:
    """The name of a command's run (its directory's stem)."""
    if isinstance(cmd, RealCommand):
        return f"real-{cmd.algo}-{cmd.env.mode}"
    return f"{cmd.algo}-sim-{cmd.env.mode}" if isinstance(cmd, SimCommand) else f"{cmd.algo}-{cmd.env}"


def made_env(cmd):
    """The env of a `sim` command (the simulator) or a `gym` one (made, and its spaces checked,
    raising `ipk_jax.exits.UserError` for an id that cannot be made or sizes the replay buffer
    cannot hold): before the run directory exists."""
    if isinstance(cmd, SimCommand):
        from ipk_jax.envs import ContinuumEnv

        return ContinuumEnv(cmd.env)
    from ipk_jax import validate
    from ipk_jax.exits import UserError
    from ipk_jax.loops.host import make_gym_env

    try:
        env = make_gym_env(cmd.env, cmd.run.seed)
        validate.check_replay_memory(cmd, env.observation_space.shape[0], env.action_space.shape[0])
        return env
    except ValueError as err:
        raise UserError(str(err)) from None


def action_size(env) -> int:
    """Action dimensions of a `made_env`: the simulator's, or a gymnasium env's Box."""
    return int(env.action_size if hasattr(env, "action_size") else env.action_space.shape[0])


def prior_of(cmd, env):
    """The prior a run of `cmd` acts on (`ipk_jax.rundir.Prior`): an IPK simulator run's,
    calibrated on `env` (or read from --prior.table, or back on resume); None for the other
    algorithms and for gym runs, which use none."""
    if cmd.algo not in type(cmd).prior_algos:
        return None
    from ipk_jax.loops.host import simulator_prior

    return simulator_prior(cmd, env, jax.random.fold_in(jax.random.key(cmd.run.seed), 1))


def build(cmd, env, prior=None) -> Experiment:
    """The experiment of a resolved `sim` or `gym` command on `env` (`made_env`) with `prior`
    (`prior_of`): builds only, writes nothing."""
    if isinstance(cmd, SimCommand):
        runner = sim_epoch_runner(cmd, env, None if prior is None else prior.table)
    else:
        runner = gym_epoch_runner(cmd, env)
    resume = cmd.resume is not None
    return Experiment(run_name(cmd), runner, cmd.train.epochs, cmd.run.seed, resume=resume, cmd=cmd, prior=prior)


def sim_epoch_runner(cmd: SimCommand, env, table=None) -> EpochRunner:
    """The jitted trainer for `sim --algo ipk|sac|mbpo|pilco` on `env` (`table`: IPK's prior), wrapped
    for the epoch loop."""
    from ipk_jax.agents.registry import make_algo
    from ipk_jax.loops.sim import PartedEpoch, Trainer

    if cmd.algo == "pilco":  # host-side iterations (fit, optimise, one episode), not a jitted epoch
        from ipk_jax.loops.pilco import sim_runner

        return sim_runner(env, cmd.pilco, cmd.pilco_algo, cmd.train.eval_episodes)
    trainer = Trainer(env, make_algo(cmd, env.obs_size, env.action_size, table), cmd.train)
    return EpochRunner(
        init=jax.jit(trainer.init),
        epoch=PartedEpoch(trainer),  # stop points between its parts
        cut_anywhere=False,
        evaluate=jax.jit(trainer.evaluate) if cmd.train.eval_episodes else None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=cmd.train.steps_per_epoch,
        params_of=lambda s: s.agent.sac,
    )


def gym_epoch_runner(cmd, env) -> EpochRunner:
    """The host-loop trainer on `env` (`made_env(cmd)`)."""
    from ipk_jax.agents.registry import make_algo
    from ipk_jax.loops.host import HostTrainer

    if cmd.algo == "pilco":
        from ipk_jax.loops.pilco import gym_runner

        env.close()  # PILCO makes its own
        return gym_runner(cmd.env, cmd.pilco, cmd.pilco_algo, cmd.run.seed, cmd.train.eval_episodes)
    algo = make_algo(cmd, env.observation_space.shape[0], env.action_space.shape[0])
    trainer = HostTrainer(env, algo, cmd.train.steps_per_epoch, cmd.train.eval_episodes, cmd.run.seed)
    return EpochRunner(
        init=trainer.init,
        epoch=trainer.epoch,  # a stop point at every env step
        cut_anywhere=False,
        evaluate=trainer.evaluate if cmd.train.eval_episodes else None,
        epoch_of=lambda s: int(s.epoch),
        steps_per_epoch=cmd.train.steps_per_epoch,
        params_of=lambda s: s.agent.sac,
    )
