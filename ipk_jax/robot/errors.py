"""Faults of the real-robot path. The host loop maps each class to one documented behaviour
(`ipk_jax.robot.safety`): recoverable ones end the episode, the others stop the motors, save
the run's state and exit (`RobotStopped`)."""

from __future__ import annotations


class RobotFault(RuntimeError):
    """Base class of everything the host loop treats as a hardware problem."""


class FrameTimeout(RobotFault):
    """No camera frame arrived within the timeout (camera unplugged, stream ended, stalled)."""


class CameraError(RobotFault):
    """The camera could not be opened."""


class SerialFault(RobotFault):
    """The serial link to the motor controller failed; the loop stops and exits."""


class SerialTimeout(SerialFault):
    """No (valid) reply within the timeout, after the configured retries."""


class CorruptReply(SerialFault):
    """Replies failed their checksum or framing, after the configured retries."""


class FirmwareError(SerialFault):
    """The firmware answered ERR (unknown command, set-point out of its range, latched stop...)."""

    def __init__(self, message: str, code: str = ""):
        super().__init__(message)
        self.code = code


class EncoderOverRange(RobotFault):
    """An encoder reads beyond the travel limit (plus margin): stop and return to zero."""

    def __init__(self, message: str, positions=None):
        super().__init__(message)
        self.positions = positions


class TargetNotFound(RobotFault):
    """The target could not be found where it must be (start of an episode, calibration)."""


class RobotStopped(RobotFault):
    """A robot run stopped by a fault or any other error, the motors stopped and the episode under
    way saved: the message says why and what the motors did (`ipk_jax.runs` adds how to go on)."""
