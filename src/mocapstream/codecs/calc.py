"""Axis Studio's Calc broadcast (0xDCCF ... 0xECCF): the sensor record (FRAME_DTYPE) on the wire.

A frame is a 64-byte header and 1 to 59 segment blocks whose layout follows the field mask
(docs/PROTOCOL.md, section calc). Decoding is one ``np.frombuffer``-style gather per frame:
for every (device, mask, block count) a *plan* maps the wire's 32-bit words straight onto the
record's float words, so a full PNS frame costs one ``np.take`` plus a few checks.

Segment k of the wire is index k of ``FRAME_DTYPE``'s segment axis ("wire index"); which joint
that is depends on the skeleton setting (Axis Studio or legacy), which the stream does not say.
The ``skeleton`` arguments only name segments in messages.
"""

from __future__ import annotations

import struct
from collections import namedtuple
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ..record import FLOAT_FIELDS, FRAME_DTYPE, LOST_UNKNOWN, as_frames, check_out
from ..skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton
from .errors import (
    BadDataCount,
    BadEndToken,
    BadFieldMask,
    BadLostWord,
    BadStartToken,
    NonFiniteValue,
    TooManySegments,
    TooShort,
    UnknownDeviceType,
    UnknownVersion,
)
from .names import utf8_name
from .timecode import decode_smpte, decode_wall_time, encode_smpte, encode_wall_time

#: What the decoders take: any bytes-like object (non-bytes are copied once, cheaply).
Buffer = bytes | bytearray | memoryview

HEADER_SIZE = 64
START_TOKEN = b"\xcf\xdc"  # u16 0xDCCF at offset 0
END_TOKEN = b"\xcf\xec"  # u16 0xECCF at offset 62
START_VALUE = 0xDCCF
END_VALUE = 0xECCF

DEVICE_PNS = 1
DEVICE_PNL = 2
DEVICES = {"pns": DEVICE_PNS, "pnl": DEVICE_PNL}
DEVICE_NAMES = {DEVICE_PNS: "pns", DEVICE_PNL: "pnl"}

#: Version our encoder writes: (major, minor, revision, build); on the wire build comes first.
DEFAULT_VERSION = (2, 0, 1, 0)
#: PNL's time word (mask bits 8/9) is defined from this version on.
PNL_TIME_VERSION = (2, 0, 1, 0)

#: Lost word values: u32 0/1 and float32 0.0/1.0 (and -0.0, which equals 0.0).
LOST_F32_ONE = 0x3F800000
LOST_F32_NEG_ZERO = 0x80000000

# (bit, field name, number of 32-bit words, kind) in wire order. kind: "f" float32 into the
# record, "lost" the Lost word, "u" u32 not in the record, "x" float32 extra (PNL).
PNS_LAYOUT: tuple[tuple[int, str, int, str], ...] = (
    (0, "lost", 1, "lost"),
    (1, "sensor_quat", 4, "f"),
    (2, "sensor_gyro", 3, "f"),
    (3, "sensor_acce", 3, "f"),
    (4, "joint_velo", 3, "f"),
    (5, "joint_posi", 3, "f"),
    (6, "bone_quat", 4, "f"),
    (7, "tail", 1, "u"),
)
# PNL: bits 8 and 9 share one u32 ("time"), present when either is set.
PNL_LAYOUT: tuple[tuple[int, str, int, str], ...] = (
    (0, "unread0", 1, "u"),
    (1, "sensor_id", 1, "u"),
    (2, "unread2", 1, "u"),
    (3, "sensor_quat", 4, "f"),
    (4, "sensor_gyro", 3, "f"),
    (5, "sensor_acce", 3, "f"),
    (6, "compass", 3, "x"),
    (7, "temperature", 1, "x"),
    (8, "time", 1, "u"),
)
PNS_FULL_MASK = 0x00FF
PNL_FULL_MASK = 0x03FF
_VALID_BITS = {DEVICE_PNS: PNS_FULL_MASK, DEVICE_PNL: PNL_FULL_MASK}

#: Time word meaning for PNL frames (``PNL_EXTRAS_DTYPE["time_kind"]``).
TIME_NONE, TIME_SMPTE, TIME_WALL, TIME_BOTH = 0, 1, 2, 3

#: PNL's extra per-segment fields (and PNS's unread tail word), one element per frame.
PNL_EXTRAS_DTYPE = np.dtype(
    [
        ("frame", np.int64),
        ("avatar", np.uint32),
        ("device", np.uint8),  # 1 PNS, 2 PNL
        ("time_kind", np.uint8),  # TIME_NONE / TIME_SMPTE (bit 8) / TIME_WALL (bit 9) / TIME_BOTH
        ("n_segments", np.uint8),
        ("sensor_id", np.uint32, (N_SEGMENTS,)),  # PNL bit 1; 0 where not carried
        ("compass", np.float32, (N_SEGMENTS, 3)),  # PNL bit 6; NaN where not carried
        ("temperature", np.float32, (N_SEGMENTS,)),  # PNL bit 7; NaN where not carried
        ("time", np.uint32, (N_SEGMENTS,)),  # PNL bits 8/9 raw word; 0 where not carried
        ("unread0", np.uint32, (N_SEGMENTS,)),  # PNL bit 0 raw word
        ("unread2", np.uint32, (N_SEGMENTS,)),  # PNL bit 2 raw word
        ("tail", np.uint32, (N_SEGMENTS,)),  # PNS bit 7 raw word
    ],
    align=True,
)

_HEADER = struct.Struct("<H4BII32sIIHHIH")  # 64 bytes
assert _HEADER.size == HEADER_SIZE

CalcHeader = namedtuple(
    "CalcHeader",
    "version data_count avatar_index avatar_name frame_index device_type field_mask "
    "block_size n_segments",
)
CalcHeader.__doc__ = """One Calc header. ``version`` is (major, minor, revision, build)."""

# The record's float fields must be one contiguous run of float32 words in FLOAT_FIELDS order;
# decode writes them with a single gather.
_FIELD_OFFSETS = {name: FRAME_DTYPE.fields[name][1] for name in FRAME_DTYPE.names}
_FIELD_COMPS = {name: FRAME_DTYPE.fields[name][0].shape[-1] for name in FLOAT_FIELDS}
_FLOAT_BYTE0 = _FIELD_OFFSETS[FLOAT_FIELDS[0]]
_FLOAT_WORD0 = _FLOAT_BYTE0 // 4
_FLOAT_WORDS = sum(N_SEGMENTS * c for c in _FIELD_COMPS.values())
_REC_WORDS = FRAME_DTYPE.itemsize // 4
_ITEM = FRAME_DTYPE.itemsize
_FIELD_BASE: dict[str, int] = {}
_pos = 0
for _name in FLOAT_FIELDS:
    if _FIELD_OFFSETS[_name] != _FLOAT_BYTE0 + 4 * _pos:
        raise ImportError("FRAME_DTYPE float fields are not contiguous: calc's plan needs it")
    _FIELD_BASE[_name] = _pos
    _pos += N_SEGMENTS * _FIELD_COMPS[_name]
assert _pos == _FLOAT_WORDS and _FLOAT_BYTE0 % 4 == 0 and _ITEM % 8 == 0
# frame, recv_mono_ns, recv_wall_ns, avatar, then the 59 Lost bytes: the record's first 87 bytes
_FIXED = struct.Struct(f"<qqqI{N_SEGMENTS}s")
_UNKNOWN_LOST = bytes([LOST_UNKNOWN]) * N_SEGMENTS
_LOST_OK = b"\x00\x01"
_LOST_OFF = 28
_ZERO_TAIL = bytes(4 * (N_SEGMENTS + 1))
_LOST_F32 = np.array([0, LOST_F32_ONE], dtype=np.uint32)
_NAN_BITS = int(np.array(np.nan, np.float32).view(np.uint32))
_FRAME_AVATAR = struct.Struct("<q16xI")  # frame, (recv times), avatar
assert [_FIELD_OFFSETS[n] for n in ("frame", "recv_mono_ns", "recv_wall_ns", "avatar", "lost")
        ] == [0, 8, 16, 24, 28]


class _Plan(NamedTuple):
    """How one (device, mask, block count) maps between wire words and record words."""

    device: int
    mask: int
    n: int
    block_size: int  # bytes
    block_words: int
    layout: tuple  # ((name, first word in block, words, kind), ...) carried fields
    # decode: for each of the record's float words, its wire word (n * block_words = the NaN
    # word appended to the wire when the plan is not full)
    src: np.ndarray
    full: bool  # every record float word comes from the wire: no NaN word needed
    check: tuple  # (start, stop) runs of carried float words in the record's float run
    lost_col: int | None  # word of the Lost word within a block
    time_kind: int
    # encode: for each wire word, its word in [record words, 59 Lost words, a zero word]
    # (calc.encode_batch relies on this layout)
    enc: np.ndarray


def _layout(device: int) -> tuple[tuple[int, str, int, str], ...]:
    return PNS_LAYOUT if device == DEVICE_PNS else PNL_LAYOUT


def block_layout(device: int, mask: int) -> tuple[tuple[str, int, int, str], ...]:
    """Carried fields of one block: (name, first 32-bit word, words, kind), in wire order."""
    out = []
    word = 0
    for bit, name, words, kind in _layout(device):
        if name == "time":
            present = mask & 0x300
        else:
            present = mask & (1 << bit)
        if present:
            out.append((name, word, words, kind))
            word += words
    return tuple(out)


_BLOCK_SIZES: dict[tuple[int, int], int] = {}


def block_size(device: int, mask: int) -> int:
    """Bytes in one segment block for this device and field mask (0 when the mask is empty)."""
    key = (device, mask)
    size = _BLOCK_SIZES.get(key)
    if size is None:
        size = 4 * sum(w for _, _, w, _ in block_layout(device, mask))
        if len(_BLOCK_SIZES) < 65536:
            _BLOCK_SIZES[key] = size
    return size


@lru_cache(maxsize=4096)
def block_dtype(device: int, mask: int) -> np.dtype:
    """A structured dtype for one wire block, for ``np.frombuffer(payload, block_dtype(...))``."""
    names, formats, offsets = [], [], []
    for name, word, words, kind in block_layout(device, mask):
        base = "<f4" if kind in ("f", "x") else "<u4"
        names.append(name)
        formats.append(base if words == 1 else (base, (words,)))
        offsets.append(4 * word)
    return np.dtype(
        {"names": names, "formats": formats, "offsets": offsets,
         "itemsize": block_size(device, mask)}
    )


_PLANS: dict[tuple[int, int, int, bool], _Plan] = {}


def _plan(device: int, mask: int, n: int, version: tuple) -> _Plan:
    key = (device, mask, n, version >= PNL_TIME_VERSION)
    plan = _PLANS.get(key)
    if plan is None:
        if len(_PLANS) >= 4096:  # fuzzed masks must not grow the cache without bound
            _PLANS.clear()
        plan = _PLANS[key] = _make_plan(device, mask, n, key[3])
    return plan


def _make_plan(device: int, mask: int, n: int, time_ok: bool) -> _Plan:
    layout = block_layout(device, mask)
    bw = sum(w for _, _, w, _ in layout)
    src = np.full(_FLOAT_WORDS, n * bw, dtype=np.intp)
    zero = _REC_WORDS + N_SEGMENTS
    enc = np.full(n * bw, zero, dtype=np.intp)
    runs = []
    lost_col = None
    seg = np.arange(n)[:, None]
    for name, word, words, kind in layout:
        if kind == "f":
            base = _FIELD_BASE[name]
            comp = np.arange(words)[None, :]
            wire_i = (seg * bw + word + comp).ravel()
            rec_i = (base + seg * words + comp).ravel()
            src[rec_i] = wire_i
            enc[wire_i] = _FLOAT_WORD0 + rec_i
            runs.append([base, base + n * words])
        elif kind == "lost":
            lost_col = word
            enc[np.arange(n) * bw + word] = _REC_WORDS + np.arange(n)
    merged: list[list[int]] = []
    for a, b in sorted(runs):
        if merged and merged[-1][1] == a:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    full = bool((src < n * bw).all())
    time_kind = TIME_NONE
    if device == DEVICE_PNL and time_ok:
        time_kind = (TIME_SMPTE if mask & 0x100 else 0) | (TIME_WALL if mask & 0x200 else 0)
    return _Plan(device, mask, n, 4 * bw, bw, layout, src, full,
                 tuple((a, b) for a, b in merged), lost_col, time_kind, enc)


_X_BYTE0 = PNL_EXTRAS_DTYPE.fields["sensor_id"][1]
_X_WORDS = (PNL_EXTRAS_DTYPE.itemsize - _X_BYTE0) // 4
_X_BASE = {name: (PNL_EXTRAS_DTYPE.fields[name][1] - _X_BYTE0) // 4
           for name in ("sensor_id", "compass", "temperature", "time", "unread0", "unread2",
                        "tail")}
_X_FLOAT = ("compass", "temperature")
_X_HEAD = struct.Struct("<qIBBB")  # frame, avatar, device, time_kind, n_segments
assert _X_BYTE0 % 4 == 0 and _X_HEAD.size <= _X_BYTE0


class _ExtrasPlan(NamedTuple):
    src: np.ndarray  # extras word -> [wire words, NaN word, zero word]
    check: tuple  # (start, stop) runs of carried compass / temperature words
    enc: np.ndarray  # wire word -> [record words, 59 Lost words, zero word, extras words]


_XPLANS: dict[tuple[int, int, int], _ExtrasPlan] = {}


def _extras_plan(plan: _Plan) -> _ExtrasPlan:
    key = (plan.device, plan.mask, plan.n)
    xp = _XPLANS.get(key)
    if xp is not None:
        return xp
    n, bw = plan.n, plan.block_words
    nan_w, zero_w = n * bw, n * bw + 1
    src = np.full(_X_WORDS, zero_w, dtype=np.intp)
    for name in _X_FLOAT:
        k = PNL_EXTRAS_DTYPE.fields[name][0].shape
        width = k[1] if len(k) > 1 else 1
        src[_X_BASE[name]:_X_BASE[name] + N_SEGMENTS * width] = nan_w
    enc = plan.enc.copy()
    runs = []
    seg = np.arange(n)[:, None]
    for name, word, words, _kind in plan.layout:
        if name not in _X_BASE:
            continue
        comp = np.arange(words)[None, :]
        wire_i = (seg * bw + word + comp).ravel()
        x_i = (_X_BASE[name] + seg * words + comp).ravel()
        src[x_i] = wire_i
        enc[wire_i] = _REC_WORDS + N_SEGMENTS + 1 + x_i
        if name in _X_FLOAT:
            runs.append((_X_BASE[name], _X_BASE[name] + n * words))
    if len(_XPLANS) >= 4096:
        _XPLANS.clear()
    xp = _XPLANS[key] = _ExtrasPlan(src, tuple(runs), enc)
    return xp


def _hex2(b: bytes) -> str:
    return " ".join(f"{x:02X}" for x in b)


def _version_str(v: tuple) -> str:
    return ".".join(str(x) for x in v)


def _check(buf, offset: int, avail: int) -> tuple[tuple, int, int]:
    """Validate the header at ``offset``: (unpacked tuple, blocks, block size).

    Builds no plan, so framing a stream of odd (fuzzed) headers stays cheap.
    """
    if avail < HEADER_SIZE:
        raise TooShort(f"calc: {avail} bytes, a header needs {HEADER_SIZE}")
    h = _HEADER.unpack_from(buf, offset)
    if h[0] != START_VALUE:
        raise BadStartToken(
            f"calc: start token {_hex2(bytes(buf[offset:offset + 2]))}, expected CF DC"
        )
    if h[13] != END_VALUE:
        raise BadEndToken(
            f"calc: end token {_hex2(bytes(buf[offset + 62:offset + 64]))} at +62, expected CF EC"
        )
    version = (h[4], h[3], h[2], h[1])
    if version[0] < 2:
        raise UnknownVersion(
            f"calc: version {_version_str(version)} is not supported (major must be 2 or more)"
        )
    device, mask, count = h[9], h[10], h[5]
    if device not in _VALID_BITS:
        raise UnknownDeviceType(f"calc: device type {device}, expected 1 (PNS) or 2 (PNL)")
    known = mask & _VALID_BITS[device]
    bsize = block_size(device, known)
    if bsize == 0:
        raise BadFieldMask(f"calc: field mask 0x{mask:04X} selects no field (zero block size)")
    if count % bsize and known != mask:
        # Bits we do not know, and the blocks are not those of the known fields alone: the
        # unknown fields take room whose size we cannot tell, so the blocks cannot be found.
        raise BadFieldMask(
            f"calc: field mask 0x{mask:04X} sets bits undefined for "
            f"{DEVICE_NAMES[device].upper()} (valid 0x{_VALID_BITS[device]:04X}) and DataCount "
            f"{count} is not a whole number of the known fields' {bsize}-byte blocks"
        )
    if count % bsize:
        raise BadDataCount(
            f"calc: DataCount {count} is not a whole number of {bsize}-byte blocks"
        )
    n = count // bsize
    if n == 0:
        raise BadDataCount("calc: DataCount 0 (no segment blocks)")
    if n > N_SEGMENTS:
        raise TooManySegments(f"calc: {n} segment blocks, at most {N_SEGMENTS}")
    return h, n, bsize


def _header_tuple(h: tuple, n: int, bsize: int) -> CalcHeader:
    name = h[7].split(b"\0", 1)[0].decode("utf-8", errors="replace")
    return CalcHeader(
        version=(h[4], h[3], h[2], h[1]),
        data_count=h[5],
        avatar_index=h[6],
        avatar_name=name,
        frame_index=h[8],
        device_type=h[9],
        field_mask=h[10],
        block_size=bsize,
        n_segments=n,
    )


def parse_header(buf: Buffer, offset: int = 0) -> CalcHeader:
    """The header at ``offset``, fully validated (payload bytes are not needed)."""
    h, n, bsize = _check(buf, offset, len(buf) - offset)
    return _header_tuple(h, n, bsize)


def frame_length(buf: Buffer, offset: int = 0) -> int | None:
    """Bytes of the frame starting at ``offset``; None while the header is incomplete.

    Raises a DecodeError subclass as soon as the bytes held show the frame is invalid (the
    start token is checked from 2 bytes on, the rest once the 64 header bytes are there).
    """
    avail = len(buf) - offset
    if avail < HEADER_SIZE:
        if avail >= 2 and bytes(buf[offset:offset + 2]) != START_TOKEN:
            raise BadStartToken(
                f"calc: start token {_hex2(bytes(buf[offset:offset + 2]))}, expected CF DC"
            )
        return None
    h, _, _ = _check(buf, offset, avail)
    return HEADER_SIZE + h[5]


def _scan(data, skeleton: Skeleton) -> list[tuple[int, tuple, _Plan]]:
    """Validate every frame's header and length: [(offset, header tuple, plan), ...]."""
    total = len(data)
    frames = []
    off = 0
    while True:
        avail = total - off
        if frames and avail and bytes(data[off:off + 2]) != START_TOKEN[: min(avail, 2)]:
            raise BadDataCount(
                f"calc: DataCount {frames[-1][1][5]} leaves {avail} trailing bytes that are "
                f"not a frame ({total} bytes held)"
            )
        h, n, _ = _check(data, off, avail)
        need = HEADER_SIZE + h[5]
        if need > avail:
            raise BadDataCount(
                f"calc: DataCount {h[5]} needs {need} bytes, the packet holds {avail}"
            )
        known = h[10] & _VALID_BITS[h[9]]  # unknown bits: decoded as if clear (see _check)
        frames.append((off, h, _plan(h[9], known, n, (h[4], h[3], h[2], h[1]))))
        off += need
        if off == total:
            return frames


def _lost_u8(words: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Lost words -> 0/1; u32 0/1 and float32 0.0/1.0 (and -0.0) are accepted."""
    if words.max() <= 1:
        return words
    ok = (words <= 1) | (words == LOST_F32_ONE) | (words == LOST_F32_NEG_ZERO)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        raise BadLostWord(
            f"calc: segment {k} ({skeleton.names[k]}): Lost word 0x{int(words[k]):08X} is "
            "not 0/1 (u32) or 0.0/1.0 (float32)"
        )
    return ((words == 1) | (words == LOST_F32_ONE)).astype(np.uint8)


def _raise_nonfinite(plan: _Plan, wire_words: np.ndarray, skeleton: Skeleton, extras=False):
    """Find the first non-finite carried float and name its segment and field."""
    f = wire_words.view(np.float32).reshape(plan.n, plan.block_words)
    for name, word, words, kind in plan.layout:
        if kind == "f" or (extras and kind == "x"):
            bad = ~np.isfinite(f[:, word:word + words])
            if bad.any():
                k = int(np.flatnonzero(bad.any(axis=1))[0])
                raise NonFiniteValue(
                    f"calc: segment {k} ({skeleton.names[k]}): {name} is not finite"
                )


_FULL_PLAN = _plan(DEVICE_PNS, PNS_FULL_MASK, N_SEGMENTS, DEFAULT_VERSION)
_FULL_LEN = HEADER_SIZE + N_SEGMENTS * _FULL_PLAN.block_size
_FULL_KEY = (START_VALUE, END_VALUE, DEVICE_PNS, PNS_FULL_MASK, _FULL_LEN - HEADER_SIZE)
_NDARRAY, _U32 = np.ndarray, np.dtype(np.uint32)
_FLOATS_SHAPE = (1, _FLOAT_WORDS)
_PAYLOAD_SHAPE = (1, (_FULL_LEN - HEADER_SIZE) // 4)
_FRAME_TIMES = struct.Struct("<qqqI")  # frame, recv_mono_ns, recv_wall_ns, avatar
_decode_rows = None


def _load_rows():
    """``calc_batch.decode_rows``, the one full-PNS decode (imported late: it imports us)."""
    global _decode_rows
    from .calc_batch import decode_rows

    _decode_rows = decode_rows
    return decode_rows


def _lost_bytes(data: bytes, p0: int, plan: _Plan, skeleton: Skeleton) -> bytes:
    """The 59 Lost bytes of the frame whose payload starts at ``p0``."""
    n = plan.n
    if plan.lost_col is None:
        return _UNKNOWN_LOST
    step = 4 * plan.block_words
    s0 = p0 + 4 * plan.lost_col
    stop = p0 + step * n
    lo = data[s0:stop:step]
    # u32 0/1, the usual case, checked on the bytes themselves: high bytes zero, low 0 or 1
    if (data[s0 + 1:stop:step] == data[s0 + 2:stop:step] == data[s0 + 3:stop:step] == bytes(n)
            and not lo.translate(None, _LOST_OK)):
        return lo + _UNKNOWN_LOST[n:]
    bw = plan.block_words
    words = np.frombuffer(data, np.uint32, n * bw, p0)[plan.lost_col::bw]
    return _lost_u8(words, skeleton).astype(np.uint8).tobytes() + _UNKNOWN_LOST[n:]


def _write(data: bytes, off: int, h: tuple, plan: _Plan, out: np.ndarray, j: int,
           recv_mono_ns: int, recv_wall_ns: int, skeleton: Skeleton, allow_nonfinite: bool):
    """Write one validated frame into record j of the C-contiguous FRAME_DTYPE array ``out``.

    Floats move as float32 words by one index gather (bit patterns, NaN payloads included,
    are kept); fields the plan does not carry gather the NaN word appended to the wire.
    """
    n, bw = plan.n, plan.block_words
    p0 = off + HEADER_SIZE
    wire = np.frombuffer(data, np.float32, n * bw, p0)
    region = np.frombuffer(out, np.float32, _FLOAT_WORDS, j * _ITEM + _FLOAT_BYTE0)
    if plan.full:
        wire.take(plan.src, out=region, mode="wrap")
    else:
        ext = np.empty(n * bw + 1, np.float32)
        ext[:-1] = wire
        ext[-1] = np.nan
        ext.take(plan.src, out=region, mode="wrap")
    if not allow_nonfinite:
        for a, z in plan.check:
            if not np.isfinite(region[a:z]).all():
                _raise_nonfinite(plan, wire, skeleton)
    _FIXED.pack_into(out, j * _ITEM, h[8], recv_mono_ns, recv_wall_ns, h[6],
                     _lost_bytes(data, p0, plan, skeleton))


def decode_into(
    data: Buffer,
    out: np.ndarray,
    *,
    recv_mono_ns: int = 0,
    recv_wall_ns: int = 0,
    skeleton: Skeleton = AXIS_STUDIO,
    allow_nonfinite: bool = False,
    rotation_order: str = "YXZ",
) -> int:
    """Decode every frame in ``data`` into ``out[0:k]`` (FRAME_DTYPE); returns k.

    All headers are validated before anything is written; a bad payload value (Lost word,
    non-finite float) raises after earlier frames were written, and the count is then not
    returned, so a ring must not advance. The receive times are stamped into every frame.
    Raises ``ValueError`` (not a DecodeError) when ``out`` has room for fewer frames.
    ``rotation_order`` is taken for the registry's uniform signature (records hold
    quaternions). A full PNS frame, the common datagram, goes through the receiver's batched
    decode (``calc_batch.decode_rows``) as a batch of one.
    """
    if type(data) is not bytes:
        data = bytes(data)  # a few hundred ns for a frame; slicing bytes below is cheapest
    if len(data) == _FULL_LEN and out.dtype == FRAME_DTYPE and out.flags.c_contiguous and len(
        out
    ):
        h = _HEADER.unpack_from(data, 0)
        if (h[0], h[13], h[9], h[10], h[5]) == _FULL_KEY and h[4] >= 2 and out.ndim == 1:
            rows = _decode_rows or _load_rows()
            # (1, n) views made by the ndarray constructor: half the cost of frombuffer+reshape
            floats = _NDARRAY(_FLOATS_SHAPE, _U32, out, _FLOAT_BYTE0)
            lost = out["lost"]  # (n, 59) u8: a field view is cheaper than a buffer view
            if len(lost) != 1:
                lost = lost[:1]
            payload = _NDARRAY(_PAYLOAD_SHAPE, _U32, data, HEADER_SIZE)
            if rows(payload, floats, lost, allow_nonfinite=allow_nonfinite) is None:
                _FRAME_TIMES.pack_into(out, 0, h[8], recv_mono_ns, recv_wall_ns, h[6])
                return 1
            # a bad Lost word or float: the general path raises with its exact message
            _write(data, 0, h, _FULL_PLAN, out, 0, recv_mono_ns, recv_wall_ns, skeleton,
                   allow_nonfinite)
            return 1
    frames = _scan(data, skeleton)
    k = len(frames)
    check_out(out, k)
    if not out.flags.c_contiguous:
        tmp = np.empty(k, FRAME_DTYPE)
        decode_into(data, tmp, recv_mono_ns=recv_mono_ns, recv_wall_ns=recv_wall_ns,
                    skeleton=skeleton, allow_nonfinite=allow_nonfinite)
        out[:k] = tmp
        return k
    for j, (off, h, plan) in enumerate(frames):
        _write(data, off, h, plan, out, j, recv_mono_ns, recv_wall_ns, skeleton,
               allow_nonfinite)
    return k


def decode(
    data: Buffer, *, skeleton: Skeleton = AXIS_STUDIO, allow_nonfinite: bool = False
) -> np.ndarray:
    """Every frame in ``data`` (one datagram, or frames back to back) as FRAME_DTYPE records.

    Fields a frame does not carry are NaN, Lost not carried is LOST_UNKNOWN; receive times 0.
    """
    if type(data) is not bytes:
        data = bytes(data)
    if len(data) == _FULL_LEN:
        out = np.zeros(1, FRAME_DTYPE)
        decode_into(data, out, skeleton=skeleton, allow_nonfinite=allow_nonfinite)
        return out
    frames = _scan(data, skeleton)
    out = np.zeros(len(frames), FRAME_DTYPE)
    for j, (off, h, plan) in enumerate(frames):
        _write(data, off, h, plan, out, j, 0, 0, skeleton, allow_nonfinite)
    return out


#: The registry's uniform name for it (codecs.registry).
decode_records_into = decode_into


def avatar_names(data: Buffer) -> dict[int, str]:
    """{avatar index: name} of the frames in ``data`` (whole frames back to back, as
    ``decode`` took them): the names the headers carry, for a receiver's stream names."""
    names: dict[int, str] = {}
    off, total = 0, len(data)
    while off + HEADER_SIZE <= total:
        count, avatar = _COUNT_AVATAR.unpack_from(data, off + 6)
        names[avatar] = bytes(data[off + 14:off + 46]).split(b"\0", 1)[0].decode(
            "utf-8", errors="replace")
        off += HEADER_SIZE + count
    return names


_COUNT_AVATAR = struct.Struct("<II")  # DataCount, AvatarIndex at offset 6


def decode_named(
    data: Buffer, *, skeleton: Skeleton = AXIS_STUDIO, rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
) -> tuple[np.ndarray, dict[int, str]]:
    """``decode`` and the avatar names the headers carry (the registry's uniform entry point;
    ``rotation_order`` has no effect: records hold quaternions)."""
    if type(data) is not bytes:
        data = bytes(data)
    frames = decode(data, skeleton=skeleton, allow_nonfinite=allow_nonfinite)
    return frames, avatar_names(data)


def held_field_masks(frames: np.ndarray) -> np.ndarray:
    """PNS field mask per record: every field the record holds, as Axis Studio sends them.

    A field that is not finite in every segment (NaN: absent in the capture) is left out
    rather than sent as NaN, and the Lost word only goes out when every segment's Lost is
    known (0 or 1), since the wire has no "unknown". The unread tail word (bit 7) always goes.
    """
    frames = as_frames(frames)
    mask = np.full(len(frames), 0x80, dtype=np.int64)
    mask |= (frames["lost"] != LOST_UNKNOWN).all(axis=1).astype(np.int64)
    for bit, name in enumerate(FLOAT_FIELDS, start=1):
        mask |= np.isfinite(frames[name]).all(axis=(1, 2)).astype(np.int64) << bit
    return mask


def encode_records(
    records: np.ndarray,
    *,
    skeleton: Skeleton = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
    avatar_name: str = "",
    device: str | int = "pns",
    field_mask: int | np.ndarray | None = None,
    version: tuple[int, int, int, int] | None = None,
    lost_as: str = "u32",
    n_segments: int = N_SEGMENTS,
    unknown_lost: int | None = None,
) -> list[bytes]:
    """One Calc frame per record (the registry's uniform entry point): ``encode_batch``, with
    ``field_mask`` None meaning, for PNS, each record's ``held_field_masks`` (what it holds goes
    out: a capture's absent fields are not sent as NaN). ``skeleton`` and ``rotation_order``
    have no effect."""
    frames = as_frames(records)
    if field_mask is None and _device_code(device) == DEVICE_PNS:
        field_mask = held_field_masks(frames)
    return encode_batch(frames, field_masks=field_mask, device=device, version=version,
                        avatar_name=avatar_name, lost_as=lost_as, n_segments=n_segments,
                        unknown_lost=unknown_lost, allow_nonfinite=allow_nonfinite)


def decode_pnl(
    data: Buffer, *, skeleton: Skeleton = AXIS_STUDIO, allow_nonfinite: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Records plus PNL_EXTRAS_DTYPE extras (sensor id, compass, temperature, time word).

    Works for PNS frames too (their extras carry only the unread tail word).
    """
    if type(data) is not bytes:
        data = bytes(data)
    frames = _scan(data, skeleton)
    out = np.zeros(len(frames), FRAME_DTYPE)
    extras = np.zeros(len(frames), PNL_EXTRAS_DTYPE)
    xsize = PNL_EXTRAS_DTYPE.itemsize
    for j, (off, h, plan) in enumerate(frames):
        _write(data, off, h, plan, out, j, 0, 0, skeleton, allow_nonfinite)
        xp = _extras_plan(plan)
        nw = plan.n * plan.block_words
        ext = np.empty(nw + 2, np.uint32)
        ext[:nw] = np.frombuffer(data, np.uint32, nw, off + HEADER_SIZE)
        ext[nw] = _NAN_BITS
        ext[nw + 1] = 0
        xw = np.frombuffer(extras, np.uint32, _X_WORDS, j * xsize + _X_BYTE0)
        ext.take(xp.src, out=xw, mode="wrap")
        if not allow_nonfinite:
            xf = xw.view(np.float32)
            for a, z in xp.check:
                if not np.isfinite(xf[a:z]).all():
                    _raise_nonfinite(plan, ext[:nw].view(np.float32), skeleton, extras=True)
        _X_HEAD.pack_into(extras, j * xsize, h[8], h[6], plan.device, plan.time_kind, plan.n)
    return out, extras


# --- time words (PNL bits 8/9; same layouts as BVH's time code) ---------------------------


# The PNL time words use the BVH bit layouts (docs/PROTOCOL.md): one implementation, with its
# range checks, under the names this module has always had.
decode_timecode = decode_smpte
encode_timecode = encode_smpte
decode_walltime = decode_wall_time
encode_walltime = encode_wall_time


# --- encoder ------------------------------------------------------------------------------


def _device_code(device: str | int) -> int:
    if isinstance(device, str):
        try:
            return DEVICES[device.lower()]
        except KeyError:
            raise ValueError(f"device must be 'pns' or 'pnl', not {device!r}") from None
    if device not in DEVICE_NAMES:
        raise ValueError(f"device must be 1 (PNS) or 2 (PNL), not {device!r}")
    return int(device)


def encode(
    frame: np.ndarray | np.void,
    *,
    device: str | int = "pns",
    field_mask: int | None = None,
    version: tuple[int, int, int, int] | None = None,
    avatar_name: str = "",
    lost_as: str = "u32",
    n_segments: int = N_SEGMENTS,
    extras: np.ndarray | np.void | None = None,
    unknown_lost: int | None = None,
    allow_nonfinite: bool = False,
) -> bytes:
    """One Calc frame from one FRAME_DTYPE record (avatar index and frame number from it).

    Defaults: a full PNS frame (mask 0xFF, 59 blocks, version 2.0.1.0), Lost as u32 0/1
    (``lost_as="f32"`` writes float32 0.0/1.0), the tail word and unread words as 0.
    A Lost of LOST_UNKNOWN cannot be written: pass a mask without bit 0, or ``unknown_lost=0``
    (or 1) to write it as that. Non-finite floats in carried fields raise ValueError unless
    ``allow_nonfinite``. PNL: default mask 0x3F (bits 0-5), or 0xFF with ``extras`` (a
    PNL_EXTRAS_DTYPE element; its ``time_kind`` adds bit 8 or 9); sensor ids come from
    ``extras`` (0 without).
    """
    rec = as_frames(frame)
    if len(rec) != 1:
        raise ValueError(f"encode takes one frame, got {len(rec)}")
    dev = _device_code(device)
    if version is None:
        version = DEFAULT_VERSION
    else:
        if len(version) != 4 or not all(0 <= int(x) <= 255 for x in version):
            raise ValueError(
                f"version must be 4 bytes (major, minor, revision, build), not {version}"
            )
        version = tuple(int(x) for x in version)
        if version[0] < 2:
            raise ValueError(f"version {_version_str(version)}: Calc needs major 2 or more")
    if extras is not None:
        extras = np.asarray(extras).reshape(-1)[0]
        if int(extras["time_kind"]) and version < (2, 0, 1, 0):
            raise ValueError(
                f"version {_version_str(version)}: PNL time words need 2.0.1.0 or later "
                "(a receiver would not read them)"
            )
    if field_mask is None:
        if dev == DEVICE_PNS:
            field_mask = PNS_FULL_MASK
        elif extras is None:
            field_mask = 0x003F
        else:
            kind = int(extras["time_kind"])
            field_mask = 0x00FF | (0x100 if kind & TIME_SMPTE else 0) | (
                0x200 if kind & TIME_WALL else 0
            )
    if field_mask & ~_VALID_BITS[dev] or block_size(dev, field_mask) == 0:
        raise ValueError(f"field mask 0x{field_mask:04X} is not valid for {DEVICE_NAMES[dev]}")
    if not 1 <= n_segments <= N_SEGMENTS:
        raise ValueError(f"n_segments must be 1..{N_SEGMENTS}, not {n_segments}")
    if lost_as not in ("u32", "f32"):
        raise ValueError(f"lost_as must be 'u32' or 'f32', not {lost_as!r}")
    plan = _plan(dev, field_mask, n_segments, version)
    n = plan.n
    raw = rec.tobytes()
    if not allow_nonfinite:
        for a, z in plan.check:
            run = np.frombuffer(raw, np.float32, z - a, _FLOAT_BYTE0 + 4 * a)
            if not np.isfinite(run).all():
                bad = a + int(np.flatnonzero(~np.isfinite(run))[0])
                name = next(x for x in reversed(FLOAT_FIELDS) if _FIELD_BASE[x] <= bad)
                k = (bad - _FIELD_BASE[name]) // _FIELD_COMPS[name]
                raise ValueError(
                    f"calc encode: segment {k}: {name} is not finite (allow_nonfinite=True "
                    "to send it, or a field mask without it)"
                )
    buf = bytearray(HEADER_SIZE + plan.block_size * n)
    wire = np.frombuffer(buf, np.uint32, n * plan.block_words, HEADER_SIZE)
    # [record words, 59 Lost words, zero word]: the Lost words are written after the gather
    if extras is None:
        np.frombuffer(raw + _ZERO_TAIL, np.uint32).take(plan.enc, out=wire, mode="wrap")
    else:
        xp = _extras_plan(plan)
        xraw = extras.tobytes()[_X_BYTE0:_X_BYTE0 + 4 * _X_WORDS]
        if not allow_nonfinite:
            for a, z in xp.check:
                if not np.isfinite(np.frombuffer(xraw, np.float32, z - a, 4 * a)).all():
                    name = "compass" if a == _X_BASE["compass"] else "temperature"
                    raise ValueError(f"calc encode: extras {name} is not finite")
        np.frombuffer(raw + _ZERO_TAIL + xraw, np.uint32).take(xp.enc, out=wire, mode="wrap")
    if plan.lost_col is not None:
        lost = raw[_LOST_OFF:_LOST_OFF + n]
        if lost.translate(None, _LOST_OK):
            arr = np.frombuffer(lost, np.uint8)
            unknown = arr == LOST_UNKNOWN
            if (~unknown & (arr > 1)).any():
                raise ValueError("calc encode: Lost values must be 0, 1 or LOST_UNKNOWN")
            if unknown_lost is None:
                raise ValueError(
                    "calc encode: Lost is unknown (255) and cannot be written; use a field "
                    "mask without bit 0, or unknown_lost=0"
                )
            lost = np.where(unknown, np.uint8(1 if unknown_lost else 0), arr).tobytes()
        lw = np.frombuffer(lost, np.uint8)
        wire[plan.lost_col::plan.block_words] = _LOST_F32[lw] if lost_as == "f32" else lw
    name_b = b""
    if avatar_name:
        if "\0" in avatar_name:
            raise ValueError(
                "calc encode: an avatar name cannot hold NUL (the field is NUL-padded)"
            )
        # At most 32 bytes, cut at a character boundary.
        name_b = utf8_name(avatar_name, "calc")[:32].decode("utf-8", "ignore").encode("utf-8")
    number, avatar = _FRAME_AVATAR.unpack_from(raw, 0)
    _HEADER.pack_into(
        buf, 0, START_VALUE, version[3], version[2], version[1], version[0],
        plan.block_size * n, avatar, name_b, number & 0xFFFFFFFF, dev, field_mask, 0, 0,
        END_VALUE,
    )
    return bytes(buf)


def encode_batch(
    frames: np.ndarray,
    *,
    field_masks: int | np.ndarray | None = None,
    device: str | int = "pns",
    version: tuple[int, int, int, int] | None = None,
    avatar_name: str = "",
    lost_as: str = "u32",
    n_segments: int = N_SEGMENTS,
    unknown_lost: int | None = None,
    allow_nonfinite: bool = False,
) -> list[bytes]:
    """``[encode(f, field_mask=m, ...) for f, m in zip(frames, field_masks)]``, byte for byte,
    with one gather per distinct mask instead of one per frame (for replay at high rates).

    ``field_masks``: None (the device's default without extras), one int, or one per frame.
    PNL extras are not supported here: use ``encode``.
    """
    frames = as_frames(frames)
    count = len(frames)
    if count == 0:
        return []
    dev = _device_code(device)
    default = PNS_FULL_MASK if dev == DEVICE_PNS else 0x003F
    masks = np.broadcast_to(
        np.asarray(default if field_masks is None else field_masks, dtype=np.int64), (count,)
    )
    # One frame through encode() validates every argument (and the first frame) exactly.
    kw = {"device": dev, "version": version, "avatar_name": avatar_name, "lost_as": lost_as,
          "n_segments": n_segments, "unknown_lost": unknown_lost,
          "allow_nonfinite": allow_nonfinite}
    first = encode(frames[0], field_mask=int(masks[0]), **kw)
    version = DEFAULT_VERSION if version is None else tuple(int(x) for x in version)
    name_b = (avatar_name.encode("utf-8")[:32].decode("utf-8", "ignore").encode("utf-8")
              if avatar_name else b"")
    out: list[bytes | None] = [None] * count
    out[0] = first
    for mask in np.unique(masks[1:]) if count > 1 else ():
        mask = int(mask)
        idx = np.flatnonzero(masks == mask)
        idx = idx[idx > 0]
        if field_mask_invalid(dev, mask):
            encode(frames[int(idx[0])], field_mask=mask, **kw)  # raises the exact message
        plan = _plan(dev, mask, n_segments, version)
        for start in range(0, len(idx), _BATCH_CHUNK):  # chunks that stay in cache
            _encode_chunk(frames, idx[start:start + _BATCH_CHUNK], plan, version, name_b,
                          lost_as, unknown_lost, allow_nonfinite, kw, out)
    return out  # type: ignore[return-value]


_BATCH_CHUNK = 32


def _encode_chunk(frames, idx, plan, version, name_b, lost_as, unknown_lost, allow_nonfinite,
                  kw, out) -> None:
    mask, n, bw = plan.mask, plan.n, plan.block_words
    rec = np.ascontiguousarray(frames[idx])
    m = len(rec)
    words = rec.view(np.uint32).reshape(m, _REC_WORDS)
    if not allow_nonfinite:
        fl = words.view(np.float32)
        for a, z in plan.check:
            ok = np.isfinite(fl[:, _FLOAT_WORD0 + a:_FLOAT_WORD0 + z]).all(axis=1)
            if not ok.all():
                encode(frames[int(idx[np.flatnonzero(~ok)[0]])], field_mask=mask, **kw)
    lost = None
    if plan.lost_col is not None:
        lost = rec["lost"][:, :n]
        if (lost > 1).any():
            if ((lost > 1) & (lost != LOST_UNKNOWN)).any() or unknown_lost is None:
                bad = np.flatnonzero((lost > 1).any(axis=1))[0]
                encode(frames[int(idx[bad])], field_mask=mask, **kw)  # raises
            lost = np.where(lost == LOST_UNKNOWN, np.uint8(1 if unknown_lost else 0), lost)
    ext = np.zeros((m, _REC_WORDS + N_SEGMENTS + 1), np.uint32)
    ext[:, :_REC_WORDS] = words
    payload = ext.take(plan.enc, axis=1, mode="wrap")
    if lost is not None:
        payload.reshape(m, n, bw)[:, :, plan.lost_col] = (
            _LOST_F32[lost] if lost_as == "f32" else lost
        )
    numbers = rec["frame"].tolist()
    avatars = rec["avatar"].tolist()
    pack = _HEADER.pack
    v3, v2, v1, v0 = version[3], version[2], version[1], version[0]
    size = plan.block_size * n
    dev = plan.device
    for row, i in enumerate(idx.tolist()):
        out[i] = pack(
            START_VALUE, v3, v2, v1, v0, size, avatars[row], name_b,
            numbers[row] & 0xFFFFFFFF, dev, mask, 0, 0, END_VALUE,
        ) + payload[row].tobytes()


def unknown_mask_bits(data: Buffer, offset: int = 0) -> int:
    """The field-mask bits of the Calc header at ``offset`` that its device does not define
    (0 for none, or when the header is too short or its device unknown). A frame whose
    DataCount is whole blocks of the known fields decodes as if they were clear (Noitom's
    library does the same); a receiver notes them rather than dropping the frame."""
    if len(data) - offset < HEADER_SIZE:
        return 0
    device, mask = struct.unpack_from("<IH", data, offset + 50)
    valid = _VALID_BITS.get(device)
    return 0 if valid is None else mask & ~valid


def field_mask_invalid(device: int, mask: int) -> bool:
    """True when ``mask`` sets bits the device does not define or selects no field."""
    return bool(mask & ~_VALID_BITS[device]) or block_size(device, mask) == 0


__all__ = [
    "DEFAULT_VERSION",
    "DEVICE_PNL",
    "DEVICE_PNS",
    "END_TOKEN",
    "HEADER_SIZE",
    "PNL_EXTRAS_DTYPE",
    "PNL_FULL_MASK",
    "PNS_FULL_MASK",
    "START_TOKEN",
    "CalcHeader",
    "avatar_names",
    "block_dtype",
    "block_layout",
    "block_size",
    "decode",
    "decode_into",
    "decode_named",
    "decode_pnl",
    "decode_records_into",
    "decode_timecode",
    "decode_walltime",
    "encode",
    "encode_batch",
    "encode_records",
    "encode_timecode",
    "encode_walltime",
    "frame_length",
    "held_field_masks",
    "parse_header",
    "unknown_mask_bits",
]
