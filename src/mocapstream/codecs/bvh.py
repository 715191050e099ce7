"""BVH binary frames as Axis Studio and Axis Neuron broadcast them (tokens 0xDDFF / 0xEEFF).

A 64-byte header, then DataCount float32 values, then (DataVersion 2.x only) a trailer of rigid
bodies and grounding records. The DataVersion alone selects the header layout:

- below 1.1: the legacy Axis Neuron header (u32 DataCount, WithDisp, WithReference; no frame
  index, no time code);
- 1.1 up to below 2.0: Axis Studio's header (u16 DataCount, u8 flags, FrameIndex, time code);
- 2.x: as 1.1 plus the trailer; u32 @58 holds flags (bit 31: the time-code word is wall time,
  bit 30: grounding records follow the rigid bodies);
- 3 and above: rejected.

The wire says neither the skeleton order nor the rotation order, so ``decode`` takes both.
Decoding is ``np.frombuffer`` on the payload; a Pose's quaternions are computed on first use
(``Pose.quat``) so that building Poses stays cheap. ``decode_into`` fills a ``POSE_DTYPE`` array
(quaternions included, vectorised over the frames) for the receiver's ring. The pose model
(``POSE_DTYPE``, ``Pose``, rigid bodies, grounding) lives in ``codecs.pose`` and is re-exported
here; ``encode_array`` writes a ``POSE_DTYPE`` batch (the replay path).

Our decisions (see docs/PROTOCOL.md, section bvh): payload floats must be finite (NonFiniteValue
otherwise); rigid-body and grounding floats are passed through unchecked; trailer counts are capped
(``MAX_RIGID_BODIES``, ``MAX_GROUNDING``, ``MAX_GROUNDED``: Oversized above) so that a length field
can never make a reader wait for, or allocate, gigabytes.
"""

from __future__ import annotations

import struct
from collections import namedtuple
from collections.abc import Sequence

import numpy as np

from ..quat import (  # noqa: F401 (_EULER_MATRICES, _basis_product, _euler_matrix: old names)
    _EULER_MATRICES,
    ROTATION_ORDERS,
    _basis_product,
    _euler_matrix,
    euler_to_quat,
)
from ..quat import check_order as _check_order
from ..skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton
from ..skeleton import get as get_skeleton
from .errors import (
    BadDataCount,
    BadEndToken,
    BadStartToken,
    NonFiniteValue,
    Oversized,
    TooShort,
    TrailerTooShort,
    UnknownVersion,
)
from .names import utf8_name
from .pose import (  # the pose model, re-exported under the names this module always had
    _TIMECODE_KINDS,
    GROUNDING_DTYPE,
    GROUNDING_FLOATS,  # noqa: F401
    POSE_DTYPE,
    RIGID_BODY_DTYPE,
    TIMECODE_NONE,
    TIMECODE_SMPTE,
    TIMECODE_WALL,
    Grounding,
    Pose,
    RigidBody,
    infer_with_disp,
    poses_to_array,
)
from .timecode import (
    SmpteTime,
    WallTime,
    decode_smpte,
    decode_wall_time,
    encode_smpte,
    encode_wall_time,
)

HEADER_SIZE = 64
START_TOKEN = 0xDDFF
END_TOKEN = 0xEEFF
_START_BYTES = b"\xff\xdd"
_END_BYTES = b"\xff\xee"

#: Floats in the motion payload: WithDisp = 1 (6 per joint) and WithDisp = 0 (Hips 6, others 3).
FLOATS_WITH_DISP = N_SEGMENTS * 6  # 354
FLOATS_WITHOUT_DISP = 6 + (N_SEGMENTS - 1) * 3  # 180
REFERENCE_FLOATS = 6

RIGID_BODY_SIZE = 44
GROUNDING_RECORD_SIZE = 128
#: Our caps on the 2.x trailer counts (Noitom documents none; far above any real take).
MAX_RIGID_BODIES = 256
MAX_GROUNDING = 64
MAX_GROUNDED = 64

FLAG_WALL_TIME = 1 << 31
FLAG_GROUNDING = 1 << 30

#: Versions as (major, minor, revision, build); on the wire the bytes are build, revision,
#: minor, major.
DEFAULT_VERSION = (1, 1, 0, 1)
DEFAULT_LEGACY_VERSION = (1, 0, 0, 0)
DEFAULT_TRAILER_VERSION = (2, 1, 0, 4)

HEADERS = ("bvh", "bvh-legacy")

# token, version, count, disp, ref, avatar, name, reserved, reserved, token
_LEGACY = struct.Struct("<H4BIIII32sIIH")
_STUDIO = struct.Struct("<H4BHBBI32sIIIIH")  # token, version, count, disp, ref, avatar, name,
#                                              frame, reserved, timecode, reserved/flags, token
_U32 = struct.Struct("<I")
_U32_PAIR = struct.Struct("<II")
assert _LEGACY.size == _STUDIO.size == HEADER_SIZE

assert RIGID_BODY_DTYPE.itemsize == RIGID_BODY_SIZE
assert GROUNDING_DTYPE.itemsize == GROUNDING_RECORD_SIZE

BvhHeader = namedtuple(
    "BvhHeader",
    "version layout data_count with_disp with_reference avatar_index avatar_name frame_index "
    "timecode flags",
)
BvhHeader.__doc__ = """A parsed header. version is (major, minor, revision, build); layout is
"legacy", "1.1" or "2.x"; frame_index is None for the legacy layout; flags is 0 below 2.x."""



# --- header and framing ---------------------------------------------------------------------


def _layout(version: tuple[int, int, int, int]) -> str:
    major, minor = version[0], version[1]
    if major >= 3:
        raise UnknownVersion(f"unknown BVH version {'.'.join(map(str, version))}")
    if (major, minor) < (1, 1):
        return "legacy"
    return "1.1" if major < 2 else "2.x"


def payload_floats(with_disp: bool, with_reference: bool) -> int:
    """DataCount for a layout: 354 / 180 floats, plus 6 with the reference node."""
    return (FLOATS_WITH_DISP if with_disp else FLOATS_WITHOUT_DISP) + (
        REFERENCE_FLOATS if with_reference else 0
    )


_COUNTS = {(d, r): payload_floats(d, r) for d in (False, True) for r in (False, True)}


_NAMES: dict[bytes, str] = {}


def _name_of(raw: bytes) -> str:
    """The NUL-padded name as text, remembered (names rarely change; the cache is bounded)."""
    nul = raw.find(b"\0")
    text = (raw if nul < 0 else raw[:nul]).decode("utf-8", "replace")
    if len(_NAMES) >= 1024:
        _NAMES.clear()
    _NAMES[raw] = text
    return text


def parse_header(buf: bytes | bytearray | memoryview, offset: int = 0) -> BvhHeader:
    """Check and read one 64-byte header; the DataCount must match WithDisp / WithReference."""
    held = len(buf) - offset
    if held < HEADER_SIZE:
        raise TooShort(f"BVH header needs {HEADER_SIZE} bytes, got {max(held, 0)}")
    fields = _STUDIO.unpack_from(buf, offset)
    token, build, revision, minor, major = fields[:5]
    if token != START_TOKEN:
        raise BadStartToken(f"BVH start token is {bytes(buf[offset:offset + 2]).hex()}, not ffdd")
    if major >= 3:
        _layout((major, minor, revision, build))
    if fields[-1] != END_TOKEN:
        raise BadEndToken(
            f"BVH end token is {bytes(buf[offset + 62:offset + 64]).hex()}, not ffee"
        )
    version = (major, minor, revision, build)
    if major < 1 or (major == 1 and minor < 1):
        layout = "legacy"
        _, _, _, _, _, count, disp, ref, avatar, name, _, _, _ = _LEGACY.unpack_from(buf, offset)
        frame_index, timecode, flags = None, 0, 0
    else:
        layout = "1.1" if major < 2 else "2.x"
        (_, _, _, _, _, count, disp, ref, avatar, name, frame_index, _, timecode, word, _) = fields
        flags = word if major == 2 else 0
    disp, ref = disp != 0, ref != 0
    if count != _COUNTS[disp, ref]:
        raise BadDataCount(
            f"BVH DataCount {count} does not match WithDisp={int(disp)} "
            f"WithReference={int(ref)} ({_COUNTS[disp, ref]} floats)"
        )
    avatar_name = _NAMES.get(name)
    if avatar_name is None:
        avatar_name = _name_of(name)
    return BvhHeader(
        version, layout, count, disp, ref, avatar, avatar_name, frame_index, timecode, flags
    )


def _check_start(buf, offset: int) -> bool:
    """False when more bytes are needed; raises on a wrong start token or version."""
    held = len(buf) - offset
    if (held >= 1 and buf[offset] != 0xFF) or (held >= 2 and buf[offset + 1] != 0xDD):
        raise BadStartToken(
            f"BVH start token is {bytes(buf[offset:offset + 2]).hex()}, not ffdd"
        )
    if held >= 6:
        _layout((buf[offset + 5], buf[offset + 4], buf[offset + 3], buf[offset + 2]))
    return held >= HEADER_SIZE


def frame_length(buf: bytes | bytearray | memoryview, offset: int = 0) -> int | None:
    """Bytes of the whole frame starting at ``offset``; None while more bytes are needed.

    Raises a DecodeError subclass as soon as the bytes held show the frame is invalid (start
    token, version, end token, DataCount, trailer counts above our caps). For 2.x it walks the
    trailer, reading each count only once its bytes are held.
    """
    if not _check_start(buf, offset):
        return None
    header = parse_header(buf, offset)
    length = HEADER_SIZE + 4 * header.data_count
    if header.layout != "2.x":
        return length
    end = _trailer_end(buf, offset + length, header.flags, need_more=None)
    return None if end is None else end - offset


def _trailer_end(buf, pos: int, flags: int, *, need_more):
    """End offset of the 2.x trailer at ``pos``; ``need_more`` is returned when bytes run out
    (None from frame_length) or, when it is an exception class, raised."""
    end = len(buf)

    def short(what: str):
        if need_more is None:
            return None
        raise need_more(f"BVH trailer too short for {what}")

    if pos + 4 > end:
        return short("the rigid-body count")
    (n,) = _U32.unpack_from(buf, pos)
    if n > MAX_RIGID_BODIES:
        raise Oversized(f"BVH rigid-body count {n} exceeds {MAX_RIGID_BODIES}")
    pos += 4 + n * RIGID_BODY_SIZE
    if flags & FLAG_GROUNDING:
        if pos > end:
            return short(f"{n} rigid bodies")
        if pos + 4 > end:
            return short("the grounding count")
        (m,) = _U32.unpack_from(buf, pos)
        if m > MAX_GROUNDING:
            raise Oversized(f"BVH grounding count {m} exceeds {MAX_GROUNDING}")
        pos += 4 + m * GROUNDING_RECORD_SIZE
        if pos + 4 > end:
            return short(f"{m} grounding records")
        (k,) = _U32.unpack_from(buf, pos)
        if k > MAX_GROUNDED:
            raise Oversized(f"BVH grounded-joint count {k} exceeds {MAX_GROUNDED}")
        pos += 4 + 4 * k
        if pos > end:
            return short(f"{k} grounded joints")
    elif pos > end:
        return short(f"{n} rigid bodies")
    return pos


# --- decode ---------------------------------------------------------------------------------


def _frames(data) -> list[tuple[int, BvhHeader, int]]:
    """(offset, header, end) of every frame in ``data``, which must hold whole frames only."""
    out = []
    offset, total = 0, len(data)
    if total == 0:
        raise TooShort(f"BVH header needs {HEADER_SIZE} bytes, got 0")
    while offset < total:
        header = parse_header(data, offset)
        payload_end = offset + HEADER_SIZE + 4 * header.data_count
        if payload_end > total:
            raise TooShort(
                f"BVH frame needs {payload_end - offset} bytes, got {total - offset}"
            )
        if header.layout == "2.x":
            end = _trailer_end(data, payload_end, header.flags, need_more=TrailerTooShort)
        else:
            end = payload_end
        out.append((offset, header, end))
        offset = end
    return out


_F4 = np.dtype("<f4")
_NAN_TRANSLATION = np.full((N_SEGMENTS, 3), np.nan, dtype=np.float32)


def _payload(data, offset: int, header: BvhHeader) -> np.ndarray:
    values = np.frombuffer(data, _F4, header.data_count, offset + HEADER_SIZE)
    if not isinstance(data, bytes):
        values = values.copy()  # the caller's buffer may be reused; bytes cannot change
    # np.isfinite, not a dot-product shortcut: the shortcut overflows on large finite values
    # and raises numpy FP warnings, which under ``-W error`` would escape as non-DecodeErrors.
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise NonFiniteValue(f"BVH payload float {bad} is {values[bad]}")
    return values


def _split(values: np.ndarray, header: BvhHeader):
    """(translation, euler, reference) views/arrays from a checked payload."""
    reference = None
    if header.with_reference:
        reference, values = values[:REFERENCE_FLOATS], values[REFERENCE_FLOATS:]
    if header.with_disp:
        joints = values.reshape(N_SEGMENTS, 6)
        return joints[:, :3], joints[:, 3:], reference
    translation = _NAN_TRANSLATION.copy()
    translation[0] = values[:3]
    return translation, values[3:].reshape(N_SEGMENTS, 3), reference


def _trailer(data, pos: int, flags: int) -> tuple[list[RigidBody], Grounding | None]:
    (n,) = _U32.unpack_from(data, pos)
    pos += 4
    bodies = [
        RigidBody(int(r["id"]), int(r["unknown1"]), int(r["unknown2"]), int(r["status"]),
                  r["position"].copy(), r["rotation"].copy())
        for r in np.frombuffer(data, RIGID_BODY_DTYPE, count=n, offset=pos)
    ]
    pos += n * RIGID_BODY_SIZE
    if not flags & FLAG_GROUNDING:
        return bodies, None
    (m,) = _U32.unpack_from(data, pos)
    pos += 4
    records = np.frombuffer(data, GROUNDING_DTYPE, count=m, offset=pos).copy()
    pos += m * GROUNDING_RECORD_SIZE
    (k,) = _U32.unpack_from(data, pos)
    tags = tuple(int(t) for t in np.frombuffer(data, "<u4", count=k, offset=pos + 4))
    return bodies, Grounding(records, tags)


def decode(
    data: bytes | bytearray | memoryview,
    rotation_order: str = "YXZ",
    skeleton: Skeleton | str = AXIS_STUDIO,
) -> list[Pose]:
    """Every frame held by ``data`` (whole frames back to back) as Poses."""
    order = rotation_order if rotation_order in ROTATION_ORDERS else _check_order(rotation_order)
    skeleton_name = skeleton.name if isinstance(skeleton, Skeleton) else get_skeleton(skeleton).name
    total = len(data)
    if total == 0:
        raise TooShort(f"BVH header needs {HEADER_SIZE} bytes, got 0")
    poses = []
    offset = 0
    while offset < total:  # inlined _frames: this loop is the hot path
        header = parse_header(data, offset)
        end = offset + HEADER_SIZE + 4 * header.data_count
        if end > total:
            raise TooShort(f"BVH frame needs {end - offset} bytes, got {total - offset}")
        translation, euler, reference = _split(_payload(data, offset, header), header)
        bodies, grounding, kind = [], None, _timecode_kind(header)
        if header.layout == "2.x":
            trailer_end = _trailer_end(data, end, header.flags, need_more=TrailerTooShort)
            bodies, grounding = _trailer(data, end, header.flags)
            end = trailer_end
        poses.append(
            Pose(
                header.avatar_index, header.avatar_name, header.frame_index, translation, euler,
                order, header.timecode, kind, header.with_disp, reference, bodies, grounding,
                header.version, skeleton_name,
            )
        )
        offset = end
    return poses


def decode_into(
    data: bytes | bytearray | memoryview,
    out: np.ndarray,
    rotation_order: str = "YXZ",
    *,
    with_quat: bool = True,
) -> int:
    """Write every frame of ``data`` into ``out`` (POSE_DTYPE, at least as long); return the count.

    Nothing is written unless the whole of ``data`` decodes. Receive times are left as they are
    (the caller stamps them). Quaternions are computed vectorised over the frames; most of the
    cost of a one-frame call, so ``with_quat=False`` leaves them NaN for consumers that use the
    Euler angles only.
    """
    return len(_decode_poses(data, out, _check_order(rotation_order), with_quat)[1])


def _decode_poses(data, out: np.ndarray | None, order: str, with_quat: bool,
                  ) -> tuple[np.ndarray, list[BvhHeader]]:
    """The one BVH binary decode: every frame of ``data`` into ``out`` (None: a new array of
    the right length); returns the array and the frames' headers."""
    frames = _frames(data)
    n = len(frames)
    if out is None:
        out = np.zeros(n, POSE_DTYPE)
    elif out.dtype != POSE_DTYPE:
        raise TypeError(f"out must be a POSE_DTYPE array, not {out.dtype}")
    if len(out) < n:
        raise ValueError(f"out holds {len(out)} poses, data has {n} frames")
    parts = [(_split(_payload(data, off, h), h), h) for off, h, _ in frames]
    if n == 1:  # the common datagram: skip the stacking
        (translation, euler, _), h = parts[0]
        rec = out[0]
        rec["avatar"], rec["timecode"] = h.avatar_index, h.timecode
        rec["timecode_kind"] = _TIMECODE_KINDS[_timecode_kind(h)]
        rec["frame"] = -1 if h.frame_index is None else h.frame_index
        rec["translation"], rec["euler"] = translation, euler
        rec["quat"] = euler_to_quat(euler, order) if with_quat else np.nan
        return out, [h]
    dest = out[:n]
    euler = np.stack([p[0][1] for p in parts])
    dest["euler"] = euler
    dest["translation"] = np.stack([p[0][0] for p in parts])
    dest["avatar"] = [h.avatar_index for _, h in parts]
    dest["frame"] = [-1 if h.frame_index is None else h.frame_index for _, h in parts]
    dest["timecode"] = [h.timecode for _, h in parts]
    dest["timecode_kind"] = [_TIMECODE_KINDS[_timecode_kind(h)] for _, h in parts]
    dest["quat"] = euler_to_quat(euler, order) if with_quat else np.nan
    return out, [h for _, h in parts]


# --- the registry's uniform entry points (codecs.registry) ---------------------------------


def decode_named(
    data: bytes | bytearray | memoryview,
    *,
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
) -> tuple[np.ndarray, dict[int, str]]:
    """Every frame of ``data`` as a POSE_DTYPE array (receive times 0), and the avatar names
    the headers carry. ``skeleton`` and ``allow_nonfinite`` are accepted for the registry's
    uniform signature: a pose array does not name its skeleton, and BVH payload floats must
    be finite (NonFiniteValue) whatever ``allow_nonfinite`` says."""
    order = rotation_order if rotation_order in ROTATION_ORDERS else _check_order(rotation_order)
    out, headers = _decode_poses(data, None, order, True)
    return out, {h.avatar_index: h.avatar_name for h in headers}


def decode_records_into(
    data: bytes | bytearray | memoryview,
    out: np.ndarray,
    *,
    recv_mono_ns: int = 0,
    recv_wall_ns: int = 0,
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
) -> int:
    """``decode_into`` with the registry's uniform keywords: receive times stamped."""
    n = decode_into(data, out, rotation_order)
    out["recv_mono_ns"][:n] = recv_mono_ns
    out["recv_wall_ns"][:n] = recv_wall_ns
    return n


def _timecode_kind(header: BvhHeader) -> str | None:
    if not header.timecode:
        return None
    return "wall" if header.flags & FLAG_WALL_TIME else "smpte"


# --- encode ---------------------------------------------------------------------------------


def _wire_version(version: Sequence[int]) -> tuple[int, int, int, int]:
    major, minor, revision, build = (int(v) for v in version)
    for v in (major, minor, revision, build):
        if not 0 <= v <= 255:
            raise ValueError(f"version part {v} is not a byte")
    return build, revision, minor, major


def _checked_version(version: Sequence[int], header: str) -> tuple[int, ...]:
    """``version`` as ints, refused when its layout is not the one ``header`` names."""
    version = tuple(int(v) for v in version)
    layout = _layout(version)
    if (layout == "legacy") != (header == "bvh-legacy"):
        raise ValueError(
            f"version {'.'.join(map(str, version))} selects the {layout} layout, "
            f"not header {header!r}"
        )
    return version


def _choose_version(pose: Pose, header: str, version) -> tuple[int, int, int, int]:
    if header not in HEADERS:
        raise ValueError(f"header must be one of {', '.join(HEADERS)}, not {header!r}")
    if version is None:
        version = pose.version
        if version is None or (_layout(tuple(version)) == "legacy") != (header == "bvh-legacy"):
            version = DEFAULT_LEGACY_VERSION if header == "bvh-legacy" else DEFAULT_VERSION
    return _checked_version(version, header)


def _encode_name(name: str) -> bytes:
    raw = utf8_name(name, "bvh")
    if len(raw) > 31:
        raise ValueError(f"avatar name is {len(raw)} bytes in UTF-8; at most 31 fit")
    return raw


def payload_values(pose: Pose, *, with_disp: bool, with_reference: bool) -> np.ndarray:
    """The DataCount floats of a pose in wire order (shared with the BVH string codec)."""
    euler = np.asarray(pose.euler, dtype=np.float32).reshape(N_SEGMENTS, 3)
    translation = np.asarray(pose.translation, dtype=np.float32).reshape(N_SEGMENTS, 3)
    if with_disp:
        motion = np.concatenate((translation, euler), axis=1).reshape(-1)
    else:
        motion = np.concatenate((translation[0], euler.reshape(-1)))
    if with_reference:
        ref = pose.reference
        ref = np.zeros(REFERENCE_FLOATS, np.float32) if ref is None else np.asarray(ref, "<f4")
        if ref.shape != (REFERENCE_FLOATS,):
            raise ValueError(f"reference must hold {REFERENCE_FLOATS} floats, not {ref.shape}")
        motion = np.concatenate((ref, motion))
    if not np.isfinite(motion).all():
        bad = int(np.flatnonzero(~np.isfinite(motion))[0])
        raise ValueError(
            f"pose value {bad} of the payload is {motion[bad]}: BVH values must be finite"
            + (" (translations of joints other than Hips are absent: encode with with_disp="
               "False)" if with_disp and not np.isfinite(translation).all() else "")
        )
    return motion.astype("<f4", copy=False)


def _encode_trailer(pose: Pose) -> bytes:
    bodies = pose.rigid_bodies or []
    if len(bodies) > MAX_RIGID_BODIES:
        raise ValueError(f"{len(bodies)} rigid bodies exceed {MAX_RIGID_BODIES}")
    arr = np.zeros(len(bodies), RIGID_BODY_DTYPE)
    for rec, b in zip(arr, bodies, strict=True):
        rec["id"], rec["unknown1"], rec["unknown2"], rec["status"] = (
            b.id, b.unknown1, b.unknown2, b.status
        )
        rec["position"], rec["rotation"] = b.position, b.rotation
    parts = [_U32.pack(len(bodies)), arr.tobytes()]
    g = pose.grounding
    if g is not None:
        records = np.asarray(g.records, GROUNDING_DTYPE).reshape(-1)
        if len(records) > MAX_GROUNDING or len(g.grounded) > MAX_GROUNDED:
            raise ValueError("too many grounding records or grounded joints")
        parts += [_U32.pack(len(records)), records.tobytes(), _U32.pack(len(g.grounded)),
                  np.asarray(g.grounded, "<u4").tobytes()]
    return b"".join(parts)


def encode(
    pose: Pose,
    *,
    header: str = "bvh",
    with_disp: bool = True,
    with_reference: bool = False,
    version: Sequence[int] | None = None,
) -> bytes:
    """One frame's bytes. ``header`` "bvh" writes Axis Studio's 1.1 layout (2.x with trailer when
    the version says 2), "bvh-legacy" the Axis Neuron layout.

    ``version=None`` uses the pose's own version when it selects the same layout, otherwise
    1.1.0.1 ("bvh") or 1.0.0.0 ("bvh-legacy"). A 2.x frame sets flag bit 31 when the pose's
    time code is wall time and bit 30 (with the grounding block) when it has grounding. The
    reference node, when asked for and absent from the pose, is written as six zeros.
    """
    ver = _choose_version(pose, header, version)
    layout = _layout(ver)
    values = payload_values(pose, with_disp=with_disp, with_reference=with_reference)
    name = _encode_name(pose.avatar_name)
    wire_version = _wire_version(ver)
    count = len(values)
    if layout == "legacy":
        head = _LEGACY.pack(START_TOKEN, *wire_version, count, int(with_disp),
                            int(with_reference), pose.avatar_index, name, 0, 0, END_TOKEN)
        return head + values.tobytes()
    flags = 0
    if pose.timecode_kind == "wall":
        if layout != "2.x":
            raise ValueError("a wall-time time code needs a 2.x version")
        flags |= FLAG_WALL_TIME
    trailer = b""
    if layout == "2.x":
        if pose.grounding is not None:
            flags |= FLAG_GROUNDING
        trailer = _encode_trailer(pose)
    frame_index = 0 if pose.frame_index is None else pose.frame_index
    head = _STUDIO.pack(START_TOKEN, *wire_version, count, int(with_disp), int(with_reference),
                        pose.avatar_index, name, frame_index & 0xFFFFFFFF, 0,
                        pose.timecode & 0xFFFFFFFF, flags, END_TOKEN)
    return head + values.tobytes() + trailer


# --- POSE_DTYPE batches to wire bytes (the replay path) --------------------------------------


def payload_array(poses: np.ndarray, *, with_disp: bool, with_reference: bool = False
                  ) -> np.ndarray:
    """(n, DataCount) float32: the payload of each POSE_DTYPE row in wire order (the reference
    node, which a pose array does not hold, as six zeros). ValueError for a non-finite value."""
    n = len(poses)
    translation, euler = poses["translation"], poses["euler"]
    if with_disp:
        values = np.concatenate((translation, euler), axis=2).reshape(n, FLOATS_WITH_DISP)
    else:
        values = np.concatenate((translation[:, 0], euler.reshape(n, -1)), axis=1)
    if with_reference:
        values = np.concatenate((np.zeros((n, REFERENCE_FLOATS), np.float32), values), axis=1)
    values = np.ascontiguousarray(values, dtype="<f4")
    if not np.isfinite(values).all():
        row = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        bad = int(np.flatnonzero(~np.isfinite(values[row]))[0])
        raise ValueError(
            f"pose {row}: value {bad} of the payload is {values[row, bad]}: BVH values must be "
            "finite" + (" (translations of joints other than Hips are absent: encode with "
                        "with_disp=False)" if with_disp and not infer_with_disp(poses) else "")
        )
    return values


def encode_array(
    poses: np.ndarray,
    *,
    header: str = "bvh",
    with_disp: bool | None = None,
    with_reference: bool = False,
    version: Sequence[int] | None = None,
    avatar_name: str = "",
) -> list[bytes]:
    """One frame per POSE_DTYPE row, byte for byte what ``encode`` writes for the same pose
    (``Pose.from_row``), with the payloads built in one pass. ``with_disp`` None: from the
    batch (``infer_with_disp``). Frame -1 (none) is written as 0; a wall-time time code needs
    a 2.x ``version``; a 2.x frame carries no rigid bodies (a pose array has none)."""
    poses = np.asarray(poses)
    if poses.dtype != POSE_DTYPE:
        raise TypeError(f"poses must be a POSE_DTYPE array, not {poses.dtype}")
    poses = poses.reshape(-1)
    if header not in HEADERS:
        raise ValueError(f"header must be one of {', '.join(HEADERS)}, not {header!r}")
    if version is None:
        version = DEFAULT_LEGACY_VERSION if header == "bvh-legacy" else DEFAULT_VERSION
    version = _checked_version(version, header)
    layout = _layout(version)
    if not len(poses):
        return []
    if with_disp is None:
        with_disp = infer_with_disp(poses)
    values = payload_array(poses, with_disp=with_disp, with_reference=with_reference)
    name = _encode_name(avatar_name)
    wire_version = _wire_version(version)
    count = values.shape[1]
    avatars = poses["avatar"].tolist()
    payloads = [row.tobytes() for row in values]
    if layout == "legacy":
        pack = _LEGACY.pack
        return [pack(START_TOKEN, *wire_version, count, int(with_disp), int(with_reference), a,
                     name, 0, 0, END_TOKEN) + p for a, p in zip(avatars, payloads, strict=True)]
    kinds = poses["timecode_kind"]
    wall = kinds == TIMECODE_WALL
    if wall.any() and layout != "2.x":
        raise ValueError("a wall-time time code needs a 2.x version")
    flags = np.where(wall, FLAG_WALL_TIME, 0).tolist()
    trailer = _U32.pack(0) if layout == "2.x" else b""
    frames = (np.maximum(poses["frame"], 0) & 0xFFFFFFFF).tolist()
    timecodes = poses["timecode"].tolist()
    pack = _STUDIO.pack
    return [
        pack(START_TOKEN, *wire_version, count, int(with_disp), int(with_reference), a, name,
             f, 0, t, fl, END_TOKEN) + p + trailer
        for a, f, t, fl, p in zip(avatars, frames, timecodes, flags, payloads, strict=True)
    ]


def encode_records(
    records: np.ndarray,
    *,
    header: str = "bvh",
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
    avatar_name: str = "",
    with_disp: bool | None = None,
    with_reference: bool = False,
    version: Sequence[int] | None = None,
) -> list[bytes]:
    """``encode_array`` with the registry's uniform keywords. ``skeleton`` and
    ``rotation_order`` have no effect (a pose's Euler angles are already in wire order) and
    BVH values must be finite whatever ``allow_nonfinite`` says."""
    return encode_array(records, header=header, with_disp=with_disp,
                        with_reference=with_reference, version=version, avatar_name=avatar_name)


__all__ = [
    "DEFAULT_LEGACY_VERSION",
    "DEFAULT_TRAILER_VERSION",
    "DEFAULT_VERSION",
    "FLAG_GROUNDING",
    "FLAG_WALL_TIME",
    "HEADER_SIZE",
    "POSE_DTYPE",
    "TIMECODE_NONE",
    "TIMECODE_SMPTE",
    "TIMECODE_WALL",
    "BvhHeader",
    "Grounding",
    "Pose",
    "RigidBody",
    "SmpteTime",
    "WallTime",
    "decode",
    "decode_into",
    "decode_named",
    "decode_records_into",
    "decode_smpte",
    "decode_wall_time",
    "encode",
    "encode_array",
    "encode_records",
    "encode_smpte",
    "encode_wall_time",
    "euler_to_quat",
    "frame_length",
    "infer_with_disp",
    "parse_header",
    "payload_array",
    "payload_floats",
    "poses_to_array",
]
