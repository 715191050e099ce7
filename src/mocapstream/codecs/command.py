"""MocapApi's remote-command frames (docs/PROTOCOL.md, "Remote commands"), sans-IO.

Over the TCP connection that carries the frames, every command and reply is one frame:
``DF D4``, ``4A 00``, a u32 little-endian length N, N bytes of compact JSON (one object),
``DF E4``. Decoding is strict about the frame (magic, length cap, trailer, JSON, an object) and
tolerant of the JSON's key order. A command frame is not a motion format (no records, no
skeleton, no ``--format``), so it lives beside ``FORMATS`` rather than in it: the TCP framer
recognises it next to whichever format it cuts (``codecs.framer``).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from typing import Any

from .errors import DecodeError, TooShort

#: The frame's first four bytes: ``DF D4`` then ``4A 00``.
COMMAND_TOKEN = b"\xdf\xd4"
COMMAND_HEAD = b"\xdf\xd4\x4a\x00"
COMMAND_TRAILER = b"\xdf\xe4"
HEADER = 8  # head (4) + u32 length
#: Our cap on the JSON length (not a wire fact): a longer claim is a bad length.
MAX_PAYLOAD = 1 << 16

#: Commands MocapApi sends, each with the extra fields it carries (besides Index, TimeStamp).
COMMANDS: dict[str, tuple[str, ...]] = {
    "StartCapture": ("DeviceRadio",),
    "StopCapture": ("ExtraFlag",),
    "ZeroPosition": ("AvatarName",),
    "CalibrateMotion": ("AvatarName", "DeviceRadio"),
    "StartRecored": ("TakeName",),
    "StopRecored": (),
    "ResumeOriginalPosture": ("AvatarName",),
}
#: The Result code we send for success (our choice: see docs/PROTOCOL.md).
SUCCESS = 0
#: The Result code our replay sends for a refused or unknown command (our choice).
FAILURE = 1

_LEN = struct.Struct("<I")


class BadCommandMagic(DecodeError):
    kind = "command-bad-magic"


class BadCommandLength(DecodeError):
    kind = "command-bad-length"


class BadCommandTrailer(DecodeError):
    kind = "command-bad-trailer"


class BadCommandJson(DecodeError):
    kind = "command-bad-json"


class CommandNotObject(DecodeError):
    kind = "command-not-object"


def frame_length(buf: Any, offset: int = 0) -> int | None:
    """Bytes of the command frame at ``offset``; None while its header is incomplete. Raises
    BadCommandMagic or BadCommandLength for what cannot begin a command frame."""
    avail = len(buf) - offset
    head = bytes(buf[offset:offset + min(4, avail)])
    if not COMMAND_HEAD.startswith(head):
        raise BadCommandMagic(f"not a command frame: starts {head.hex()}")
    if avail < HEADER:
        return None
    (n,) = _LEN.unpack_from(buf, offset + 4)
    if n > MAX_PAYLOAD:
        raise BadCommandLength(f"command frame claims {n} bytes of JSON (cap {MAX_PAYLOAD})")
    return HEADER + n + len(COMMAND_TRAILER)


def encode(message: dict[str, Any]) -> bytes:
    """One frame holding ``message`` as compact JSON (keys sorted, so the bytes are stable)."""
    body = json.dumps(message, separators=(",", ":"), sort_keys=True,
                      ensure_ascii=False, allow_nan=False).encode("utf-8")
    if len(body) > MAX_PAYLOAD:
        raise ValueError(f"command JSON of {len(body)} bytes exceeds {MAX_PAYLOAD}")
    return COMMAND_HEAD + _LEN.pack(len(body)) + body + COMMAND_TRAILER


def decode(data: Any) -> dict[str, Any]:
    """The JSON object of one whole frame (``data`` is exactly that frame)."""
    data = bytes(data)
    n = frame_length(data)
    if n is None:
        raise TooShort(f"command frame of {len(data)} bytes: its header is {HEADER}")
    if len(data) < n:
        raise TooShort(f"command frame of {len(data)} bytes; its header says {n}")
    if len(data) > n:
        raise BadCommandLength(f"command frame of {len(data)} bytes; its header says {n}")
    if data[n - 2:n] != COMMAND_TRAILER:
        raise BadCommandTrailer(f"command frame ends {data[n - 2:n].hex()}, not dfe4")
    try:
        obj = json.loads(data[HEADER:n - 2].decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise BadCommandJson(f"command frame JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise CommandNotObject(f"command frame holds a JSON {type(obj).__name__}, not an object")
    return obj


# --- messages -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    """``{"Type":"Command","Command":name,"Index":..,"TimeStamp":..,<fields>}``."""

    name: str
    index: int
    timestamp: float
    fields: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {**self.fields, "Type": "Command", "Command": self.name, "Index": self.index,
                "TimeStamp": self.timestamp}


@dataclass(frozen=True)
class Response:
    """The acknowledgement that comes first: ``{"Type":"Response","Command":..,"Index":..}``."""

    command: str
    index: int

    def to_json(self) -> dict[str, Any]:
        return {"Type": "Response", "Command": self.command, "Index": self.index}


@dataclass(frozen=True)
class Result:
    """The outcome: ``Code`` (0 success, our choice), ``Message`` and ``TimeStamp`` (always
    present: MocapApi aborts without it)."""

    command: str
    index: int
    code: int
    message: str
    timestamp: float

    @property
    def ok(self) -> bool:
        return self.code == SUCCESS

    def to_json(self) -> dict[str, Any]:
        return {"Type": "Result", "Command": self.command, "Index": self.index,
                "Code": self.code, "Message": self.message, "TimeStamp": self.timestamp}


@dataclass(frozen=True)
class Notify:
    """``{"Type":"Notify", event: body}`` (``RecordStarted`` / ``RecordFinished``)."""

    event: str
    body: Any = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"Type": "Notify", self.event: self.body}


@dataclass(frozen=True)
class Unknown:
    """A well-framed object of a ``Type`` we do not know (kept, not refused)."""

    data: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return dict(self.data)


Message = Command | Response | Result | Notify | Unknown


def _get(obj: dict, key: str, kind: type, what: str) -> Any:
    v = obj.get(key)
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or isinstance(v, bool):
        raise BadCommandJson(f"{what} without a valid {key}: {v!r}")
    return v


def parse(obj: dict[str, Any]) -> Message:
    """The typed message of a decoded object; BadCommandJson when a known Type lacks a field."""
    t = obj.get("Type")
    if t == "Command":
        name = _get(obj, "Command", str, "Command")
        fields = {k: v for k, v in obj.items() if k not in ("Type", "Command", "Index",
                                                            "TimeStamp")}
        return Command(name, _get(obj, "Index", int, name), _get(obj, "TimeStamp", float, name),
                       fields)
    if t == "Response":
        name = _get(obj, "Command", str, "Response")
        return Response(name, _get(obj, "Index", int, "Response"))
    if t == "Result":
        name = _get(obj, "Command", str, "Result")
        return Result(name, _get(obj, "Index", int, "Result"), _get(obj, "Code", int, "Result"),
                      str(obj.get("Message", "")), _get(obj, "TimeStamp", float, "Result"))
    if t == "Notify":
        events = [k for k in obj if k != "Type"]
        if len(events) != 1:
            raise BadCommandJson(f"Notify with {len(events)} events, not one")
        return Notify(events[0], obj[events[0]])
    return Unknown(dict(obj))


def decode_message(data: Any) -> Message:
    """``parse(decode(data))``."""
    return parse(decode(data))


def encode_message(message: Message) -> bytes:
    return encode(message.to_json())


__all__ = [
    "COMMANDS", "COMMAND_HEAD", "COMMAND_TOKEN", "COMMAND_TRAILER", "FAILURE", "HEADER",
    "MAX_PAYLOAD", "SUCCESS", "BadCommandJson", "BadCommandLength", "BadCommandMagic",
    "BadCommandTrailer", "Command", "CommandNotObject", "Message", "Notify", "Response",
    "Result", "Unknown", "decode", "decode_message", "encode", "encode_message", "frame_length",
    "parse",
]
