"""A simulated motor controller: speaks `ipk_jax.robot.protocol` on a pseudo-terminal and drives
the simulated robot, so the real `MotorDriver` is tested over a real serial device.

    world = SimWorld(env)
    with SimFirmware(world) as fw:          # opens the pty, starts the firmware thread
        driver = MotorDriver(fw.port)       # fw.port is the pty's slave path, e.g. /dev/pts/5

Timing is lock-step by default: a SET runs one control step of physics (the env's jitted step,
motors moving towards the set-points) before its reply, so the host needs no wait. With
`period_s > 0` the world runs in wall-clock time instead (`--realtime`), as hardware does: one
control step per `period_s`, whatever the host does. A SET is answered at once and its step runs
on arrival, unless that would put the world more than half a period ahead of the wall clock (then
it waits); when no SET comes, the world moves on with the motors held at their last set-point (and
the target following its route's rule), one step per period once it lags half a period. So a host
that acts every period sees one step per SET, and a host that stalls finds the world moved on. A
robot at rest after a return to zero waits for the next command (the rig holds the new target at
its route's start until the episode begins). ZERO is answered at
once, as a real controller does; the motors then ramp to 0 at full speed and the robot settles
for `settle_steps` control steps, one control step whenever no command is waiting, and replies
carry MOVING until that is over (the host polls ENC). With `rest_after_zero` (the default) the
robot is then put at rest: the simulated chain has a lightly damped swing that takes minutes to
die out after a large motion, where a real robot is waited for (`--safety.settle-s`); episodes
then start from rest, as the simulator's do. Encoders report the set-points
actually reached. With `watchdog_s > 0` the firmware latches a stop (flags STOPPED|WATCHDOG)
when no command arrives for that long, as a real one should.

Fault injection (`firmware.faults`, may be changed while running) for the host's safety tests:
corrupt replies (one byte changed), dropped replies, and encoders reading over range.
"""

from __future__ import annotations

import dataclasses
import os
import select
import threading
import time
import tty

import numpy as np

from ipk_jax.robot import protocol
from ipk_jax.robot.sim_world import SimWorld


@dataclasses.dataclass
class FirmwareFaults:
    """Faults to inject into replies. Counters count down as they are used."""

    corrupt_replies: int = 0
    """The next this-many replies have one byte changed (the CRC no longer matches)."""
    drop_replies: int = 0
    """The next this-many replies are not sent."""
    corrupt_prob: float = 0.0
    """Each reply is corrupted with this probability."""
    drop_prob: float = 0.0
    """Each reply is dropped with this probability."""
    corrupt_after_sets: int | None = None
    """Once this many SETs have been served (the one being answered included), every reply is
    corrupted (a noisy line)."""
    drop_after_sets: int | None = None
    """Likewise, from then on no reply is sent (a dead line)."""
    overrange_after_sets: int | None = None
    """Once this many SETs have been served (the one being answered included), encoder
    `overrange_motor` reads `overrange_value`..."""
    overrange_replies: int = 1
    """...in this many replies (a large number makes it persist)."""
    overrange_motor: int = 0
    overrange_value: float = 2.5
    seed: int = 0


class SimFirmware:
    """The controller's firmware, in a thread, on the master side of a pty."""

    def __init__(
        self,
        world: SimWorld,
        travel: float | None = None,
        settle_steps: int = 10,
        watchdog_s: float = 0.0,
        faults: FirmwareFaults | None = None,
        rest_after_zero: bool = True,
        period_s: float = 0.0,
    ):
        self.world = world
        self.period_s = float(period_s)  # 0: lock-step; else the world's control period in wall time
        self._world_time: float | None = None  # wall time the world has been simulated to (None: at rest)
        self._fresh = False  # a motion command arrived that has had no control step yet
        self.held_steps = 0  # control steps run with the motors held, no command or motion under way (real time)
        self.travel = float(world.env.config.motor_travel if travel is None else travel)
        self.settle_steps = settle_steps
        self.rest_after_zero = rest_after_zero
        self.zeros_completed = 0
        self.watchdog_s = watchdog_s
        self.faults = faults or FirmwareFaults()
        self.stopped = False
        self.watchdog_tripped = False
        self.watchdog_trips = 0
        self.sets = 0
        self._goal: np.ndarray | None = None  # set-points of a motion under way
        self._zeroing = False
        self._settle_left = 0
        self.log: list[str] = []  # names of the commands received, in order ("?" for corrupt ones)
        self._rng = np.random.default_rng(self.faults.seed)
        self._last: tuple[str, bytes] | None = None  # (command line, reply) for retransmissions
        self._last_seq: int | None = None  # sequence number of the last executed command
        self.stale_refused = 0  # SET/ZERO refused for a sequence number not newer than the last
        self._master = self._slave = None
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()
        self.port: str | None = None
        self.error: BaseException | None = None

    # ------------------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, before anyone opens it
        self._master, self._slave = master, slave
        self.port = os.ttyname(slave)
        self._halt.clear()
        self._thread = threading.Thread(target=self._serve, name="sim-firmware", daemon=True)
        self._thread.start()
        return self.port

    def close(self) -> None:
        self._halt.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self) -> "SimFirmware":
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------ serving
    def _serve(self) -> None:
        buffer = b""
        last_command = time.monotonic()
        try:
            while not self._halt.is_set():
                if self.period_s > 0:
                    due = self._tick_due()
                    wait = 0.02 if due is None else min(0.02, max(0.0, due - time.monotonic()))
                else:
                    wait = 0.0 if self._moving() else 0.02
                ready, _, _ = select.select([self._master], [], [], wait)
                if self.watchdog_s > 0 and not self.stopped and time.monotonic() - last_command > self.watchdog_s:
                    self.stopped = self.watchdog_tripped = True
                    self._goal, self._zeroing = None, False
                    self.watchdog_trips += 1
                if not ready:
                    if self.period_s > 0:
                        self._clock()
                    elif self._moving():
                        self._motion_step()
                    continue
                try:
                    chunk = os.read(self._master, 4096)
                except OSError:  # the host side closed; wait for it to reopen
                    time.sleep(0.02)
                    continue
                buffer += chunk
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    last_command = time.monotonic()
                    reply = self._handle(line)
                    if reply is not None:
                        self._send(reply)
                if len(buffer) > 16 * protocol.MAX_LINE:
                    buffer = b""
                if self.period_s > 0:
                    self._clock()  # after the replies: a SET's step does not delay its answer
        except BaseException as err:  # noqa: BLE001  report, do not die silently
            self.error = err

    def _send(self, reply: bytes) -> None:
        f = self.faults
        if f.drop_after_sets is not None and self.sets >= f.drop_after_sets:
            return
        if f.drop_replies > 0 or (f.drop_prob and self._rng.random() < f.drop_prob):
            f.drop_replies = max(0, f.drop_replies - 1)
            return
        persistent = f.corrupt_after_sets is not None and self.sets >= f.corrupt_after_sets
        if persistent or f.corrupt_replies > 0 or (f.corrupt_prob and self._rng.random() < f.corrupt_prob):
            f.corrupt_replies = max(0, f.corrupt_replies - 1)
            reply = corrupt_byte(reply, self._rng)
        os.write(self._master, reply)

    def _moving(self) -> bool:
        return self._goal is not None

    def _motion_step(self) -> None:
        """One control step of an unfinished motion (a far SET, a return to zero, settling)."""
        if np.max(np.abs(self.world.setpoint - self._goal)) > 1e-6:
            self.world.drive(self._goal)
        elif self._settle_left > 0:
            self.world.drive(self._goal)
            self._settle_left -= 1
        else:
            if self._zeroing:
                if self.rest_after_zero:
                    self.world.to_rest()
                    self._world_time = None  # at rest: the world waits for the next command
                self.zeros_completed += 1
            self._goal, self._zeroing = None, False

    # ------------------------------------------------------------------------------ real time
    def _tick_due(self) -> float | None:
        """When the world's next control step is due (monotonic time), None while at rest."""
        half = self.period_s / 2
        if self._fresh:
            return -np.inf if self._world_time is None else self._world_time - half
        return None if self._world_time is None else self._world_time + half

    def _clock(self) -> None:
        """Run the world's control step if one is due: a new command's, or the motors held."""
        due = self._tick_due()
        now = time.monotonic()
        if due is None or now < due:
            return
        # the step covers the next period of wall time (from rest: from now); a firmware thread
        # that was starved of the CPU catches up step by step
        self._world_time = (now if self._world_time is None else self._world_time) + self.period_s
        fresh, self._fresh = self._fresh, False
        steps = self.world.physics_steps
        if self._moving():
            self._motion_step()
        if self._world_time is not None and self.world.physics_steps == steps:  # a step with nothing to move
            self.world.drive(self.world.setpoint)
            self.held_steps += not fresh

    def _flags(self, positions) -> int:
        flags = protocol.FLAG_MOVING if self._moving() else 0
        if self.stopped:
            flags |= protocol.FLAG_STOPPED
        if self.watchdog_tripped:
            flags |= protocol.FLAG_WATCHDOG
        if np.any(np.abs(positions) >= self.travel - 1e-9):
            flags |= protocol.FLAG_LIMIT
        return flags

    def _encoders(self, seq: int) -> bytes:
        positions = self.world.setpoint.copy()
        f = self.faults
        if f.overrange_after_sets is not None and self.sets >= f.overrange_after_sets and f.overrange_replies > 0:
            f.overrange_replies -= 1
            positions[f.overrange_motor] = f.overrange_value
        return protocol.enc_reply(seq, positions, self._flags(positions)).encode()

    def _handle(self, line: bytes) -> bytes | None:
        try:
            payload = protocol.decode(line)
        except protocol.FrameError:
            self.log.append("?")
            return protocol.err_reply(None, "CRC").encode()
        if self._last is not None and self._last[0] == payload:
            self.log.append("resend")
            return self._last[1]  # a retransmission: same reply, not executed twice
        try:
            command = protocol.parse_command(payload)
        except KeyError:
            self.log.append("?")
            return protocol.err_reply(_seq_of(payload), "UNKNOWN", payload.split(" ")[0]).encode()
        except ValueError as err:
            self.log.append("?")
            return protocol.err_reply(_seq_of(payload), "SYNTAX", str(err)).encode()
        if command.name in STALE_CHECKED and self._last_seq is not None and not seq_newer(command.seq, self._last_seq):
            # A replayed or reordered motion command: executing it would move to an old set-point.
            self.log.append("stale")
            self.stale_refused += 1
            return protocol.err_reply(
                command.seq,
                "SYNTAX",
                f"stale seq {command.seq}: not newer than the last executed {self._last_seq}; HELLO starts over",
            ).encode()
        self.log.append(command.name)
        self._last_seq = command.seq
        try:
            reply = self._execute(command)
        except Exception as err:  # noqa: BLE001  a firmware bug must not kill the link
            self.error = err
            return protocol.err_reply(command.seq, "UNKNOWN", type(err).__name__).encode()
        self._last = (payload, reply)
        return reply

    def _execute(self, command: protocol.Command) -> bytes:
        seq = command.seq
        if command.name == "HELLO":
            return protocol.hello_reply(seq, self.travel).encode()
        if command.name == "ENC":
            return self._encoders(seq)
        if command.name == "STOP":
            self.stopped = True
            self._goal, self._zeroing = None, False
            return self._encoders(seq)
        if command.name == "ZERO":
            self.stopped = self.watchdog_tripped = False
            self._goal, self._zeroing, self._settle_left = np.zeros(protocol.NUM_MOTORS), True, self.settle_steps
            self._fresh = self.period_s > 0
            return self._encoders(seq)
        # SET
        if self.stopped:
            return protocol.err_reply(seq, "STOPPED", "send ZERO to clear the stop").encode()
        targets = np.asarray(command.setpoints)
        if np.any(np.abs(targets) > self.travel + 1e-9):
            return protocol.err_reply(seq, "RANGE", f"set-points beyond +-{self.travel:g}").encode()
        # A new set-point overrides any motion under way. One control step now (lock-step); a
        # set-point beyond one step's reach goes on while idle, with MOVING set.
        self._goal, self._zeroing, self._settle_left = targets.astype(np.float64), False, 0
        self.sets += 1
        if self.period_s > 0:  # its control step runs on the world's clock (`_clock`), after this reply
            self._fresh = True
            return self._encoders(seq)
        self.world.drive(targets)
        if np.max(np.abs(self.world.setpoint - self._goal)) <= 1e-6:
            self._goal = None
        return self._encoders(seq)


# Commands refused when their sequence number is not newer than the last executed one (modulo
# the 16-bit wrap): the ones that move the motors. HELLO starts a new session (a host restarts its
# count), STOP is always obeyed (safety) and ENC changes nothing; each still sets the last number.
STALE_CHECKED = ("SET", "ZERO")


def seq_newer(seq: int, last: int) -> bool:
    """Whether `seq` comes after `last` in 16-bit serial-number arithmetic (RFC 1982): up to
    32767 ahead, across the wrap from 65535 to 0."""
    return 0 < (seq - last) % 0x10000 < 0x8000


def _seq_of(payload: str) -> int | None:
    fields = payload.split(" ")
    return int(fields[1]) if len(fields) > 1 and fields[1].isdigit() and int(fields[1]) <= 0xFFFF else None


def corrupt_byte(line: bytes, rng: np.random.Generator) -> bytes:
    """`line` with one byte before its line break changed to another byte that is not a line break."""
    data = bytearray(line)
    i = int(rng.integers(0, len(data) - 1))
    new = data[i]
    while new == data[i] or new in (0x0A, 0x0D):
        new = int(rng.integers(0, 256))
    data[i] = new
    return bytes(data)
