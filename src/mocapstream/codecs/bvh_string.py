"""BVH string frames, Axis Neuron's text form: ``"<avatarIndex> <avatarName> v0 v1 ... vN ||"``.

The values follow the binary payload's layout (354 floats with displacement, 180 without, six
more first with the reference node). The text carries no version, frame index or time code, so
its Poses have ``frame_index`` None. Known only from community decoders (Noitom's Linux library
rejects the format), so most of this is our reading; see docs/PROTOCOL.md, section bvh-string.

Avatar names with spaces: the value count is one of four known counts, so the decoder takes as
the name whatever tokens precede the values, choosing the shortest name (at most 32 UTF-8 bytes,
as the binary AvatarName field) whose remaining tokens are all numbers of a known count; runs of
whitespace inside a name come back as one space. The encoder refuses names holding ``||`` or line
breaks, which would break the framing, and names longer than the binary codec allows.
"""

from __future__ import annotations

import re

import numpy as np

from ..quat import euler_to_quat
from ..skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton
from ..skeleton import get as get_skeleton
from .bvh import (
    FLOATS_WITH_DISP,
    FLOATS_WITHOUT_DISP,
    POSE_DTYPE,
    REFERENCE_FLOATS,
    Pose,
    _check_order,
    infer_with_disp,
    payload_array,
    payload_values,
)
from .errors import BadText, NonFiniteValue, Oversized
from .names import utf8_name

DELIMITER = b"||"
#: Longest avatar name, in UTF-8 bytes: the binary header's AvatarName field.
MAX_NAME = 32
#: Longest text frame we accept: 360 values of 32 characters, a name and slack.
MAX_TEXT = 16384

#: One BVH number, ASCII only: Python's float() would also take "1_0" and non-ASCII digits.
_NUMBER = r"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)"
_NUMBERS = re.compile(rf"{_NUMBER}(?: {_NUMBER})*", re.ASCII | re.IGNORECASE)
_F32_MAX = float(np.finfo(np.float32).max)

_COUNTS = {
    # value count -> (with_disp, with_reference)
    FLOATS_WITH_DISP: (True, False),
    FLOATS_WITH_DISP + REFERENCE_FLOATS: (True, True),
    FLOATS_WITHOUT_DISP: (False, False),
    FLOATS_WITHOUT_DISP + REFERENCE_FLOATS: (False, True),
}


def _frames_of(text: str | bytes | bytearray | memoryview) -> list[str]:
    if isinstance(text, str):
        raw = text
        if not raw.isascii():
            try:  # a str may hold lone surrogates, which no wire frame can carry
                raw.encode("utf-8")
            except UnicodeEncodeError as exc:
                raise BadText(f"BVH string has no UTF-8 form (index {exc.start})") from None
    else:
        try:
            raw = bytes(text).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise BadText(f"BVH string is not UTF-8 (byte {exc.start})") from None
    if len(raw) > MAX_TEXT * 64:
        raise Oversized(f"BVH string of {len(raw)} characters exceeds {MAX_TEXT * 64}")
    parts = [p for p in raw.split("||") if p.strip()]
    if not parts:
        raise BadText("BVH string frame is empty")
    return parts


def _parse_one(frame: str, with_disp: bool | None) -> tuple:
    """(avatar index, name, translation, euler, with_disp, reference) of one text frame."""
    if len(frame) > MAX_TEXT:
        raise Oversized(f"BVH string frame of {len(frame)} characters exceeds {MAX_TEXT}")
    tokens = frame.split()
    if not tokens:
        raise BadText("BVH string frame is empty")
    try:
        avatar_index = int(tokens[0])
    except ValueError:
        raise BadText(f"BVH string avatar index {tokens[0][:20]!r} is not an integer") from None
    if not 0 <= avatar_index <= 0xFFFFFFFF:
        raise BadText(f"BVH string avatar index {avatar_index} is out of range")
    rest = tokens[1:]
    counts = [c for c, (disp, _) in _COUNTS.items() if with_disp is None or disp == with_disp]
    # Shortest name first: the largest count that fits.
    values = None
    for count in sorted(counts, reverse=True):
        k = len(rest) - count
        if k < 0 or len(" ".join(rest[:k]).encode()) > MAX_NAME:
            continue
        text = " ".join(rest[k:])
        if not _NUMBERS.fullmatch(text):
            continue
        wide = np.array(text.split(" "), dtype=np.float64)
        big = np.abs(wide) > _F32_MAX  # NaN compares False; inf is caught below
        if big.any() and np.isfinite(wide[big]).any():
            bad = int(np.flatnonzero(big & np.isfinite(wide))[0])
            raise BadText(f"BVH string value {bad} ({rest[k + bad][:20]}) is beyond float32")
        values = wide.astype(np.float32)
        name_tokens = rest[:k]
        break
    if values is None:
        known = "/".join(str(c) for c in sorted(counts))
        raise BadText(
            f"BVH string has {len(rest)} tokens after the avatar index; expected a name and "
            f"{known} numbers"
        )
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise NonFiniteValue(f"BVH string value {bad} is {values[bad]}")
    disp, ref = _COUNTS[len(values)]
    reference = None
    if ref:
        reference, values = values[:REFERENCE_FLOATS], values[REFERENCE_FLOATS:]
    if disp:
        joints = values.reshape(N_SEGMENTS, 6)
        translation, euler = joints[:, :3], joints[:, 3:]
    else:
        translation = np.full((N_SEGMENTS, 3), np.nan, dtype=np.float32)
        translation[0] = values[:3]
        euler = values[3:].reshape(N_SEGMENTS, 3)
    return avatar_index, " ".join(name_tokens), translation, euler, disp, reference


def _decode_one(frame: str, order: str, skeleton_name: str, with_disp: bool | None) -> Pose:
    avatar_index, name, translation, euler, disp, reference = _parse_one(frame, with_disp)
    return Pose(
        avatar_index=avatar_index,
        avatar_name=name,
        frame_index=None,
        translation=translation,
        euler=euler,
        rotation_order=order,
        with_disp=disp,
        reference=reference,
        skeleton=skeleton_name,
    )


def decode(
    text: str | bytes | bytearray | memoryview,
    rotation_order: str = "YXZ",
    skeleton: Skeleton | str = AXIS_STUDIO,
    with_disp: bool | None = None,
) -> list[Pose]:
    """Every ``||``-terminated frame in ``text`` (the trailing ``||`` may be missing, as the
    Framer strips it). ``with_disp`` None infers the layout from the value count."""
    order = _check_order(rotation_order)
    skeleton_name = get_skeleton(skeleton).name
    return [_decode_one(f, order, skeleton_name, with_disp) for f in _frames_of(text)]


def decode_named(
    text: str | bytes | bytearray | memoryview,
    *,
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
) -> tuple[np.ndarray, dict[int, str]]:
    """Every frame of ``text`` as a POSE_DTYPE array (frame -1: the text carries no number;
    quaternions in ``rotation_order``), and the avatar names. ``skeleton`` and
    ``allow_nonfinite`` are taken for the registry's uniform signature (values must be finite)."""
    order = _check_order(rotation_order)
    parsed = [_parse_one(f, None) for f in _frames_of(text)]
    out = np.zeros(len(parsed), POSE_DTYPE)
    out["frame"] = -1
    out["avatar"] = [p[0] for p in parsed]
    out["translation"] = np.stack([p[2] for p in parsed])
    out["euler"] = np.stack([p[3] for p in parsed])
    out["quat"] = euler_to_quat(out["euler"], order)
    return out, {p[0]: p[1] for p in parsed}


def decode_records_into(
    text: str | bytes | bytearray | memoryview,
    out: np.ndarray,
    *,
    recv_mono_ns: int = 0,
    recv_wall_ns: int = 0,
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
) -> int:
    """``decode_named`` into ``out[:k]`` (POSE_DTYPE), receive times stamped; returns k."""
    poses, _ = decode_named(text, rotation_order=rotation_order)
    k = len(poses)
    if out.dtype != POSE_DTYPE:
        raise TypeError(f"out must be a POSE_DTYPE array, not {out.dtype}")
    if len(out) < k:
        raise ValueError(f"out holds {len(out)} poses, data has {k} frames")
    out[:k] = poses
    out["recv_mono_ns"][:k] = recv_mono_ns
    out["recv_wall_ns"][:k] = recv_wall_ns
    return k


def _check_name(name: str) -> None:
    if "||" in name or "\n" in name or "\r" in name:
        raise ValueError("a BVH string avatar name cannot hold '||' or line breaks")
    size = len(utf8_name(name, "bvh-string"))
    if size > MAX_NAME - 1:
        raise ValueError(f"avatar name is {size} bytes in UTF-8; at most 31 fit")


def encode_records(
    records: np.ndarray,
    *,
    skeleton: Skeleton | str = AXIS_STUDIO,
    rotation_order: str = "YXZ",
    allow_nonfinite: bool = False,
    avatar_name: str = "",
    with_disp: bool | None = None,
    with_reference: bool = False,
    decimals: int | None = None,
) -> list[bytes]:
    """One text frame per POSE_DTYPE row, as ``encode`` writes it for the same pose;
    ``with_disp`` None: from the batch (``bvh.infer_with_disp``). ``skeleton`` and
    ``rotation_order`` have no effect, and values must be finite."""
    records = np.asarray(records)
    if records.dtype != POSE_DTYPE:
        raise TypeError(f"records must be a POSE_DTYPE array, not {records.dtype}")
    records = records.reshape(-1)
    _check_name(avatar_name)
    if with_disp is None:
        with_disp = infer_with_disp(records)
    values = payload_array(records, with_disp=with_disp, with_reference=with_reference)
    name = avatar_name
    out = []
    for avatar, row in zip(records["avatar"].tolist(), values, strict=True):
        head = f"{int(avatar)} {name} " if name.strip() else f"{int(avatar)} "
        out.append((head + _format(row, decimals) + " ||").encode("utf-8"))
    return out


def _format(values: np.ndarray, decimals: int | None) -> str:
    if decimals is None:
        return " ".join(map(str, values))  # numpy's shortest text that reads back the same float32
    return " ".join(f"{v:.{decimals}f}" for v in values.tolist())


def encode(
    pose: Pose,
    with_disp: bool = True,
    *,
    with_reference: bool = False,
    decimals: int | None = None,
) -> bytes:
    """One text frame ending in ``" ||"``. ``decimals`` None writes each float32 exactly (its
    shortest round-tripping text); an int writes fixed decimals as Axis Neuron's exports do (6)."""
    name = pose.avatar_name
    _check_name(name)
    values = payload_values(pose, with_disp=with_disp, with_reference=with_reference)
    head = f"{int(pose.avatar_index)} {name} " if name.strip() else f"{int(pose.avatar_index)} "
    return (head + _format(values, decimals) + " ||").encode("utf-8")


__all__ = ["DELIMITER", "MAX_NAME", "MAX_TEXT", "decode", "decode_named", "decode_records_into",
           "encode", "encode_records"]
