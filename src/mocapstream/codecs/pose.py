"""The pose model: one performer's BVH frame as a ``POSE_DTYPE`` element (the hot paths'
representation: the receiver's ring, the replay path) or as a ``Pose`` (a single-frame
convenience with what the wire's header and trailer add: name, version, reference node, rigid
bodies, grounding). Wire layouts and the codecs live in ``codecs.bvh`` and ``codecs.bvh_string``;
Euler / quaternion math in ``mocapstream.quat``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from ..quat import euler_to_quat
from ..skeleton import AXIS_STUDIO, N_SEGMENTS
from .timecode import SmpteTime, WallTime, decode_smpte, decode_wall_time

GROUNDING_FLOATS = 30

RIGID_BODY_DTYPE = np.dtype(
    [
        ("id", "<i4"),
        ("unknown1", "<u4"),
        ("unknown2", "<u4"),
        ("status", "<i4"),
        ("position", "<f4", (3,)),
        ("rotation", "<f4", (4,)),
    ]
)
GROUNDING_DTYPE = np.dtype(
    [("joint_tag", "<u4"), ("lowest_index", "<u4"), ("values", "<f4", (GROUNDING_FLOATS,))]
)

#: ``POSE_DTYPE["timecode_kind"]``: what the raw ``timecode`` word means.
TIMECODE_NONE, TIMECODE_SMPTE, TIMECODE_WALL = 0, 1, 2
_TIMECODE_KINDS = {None: TIMECODE_NONE, "smpte": TIMECODE_SMPTE, "wall": TIMECODE_WALL}

#: One pose per element, for the receiver's ring; frame -1 = the wire carries no frame index.
POSE_DTYPE = np.dtype(
    [
        ("avatar", np.uint32),
        ("frame", np.int64),
        ("timecode", np.uint32),
        ("timecode_kind", np.uint8),  # TIMECODE_NONE / _SMPTE / _WALL (2.x flag bit 31)
        ("recv_mono_ns", np.int64),
        ("recv_wall_ns", np.int64),
        ("translation", np.float32, (N_SEGMENTS, 3)),
        ("euler", np.float32, (N_SEGMENTS, 3)),
        ("quat", np.float32, (N_SEGMENTS, 4)),
    ],
    align=True,
)


@dataclass
class RigidBody:
    """One 44-byte rigid-body record of the 2.x trailer (two u32 fields are not understood)."""

    id: int
    unknown1: int
    unknown2: int
    status: int
    position: np.ndarray  # (3,) f4
    rotation: np.ndarray  # (4,) f4, x, y, z, w

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RigidBody):
            return NotImplemented
        return (self.id, self.unknown1, self.unknown2, self.status) == (
            other.id, other.unknown1, other.unknown2, other.status
        ) and _same_floats(self.position, other.position) and _same_floats(
            self.rotation, other.rotation
        )


@dataclass
class Grounding:
    """The 2.x grounding block: M records of 128 bytes, then the K joint tags that are grounded."""

    records: np.ndarray  # GROUNDING_DTYPE, (M,)
    grounded: tuple[int, ...] = ()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Grounding):
            return NotImplemented
        return tuple(self.grounded) == tuple(other.grounded) and (
            self.records.tobytes() == np.asarray(other.records, GROUNDING_DTYPE).tobytes()
        )


def _same_floats(a: np.ndarray, b: np.ndarray) -> bool:
    return np.asarray(a, "<f4").tobytes() == np.asarray(b, "<f4").tobytes()


@dataclass(eq=False)
class Pose:
    """One performer's BVH frame: per-joint translation (cm) and rotation (degrees, wire order).

    ``translation`` rows of joints the wire does not carry (WithDisp = 0: all but Hips) are NaN.
    ``quat`` (x, y, z, w) is q_a1(angle1) * q_a2(angle2) * q_a3(angle3) for rotation order
    a1a2a3, computed from ``euler`` on first access unless given. Decoded from ``bytes``, the
    arrays are read-only views of those (immutable) bytes; from other buffers they are copies.
    """

    avatar_index: int
    avatar_name: str
    frame_index: int | None
    translation: np.ndarray  # (59, 3) f4
    euler: np.ndarray  # (59, 3) f4
    rotation_order: str = "YXZ"
    timecode: int = 0
    timecode_kind: str | None = None  # "smpte", "wall" or None (absent)
    with_disp: bool = True
    reference: np.ndarray | None = None  # (6,) f4 when WithReference
    rigid_bodies: list[RigidBody] = field(default_factory=list)
    grounding: Grounding | None = None
    version: tuple[int, int, int, int] | None = None
    skeleton: str = AXIS_STUDIO.name
    recv_mono_ns: int = 0
    recv_wall_ns: int = 0
    _quat: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_row(cls, row: np.void | np.ndarray, *, avatar_name: str = "",
                 rotation_order: str = "YXZ", skeleton: str = AXIS_STUDIO.name) -> Pose:
        """A Pose view of one POSE_DTYPE element (the hot paths keep pose arrays; this is the
        single-frame convenience). ``with_disp`` follows the translations' finiteness."""
        row = np.asarray(row).reshape(-1)[0]
        frame = int(row["frame"])
        kind = int(row["timecode_kind"])
        return cls(
            int(row["avatar"]), avatar_name, None if frame < 0 else frame,
            np.array(row["translation"]), np.array(row["euler"]), rotation_order,
            int(row["timecode"]), {TIMECODE_SMPTE: "smpte", TIMECODE_WALL: "wall"}.get(kind),
            bool(np.isfinite(row["translation"][1:]).all()), skeleton=skeleton,
            recv_mono_ns=int(row["recv_mono_ns"]), recv_wall_ns=int(row["recv_wall_ns"]),
            _quat=np.array(row["quat"]) if np.isfinite(row["quat"]).all() else None,
        )

    @property
    def quat(self) -> np.ndarray:
        if self._quat is None:
            self._quat = euler_to_quat(self.euler, self.rotation_order).astype(np.float32)
        return self._quat

    @quat.setter
    def quat(self, value: np.ndarray) -> None:
        self._quat = value

    @property
    def smpte(self) -> SmpteTime | None:
        return decode_smpte(self.timecode) if self.timecode_kind == "smpte" else None

    @property
    def wall_time(self) -> WallTime | None:
        return decode_wall_time(self.timecode) if self.timecode_kind == "wall" else None


def poses_to_array(poses: Iterable[Pose]) -> np.ndarray:
    """Poses as a POSE_DTYPE array (frame -1 where the pose has no frame index); quaternions
    not yet computed are computed in one batch."""
    poses = list(poses)
    out = np.zeros(len(poses), dtype=POSE_DTYPE)
    if not poses:
        return out
    out["avatar"] = [p.avatar_index for p in poses]
    out["frame"] = [-1 if p.frame_index is None else p.frame_index for p in poses]
    out["timecode"] = [p.timecode for p in poses]
    out["timecode_kind"] = [_TIMECODE_KINDS[p.timecode_kind] for p in poses]
    out["recv_mono_ns"] = [p.recv_mono_ns for p in poses]
    out["recv_wall_ns"] = [p.recv_wall_ns for p in poses]
    out["translation"] = np.stack([p.translation for p in poses])
    out["euler"] = np.stack([p.euler for p in poses])
    orders = {p.rotation_order for p in poses}
    if len(orders) == 1 and all(p._quat is None for p in poses):
        out["quat"] = euler_to_quat(out["euler"], orders.pop())
    else:
        out["quat"] = np.stack([p.quat for p in poses])
    return out


def infer_with_disp(poses: np.ndarray) -> bool:
    """True when every pose of the batch carries every joint's translation (WithDisp = 1);
    poses whose non-root translations are NaN go out with Hips's translation only."""
    return bool(len(poses)) and bool(np.isfinite(poses["translation"][:, 1:]).all())


__all__ = ["GROUNDING_DTYPE", "POSE_DTYPE", "RIGID_BODY_DTYPE", "TIMECODE_NONE", "TIMECODE_SMPTE",
           "TIMECODE_WALL", "Grounding", "Pose", "RigidBody", "infer_with_disp", "poses_to_array"]
