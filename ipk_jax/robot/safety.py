"""Safety rules of the real-robot loop (docs/method.md §3, §7) and the actions that carry them out.

| event                                   | behaviour                                              |
| --------------------------------------- | ------------------------------------------------------ |
| target lost / out of view (§3)          | reward - 10, episode ends, return to zero, go on       |
| encoder over range                      | STOP, episode ends ("overrange"), return to zero, go on |
| still over range after return to zero   | fatal (below)                                          |
| watchdog stop between episodes          | cleared by a ZERO before the episode's first SET       |
| lost frame (camera timeout)             | fatal: STOP, save state, exit with a message           |
| serial timeout / corrupt replies        | fatal (after `driver.retries` resends)                 |
| controller refuses a command (ERR)      | fatal                                                  |
| return to zero does not complete        | fatal                                                  |
| target not found at an episode's start  | fatal                                                  |
| Ctrl-C, SIGTERM, SIGHUP                 | STOP, return to zero, save state, exit 130 / 143 / 129 |
| any other error (a bug, a bad checkpoint)| fatal                                                  |

Fatal: STOP (`Halt`), save state, exit 4 with a message. "Save state" is a checkpoint of
everything learned (networks, optimiser, replay buffers, keys, counters), the same as at every
episode end (the episode cut short counts as one), so `--resume` goes on from its end.
"""

from __future__ import annotations

import dataclasses
import sys
import time

from ipk_jax.robot.errors import EncoderOverRange, RobotFault


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Timeouts and waits of the host loop."""

    frame_timeout_s: float = 2.0
    """A frame that does not arrive within this is a fault."""
    start_timeout_s: float = 10.0
    """At an episode's start the target must be found within this (frames are read until then)."""
    settle_s: float = 0.0
    """Wait after a return to zero before the next episode (hardware: let the robot stop swinging;
    the simulated firmware settles the robot itself before it replies)."""
    learner_wait_s: float = 300.0
    """With a learner thread: between episodes (and after a fault, the motors stopped) the
    learner must finish the transitions queued within this, else the run stops."""

    def __post_init__(self):
        for name in ("frame_timeout_s", "start_timeout_s", "learner_wait_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"safety.{name} must be > 0, got {getattr(self, name)}")
        if self.settle_s < 0:
            raise ValueError(f"safety.settle_s must be >= 0, got {self.settle_s}")


def return_to_zero(driver, config: SafetyConfig):
    """ZERO, wait until the encoders read 0 and the motors are idle, then settle. Raises
    EncoderOverRange (still over range: fatal here), ReturnToZeroFailed or a SerialFault."""
    reading = driver.zero(wait=True)
    if config.settle_s:
        time.sleep(config.settle_s)
    return reading


def clear_watchdog(driver, config: SafetyConfig) -> bool:
    """Before an episode's first SET: read the encoders and, if the firmware's watchdog latched a
    stop while the host was busy between commands (saving a checkpoint, compiling), clear it with
    a return to zero (the robot is at zero already). Returns whether it had. A stop latched for
    any other reason is left: the SET is refused and the run stops."""
    from ipk_jax.robot.protocol import FLAG_WATCHDOG

    reading = driver.read_encoders()
    if reading.stopped and reading.flags & FLAG_WATCHDOG:
        return_to_zero(driver, config)
        return True
    return False


def emergency_stop(driver) -> str:
    """Best effort STOP; returns a line for the exit message (never raises)."""
    if driver is None:
        return "no motor link was open"
    try:
        driver.stop()
        return "motors stopped (STOP acknowledged)"
    except Exception as err:  # noqa: BLE001  the link may be what failed
        return f"STOP not acknowledged ({err}); the controller's watchdog must stop the motors"


class Halt:
    """The motors' stop when a run ends early, carried out once whichever handler meets the error
    first (the episode's, then the run's): STOP; after an interrupt (Ctrl-C, SIGTERM, SIGHUP: a stop
    asked for, the link still up) also a return to zero, said on stderr. `note` says what was done."""

    def __init__(self, driver, config: SafetyConfig):
        self.driver, self.config, self.note = driver, config, None

    def __call__(self, err: BaseException) -> str:
        if self.note is None:
            self.note = emergency_stop(self.driver)
            if isinstance(err, KeyboardInterrupt) and self.driver is not None:
                try:
                    return_to_zero(self.driver, self.config)
                    self.note += ", returned to zero"
                except Exception as zero_err:  # noqa: BLE001  said, not raised: the run is stopping anyway
                    self.note += f"; the return to zero failed ({describe(zero_err)})"
                print(f"{describe(err)}: {self.note}", file=sys.stderr, flush=True)
        return self.note


def recoverable(err: BaseException) -> bool:
    """Faults that end the episode (after a stop and a return to zero) instead of the run."""
    return isinstance(err, EncoderOverRange)


def describe(err: BaseException) -> str:
    if isinstance(err, KeyboardInterrupt):  # SIGTERM, SIGHUP: `ipk_jax.loops.epochs.Terminated`, named by its signal
        return f"terminated by {err}" if hasattr(err, "signum") else "interrupted (Ctrl-C)"
    kind = type(err).__name__
    return f"{kind}: {err}" if isinstance(err, RobotFault) else f"unexpected {kind}: {err}"
