"""The host side of a training run: run directory, epochs, evaluation, checkpoints, resume,
divergence checks and Ctrl-C. Shared by the simulator trainer and the gymnasium host loop."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
import time
from typing import Any, Callable

import jax
import numpy as np

from ipk_jax import checkpoint
from ipk_jax.metrics_log import MetricsLogger
from ipk_jax.plot import plot_curves
from ipk_jax.rundir import CHECKPOINTS, RunDir


class TrainingDiverged(RuntimeError):
    """A loss or a parameter became NaN/Inf; the last good checkpoint is the newest one on disk."""


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (what SLURM and other schedulers send before a kill or at preemption, a
    closed terminal), taken as Ctrl-C is: the epoch under way is abandoned, the last finished one
    kept. The process then exits with status 128 + the signal's number (143, 129)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def stop_signals_interrupt():
    """Inside, SIGTERM and SIGHUP raise `Terminated` in the main thread (elsewhere, e.g. a
    thread of the Python API, nothing changes); the handlers before are restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated(signum)

    before = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, old in before.items():
            signal.signal(sig, old)


def first_nonfinite(tree: Any, prefix: str = "") -> str | None:
    """Path of the first floating-point leaf of `tree` holding a NaN or Inf, else None."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        arr = np.asarray(leaf) if not jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key) else None
        if arr is not None and np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
            return prefix + jax.tree_util.keystr(path)
    return None


def bad_metric(metrics: dict, loss_names: tuple[str, ...]) -> str | None:
    """Name of a loss metric that is NaN/Inf although updates ran this epoch."""
    if float(metrics.get("update_steps", 0)) <= 0:
        return None
    for name in loss_names:
        if name in metrics and not math.isfinite(float(metrics[name])):
            return name
    return None


FIRST_COLUMNS = ("epoch", "env_steps", "episodes", "train_return", "train_task_length")


def host_scalars(metrics: dict) -> dict:
    """Scalars as floats; small arrays (e.g. the elite indices) as space-separated text. The
    columns a reader looks for first come first (pytrees come back with sorted keys)."""
    order = [k for k in FIRST_COLUMNS if k in metrics] + [k for k in metrics if k not in FIRST_COLUMNS]

    def cell(v):
        if isinstance(v, str):
            return v
        return float(v) if np.ndim(v) == 0 else " ".join(str(x) for x in np.asarray(v).ravel().tolist())

    return {k: cell(metrics[k]) for k in order}


@dataclasses.dataclass
class EpochRunner:
    """What the loop needs from a trainer: pure-ish callables over an explicit state."""

    init: Callable[[jax.Array], Any]  # key -> state
    epoch: Callable[[Any], tuple[Any, dict]]  # state -> (state, metrics), one epoch
    evaluate: Callable[[Any, jax.Array], dict] | None  # (state, key) -> metrics
    epoch_of: Callable[[Any], int]  # epochs completed in a state
    steps_per_epoch: int
    loss_names: tuple[str, ...] = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "q_mean")
    params_of: Callable[[Any], Any] = lambda state: state  # what the NaN check inspects
    env_steps_of: Callable[[Any], int] = lambda state: int(state.env_steps)


def run_epochs(
    runner: EpochRunner,
    run_dir: RunDir,
    epochs: int,
    seed: int,
    resume: bool = False,
    progress: bool = True,
    desc: str = "train",
    plot_ys: tuple[str, ...] = ("train_return", "eval_return"),
    keep: int = 3,
    wandb: bool = False,
) -> Any:
    """Run (or continue) `epochs` epochs, logging each and checkpointing after each (keeping `keep`).

    Stops with `TrainingDiverged` on a NaN/Inf loss or parameter; the last good state is the
    checkpoint already on disk (every finished epoch is saved, a resumed state was verified on
    restore), so nothing is saved then and that checkpoint is never overwritten. On Ctrl-C returns
    the last completed epoch (saved already; a fresh state with no epoch yet, or an epoch whose save
    the interrupt cut off, is saved then). On SIGTERM or SIGHUP does the same, then raises
    `Terminated` for the caller's exit status.
    """
    from tqdm import tqdm

    def save(state):
        meta = {"epoch": runner.epoch_of(state), "env_steps": runner.env_steps_of(state)}
        return checkpoint.save(ckpt_dir, runner.epoch_of(state), state, meta, keep=keep)

    ckpt_dir = run_dir.path / CHECKPOINTS
    # Commit the state to the device, as a restored one is: otherwise a resumed run's first epoch
    # would compile again for differently placed arguments.
    state = jax.device_put(runner.init(jax.random.key(seed)), jax.devices()[0])
    if resume:
        state, _ = checkpoint.restore(ckpt_dir, state)
        problem = first_nonfinite(runner.params_of(state), "params")
        if problem:  # saved so by an older version; resuming would only stop again
            raise TrainingDiverged(
                f"{problem} is NaN/Inf in the checkpoint of epoch {runner.epoch_of(state)} "
                f"restored from {ckpt_dir}; not resuming from it"
            )
    start_epoch = runner.epoch_of(state)
    # On resume, rows logged after the checkpoint (an epoch cut short by a crash) are dropped.
    logger = MetricsLogger(
        run_dir.path, resume=resume, resume_step=runner.env_steps_of(state) if resume else None, wandb=wandb
    )
    eval_key_root = jax.random.fold_in(jax.random.key(seed), 0x5EED)
    bar = tqdm(
        total=epochs * runner.steps_per_epoch,
        initial=start_epoch * runner.steps_per_epoch,
        disable=not progress,
        unit="step",
        desc=desc,
        dynamic_ncols=True,
    )
    good = state
    # Whether `good` is a checkpoint on disk: a restored state was verified against its checksums,
    # and every finished epoch is saved before it becomes `good`. Such a state is never re-saved
    # (re-saving would replace the verified files with a copy of what is in memory).
    good_on_disk = resume
    finished = None  # an epoch logged whose checkpoint is not written yet
    with stop_signals_interrupt():  # SIGTERM, SIGHUP: as Ctrl-C
        try:
            for epoch in range(start_epoch, epochs):
                t0 = time.perf_counter()
                state, metrics = runner.epoch(state)
                metrics = host_scalars(jax.device_get(metrics))
                elapsed = time.perf_counter() - t0
                problem = bad_metric(metrics, runner.loss_names) or first_nonfinite(runner.params_of(state), "params")
                if problem:
                    where = (
                        f"last good state (epoch {runner.epoch_of(good)}) is the checkpoint "
                        f"{ckpt_dir / str(runner.epoch_of(good))}"
                        if good_on_disk
                        else "no epoch finished before it, nothing saved"
                    )
                    raise TrainingDiverged(f"{problem} became NaN/Inf in epoch {epoch + 1}; stopped, {where}")
                if runner.evaluate is not None:
                    metrics.update(
                        host_scalars(jax.device_get(runner.evaluate(state, jax.random.fold_in(eval_key_root, epoch))))
                    )
                metrics["steps_per_s"] = runner.steps_per_epoch / elapsed
                metrics["epoch_seconds"] = elapsed
                logger.log(metrics)
                finished = state  # logged: an interrupt from here on keeps this epoch (saving it again)
                save(state)
                good, good_on_disk, finished = state, True, None
                bar.update(runner.steps_per_epoch)
                shown = {k: metrics[k] for k in ("train_return", "eval_return") if k in metrics}
                bar.set_postfix({**{k: f"{v:.1f}" for k, v in shown.items()}, "sps": f"{metrics['steps_per_s']:.0f}"})
                plot_curves(
                    logger.csv_path,
                    run_dir.path / "returns.png",
                    x="env_steps",
                    ys=tuple(y for y in plot_ys if y in metrics),
                    title=desc,
                )
        except KeyboardInterrupt as err:
            if finished is not None:  # Ctrl-C during its save: the half-written copy is gone, write it whole
                good, good_on_disk = finished, False
            path = ckpt_dir / str(runner.epoch_of(good)) if good_on_disk else save(good)
            print(
                f"\ninterrupted: saved epoch {runner.epoch_of(good)} at {path}; continue with --resume {run_dir.path}"
            )
            if isinstance(err, Terminated):
                raise
            return good
        finally:
            logger.close()
            bar.close()
    return state
