"""The host <-> motor-controller line protocol (docs/method.md §7).

Every message, either way, is one ASCII line::

    <payload>*<CC>\\n

`<CC>` is the CRC-8 (polynomial 0x07, initial value 0, no reflection: CRC-8/SMBUS) of the
payload's bytes, as two upper-case hex digits. A line whose checksum, framing (one '*', ASCII,
at most `MAX_LINE` bytes) or fields do not parse is rejected whole; CRC-8 catches every error of
up to 8 consecutive bits, so any single corrupted byte. Payload fields are separated by one
space; the second field is always a sequence number `<seq>` (0..65535, wrapping), which a reply
echoes so that a late reply to an earlier command is recognised and dropped.

Host -> controller (numbers in motor set-point units: the simulator's accumulated `0.1·a`)::

    HELLO <seq>                      handshake
    SET <seq> <m1> <m2> <m3> <m4>    move to these absolute set-points (4 decimals)
    ENC <seq>                        read the encoders
    ZERO <seq>                       return all motors to 0 (clears a latched STOP)
    STOP <seq>                       stop now and hold; latched: SET is refused until ZERO

Controller -> host::

    OK <seq> IPKFW <version> <motors> <travel>           reply to HELLO
    ENC <seq> <e1> <e2> <e3> <e4> <flags>                reply to SET, ENC, ZERO, STOP
    ERR <seq> <code> [text]                              refused; seq '-' if unparseable

`flags` is a bit set: 1 MOVING (a motion is under way), 2 STOPPED (STOP latched), 4 LIMIT (an
encoder at or beyond the firmware's travel), 8 WATCHDOG (no command for the watchdog period:
the firmware stopped by itself). Error codes: CRC (command failed its checksum), SYNTAX, RANGE
(set-point beyond the firmware's travel), STOPPED (SET while a STOP is latched), UNKNOWN.

A SET is answered with the encoders after the command has been applied (a real controller
replies at once, while moving: MOVING set; the simulated one runs one control step of physics
first). Resending a command with the same `seq` is answered with the cached reply and not
executed twice, so the host may retry safely.
"""

from __future__ import annotations

import dataclasses

import numpy as np

MAX_LINE = 160
NUM_MOTORS = 4
VERSION = "1"

FLAG_MOVING = 1
FLAG_STOPPED = 2
FLAG_LIMIT = 4
FLAG_WATCHDOG = 8

COMMANDS = ("HELLO", "SET", "ENC", "ZERO", "STOP")
ERROR_CODES = ("CRC", "SYNTAX", "RANGE", "STOPPED", "UNKNOWN")


class FrameError(ValueError):
    """A line that is not a valid message (checksum, framing or fields)."""


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return table


_TABLE = _crc_table()


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS (poly 0x07, init 0x00, no reflection, no final xor); crc8(b'123456789') == 0xF4."""
    crc = 0
    for byte in data:
        crc = _TABLE[crc ^ byte]
    return crc


def encode(payload: str) -> bytes:
    """`payload*CC\\n` as bytes."""
    raw = payload.encode("ascii")
    if b"*" in raw or b"\n" in raw or b"\r" in raw:
        raise ValueError(f"payload may not contain '*' or line breaks: {payload!r}")
    line = raw + b"*" + f"{crc8(raw):02X}".encode("ascii") + b"\n"
    if len(line) > MAX_LINE:
        raise ValueError(f"message longer than {MAX_LINE} bytes: {payload!r}")
    return line


def decode(line: bytes) -> str:
    """The payload of one received line (with or without its line break); FrameError if invalid."""
    line = line.rstrip(b"\r\n")
    if len(line) > MAX_LINE:
        raise FrameError(f"line longer than {MAX_LINE} bytes")
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError(f"non-ASCII bytes in {line!r}") from None
    if text.count("*") != 1:
        raise FrameError(f"no single '*' checksum separator in {text!r}")
    payload, checksum = text.split("*")
    if len(checksum) != 2 or any(c not in "0123456789ABCDEF" for c in checksum):
        raise FrameError(f"malformed checksum {checksum!r} in {text!r}")
    if int(checksum, 16) != crc8(payload.encode("ascii")):
        raise FrameError(f"checksum mismatch in {text!r}")
    if not payload or payload != payload.strip() or "  " in payload:
        raise FrameError(f"malformed payload {payload!r}")
    return payload


def _fmt(x: float) -> str:
    return f"{float(x):.4f}"


def _num(text: str) -> float:
    value = float(text)
    if not np.isfinite(value):
        raise ValueError(f"non-finite number {text!r}")
    return value


def _seq(text: str) -> int:
    if not text.isdigit() or int(text) > 0xFFFF:
        raise ValueError(f"bad sequence number {text!r}")
    return int(text)


# --------------------------------------------------------------------------------- commands
@dataclasses.dataclass(frozen=True)
class Command:
    name: str
    seq: int
    setpoints: tuple[float, ...] | None = None

    def encode(self) -> bytes:
        if self.name == "SET":
            return encode(" ".join(["SET", str(self.seq), *(_fmt(x) for x in self.setpoints)]))
        return encode(f"{self.name} {self.seq}")


def set_command(seq: int, setpoints) -> Command:
    values = tuple(float(x) for x in np.asarray(setpoints, dtype=np.float64).reshape(-1))
    if len(values) != NUM_MOTORS:
        raise ValueError(f"SET needs {NUM_MOTORS} set-points, got {len(values)}")
    if not all(np.isfinite(values)):
        raise ValueError(f"SET set-points must be finite, got {values}")
    return Command("SET", seq % 0x10000, values)


def parse_command(payload: str) -> Command:
    """A decoded payload as a command (firmware side); ValueError if malformed."""
    fields = payload.split(" ")
    name = fields[0]
    if name not in COMMANDS:
        raise KeyError(name)
    if len(fields) < 2:
        raise ValueError("missing sequence number")
    seq = _seq(fields[1])
    if name == "SET":
        if len(fields) != 2 + NUM_MOTORS:
            raise ValueError(f"SET takes {NUM_MOTORS} set-points, got {len(fields) - 2}")
        return Command(name, seq, tuple(_num(x) for x in fields[2:]))
    if len(fields) != 2:
        raise ValueError(f"{name} takes no arguments")
    return Command(name, seq)


# ---------------------------------------------------------------------------------- replies
@dataclasses.dataclass(frozen=True)
class Reply:
    kind: str  # "OK", "ENC" or "ERR"
    seq: int | None  # None for an ERR to an unparseable command
    encoders: tuple[float, ...] | None = None
    flags: int = 0
    code: str = ""
    text: str = ""
    info: tuple[str, ...] = ()

    def encode(self) -> bytes:
        seq = "-" if self.seq is None else str(self.seq)
        if self.kind == "ENC":
            return encode(" ".join(["ENC", seq, *(_fmt(x) for x in self.encoders), str(int(self.flags))]))
        if self.kind == "ERR":
            text = " ".join(self.text.split())  # one line, single spaces
            return encode(" ".join(["ERR", seq, self.code] + ([text] if text else [])))
        return encode(" ".join(["OK", seq, *self.info]))


def enc_reply(seq: int, encoders, flags: int) -> Reply:
    return Reply("ENC", seq, tuple(float(x) for x in encoders), int(flags))


def err_reply(seq: int | None, code: str, text: str = "") -> Reply:
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}")
    return Reply("ERR", seq, code=code, text=text)


def hello_reply(seq: int, travel: float) -> Reply:
    return Reply("OK", seq, info=("IPKFW", VERSION, str(NUM_MOTORS), _fmt(travel)))


def parse_reply(payload: str) -> Reply:
    """A decoded payload as a reply (host side); FrameError if the fields do not parse."""
    fields = payload.split(" ")
    try:
        kind = fields[0]
        if kind == "ERR":
            if len(fields) < 3:
                raise ValueError("ERR needs a code")
            seq = None if fields[1] == "-" else _seq(fields[1])
            return Reply("ERR", seq, code=fields[2], text=" ".join(fields[3:]))
        seq = _seq(fields[1])
        if kind == "ENC":
            if len(fields) != 3 + NUM_MOTORS:
                raise ValueError(f"ENC has {len(fields) - 3} encoder fields, expected {NUM_MOTORS}")
            flags = int(fields[-1])
            if not 0 <= flags < 256:
                raise ValueError(f"bad flags {flags}")
            return Reply("ENC", seq, tuple(_num(x) for x in fields[2:-1]), flags)
        if kind == "OK":
            return Reply("OK", seq, info=tuple(fields[2:]))
        raise ValueError(f"unknown reply kind {kind!r}")
    except (ValueError, IndexError) as err:
        raise FrameError(f"malformed reply {payload!r}: {err}") from None
