"""BVH motion files as Axis Studio and Axis Neuron export them (.bvh, or gzip of one).

HIERARCHY (ROOT / JOINT / End Site, OFFSET, CHANNELS in any count and order, translation
channels on any joint or none) and MOTION (``Frames:``, ``Frame Time:``, one line of values per
frame). CRLF and trailing spaces are fine. The MOTION section streams in batches
(``BvhMotion.iter_batches``), so memory stays bounded whatever the file size;
``read_bvh(path)`` loads the values too unless told not to.

``BvhMotion.to_poses`` maps the file's joints to one of our skeletons by name (legacy when there
is a Spine3, Axis Studio when there is a Neck1) and reorders the channel values into the BVH
wire layout: rotations in the file's rotation order (one order for all joints, or an error),
translations from position channels where a joint has them and from its OFFSET otherwise (what
Axis Studio sends with WithDisp = 1: the joint's static offset in the parent's frame, in cm).
"""

from __future__ import annotations

import gzip
import io
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..codecs.bvh import POSE_DTYPE, Pose
from ..errors import MocapstreamError
from ..quat import ROTATION_ORDERS, euler_to_quat
from ..skeleton import AXIS_STUDIO, LEGACY, Skeleton
from ..skeleton import get as get_skeleton

#: The joint Axis Neuron writes for the reference node when an export carries one.
REFERENCE_JOINT = "Reference"
_CHANNELS = {
    "xposition": ("position", 0), "yposition": ("position", 1), "zposition": ("position", 2),
    "xrotation": ("rotation", 0), "yrotation": ("rotation", 1), "zrotation": ("rotation", 2),
}
#: Longest line we read (a frame of 360 values is about 4 KB).
MAX_LINE = 1 << 20


class BvhFormatError(MocapstreamError, ValueError):
    """A BVH file that does not follow the format; says the file and line."""

    def __init__(self, message: str, *, path: str | None = None, line: int | None = None):
        self.path, self.line, self.message = path, line, message
        where = ", ".join(p for p in (path, None if line is None else f"line {line}") if p)
        super().__init__(f"{where}: {message}" if where else message)


class BvhSettingsError(BvhFormatError):
    """A skeleton or rotation order was asked for that the file's joints or CHANNELS contradict."""


@dataclass
class BvhJoint:
    name: str
    parent: int  # index into BvhMotion.joints, -1 for a root
    offset: tuple[float, float, float]
    channels: tuple[str, ...]  # as written, e.g. ("Xposition", ..., "Zrotation")
    first_channel: int  # column of the first channel in a MOTION line
    end_site: tuple[float, float, float] | None = None


@dataclass
class BvhMotion:
    """A parsed BVH file: the hierarchy, the frame time and (when loaded) the values."""

    path: str
    joints: list[BvhJoint]
    n_frames: int
    frame_time: float
    values: np.ndarray | None = None  # (n_frames, n_channels) float32
    _data_line: int = field(default=0, repr=False)  # 1-based line of the first frame

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def parents(self) -> tuple[int, ...]:
        return tuple(j.parent for j in self.joints)

    @property
    def offsets(self) -> np.ndarray:
        return np.array([j.offset for j in self.joints], dtype=np.float64).reshape(-1, 3)

    @property
    def channels(self) -> tuple[tuple[str, ...], ...]:
        return tuple(j.channels for j in self.joints)

    @property
    def n_channels(self) -> int:
        return sum(len(j.channels) for j in self.joints)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.frame_time if self.frame_time > 0 else 0.0

    def detect_skeleton(self) -> Skeleton:
        """Legacy when the file has Spine3 (and no Neck1), Axis Studio when it has Neck1."""
        names = set(self.names)
        if "Neck1" in names and "Spine3" not in names:
            return AXIS_STUDIO
        if "Spine3" in names and "Neck1" not in names:
            return LEGACY
        raise BvhFormatError(
            "cannot tell the skeleton: expected a Spine3 (legacy) or a Neck1 (Axis Studio) joint",
            path=self.path,
        )

    def rotation_order(self) -> str:
        """The one rotation order every joint's rotation channels agree with (YXZ preferred)."""
        fitting = list(ROTATION_ORDERS)
        for j in self.joints:
            axes = [c[0].upper() for c in j.channels if c.lower().endswith("rotation")]
            fitting = [o for o in fitting if [a for a in o if a in axes] == axes]
            if not fitting:
                orders = sorted({
                    "".join(c[0].upper() for c in k.channels if c.lower().endswith("rotation"))
                    for k in self.joints
                } - {""})
                raise BvhFormatError(
                    f"joints use different rotation orders ({', '.join(orders)}); "
                    "one order for all joints is needed",
                    path=self.path,
                )
        return "YXZ" if "YXZ" in fitting else fitting[0]

    @property
    def per_joint_translation(self) -> bool:
        """Every joint has position channels (a per-frame translation, as WithDisp = 1 sends)."""
        return all(
            any(c.lower().endswith("position") for c in j.channels) for j in self.joints
        )

    def settings(
        self, skeleton: Skeleton | str | None = None, rotation_order: str | None = None
    ) -> tuple[Skeleton, str]:
        """The skeleton (from the joint names) and rotation order (from the CHANNELS lines) the
        file states; one given that contradicts them raises ``BvhSettingsError`` naming the
        file and what it says (a ZXY export read as YXZ puts positions a metre off; a legacy
        skeleton read as Axis Studio's, the shoulders 10-12 cm). None takes the file's."""
        order = self.rotation_order()
        if rotation_order is not None:
            asked = rotation_order.upper()
            if asked not in self._fitting_orders():
                raise BvhSettingsError(
                    f"its CHANNELS lines give rotation order {order}, not {asked} as asked; "
                    "leave the rotation order out to use the file's",
                    path=self.path,
                )
            order = asked
        if skeleton is None:
            return self.detect_skeleton(), order
        skel = get_skeleton(skeleton)
        try:
            own = self.detect_skeleton()
        except BvhFormatError:
            return skel, order  # the names do not say: the mapping checks them
        if own is not skel:
            said = "legacy (Spine3, no Neck1)" if own is LEGACY else "axis-studio (Neck1)"
            raise BvhSettingsError(
                f"its joint names are the {said} skeleton, not {skel.name} as asked; "
                "leave the skeleton out to use the file's",
                path=self.path,
            )
        return skel, order

    def _fitting_orders(self) -> list[str]:
        fitting = list(ROTATION_ORDERS)
        for j in self.joints:
            axes = [c[0].upper() for c in j.channels if c.lower().endswith("rotation")]
            fitting = [o for o in fitting if [a for a in o if a in axes] == axes]
        return fitting

    def iter_batches(self, batch_size: int = 1024) -> Iterator[np.ndarray]:
        """The MOTION values, (<= batch_size, n_channels) float32 at a time, from memory when
        loaded, else streamed from the file."""
        if batch_size < 1:
            raise ValueError("batch_size must be at least 1")
        if self.values is not None:
            for start in range(0, len(self.values), batch_size):
                yield self.values[start : start + batch_size]
            return
        with _open_text(self.path) as f:
            for _ in range(self._data_line - 1):
                f.readline()
            yield from _read_values(f, self, batch_size)

    def pose_arrays(
        self,
        avatar_index: int = 0,
        *,
        skeleton: Skeleton | str | None = None,
        batch_size: int = 1024,
        rotation_order: str | None = None,
        offsets: bool = False,
        with_quat: bool = False,
    ) -> Iterator[np.ndarray]:
        """The motion as POSE_DTYPE batches (the replay path): ``frame`` = frame number in the
        file (from 0), values reordered into the wire layout. A joint without position channels
        has NaN translation (what a WithDisp = 0 stream carries), or its OFFSET with
        ``offsets``; quaternions NaN unless ``with_quat``. ``skeleton`` / ``rotation_order``
        None take the file's; one that contradicts the file raises ``BvhSettingsError``."""
        yield from (arr for arr, _ in self._arrays(avatar_index, skeleton, batch_size,
                                                   rotation_order, offsets, with_quat))

    def _arrays(self, avatar_index, skeleton, batch_size, rotation_order, offsets, with_quat):
        """(POSE_DTYPE batch, reference values or None) per batch of the file."""
        skel, order = self.settings(skeleton, rotation_order)
        rot_idx, pos_idx, base, ref_idx = self._gather(skel, order)
        with_disp = bool((pos_idx[:] >= 0).all())
        frame = 0
        for batch in self.iter_batches(batch_size):
            ext = np.concatenate((batch, np.zeros((len(batch), 1), np.float32)), axis=1)
            out = np.zeros(len(batch), POSE_DTYPE)
            out["avatar"] = avatar_index
            out["frame"] = np.arange(frame, frame + len(batch))
            out["euler"] = ext[:, rot_idx]  # (B, 59, 3); index -1 -> the zero column
            trans = np.where(pos_idx >= 0, ext[:, pos_idx], base)
            if not offsets and not with_disp:
                trans[:, 1:] = np.nan  # only Hips's translation travels without displacement
            out["translation"] = trans
            out["quat"] = euler_to_quat(out["euler"], order) if with_quat else np.nan
            frame += len(batch)
            yield out, None if ref_idx is None else ext[:, ref_idx]

    def to_poses(
        self,
        avatar_index: int = 0,
        avatar_name: str = "",
        *,
        skeleton: Skeleton | str | None = None,
        batch_size: int = 1024,
        rotation_order: str | None = None,
    ) -> Iterator[Pose]:
        """One Pose per frame (frame_index = frame number in the file, from 0), values reordered
        into the wire layout: single-frame views of ``pose_arrays`` (with each joint's OFFSET
        where it has no position channels). ``skeleton`` / ``rotation_order`` None take the
        file's; one that contradicts the file raises ``BvhSettingsError`` (see ``settings``)."""
        skel, order = self.settings(skeleton, rotation_order)
        _, pos_idx, _, _ = self._gather(skel, order)
        with_disp = bool((pos_idx[:] >= 0).all())
        for arr, refs in self._arrays(avatar_index, skel, batch_size, order, True, False):
            for b in range(len(arr)):
                yield Pose(
                    avatar_index=avatar_index,
                    avatar_name=avatar_name,
                    frame_index=int(arr["frame"][b]),
                    translation=arr["translation"][b],
                    euler=arr["euler"][b],
                    rotation_order=order,
                    with_disp=with_disp,
                    reference=None if refs is None else refs[b],
                    skeleton=skel.name,
                )

    def to_frames(
        self,
        avatar_index: int = 0,
        *,
        skeleton: Skeleton | str | None = None,
        rotation_order: str | None = None,
        batch_size: int = 1024,
    ) -> Iterator[np.ndarray]:
        """FRAME_DTYPE batches by the forward kinematics a live BVH stream goes through
        (``codecs.bvh_convert.pose_array_to_frames``): ``bone_quat`` and ``joint_posi`` (m; a
        joint without position channels is placed by its OFFSET), ``frame`` = frame in the file,
        ``avatar``; the sensor fields NaN and Lost unknown (a BVH file has none)."""
        from ..codecs.bvh_convert import pose_array_to_frames

        skel, order = self.settings(skeleton, rotation_order)
        for arr in self.pose_arrays(avatar_index, skeleton=skel, batch_size=batch_size,
                                    rotation_order=order, offsets=True):
            yield pose_array_to_frames(arr, skeleton=skel, rotation_order=order)

    def _gather(self, skel: Skeleton, order: str):
        """Column indices (-1: none) for each wire joint's three angles and x, y, z positions."""
        by_name = {j.name: j for j in self.joints}
        missing = [n for n in skel.names if n not in by_name]
        if missing:
            shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
            raise BvhFormatError(
                f"{len(missing)} joints of the {skel.name} skeleton are missing: {shown}",
                path=self.path,
            )
        n = len(skel.names)
        rot = np.full((n, 3), -1, dtype=np.int64)
        pos = np.full((n, 3), -1, dtype=np.int64)
        base = np.zeros((n, 3), dtype=np.float32)
        for k, name in enumerate(skel.names):
            self._columns(by_name[name], order, rot[k], pos[k])
            base[k] = by_name[name].offset
        ref = None
        if REFERENCE_JOINT in by_name:
            r_rot, r_pos = np.full(3, -1), np.full(3, -1)
            self._columns(by_name[REFERENCE_JOINT], order, r_rot, r_pos)
            ref = np.concatenate((r_pos, r_rot))
        return rot, pos, base, ref

    @staticmethod
    def _columns(joint: BvhJoint, order: str, rot: np.ndarray, pos: np.ndarray) -> None:
        for c, ch in enumerate(joint.channels):
            kind, axis = _CHANNELS[ch.lower()]
            col = joint.first_channel + c
            if kind == "position":
                pos[axis] = col
            else:
                rot[order.index("XYZ"[axis])] = col


def _open_text(path: str | Path) -> io.TextIOBase:
    """Text with universal newlines (CRLF fine); gzip recognised by its magic bytes."""
    with open(path, "rb") as probe:
        magic = probe.read(2)
    raw = gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")
    return io.TextIOWrapper(raw, encoding="utf-8", errors="surrogateescape", newline=None)


class _Lines:
    """Line reader that counts lines and names them in errors."""

    def __init__(self, f, path: str):
        self.f, self.path, self.line = f, path, 0

    def next(self) -> str | None:
        """The next non-blank line, stripped; None at the end of the file."""
        while True:
            text = self.f.readline(MAX_LINE + 1)
            if not text:
                return None
            self.line += 1
            if len(text) > MAX_LINE:
                raise self.error(f"line longer than {MAX_LINE} characters")
            text = text.strip()
            if text:
                return text

    def error(self, message: str) -> BvhFormatError:
        return BvhFormatError(message, path=self.path, line=self.line)


def _floats(lines: _Lines, parts: list[str], n: int, what: str) -> tuple[float, ...]:
    if len(parts) != n:
        raise lines.error(f"{what} needs {n} numbers, got {len(parts)}")
    try:
        return tuple(float(p) for p in parts)
    except ValueError:
        bad = " ".join(parts)[:60]
        raise lines.error(f"{what} has a value that is not a number: {bad}") from None


def _parse_hierarchy(lines: _Lines) -> list[BvhJoint]:
    first = lines.next()
    if first is None or first.upper() != "HIERARCHY":
        raise lines.error("file does not start with HIERARCHY")
    joints: list[BvhJoint] = []
    stack: list[int | str] = []  # joint indices, or "end" for an End Site block
    pending: tuple[str, int] | None = None  # a ROOT/JOINT/End Site waiting for its "{"
    channel = 0
    while True:
        text = lines.next()
        if text is None:
            raise lines.error("file ends inside HIERARCHY (no MOTION section)")
        parts = text.split()
        key = parts[0].upper()
        if pending is not None:
            if text != "{":
                raise lines.error(f"expected '{{' after {pending[0]}, got {text[:40]!r}")
            name, parent = pending
            pending = None
            if name == "End Site":
                stack.append("end")
            else:
                joints.append(BvhJoint(name, parent, (0.0, 0.0, 0.0), (), channel))
                stack.append(len(joints) - 1)
            continue
        if key == "MOTION":
            if stack:
                raise lines.error("MOTION before every '{' is closed")
            if not joints:
                raise lines.error("HIERARCHY has no joints")
            return joints
        if key in ("ROOT", "JOINT"):
            if len(parts) != 2:
                raise lines.error(f"{parts[0]} needs one name, got {text[:60]!r}")
            if key == "ROOT" and stack:
                raise lines.error("ROOT inside another joint")
            if key == "JOINT" and (not stack or stack[-1] == "end"):
                raise lines.error("JOINT outside a joint")
            if any(j.name == parts[1] for j in joints):
                raise lines.error(f"joint {parts[1]!r} appears twice")
            pending = (parts[1], stack[-1] if stack else -1)
        elif key == "END":
            if len(parts) != 2 or parts[1].upper() != "SITE" or not stack or stack[-1] == "end":
                raise lines.error(f"unexpected {text[:40]!r}")
            pending = ("End Site", stack[-1])
        elif key == "OFFSET":
            values = _floats(lines, parts[1:], 3, "OFFSET")
            if not stack:
                raise lines.error("OFFSET outside a joint")
            if stack[-1] == "end":
                joints[stack[-2]].end_site = values
            else:
                joints[stack[-1]].offset = values
        elif key == "CHANNELS":
            if not stack or stack[-1] == "end":
                raise lines.error("CHANNELS outside a joint")
            try:
                count = int(parts[1])
            except (IndexError, ValueError):
                raise lines.error("CHANNELS needs a count") from None
            names = tuple(parts[2:])
            if count != len(names):
                raise lines.error(f"CHANNELS says {count} but names {len(names)}")
            seen = set()
            for ch in names:
                if ch.lower() not in _CHANNELS or ch.lower() in seen:
                    raise lines.error(f"unknown or repeated channel {ch!r}")
                seen.add(ch.lower())
            joint = joints[stack[-1]]
            if joint.channels:
                raise lines.error(f"joint {joint.name!r} has CHANNELS twice")
            joint.channels, joint.first_channel = names, channel
            channel += len(names)
        elif text == "}":
            if not stack:
                raise lines.error("unbalanced '}'")
            stack.pop()
        else:
            raise lines.error(f"unexpected {text[:40]!r} in HIERARCHY")


def _parse_motion_header(lines: _Lines) -> tuple[int, float]:
    text = lines.next()
    if text is None or not text.lower().startswith("frames:"):
        raise lines.error("expected 'Frames: N' after MOTION")
    try:
        n_frames = int(text.split(":", 1)[1])
    except ValueError:
        raise lines.error(f"bad frame count {text[:40]!r}") from None
    if n_frames < 0:
        raise lines.error(f"negative frame count {n_frames}")
    text = lines.next()
    if text is None or not text.lower().startswith("frame time:"):
        raise lines.error("expected 'Frame Time: seconds' after Frames")
    try:
        frame_time = float(text.split(":", 1)[1])
    except ValueError:
        raise lines.error(f"bad frame time {text[:40]!r}") from None
    if not frame_time > 0 or frame_time == float("inf"):
        raise lines.error(f"frame time must be positive, got {frame_time}")
    return n_frames, frame_time


def _read_values(f, motion: BvhMotion, batch_size: int) -> Iterator[np.ndarray]:
    lines = _Lines(f, motion.path)
    lines.line = motion._data_line - 1
    n_ch, remaining = motion.n_channels, motion.n_frames
    while remaining > 0:
        want = min(batch_size, remaining)
        rows: list[list[str]] = []
        numbers: list[int] = []
        for _ in range(want):
            text = lines.next()
            if text is None:
                done = motion.n_frames - remaining + len(rows)
                raise lines.error(f"file ends after {done} of {motion.n_frames} frames")
            tokens = text.split()
            if len(tokens) != n_ch:
                raise lines.error(f"frame has {len(tokens)} values, the HIERARCHY has {n_ch}")
            rows.append(tokens)
            numbers.append(lines.line)
        try:
            batch = np.array(
                [float(t) for row in rows for t in row], dtype=np.float64
            ).astype(np.float32).reshape(len(rows), n_ch)
        except ValueError:
            for number, row in zip(numbers, rows, strict=True):
                try:
                    [float(t) for t in row]
                except ValueError:
                    raise BvhFormatError(
                        "frame has a value that is not a number", path=motion.path, line=number
                    ) from None
            raise
        remaining -= len(rows)
        yield batch
    extra = lines.next()
    if extra is not None:
        raise lines.error(f"more frames than the {motion.n_frames} that Frames: declares")


def is_bvh(path: str | Path) -> bool:
    """The file starts with HIERARCHY (gzip or not), whatever its name."""
    try:
        with _open_text(path) as f:
            return f.read(64).lstrip().upper().startswith("HIERARCHY")
    except (OSError, EOFError, zlib.error, UnicodeError):
        return False


def bvh_info(path: str | Path) -> dict:
    """What a BVH motion file holds, for ``mocapstream info``: frames, rate, duration, joints,
    skeleton and rotation order (as the file states them), whether every joint carries a
    per-frame translation, and where the positions of a conversion come from. Reads the
    header only (the frame count is the file's ``Frames:``)."""
    motion = read_bvh(path, load=False)
    try:
        skeleton: str | None = motion.detect_skeleton().name
    except BvhFormatError:
        skeleton = None
    try:
        order: str | None = motion.rotation_order()
    except BvhFormatError:
        order = None
    per_joint = motion.per_joint_translation
    return {
        "path": str(path),
        "kind": "bvh",
        "frames": motion.n_frames,
        "frame_time_s": motion.frame_time,
        "rate_hz": round(motion.rate_hz, 6),
        "duration_s": round(motion.n_frames * motion.frame_time, 6),
        "joints": len(motion.joints),
        "channels": motion.n_channels,
        "skeleton": skeleton,
        "rotation_order": order,
        "per_joint_translation": per_joint,
        "root_translation": any(
            c.lower().endswith("position") for c in motion.joints[0].channels
        ),
        "reference_node": REFERENCE_JOINT in motion.names,
        "positions": (
            "every joint's per-frame translation" if per_joint
            else "the root's translation channels and every other joint's OFFSET"
        ),
    }


def read_bvh(path: str | Path, *, load: bool = True) -> BvhMotion:
    """Parse a .bvh / .bvh.gz file; ``load=False`` reads the header only (values streamed later
    through ``iter_batches`` / ``to_poses``). Errors are BvhFormatError naming file and line."""
    path = str(path)
    try:
        f = _open_text(path)
    except OSError as exc:
        raise BvhFormatError(f"cannot open: {exc.strerror or exc}", path=path) from None
    with f:
        lines = _Lines(f, path)
        try:
            joints = _parse_hierarchy(lines)
            n_frames, frame_time = _parse_motion_header(lines)
            motion = BvhMotion(path, joints, n_frames, frame_time, None, lines.line + 1)
            if load:
                batches = list(_read_values(f, motion, 4096))
                motion.values = (
                    np.concatenate(batches) if batches
                    else np.empty((0, motion.n_channels), np.float32)
                )
        except (OSError, EOFError, zlib.error) as exc:
            raise BvhFormatError(f"cannot read: {exc}", path=path, line=lines.line) from None
    return motion


__all__ = ["REFERENCE_JOINT", "BvhFormatError", "BvhJoint", "BvhMotion", "BvhSettingsError",
           "bvh_info", "is_bvh", "read_bvh"]
