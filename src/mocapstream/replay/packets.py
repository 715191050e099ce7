"""Records (or BVH poses) to wire bytes, through the codecs' own encoders, so every packet is
byte-exact to the codecs' specification.

- ``calc``: Axis Studio's Calc frame, PNS device, all fields (Lost included).
- ``calc-legacy``: Axis Neuron's older Calc frame (no Lost on that wire).
- ``bvh`` / ``bvh-legacy``: BVH binary, Axis Studio's 1.1 header or Axis Neuron's old one; from
  records through ``codecs.bvh_convert.frames_to_poses`` (Noitom's parents), from a BVH file as
  the file's own values.
- ``bvh-string``: Axis Neuron's text frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..codecs import FORMATS
from ..record import FLOAT_FIELDS, LOST_UNKNOWN
from ..skeleton import AXIS_STUDIO, Skeleton
from .sources import CaptureError

BVH_FORMATS = ("bvh", "bvh-legacy", "bvh-string")


def check_format(name: str) -> str:
    if name not in FORMATS:
        raise ValueError(f"unknown format {name!r}; known: {', '.join(FORMATS)}")
    return name


class Packetizer:
    """Encodes batches for one wire format. ``avatar`` and frame numbers are set by the caller."""

    def __init__(self, format: str = "calc", *, skeleton: Skeleton = AXIS_STUDIO,
                 avatar_name: str = "", rotation_order: str = "YXZ") -> None:
        self.format = check_format(format)
        self.skeleton = skeleton
        self.rotation_order = rotation_order  # of BVH from records
        self.avatar_name = avatar_name
        if format == "calc":
            from ..codecs import calc as mod
        elif format == "calc-legacy":
            from ..codecs import calc_legacy as mod
        elif format == "bvh-string":
            from ..codecs import bvh_string as mod
        else:
            from ..codecs import bvh as mod
        self._mod = mod

    def records(self, frames: np.ndarray) -> list[bytes]:
        """One packet per record (FRAME_DTYPE batch)."""
        if self.format == "calc":
            return encode_calc_batch(frames, calc_masks(frames), self.avatar_name)
        if self.format == "calc-legacy":
            enc = self._mod.encode
            name = self.avatar_name
            return [enc(frames[i], avatar_name=name) for i in range(len(frames))]
        from ..codecs.bvh_convert import frames_to_poses

        # records of a BVH stream without per-joint translation hold no position but the
        # root's: they go out as such a stream again (translation for the root only)
        with_disp = bool(np.isfinite(frames["joint_posi"][:, 1:]).all())
        poses = frames_to_poses(frames, skeleton=self.skeleton,
                                rotation_order=self.rotation_order, with_disp=with_disp)
        if self.avatar_name:
            for p in poses:
                p.avatar_name = self.avatar_name
        return self.poses(poses)

    def poses(self, poses: Sequence) -> list[bytes]:
        """One packet per BVH ``Pose``."""
        if self.format not in BVH_FORMATS:
            raise CaptureError(
                f"a BVH motion file holds joint rotations only: it replays as "
                f"{', '.join(BVH_FORMATS)}, not {self.format}"
            )
        if self.format == "bvh-string":
            return [self._mod.encode(p, with_disp=p.with_disp) for p in poses]
        header = self.format
        enc = self._mod.encode
        return [enc(p, header=header, with_disp=p.with_disp) for p in poses]

    def corrupt(self, packet: bytes) -> bytes:
        """The packet with its start damaged so that any decoder rejects it (see faults)."""
        b = bytearray(packet)
        if self.format == "bvh-string":
            b[0:1] = b"#"
        else:
            b[0:2] = b"\x00\x00"
        return bytes(b)


def calc_masks(frames: np.ndarray) -> np.ndarray:
    """Calc field mask per record: every field the record holds, as Axis Studio sends them.

    A field that is not finite in every segment (NaN: absent in the capture) is left out
    rather than sent as NaN, and the Lost word only goes out when every segment's Lost is
    known (0 or 1), since the wire has no "unknown". The unread tail word (bit 7) always goes.
    """
    mask = np.full(len(frames), 0x80, dtype=np.int64)
    mask |= (frames["lost"] != LOST_UNKNOWN).all(axis=1).astype(np.int64)
    for bit, name in enumerate(FLOAT_FIELDS, start=1):
        mask |= np.isfinite(frames[name]).all(axis=(1, 2)).astype(np.int64) << bit
    return mask


def encode_calc_batch(frames: np.ndarray, masks: np.ndarray, avatar_name: str = ""
                      ) -> list[bytes]:
    """PNS Calc packets for a batch, one field mask per record (see ``calc_masks``), through the
    codec's batch encoder (one gather per mask: the server's highest send rate depends on it)."""
    from ..codecs import calc

    return calc.encode_batch(frames, field_masks=masks, avatar_name=avatar_name)


def renumber_poses(poses: Sequence, avatar: int, frames: Sequence[int]) -> list:
    """Copies of ``poses`` with the stream's avatar index and frame numbers."""
    return [dataclasses.replace(p, avatar_index=avatar, frame_index=int(f))
            for p, f in zip(poses, frames, strict=True)]


__all__ = ["BVH_FORMATS", "Packetizer", "calc_masks", "check_format", "encode_calc_batch",
           "renumber_poses"]
