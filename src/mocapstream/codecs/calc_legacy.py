"""Axis Neuron's older Calc frames (0x88FF ... 0x99FF, NeuronDataReader's CalcDataHeader).

16 float32 per segment: position, velocity, quaternion (w, x, y, z: w first), acceleration,
angular velocity. The mapping into the sensor record is our reading (docs/PROTOCOL.md, section
calc-legacy): position -> joint_posi, velocity -> joint_velo, quaternion -> bone_quat (reordered
to x, y, z, w), acceleration -> sensor_acce, angular velocity -> sensor_gyro; sensor_quat is NaN
and Lost is LOST_UNKNOWN (the format carries neither). Values pass through unchanged: their
units are Axis Neuron's and not confirmed. Block k goes to wire index k (DataCount is trusted).
"""

from __future__ import annotations

import struct
from collections import namedtuple

import numpy as np

from ..record import FRAME_DTYPE, as_frames, check_out
from ..skeleton import LEGACY, N_SEGMENTS, Skeleton
from .calc import (
    _FIELD_BASE,
    _FIXED,
    _FLOAT_BYTE0,
    _FLOAT_WORD0,
    _FLOAT_WORDS,
    _ITEM,
    _UNKNOWN_LOST,
    Buffer,
)
from .errors import (
    BadDataCount,
    BadEndToken,
    BadStartToken,
    NonFiniteValue,
    TooManySegments,
    TooShort,
)
from .names import utf8_name

HEADER_SIZE = 64
START_TOKEN = b"\xff\x88"  # u16 0x88FF at offset 0
END_TOKEN = b"\xff\x99"  # u16 0x99FF at offset 62
START_VALUE = 0x88FF
END_VALUE = 0x99FF
FLOATS_PER_SEGMENT = 16
#: Version our encoder writes (major, minor, revision, build): our choice, not confirmed.
DEFAULT_VERSION = (1, 0, 0, 0)

# (record field, first float in the 16-float block, order of the components taken from it)
MAPPING: tuple[tuple[str, int, tuple[int, ...]], ...] = (
    ("joint_posi", 0, (0, 1, 2)),
    ("joint_velo", 3, (0, 1, 2)),
    ("bone_quat", 6, (1, 2, 3, 0)),  # wire w, x, y, z -> record x, y, z, w
    ("sensor_acce", 10, (0, 1, 2)),
    ("sensor_gyro", 13, (0, 1, 2)),
)
WIRE_NAMES = ("position", "velocity", "quaternion", "acceleration", "gyro")

_HEADER = struct.Struct("<H4BII32sIIIIH")
assert _HEADER.size == HEADER_SIZE

LegacyCalcHeader = namedtuple(
    "LegacyCalcHeader",
    "version data_count avatar_index avatar_name frame_index reserved n_segments",
)
LegacyCalcHeader.__doc__ = (
    "One older Calc header; ``version`` is (major, minor, revision, build), data_count in floats."
)


def _make_index(n: int) -> tuple[np.ndarray, np.ndarray]:
    src, dst = [], []
    for name, first, comps in MAPPING:
        k = len(comps)
        for s in range(n):
            for c in range(k):
                src.append(s * FLOATS_PER_SEGMENT + first + comps[c])
                dst.append(_FIELD_BASE[name] + s * k + c)
    order = np.argsort(dst, kind="stable")
    return np.asarray(src, np.intp)[order], np.asarray(dst, np.intp)[order]


_INDEX = [None] + [_make_index(n) for n in range(1, N_SEGMENTS + 1)]


def _make_src(n: int) -> np.ndarray:
    """For each record float word, its wire float (n * 16 = the NaN appended to the wire)."""
    src = np.full(_FLOAT_WORDS, n * FLOATS_PER_SEGMENT, np.intp)
    s, d = _INDEX[n]
    src[d] = s
    return src


_SRC = [None] + [_make_src(n) for n in range(1, N_SEGMENTS + 1)]


def _hex2(b) -> str:
    return " ".join(f"{x:02X}" for x in bytes(b))


def _check(buf, offset: int, avail: int) -> tuple:
    if avail < HEADER_SIZE:
        raise TooShort(f"calc-legacy: {avail} bytes, a header needs {HEADER_SIZE}")
    h = _HEADER.unpack_from(buf, offset)
    if h[0] != START_VALUE:
        raise BadStartToken(
            f"calc-legacy: start token {_hex2(buf[offset:offset + 2])}, expected FF 88"
        )
    if h[12] != END_VALUE:
        raise BadEndToken(
            f"calc-legacy: end token {_hex2(buf[offset + 62:offset + 64])} at +62, "
            "expected FF 99"
        )
    count = h[5]
    if count % FLOATS_PER_SEGMENT:
        raise BadDataCount(
            f"calc-legacy: DataCount {count} is not a whole number of 16-float segments"
        )
    n = count // FLOATS_PER_SEGMENT
    if n == 0:
        raise BadDataCount("calc-legacy: DataCount 0 (no segments)")
    if n > N_SEGMENTS:
        raise TooManySegments(f"calc-legacy: {n} segments, at most {N_SEGMENTS}")
    return h, n


def parse_header(buf: Buffer, offset: int = 0) -> LegacyCalcHeader:
    """The header at ``offset``, validated (payload bytes are not needed)."""
    h, n = _check(buf, offset, len(buf) - offset)
    return LegacyCalcHeader(
        version=(h[4], h[3], h[2], h[1]),
        data_count=h[5],
        avatar_index=h[6],
        avatar_name=h[7].split(b"\0", 1)[0].decode("utf-8", errors="replace"),
        frame_index=h[8],
        reserved=(h[9], h[10], h[11]),
        n_segments=n,
    )


def frame_length(buf: Buffer, offset: int = 0) -> int | None:
    """Bytes of the frame at ``offset``; None while the header is incomplete (see calc)."""
    avail = len(buf) - offset
    if avail < HEADER_SIZE:
        if avail >= 2 and bytes(buf[offset:offset + 2]) != START_TOKEN:
            raise BadStartToken(
                f"calc-legacy: start token {_hex2(buf[offset:offset + 2])}, expected FF 88"
            )
        return None
    h, _ = _check(buf, offset, avail)
    return HEADER_SIZE + 4 * h[5]


def _scan(data) -> list[tuple[int, tuple, int]]:
    total = len(data)
    frames = []
    off = 0
    while True:
        avail = total - off
        if frames and bytes(data[off:off + 2]) != START_TOKEN[: min(avail, 2)]:
            raise BadDataCount(
                f"calc-legacy: DataCount {frames[-1][1][5]} leaves {avail} trailing bytes "
                f"that are not a frame ({total} bytes held)"
            )
        h, n = _check(data, off, avail)
        need = HEADER_SIZE + 4 * h[5]
        if need > avail:
            raise BadDataCount(
                f"calc-legacy: DataCount {h[5]} needs {need} bytes, the packet holds {avail}"
            )
        frames.append((off, h, n))
        off += need
        if off == total:
            return frames


def _write(data, off, h, n, out, j, recv_mono_ns, recv_wall_ns, skeleton, allow_nonfinite):
    wire = np.frombuffer(data, np.float32, n * FLOATS_PER_SEGMENT, off + HEADER_SIZE)
    if not allow_nonfinite and not np.isfinite(wire).all():
        bad = ~np.isfinite(wire.reshape(n, FLOATS_PER_SEGMENT))
        k = int(np.flatnonzero(bad.any(axis=1))[0])
        col = int(np.flatnonzero(bad[k])[0])
        name = WIRE_NAMES[[0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 4, 4, 4][col]]
        label = skeleton.names[k] if k < len(skeleton.names) else "?"
        raise NonFiniteValue(f"calc-legacy: segment {k} ({label}): {name} is not finite")
    src = _SRC[n]
    region = np.frombuffer(out, np.float32, _FLOAT_WORDS, j * _ITEM + _FLOAT_BYTE0)
    ext = np.empty(n * FLOATS_PER_SEGMENT + 1, np.float32)
    ext[:-1] = wire
    ext[-1] = np.nan
    ext.take(src, out=region, mode="wrap")
    _FIXED.pack_into(out, j * _ITEM, h[8], recv_mono_ns, recv_wall_ns, h[6], _UNKNOWN_LOST)


def decode_into(
    data: Buffer,
    out: np.ndarray,
    *,
    recv_mono_ns: int = 0,
    recv_wall_ns: int = 0,
    skeleton: Skeleton = LEGACY,
    allow_nonfinite: bool = False,
    rotation_order: str = "YXZ",
) -> int:
    """Decode every frame in ``data`` into ``out[0:k]``; returns k (contract as calc's;
    ``rotation_order`` has no effect)."""
    if type(data) is not bytes:
        data = bytes(data)
    frames = _scan(data)
    k = len(frames)
    check_out(out, k)
    if not out.flags.c_contiguous:
        tmp = np.empty(k, FRAME_DTYPE)
        decode_into(data, tmp, recv_mono_ns=recv_mono_ns, recv_wall_ns=recv_wall_ns,
                    skeleton=skeleton, allow_nonfinite=allow_nonfinite)
        out[:k] = tmp
        return k
    for j, (off, h, n) in enumerate(frames):
        _write(data, off, h, n, out, j, recv_mono_ns, recv_wall_ns, skeleton, allow_nonfinite)
    return k


def decode(
    data: Buffer, *, skeleton: Skeleton = LEGACY, allow_nonfinite: bool = False
) -> np.ndarray:
    """Every frame in ``data`` as FRAME_DTYPE records (mapping in the module docstring)."""
    if type(data) is not bytes:
        data = bytes(data)
    frames = _scan(data)
    out = np.zeros(len(frames), FRAME_DTYPE)
    for j, (off, h, n) in enumerate(frames):
        _write(data, off, h, n, out, j, 0, 0, skeleton, allow_nonfinite)
    return out


#: The registry's uniform name for it (codecs.registry).
decode_records_into = decode_into


def decode_named(
    data: Buffer, *, skeleton: Skeleton = LEGACY, rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
) -> tuple[np.ndarray, dict[int, str]]:
    """``decode`` and the avatar names the headers carry (the registry's uniform entry point;
    ``rotation_order`` has no effect)."""
    if type(data) is not bytes:
        data = bytes(data)
    frames = decode(data, skeleton=skeleton, allow_nonfinite=allow_nonfinite)
    names: dict[int, str] = {}
    off = 0
    for _ in range(len(frames)):
        h = _HEADER.unpack_from(data, off)
        names[h[6]] = h[7].split(b"\0", 1)[0].decode("utf-8", errors="replace")
        off += HEADER_SIZE + 4 * h[5]
    return frames, names


def encode_records(
    records: np.ndarray,
    *,
    skeleton: Skeleton = LEGACY,
    rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
    avatar_name: str = "",
    version: tuple[int, int, int, int] | None = None,
    n_segments: int = N_SEGMENTS,
) -> list[bytes]:
    """One frame per record (the registry's uniform entry point); ``skeleton`` and
    ``rotation_order`` have no effect."""
    frames = as_frames(records)
    return [encode(frames[i], version=version, avatar_name=avatar_name, n_segments=n_segments,
                   allow_nonfinite=allow_nonfinite) for i in range(len(frames))]


def encode(
    frame: np.ndarray | np.void,
    *,
    version: tuple[int, int, int, int] | None = None,
    avatar_name: str = "",
    n_segments: int = N_SEGMENTS,
    allow_nonfinite: bool = False,
) -> bytes:
    """One older Calc frame from a record: the inverse of ``decode``'s mapping.

    sensor_quat and Lost are not written (the format has no place for them). Non-finite
    values in the written fields raise ValueError unless ``allow_nonfinite``.
    """
    rec = np.ascontiguousarray(as_frames(frame))
    if len(rec) != 1:
        raise ValueError(f"encode takes one frame, got {len(rec)}")
    if not 1 <= n_segments <= N_SEGMENTS:
        raise ValueError(f"n_segments must be 1..{N_SEGMENTS}, not {n_segments}")
    version = DEFAULT_VERSION if version is None else tuple(int(x) for x in version)
    if len(version) != 4 or not all(0 <= x <= 255 for x in version):
        raise ValueError(f"version must be 4 bytes (major, minor, revision, build), not {version}")
    n = n_segments
    src, dst = _INDEX[n]
    g = rec.view(np.float32)[_FLOAT_WORD0 + dst]
    if not allow_nonfinite and not np.isfinite(g).all():
        bad = int(dst[np.flatnonzero(~np.isfinite(g))[0]])
        name = max((f for f, _, _ in MAPPING if _FIELD_BASE[f] <= bad), key=_FIELD_BASE.get)
        k = (bad - _FIELD_BASE[name]) // (4 if name == "bone_quat" else 3)
        raise ValueError(f"calc-legacy encode: segment {k}: {name} is not finite")
    buf = bytearray(HEADER_SIZE + 4 * FLOATS_PER_SEGMENT * n)
    wire = np.frombuffer(buf, np.float32, FLOATS_PER_SEGMENT * n, HEADER_SIZE)
    wire[src] = g
    if "\0" in avatar_name:
        raise ValueError("calc-legacy encode: an avatar name cannot hold NUL")
    name_b = utf8_name(avatar_name, "calc-legacy")[:32].decode("utf-8", "ignore").encode("utf-8")
    _HEADER.pack_into(
        buf, 0, START_VALUE, version[3], version[2], version[1], version[0],
        FLOATS_PER_SEGMENT * n, int(rec["avatar"][0]), name_b,
        int(rec["frame"][0]) & 0xFFFFFFFF, 0, 0, 0, END_VALUE,
    )
    return bytes(buf)


__all__ = [
    "DEFAULT_VERSION",
    "END_TOKEN",
    "FLOATS_PER_SEGMENT",
    "HEADER_SIZE",
    "MAPPING",
    "START_TOKEN",
    "LegacyCalcHeader",
    "decode",
    "decode_into",
    "decode_named",
    "decode_records_into",
    "encode",
    "encode_records",
    "frame_length",
    "parse_header",
]
