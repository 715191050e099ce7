"""Records (or BVH poses) to wire bytes, through the codec registry's encoders, so every packet
is byte-exact to the codecs' specification.

What goes out is the format's ``Codec`` (``codecs.FORMATS``): Calc formats encode FRAME_DTYPE
records (Calc with each record's held fields: ``calc.held_field_masks``); BVH formats encode
``POSE_DTYPE`` batches: from records through ``codecs.bvh_convert.frames_to_pose_array``
(Noitom's parents), from a BVH file as the file's own values (``BvhMotion.pose_arrays``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..codecs import FORMATS
from ..codecs.bvh import POSE_DTYPE, infer_with_disp, poses_to_array
from ..codecs.calc import encode_batch, held_field_masks
from ..skeleton import Skeleton
from .sources import CaptureError

#: The formats that carry poses (BVH), from the codec registry.
BVH_FORMATS = tuple(c.name for c in FORMATS.values() if c.poses)


def check_format(name: str) -> str:
    if name not in FORMATS:
        raise ValueError(f"unknown format {name!r}; known: {', '.join(FORMATS)}")
    return name


class Packetizer:
    """Encodes batches for one wire format. ``avatar`` and frame numbers are set by the caller."""

    def __init__(self, format: str = "calc", *, skeleton: Skeleton | str | None = None,
                 avatar_name: str = "", rotation_order: str = "YXZ") -> None:
        self.format = check_format(format)
        self.codec = FORMATS[format]
        self.skeleton = self.codec.skeleton(skeleton)  # None: the format's own
        self.rotation_order = rotation_order  # of BVH from records
        self.avatar_name = avatar_name

    def records(self, frames: np.ndarray) -> list[bytes]:
        """One packet per record (FRAME_DTYPE batch)."""
        if not self.codec.poses:
            return self.codec.encode_batch(frames, avatar_name=self.avatar_name)
        from ..codecs.bvh_convert import frames_to_pose_array

        # records of a BVH stream without per-joint translation hold no position but the
        # root's: they go out as such a stream again (translation for the root only)
        with_disp = bool(np.isfinite(frames["joint_posi"][:, 1:]).all())
        poses = frames_to_pose_array(frames, skeleton=self.skeleton,
                                     rotation_order=self.rotation_order, with_disp=with_disp,
                                     with_quat=False)
        return self.poses(poses)

    def poses(self, poses: np.ndarray | Sequence[Any]) -> list[bytes]:
        """One packet per pose: a POSE_DTYPE batch (WithDisp when every pose carries every
        joint's translation, ``bvh.infer_with_disp``), or a sequence of BVH ``Pose`` objects
        (each with its own ``with_disp`` and name; the older form)."""
        if not self.codec.poses:
            raise CaptureError(
                f"a BVH motion file holds joint rotations only: it replays as "
                f"{', '.join(BVH_FORMATS)}, not {self.format}"
            )
        if isinstance(poses, np.ndarray) and poses.dtype == POSE_DTYPE:
            return self.codec.encode_batch(poses, avatar_name=self.avatar_name)
        return self._pose_objects(list(poses))

    def _pose_objects(self, poses: list) -> list[bytes]:
        """Pose objects, grouped by what the array form does not hold (name, WithDisp)."""
        out: list[bytes] = []
        i = 0
        while i < len(poses):
            key = (poses[i].avatar_name, poses[i].with_disp)
            j = i + 1
            while j < len(poses) and (poses[j].avatar_name, poses[j].with_disp) == key:
                j += 1
            out += self.codec.encode_batch(poses_to_array(poses[i:j]), avatar_name=key[0],
                                           with_disp=key[1])
            i = j
        return out

    def corrupt(self, packet: bytes) -> bytes:
        """The packet with its start damaged so that any decoder rejects it (see faults)."""
        b = bytearray(packet)
        if self.codec.text:
            b[0:1] = b"#"
        else:
            b[0:2] = b"\x00\x00"
        return bytes(b)


def calc_masks(frames: np.ndarray) -> np.ndarray:
    """Calc field mask per record: every field the record holds (``calc.held_field_masks``)."""
    return held_field_masks(frames)


def encode_calc_batch(frames: np.ndarray, masks: np.ndarray, avatar_name: str = ""
                      ) -> list[bytes]:
    """PNS Calc packets for a batch, one field mask per record (see ``calc_masks``), through the
    codec's batch encoder (one gather per mask: the server's highest send rate depends on it)."""
    return encode_batch(frames, field_masks=masks, avatar_name=avatar_name)


def renumber_poses(poses: np.ndarray | Sequence[Any], avatar: int, frames: Sequence[int]
                   ) -> Any:
    """``poses`` with the stream's avatar index and frame numbers: a renumbered copy of a
    POSE_DTYPE batch, or copies of ``Pose`` objects (the older form)."""
    if isinstance(poses, np.ndarray):
        out = poses.copy()
        out["avatar"] = avatar
        out["frame"] = np.asarray(frames, dtype=np.int64)
        return out
    return [dataclasses.replace(p, avatar_index=avatar, frame_index=int(f))
            for p, f in zip(poses, frames, strict=True)]


__all__ = ["BVH_FORMATS", "Packetizer", "calc_masks", "check_format", "encode_calc_batch",
           "infer_with_disp", "renumber_poses"]
