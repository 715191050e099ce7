"""The msgpack envelope that carries frame records over ZeroMQ (sans-IO: bytes in, bytes out).

One message is two ZeroMQ frames: a topic (``b"avatar.<index>."``; the trailing dot lets a
subscriber's prefix pick avatar 1 without also matching avatar 10) and a msgpack map::

    {"v": FORMAT_VERSION, "pub": publisher id (u32), "seq": frames this publisher sent on this
     topic before this message, "avatar": int, "name": str, "frame": first frame number, "n": count,
     "recv_mono_ns": int, "recv_wall_ns": int (of the first frame), "dtype": numpy descr as JSON,
     "data": n records' raw bytes (little-endian ``FRAME_DTYPE``, 4808 bytes each)}

The records travel as their raw bytes with their dtype description, never as per-float lists
(1.6 us to pack a frame against 40 us for lists). A non-Python consumer reads ``dtype`` (the
numpy array-protocol descr, padding fields named "") to decode ``data``.

Unpacking is bounded: msgpack limits on every container and string, and a cap on frames per
message, so a hostile or broken message cannot make us allocate more than about
``MAX_FRAMES_PER_MESSAGE`` records. Nothing here uses pickle.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import msgpack
import numpy as np

from ..errors import MocapstreamError
from ..record import FRAME_DTYPE

#: Bumped on any incompatible change of the envelope or the record layout.
FORMAT_VERSION = 1

#: Frames one message may carry (a publisher batches what it has at hand up to this).
MAX_FRAMES_PER_MESSAGE = 256

#: Longest avatar name accepted.
MAX_NAME_LEN = 256

#: The descr of ``FRAME_DTYPE`` as sent; compared as a string on the fast path.
DTYPE_DESCR = json.dumps(np.lib.format.dtype_to_descr(FRAME_DTYPE))

TOPIC_PREFIX = b"avatar."

#: Largest message a subscriber accepts; larger ones are counted as ``oversized`` (libzmq reads
#: up to the subscriber's ``max_message_bytes``, above this, so they can be counted).
MAX_MESSAGE_BYTES = MAX_FRAMES_PER_MESSAGE * FRAME_DTYPE.itemsize + 64 * 1024

_UNPACK_LIMITS = {
    "max_bin_len": MAX_FRAMES_PER_MESSAGE * FRAME_DTYPE.itemsize,
    "max_str_len": 4096,
    "max_array_len": 64,
    "max_map_len": 32,
    "max_ext_len": 0,
}
_REQUIRED = ("v", "avatar", "frame", "n", "data")
_HEAD = struct.Struct("<qqqI")  # frame, recv_mono_ns, recv_wall_ns, avatar (FRAME_DTYPE head)
_AVATAR_OFFSET = FRAME_DTYPE.fields["avatar"][1]
_U32 = struct.Struct("<I")


class EnvelopeVersionError(MocapstreamError):
    """A message in an envelope version this code does not know; a subscriber stops on it."""

    def __init__(self, got: object, supported: int = FORMAT_VERSION) -> None:
        self.got = got
        self.supported = supported
        super().__init__(
            f"ZeroMQ envelope format version {got!r} is not supported: this mocapstream reads "
            f"version {supported}; upgrade the older side"
        )


class MalformedEnvelope(MocapstreamError, ValueError):
    """A message that is not a valid envelope; ``kind`` labels the problem for the counters."""

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)


@dataclass(frozen=True)
class Envelope:
    avatar: int
    name: str
    frames: np.ndarray  # FRAME_DTYPE, 1-d
    pub: int = 0
    seq: int = -1  # -1: the publisher did not say


def topic(avatar: int) -> bytes:
    """The topic of one avatar: a subscription to it matches that avatar only."""
    return b"%s%d." % (TOPIC_PREFIX, int(avatar))


_packer = msgpack.Packer(use_bin_type=True)


def pack(
    frames: np.ndarray,
    *,
    avatar: int | None = None,
    name: str = "",
    pub: int = 0,
    seq: int = -1,
) -> bytes:
    """The payload of one message: a batch of one avatar's frames (1..MAX_FRAMES_PER_MESSAGE)."""
    arr = frames if isinstance(frames, np.ndarray) else np.asarray(frames)
    if arr.dtype != FRAME_DTYPE:
        raise TypeError(f"expected FRAME_DTYPE records, got dtype {arr.dtype}")
    if arr.ndim != 1:
        arr = arr.reshape(-1)
    n = len(arr)
    if not 0 < n <= MAX_FRAMES_PER_MESSAGE:
        raise ValueError(f"a message carries 1..{MAX_FRAMES_PER_MESSAGE} frames, got {n}")
    # small batches: a copy (0.1 us) is cheaper than exporting a structured array's buffer (2 us)
    if n <= 32 or not arr.flags.c_contiguous:
        data: bytes | memoryview = arr.tobytes()
    else:
        data = arr.view(np.uint8).data
    # the first record's leading fields straight from its bytes (field access on a numpy
    # structured scalar costs a microsecond each)
    frame, mono, wall, first_avatar = _HEAD.unpack_from(data)
    return _packer.pack(
        {
            "v": FORMAT_VERSION,
            "pub": pub,
            "seq": seq,
            "avatar": first_avatar if avatar is None else int(avatar),
            "name": name,
            "frame": frame,
            "n": n,
            "recv_mono_ns": mono,
            "recv_wall_ns": wall,
            "dtype": DTYPE_DESCR,
            "data": data,
        }
    )


def _dtype_matches(descr: object) -> bool:
    """The sender's record dtype, as a JSON dtype description, is exactly ``FRAME_DTYPE``.

    Anything else (another layout, a hostile string) is refused: the raw bytes would be misread.
    RecursionError is caught because a deeply nested JSON array within the string limit makes
    ``json.loads`` recurse."""
    if descr == DTYPE_DESCR:
        return True
    if not isinstance(descr, str):
        return False
    try:
        parsed = json.loads(descr)
        dtype = np.lib.format.descr_to_dtype(
            [tuple(x) if isinstance(x, list) else x for x in parsed]
        )
    except (ValueError, TypeError, KeyError, IndexError, RecursionError):
        return False
    return dtype == FRAME_DTYPE


def unpack(payload: bytes | memoryview, *, copy: bool = True) -> Envelope:
    """Decode one payload; ``MalformedEnvelope`` for bad input, ``EnvelopeVersionError`` for a
    version we do not read. With ``copy=False`` the records are a read-only view of ``payload``."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise MalformedEnvelope("oversized", f"message of {len(payload)} bytes is too large")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, **_UNPACK_LIMITS)
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise MalformedEnvelope("not-msgpack", f"not a msgpack envelope: {exc}") from None
    if not isinstance(obj, dict):
        raise MalformedEnvelope("not-a-map", "envelope is not a msgpack map")
    version = obj.get("v")
    if version != FORMAT_VERSION:
        if version is None:
            raise MalformedEnvelope("missing-field", "envelope has no version field 'v'")
        raise EnvelopeVersionError(version)
    for key in _REQUIRED:
        if key not in obj:
            raise MalformedEnvelope("missing-field", f"envelope has no field {key!r}")
    data, n, avatar = obj["data"], obj["n"], obj["avatar"]
    if not isinstance(data, bytes):
        raise MalformedEnvelope("bad-field", "envelope field 'data' is not binary")
    if not (isinstance(n, int) and 0 < n <= MAX_FRAMES_PER_MESSAGE):
        raise MalformedEnvelope("bad-field", f"envelope frame count {n!r} out of range")
    if not (isinstance(avatar, int) and 0 <= avatar < 2**32):
        raise MalformedEnvelope("bad-field", f"envelope avatar {avatar!r} out of range")
    if len(data) != n * FRAME_DTYPE.itemsize:
        raise MalformedEnvelope(
            "bad-length",
            f"envelope data holds {len(data)} bytes, expected {n} x {FRAME_DTYPE.itemsize}",
        )
    if not _dtype_matches(obj.get("dtype", DTYPE_DESCR)):
        raise MalformedEnvelope("bad-dtype", "envelope records have an unknown dtype")
    name = obj.get("name", "")
    if not isinstance(name, str) or len(name) > MAX_NAME_LEN:
        raise MalformedEnvelope("bad-field", "envelope field 'name' is not a short string")
    # bytearray: a writable byte-exact copy (ndarray.copy() leaves struct padding undefined)
    pub, seq = obj.get("pub", 0), obj.get("seq", -1)
    if not isinstance(pub, int) or not isinstance(seq, int):
        raise MalformedEnvelope("bad-field", "envelope fields 'pub' / 'seq' are not integers")
    if n == 1:
        mismatch = _U32.unpack_from(data, _AVATAR_OFFSET)[0] != avatar
    else:
        avatars = np.ndarray((n,), "<u4", data, _AVATAR_OFFSET, (FRAME_DTYPE.itemsize,))
        mismatch = bool((avatars != avatar).any())
    if mismatch:
        raise MalformedEnvelope("bad-field", "records' avatar differs from the envelope's")
    frames = np.frombuffer(bytearray(data) if copy else data, dtype=FRAME_DTYPE)
    return Envelope(avatar=avatar, name=name, frames=frames, pub=pub, seq=seq)


__all__ = [
    "DTYPE_DESCR",
    "FORMAT_VERSION",
    "MAX_FRAMES_PER_MESSAGE",
    "MAX_MESSAGE_BYTES",
    "TOPIC_PREFIX",
    "Envelope",
    "EnvelopeVersionError",
    "MalformedEnvelope",
    "pack",
    "topic",
    "unpack",
]
