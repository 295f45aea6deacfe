"""Zaber ASCII protocol: pure functions to encode commands and parse replies.

Commands: ``/<device> <axis> [<id>] <command...>[:<checksum>]\\n``.
Replies:  ``@<dd> <axis> [<id>] OK|RJ BUSY|IDLE <ww> <data>[:<checksum>]\\r\\n``; alerts start with
``!`` and info lines with ``#``. The checksum is two hexadecimal digits: the two's complement
(mod 256) of the byte sum of the text after the leading ``/`` or ``@``. Warning flags are two
letters (``--`` for none), e.g. WR (no reference position: not homed), FS (stall), WL (unexpected
limit). Rejection reasons in the data field include BADDATA, BADCOMMAND, BADAXIS, STATUSBUSY and
PARKED. Native units: speed data = microsteps/s x 1.6384, accel data = microsteps/s^2 x 1.6384 / 10000.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import FocalSweepError

SPEED_FACTOR = 1.6384
ACCEL_FACTOR = 1.6384 / 10000.0


class StageError(FocalSweepError, RuntimeError):
    """Base class of stage errors."""


class StageProtocolError(StageError):
    """A reply that does not parse (garbled, truncated, non-ASCII, bad checksum); quotes the raw bytes."""

    def __init__(self, message: str, raw: bytes = b""):
        super().__init__(f"{message}: {raw!r}")
        self.raw = raw


def checksum(text: str) -> str:
    """Two hex digits: two's complement of the byte sum of *text* (without the leading / or @)."""
    return f"{(-sum(text.encode('ascii'))) & 0xFF:02X}"


def encode_command(device: int, axis: int, command: str, msg_id: int | None = None, *, with_checksum: bool = False) -> bytes:
    if not 0 <= device <= 99 or not 0 <= axis <= 9:
        raise ValueError(f"device must be 0-99 and axis 0-9, got {device}, {axis}")
    if msg_id is not None and not 0 <= msg_id <= 99:
        raise ValueError(f"message id must be 0-99, got {msg_id}")
    body = f"{device} {axis}" + (f" {msg_id}" if msg_id is not None else "") + (f" {command}" if command else "")
    if with_checksum:
        body += ":" + checksum(body)
    return ("/" + body + "\n").encode("ascii")


@dataclass(frozen=True)
class Reply:
    kind: str  # "@" reply, "!" alert, "#" info
    device: int
    axis: int
    msg_id: int | None
    flag: str | None  # OK / RJ (replies only)
    status: str | None  # BUSY / IDLE
    warning: str | None  # "--" or two letters
    data: str

    @property
    def ok(self) -> bool:
        return self.flag == "OK"


def parse_reply(raw: bytes, *, require_checksum: bool = False) -> Reply:
    """Parse one line; StageProtocolError (quoting the raw bytes) when it is not a valid message."""
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise StageProtocolError("non-ASCII bytes in a reply", raw) from None
    text = text.rstrip("\r\n")
    if not text or text[0] not in "@!#":
        raise StageProtocolError("a reply must start with @, ! or #", raw)
    kind, body = text[0], text[1:]
    if ":" in body:
        body, cs = body.rsplit(":", 1)
        if len(cs) != 2 or cs.upper() != checksum(body):
            raise StageProtocolError("bad checksum", raw)
    elif require_checksum:
        raise StageProtocolError("missing checksum", raw)
    parts = body.split(" ")
    try:
        device, axis = int(parts[0]), int(parts[1])
    except (IndexError, ValueError):
        raise StageProtocolError("no device and axis number", raw) from None
    rest = parts[2:]
    if kind == "#":
        return Reply("#", device, axis, None, None, None, None, " ".join(rest))
    msg_id = None
    if rest and rest[0].isdigit():
        msg_id = int(rest[0])
        rest = rest[1:]
    if kind == "@":
        if len(rest) < 4 or rest[0] not in ("OK", "RJ") or rest[1] not in ("BUSY", "IDLE") or len(rest[2]) != 2:
            raise StageProtocolError("truncated or malformed reply", raw)
        return Reply("@", device, axis, msg_id, rest[0], rest[1], rest[2], " ".join(rest[3:]))
    if len(rest) < 2 or rest[0] not in ("BUSY", "IDLE") or len(rest[1]) != 2:
        raise StageProtocolError("truncated or malformed alert", raw)
    return Reply("!", device, axis, msg_id, None, rest[0], rest[1], " ".join(rest[2:]))


def format_reply(device: int, axis: int, msg_id: int | None, flag: str, status: str, warning: str, data: str,
                 *, with_checksum: bool = False) -> bytes:
    body = f"{device:02d} {axis}" + (f" {msg_id}" if msg_id is not None else "") + f" {flag} {status} {warning} {data}"
    if with_checksum:
        body += ":" + checksum(body)
    return ("@" + body + "\r\n").encode("ascii")


def format_alert(device: int, axis: int, status: str, warning: str, data: str = "") -> bytes:
    return (f"!{device:02d} {axis} {status} {warning} {data}".rstrip() + "\r\n").encode("ascii")


def parse_command(raw: bytes) -> tuple[int, int, int | None, str, bool]:
    """(device, axis, id, command, had_checksum) of a command line; ValueError if malformed."""
    text = raw.decode("ascii").strip()
    if not text.startswith("/"):
        raise ValueError("not a command")
    body = text[1:]
    had = False
    if ":" in body:
        body, cs = body.rsplit(":", 1)
        if cs.upper() != checksum(body):
            raise ValueError("bad checksum")
        had = True
    parts = body.split()
    device = int(parts[0]) if parts else 0
    axis = int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else 0
    rest = parts[2:] if len(parts) > 1 and parts[1].isdigit() else parts[1:]
    msg_id = None
    if rest and rest[0].isdigit():
        msg_id = int(rest[0])
        rest = rest[1:]
    return device, axis, msg_id, " ".join(rest), had
