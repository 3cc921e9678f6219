"""What the epoch loop (`ipk_jax.experiment.run`) runs and checks: a trainer's epoch functions
(`EpochRunner`), the divergence checks, an epoch cut short but kept (`EpochCut`), and a metrics
row's host values. Shared by the simulator trainer, the gymnasium host loop, PILCO, the robot, the
sweep and the comparison. The stop signals (Ctrl-C, SIGTERM, SIGHUP) are `ipk_jax.stops`'."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import numpy as np

from ipk_jax.stops import StopSignals, Terminated, stop_error, stop_point, stop_signals  # noqa: F401  (re-exported)


class TrainingDiverged(RuntimeError):
    """A loss or a parameter became NaN/Inf; the last good checkpoint is the newest one on disk."""


class EpochCut(Exception):
    """An epoch stopped part way by `cause` (a fault, Ctrl-C, a signal) whose part is kept: a robot's
    episode, whose moves happened and whose transitions were learned from. The loop logs and saves
    `state` and `metrics` as a finished epoch, then stops for `cause` as it would have anyway."""

    def __init__(self, state: Any, metrics: dict, cause: BaseException):
        super().__init__(str(cause))
        self.state, self.metrics, self.cause = state, metrics, cause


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
    # Whether a stop signal may raise anywhere in `epoch` (`ipk_jax.stops.StopSignals.cuttable`):
    # a robot's episode, which stops the motors and keeps its part (`EpochCut`). False: `epoch`
    # calls `ipk_jax.stops.stop_point()` where it may stop (between the chunks of a sim epoch).
    cut_anywhere: bool = True
