"""Foxglove's view of a performer: per frame one ``foxglove.FrameTransforms`` (the joint tree)
and one ``foxglove.SceneUpdate`` (a stick figure whose Lost segments have another colour),
protobuf-encoded a batch at a time (``scene.wire``). Pure: records or poses in, bytes out; the
SDK supplies only the schemas (``scene.schemas``) and the live server. docs/FOXGLOVE.md has the
topics, frame ids, axes and colours.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..codecs.pose import POSE_DTYPE
from ..record import FRAME_DTYPE
from ..skeleton import AXIS_STUDIO, Skeleton
from ..skeleton import get as get_skeleton
from . import kinematics, wire
from .palette import COLOR_LOST, COLOR_MEASURED, COLOR_UNKNOWN, lost_colors
from .wire import Doubles, Stamp, const_doubles, string, submessage

#: Foxglove's convention for the display frame: Z up, metres.
WORLD_FRAME = "world"
#: Axis Studio's world: Y up, metres; a child of WORLD_FRAME, turned +90 degrees about X.
NOITOM_FRAME = "noitom_world"
TF_SCHEMA = "foxglove.FrameTransforms"
SCENE_SCHEMA = "foxglove.SceneUpdate"
MESSAGE_ENCODING = "protobuf"

#: Sphere diameter of a joint and line thickness of a bone, metres.
JOINT_DIAMETER = 0.04
BONE_THICKNESS = 0.01

#: WORLD_FRAME -> NOITOM_FRAME: +90 degrees about X takes Noitom's +Y (up) to Foxglove's +Z.
_Y_UP_TO_Z_UP = (np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5))
_LINE_LIST = 2  # foxglove.LinePrimitive.Type


def tf_topic(avatar: int) -> str:
    return f"/avatar/{int(avatar)}/tf"


def skeleton_topic(avatar: int) -> str:
    return f"/avatar/{int(avatar)}/skeleton"


def frame_id(avatar: int, segment: str) -> str:
    return f"avatar/{int(avatar)}/{segment}"


def entity_id(avatar: int) -> str:
    return f"avatar/{int(avatar)}/skeleton"


def log_times_ns(batch: np.ndarray, rate_hz: float | None, *, origin_frame: int = 0) -> np.ndarray:
    """Each frame's timestamp: its receive wall time where known (nonzero), else its frame
    number's time at ``rate_hz`` after ``origin_frame`` (a capture without receive times starts
    at 1970-01-01 in a viewer's timeline, which it shows as seconds from the start)."""
    wall = np.asarray(batch["recv_wall_ns"], dtype=np.int64)
    unknown = wall <= 0
    if not unknown.any():
        return wall.copy()
    frames = np.asarray(batch["frame"], dtype=np.int64)
    if rate_hz is None or not rate_hz > 0:
        raise ValueError("frames without receive times need a rate to be placed in time")
    if (frames[unknown] < 0).any():
        raise ValueError("a frame with neither a receive time nor a frame number")
    offset = frames - int(origin_frame)
    if (offset[unknown] < 0).any():
        raise ValueError(f"a frame number before the origin frame {origin_frame}")
    derived = np.round(offset * (1e9 / float(rate_hz))).astype(np.int64)
    return np.where(unknown, derived, wall)


@dataclass(frozen=True)
class SceneMessages:
    """One FrameTransforms (``tf``) and one SceneUpdate (``skeleton``) per frame of a batch."""

    avatar: np.ndarray
    log_time_ns: np.ndarray
    tf: list[bytes]
    skeleton: list[bytes]

    def __len__(self) -> int:
        return len(self.tf)

    def items(self) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, schema name, log time ns, data) in frame order, each frame's tf first."""
        for i in range(len(self.tf)):
            a, t = int(self.avatar[i]), int(self.log_time_ns[i])
            yield tf_topic(a), TF_SCHEMA, t, self.tf[i]
            yield skeleton_topic(a), SCENE_SCHEMA, t, self.skeleton[i]


class SceneEncoder:
    """Encodes batches of one skeleton; templates are compiled per avatar and timestamp length
    on first use and kept (a few per stream)."""

    def __init__(self, skeleton: Skeleton | str = AXIS_STUDIO) -> None:
        self.skeleton = get_skeleton(skeleton)
        self._parents = self.skeleton.parent_array(bvh=True)
        self._bones = np.flatnonzero(self._parents >= 0)  # child joints of the lines
        self._templates: dict[tuple[str, int, int], wire.Template] = {}

    def encode_frames(self, frames: np.ndarray, times_ns: np.ndarray) -> SceneMessages:
        """Records (FRAME_DTYPE, any avatars): transforms from bone_quat and joint_posi."""
        frames = np.asarray(frames)
        if frames.dtype != FRAME_DTYPE:
            raise TypeError(f"expected FRAME_DTYPE records, got {frames.dtype}")
        frames = frames.reshape(-1)
        return self._encode(kinematics.from_frames(frames, self.skeleton), frames["avatar"],
                            times_ns)

    def encode_poses(self, poses: np.ndarray, times_ns: np.ndarray) -> SceneMessages:
        """BVH poses (POSE_DTYPE with their quaternions, as the receiver and readers give them)."""
        poses = np.asarray(poses)
        if poses.dtype != POSE_DTYPE:
            raise TypeError(f"expected POSE_DTYPE poses, got {poses.dtype}")
        poses = poses.reshape(-1)
        return self._encode(kinematics.from_poses(poses, self.skeleton), poses["avatar"],
                            times_ns)

    def _encode(self, body: kinematics.Body, avatars: np.ndarray,
                times_ns: np.ndarray) -> SceneMessages:
        n = len(avatars)
        times = np.asarray(times_ns, dtype=np.int64).reshape(-1)
        if len(times) != n:
            raise ValueError(f"{n} frames but {len(times)} timestamps")
        tf: list[bytes] = [b""] * n
        scene: list[bytes] = [b""] * n
        if n == 0:
            return SceneMessages(np.asarray(avatars, np.uint32), times, tf, scene)
        tf_values = np.concatenate(
            (body.translation, body.rotation), axis=-1).reshape(n, -1)
        colors = lost_colors(body.lost)  # (N, 59, 4)
        parents = self._parents[self._bones]
        line_points = np.stack((body.position[:, parents], body.position[:, self._bones]), axis=2)
        line_colors = np.repeat(colors[:, parents], 2, axis=1)
        scene_values = np.concatenate((
            np.concatenate((body.position, colors), axis=-1).reshape(n, -1),
            line_points.reshape(n, -1),
            line_colors.reshape(n, -1),
        ), axis=1)
        for idx, stamps in wire.stamp_bodies(times):
            size = stamps.shape[1]
            for avatar in np.unique(avatars[idx]):
                mine = avatars[idx] == avatar
                rows, sub = idx[mine], stamps[mine]
                for kind, values, out in (("tf", tf_values, tf), ("scene", scene_values, scene)):
                    filled = self._template(kind, int(avatar), size).fill(values[rows], sub)
                    for row, message in zip(rows, filled, strict=True):
                        out[row] = message.tobytes()
        return SceneMessages(np.asarray(avatars, np.uint32), times, tf, scene)

    def _template(self, kind: str, avatar: int, stamp_size: int) -> wire.Template:
        key = (kind, avatar, stamp_size)
        t = self._templates.get(key)
        if t is None:
            build = self._tf_parts if kind == "tf" else self._scene_parts
            parts, n_values = build(avatar, stamp_size)
            t = self._templates[key] = wire.compile_parts(parts, n_values)
        return t

    def _tf_parts(self, avatar: int, stamp_size: int) -> tuple[list, int]:
        names = self.skeleton.names

        def transform(parent: str, child: str, translation: list, rotation: list) -> list:
            return submessage(1, [
                *submessage(1, [Stamp(stamp_size)]),
                string(2, parent),
                string(3, child),
                *submessage(4, translation),
                *submessage(5, rotation),
            ])

        parts = transform(WORLD_FRAME, NOITOM_FRAME, [const_doubles((0.0, 0.0, 0.0))],
                          [const_doubles(_Y_UP_TO_Z_UP)])
        for k, name in enumerate(names):
            par = self._parents[k]
            parent = NOITOM_FRAME if par < 0 else frame_id(avatar, names[par])
            parts += transform(parent, frame_id(avatar, name),
                               [Doubles(1, 3, 7 * k)], [Doubles(1, 4, 7 * k + 3)])
        return parts, 7 * len(names)

    def _scene_parts(self, avatar: int, stamp_size: int) -> tuple[list, int]:
        n_joints = len(self.skeleton.names)
        n_points = 2 * len(self._bones)
        entity: list = [
            *submessage(1, [Stamp(stamp_size)]),
            string(2, NOITOM_FRAME),
            string(3, entity_id(avatar)),
        ]
        size = submessage(2, [const_doubles((JOINT_DIAMETER,) * 3)])
        for k in range(n_joints):
            pose = submessage(1, [
                *submessage(1, [Doubles(1, 3, 7 * k)]),
                *submessage(2, [const_doubles((0.0, 0.0, 0.0, 1.0))]),
            ])
            color = submessage(3, [Doubles(1, 4, 7 * k + 3)])
            entity += submessage(9, [*pose, *size, *color])
        first_point = 7 * n_joints
        first_color = first_point + 3 * n_points
        line: list = [
            wire.tag(1, wire.WIRE_VARINT) + wire.varint(_LINE_LIST),
            *submessage(2, [
                *submessage(1, [const_doubles((0.0, 0.0, 0.0))]),
                *submessage(2, [const_doubles((0.0, 0.0, 0.0, 1.0))]),
            ]),
            wire.tag(3, wire.WIRE_FIXED64) + np.float64(BONE_THICKNESS).tobytes(),
        ]
        for j in range(n_points):
            line += submessage(5, [Doubles(1, 3, first_point + 3 * j)])
        for j in range(n_points):
            line += submessage(7, [Doubles(1, 4, first_color + 4 * j)])
        entity += submessage(11, line)
        return submessage(2, entity), first_color + 4 * n_points


__all__ = [
    "BONE_THICKNESS",
    "COLOR_LOST",
    "COLOR_MEASURED",
    "COLOR_UNKNOWN",
    "JOINT_DIAMETER",
    "MESSAGE_ENCODING",
    "NOITOM_FRAME",
    "SCENE_SCHEMA",
    "TF_SCHEMA",
    "WORLD_FRAME",
    "SceneEncoder",
    "SceneMessages",
    "entity_id",
    "frame_id",
    "log_times_ns",
    "skeleton_topic",
    "tf_topic",
]
