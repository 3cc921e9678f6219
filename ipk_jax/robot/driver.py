"""The host side of the motor controller's serial link (protocol in `ipk_jax.robot.protocol`).

`MotorDriver` owns the port and enforces, whatever the caller asks:

- travel limits: set-points are clipped to `[-travel, travel]` (non-finite ones refused);
- a command rate limit: at least `min_interval_s` between two commands (it waits);
- framing: every reply is checked (CRC-8, fields, sequence number); a corrupt or missing reply
  is retried `retries` times with the same sequence number (the firmware answers a repeated
  sequence number from its cache without acting twice), then raises `CorruptReply` /
  `SerialTimeout`; late replies to older commands are dropped;
- encoder range: any encoder beyond `travel + overrange_margin` raises `EncoderOverRange`,
  except in `stop`, which must always get through, and in `zero` while the motors are on their
  way back (ZERO is how an over-range motor returns); one still over range once the firmware
  reports the return done raises it there.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ipk_jax.robot import protocol
from ipk_jax.robot.errors import (
    CorruptReply,
    EncoderOverRange,
    FirmwareError,
    RobotFault,
    SerialFault,
    SerialTimeout,
)


@dataclasses.dataclass(frozen=True)
class DriverConfig:
    """Serial link and motor limits."""

    baudrate: int = 115200
    """Serial baud rate (ignored by a pseudo-terminal)."""
    timeout_s: float = 0.5
    """How long to wait for each reply."""
    retries: int = 1
    """Times a command is resent after a corrupt or missing reply before the link counts as failed."""
    travel: float = 1.5
    """Set-points are clipped to [-travel, travel] (motor set-point units, the simulator's)."""
    overrange_margin: float = 0.05
    """An encoder beyond travel + this margin is a fault (stop, return to zero)."""
    min_interval_s: float = 0.01
    """Rate limit: the least time between two commands."""
    zero_tolerance: float = 0.01
    """Return to zero is complete when every encoder is within this of 0 and no motion is under way."""
    zero_timeout_s: float = 15.0
    """Return to zero must complete within this time."""
    poll_interval_s: float = 0.05
    """Encoder polling period while waiting for a motion to complete."""

    def __post_init__(self):
        for name in ("baudrate", "timeout_s", "travel", "zero_tolerance", "zero_timeout_s", "poll_interval_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"driver.{name} must be > 0, got {getattr(self, name)}")
        for name in ("retries", "overrange_margin", "min_interval_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"driver.{name} must be >= 0, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class EncoderReading:
    positions: np.ndarray  # (4,) float
    flags: int

    @property
    def moving(self) -> bool:
        return bool(self.flags & protocol.FLAG_MOVING)

    @property
    def stopped(self) -> bool:
        return bool(self.flags & protocol.FLAG_STOPPED)


@dataclasses.dataclass(frozen=True)
class FirmwareInfo:
    version: str
    motors: int
    travel: float


class ReturnToZeroFailed(RobotFault):
    """The motors did not reach zero within the timeout."""


@dataclasses.dataclass
class LinkStats:
    commands: int = 0
    retries: int = 0
    corrupt_replies: int = 0
    timeouts: int = 0
    stale_replies: int = 0


class MotorDriver:
    """Four position-controlled motors behind a serial line.

    `port` is a device path (`/dev/ttyUSB0`, a pty's slave path) or any pyserial URL; pass an
    open serial-like object as `link` instead to use another transport.
    """

    def __init__(self, port: str, config: DriverConfig = DriverConfig(), link=None):
        self.port = port
        self.config = config
        if link is None:
            import serial

            try:
                link = serial.serial_for_url(
                    port, baudrate=config.baudrate, timeout=config.timeout_s, write_timeout=config.timeout_s
                )
            except (serial.SerialException, ValueError, OSError) as err:
                raise SerialFault(f"cannot open serial port {port!r}: {err}") from None
        self._link = link
        # Short reads in a loop up to each reply's deadline (setting a pyserial timeout per read
        # would reconfigure the port every time).
        self._link.timeout = min(0.05, config.timeout_s)
        self._seq = 0
        self._buffer = b""
        self._last_send = -np.inf
        self.stats = LinkStats()
        self.last_reading: EncoderReading | None = None

    # ------------------------------------------------------------------------------ plumbing
    def close(self) -> None:
        try:
            self._link.close()
        except Exception:  # noqa: BLE001  closing a dead port must not mask the real error
            pass

    def __enter__(self) -> "MotorDriver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _throttle(self) -> None:
        wait = self._last_send + self.config.min_interval_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self._last_send = time.monotonic()

    def _readline(self, deadline: float) -> bytes | None:
        while b"\n" not in self._buffer:
            if time.monotonic() >= deadline:
                return None
            try:
                chunk = self._link.read(max(1, getattr(self._link, "in_waiting", 0) or 1))
            except Exception as err:  # noqa: BLE001  pyserial raises SerialException / OSError
                raise SerialFault(f"serial port {self.port!r} failed: {err}") from None
            if chunk:
                self._buffer += chunk
                if len(self._buffer) > 16 * protocol.MAX_LINE and b"\n" not in self._buffer:
                    self._buffer = b""  # garbage without line breaks: drop it
        line, self._buffer = self._buffer.split(b"\n", 1)
        return line

    def _write(self, data: bytes) -> None:
        try:
            self._link.write(data)
            self._link.flush()
        except Exception as err:  # noqa: BLE001
            raise SerialFault(f"cannot write to serial port {self.port!r}: {err}") from None

    def transact(self, command: protocol.Command) -> protocol.Reply:
        """Send `command` and return its (valid) reply, retrying as configured."""
        data = command.encode()
        problem = None
        for attempt in range(self.config.retries + 1):
            if attempt:
                self.stats.retries += 1
            self._throttle()
            self._write(data)
            self.stats.commands += 1
            deadline = time.monotonic() + self.config.timeout_s
            problem = "timeout"
            while True:
                line = self._readline(deadline)
                if line is None:
                    self.stats.timeouts += 1
                    break
                try:
                    reply = protocol.parse_reply(protocol.decode(line))
                except protocol.FrameError as err:
                    self.stats.corrupt_replies += 1
                    problem = f"corrupt reply ({err})"
                    break  # it may have been ours: ask again
                if reply.kind == "ERR" and reply.code == "CRC":
                    problem = "the controller received a corrupt command"
                    break
                if reply.seq != command.seq:
                    self.stats.stale_replies += 1
                    continue
                if reply.kind == "ERR":
                    raise FirmwareError(
                        f"controller refused {command.name} {command.seq}: {reply.code} {reply.text}".rstrip(),
                        reply.code,
                    )
                return reply
        tries = self.config.retries + 1
        if problem == "timeout":
            raise SerialTimeout(
                f"no reply to {command.name} {command.seq} on {self.port} within {self.config.timeout_s:g} s "
                f"({tries} tries)"
            )
        raise CorruptReply(f"{command.name} {command.seq} on {self.port}: {problem} ({tries} tries)")

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) % 0x10000
        return self._seq

    def _reading(self, reply: protocol.Reply, check: bool = True) -> EncoderReading:
        if reply.kind != "ENC":
            raise CorruptReply(f"expected an ENC reply, got {reply.kind}")
        reading = EncoderReading(np.asarray(reply.encoders, dtype=np.float64), reply.flags)
        self.last_reading = reading
        if check:
            self.check_range(reading)
        return reading

    def check_range(self, reading: EncoderReading) -> None:
        limit = self.config.travel + self.config.overrange_margin
        over = np.flatnonzero(np.abs(reading.positions) > limit)
        if over.size:
            detail = ", ".join(f"motor {i + 1} at {reading.positions[i]:+.4f}" for i in over)
            raise EncoderOverRange(f"encoder over range (limit ±{limit:g}): {detail}", reading.positions)

    # ------------------------------------------------------------------------------ commands
    def hello(self) -> FirmwareInfo:
        """Handshake; checks the controller drives 4 motors over at least the configured travel."""
        reply = self.transact(protocol.Command("HELLO", self._next_seq()))
        if reply.kind != "OK" or len(reply.info) != 4 or reply.info[0] != "IPKFW":
            raise CorruptReply(f"unexpected HELLO reply {reply}")
        try:
            info = FirmwareInfo(version=reply.info[1], motors=int(reply.info[2]), travel=float(reply.info[3]))
        except ValueError:
            raise CorruptReply(f"unexpected HELLO reply {reply}") from None
        if info.motors != protocol.NUM_MOTORS:
            raise FirmwareError(f"controller drives {info.motors} motors, expected {protocol.NUM_MOTORS}")
        if info.travel + 1e-9 < self.config.travel:
            raise FirmwareError(
                f"controller travel ±{info.travel:g} is smaller than --driver.travel {self.config.travel:g}"
            )
        return info

    def clip(self, setpoints) -> np.ndarray:
        values = np.asarray(setpoints, dtype=np.float64).reshape(-1)
        if values.shape != (protocol.NUM_MOTORS,) or not np.all(np.isfinite(values)):
            raise ValueError(f"need {protocol.NUM_MOTORS} finite set-points, got {setpoints!r}")
        return np.clip(values, -self.config.travel, self.config.travel)

    def set(self, setpoints) -> EncoderReading:
        """Move to absolute set-points (clipped to the travel); returns the encoders."""
        command = protocol.set_command(self._next_seq(), np.round(self.clip(setpoints), 4))
        return self._reading(self.transact(command))

    def read_encoders(self, check: bool = True) -> EncoderReading:
        """The encoders (and flags); with `check`, EncoderOverRange for one beyond the travel."""
        return self._reading(self.transact(protocol.Command("ENC", self._next_seq())), check=check)

    def stop(self) -> EncoderReading:
        """Stop and hold (latched until `zero`). Never raises EncoderOverRange."""
        return self._reading(self.transact(protocol.Command("STOP", self._next_seq())), check=False)

    def zero(self, wait: bool = True) -> EncoderReading:
        """Return every motor to 0 (clears a latched stop); with `wait`, poll the encoders until
        they are within `zero_tolerance` of 0 and idle. The replies are not range-checked while
        the motors move back (an over-range motor is what ZERO recovers from); raises
        EncoderOverRange when one is still over range with the motors idle, ReturnToZeroFailed
        when the return does not complete within `zero_timeout_s`."""
        reading = self._reading(self.transact(protocol.Command("ZERO", self._next_seq())), check=False)
        if not wait:
            return reading
        deadline = time.monotonic() + self.config.zero_timeout_s
        polled = False
        while reading.moving or np.max(np.abs(reading.positions)) > self.config.zero_tolerance:
            if polled and not reading.moving:  # the firmware is done (the ZERO reply itself may predate MOVING)
                try:
                    self.check_range(reading)
                except EncoderOverRange as err:
                    raise EncoderOverRange(f"still over range after a return to zero: {err}", err.positions) from None
            if time.monotonic() > deadline:
                raise ReturnToZeroFailed(
                    f"motors did not return to zero within {self.config.zero_timeout_s:g} s "
                    f"(encoders {np.round(reading.positions, 4).tolist()})"
                )
            time.sleep(self.config.poll_interval_s)
            reading = self.read_encoders(check=False)
            polled = True
        return reading
