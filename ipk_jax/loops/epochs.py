"""What the epoch loop (`ipk_jax.experiment.run`) runs and checks: a trainer's epoch functions
(`EpochRunner`), the divergence checks, SIGTERM/SIGHUP taken as Ctrl-C, an epoch cut short but
kept (`EpochCut`), and a metrics row's host values. Shared by the simulator trainer, the gymnasium
host loop, PILCO, the robot, the sweep and the comparison."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
from typing import Any, Callable

import jax
import numpy as np


class TrainingDiverged(RuntimeError):
    """A loss or a parameter became NaN/Inf; the last good checkpoint is the newest one on disk."""


class EpochCut(Exception):
    """An epoch stopped part way by `cause` (a fault, Ctrl-C, a signal) whose part is kept: a robot's
    episode, whose moves happened and whose transitions were learned from. The loop logs and saves
    `state` and `metrics` as a finished epoch, then stops for `cause` as it would have anyway."""

    def __init__(self, state: Any, metrics: dict, cause: BaseException):
        super().__init__(str(cause))
        self.state, self.metrics, self.cause = state, metrics, cause


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP (what SLURM and other schedulers send before a kill or at preemption, a
    closed terminal), taken as Ctrl-C is: the epoch under way is abandoned, the last finished one
    kept. The process then exits with status 128 + the signal's number (143, 129)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def stop_error(signum: int) -> KeyboardInterrupt:
    """What a stop signal raises: KeyboardInterrupt for Ctrl-C's SIGINT, `Terminated` for the others."""
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


class StopSignals:
    """The handler of the stop signals: raises `stop_error` at once, or, inside `held()`, when
    the block ends (so that what it does, such as a checkpoint save, is never cut in half)."""

    def __init__(self):
        self.holding = 0
        self.pending: int | None = None

    def __call__(self, signum, frame):
        if not self.holding:
            raise stop_error(signum)
        self.pending = self.pending or signum  # the first one counts; the block is not cut short

    @contextlib.contextmanager
    def held(self):
        """Inside, a stop signal waits for the block to end (a save in flight finishes), then is
        raised as it would have been at the block's end. One that left by an error is dropped."""
        self.holding += 1
        try:
            yield
        finally:
            self.holding -= 1
            signum = None if self.holding else self.pending
            if signum is not None:
                self.pending = None
        if signum is not None:
            raise stop_error(signum)


@contextlib.contextmanager
def stop_signals_interrupt():
    """Inside, SIGTERM and SIGHUP raise `Terminated` in the main thread, and Ctrl-C its
    KeyboardInterrupt, through a `StopSignals` (yielded: its `held()` defers them); a signal that
    is ignored (`nohup`, a background job's SIGINT) stays ignored. Elsewhere (a thread of the
    Python API) nothing changes. The handlers before are restored after."""
    stops = StopSignals()
    if threading.current_thread() is not threading.main_thread():
        yield stops
        return
    before = {}
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        old = signal.getsignal(sig)
        if old is not signal.SIG_IGN and (
            sig != signal.SIGINT or old is signal.default_int_handler or isinstance(old, StopSignals)
        ):
            before[sig] = signal.signal(sig, stops)
    try:
        yield stops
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
    if not loss_names or float(metrics.get("update_steps", 0)) <= 0:
        return None
    for name in loss_names:
        if name in metrics and not math.isfinite(float(metrics[name])):
            return name
    return None


FIRST_COLUMNS = ("epoch", "env_steps", "episodes", "train_return", "train_task_length")


def host_scalars(metrics: dict) -> dict:
    """Scalars as floats (Python ints, e.g. a robot episode's counts, and strings as they are);
    small arrays (e.g. the elite indices) as space-separated text. The columns a reader looks for
    first come first (pytrees come back with sorted keys)."""
    order = [k for k in FIRST_COLUMNS if k in metrics] + [k for k in metrics if k not in FIRST_COLUMNS]

    def cell(v):
        if isinstance(v, (str, int)):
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
    # Put the initial state on the first device, as a restored one is (else a resumed run's first
    # epoch compiles again for differently placed arguments); False where `init` places it itself.
    commit: bool = True
