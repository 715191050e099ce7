"""The frame record: one numpy structured element per performer per frame.

Field names are MocapApi's quantities (docs/RECORD.md) in snake case; each per-segment field has
the 59 segments as its first axis, so ``frames["bone_quat"]`` of a batch is an (N, 59, 4) view,
not a copy.
Quaternions are (x, y, z, w), as in a capture's CSV columns and on Axis Studio's wire.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence

import numpy as np

from .skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton

#: Lost value for a frame whose wire format does not carry the flag (never 0: unknown is not
#: "measured"). 0 and 1 are MocapApi's values (docs/RECORD.md).
LOST_UNKNOWN = 255

#: Per-segment quantities in the CSV's column order (docs/RECORD.md):
#: (field, CSV group, CSV quantity, components).
QUANTITIES: tuple[tuple[str, str, str, str], ...] = (
    ("sensor_quat", "Sensor", "Quat", "xyzw"),
    ("sensor_gyro", "Sensor", "Gyro", "xyz"),
    ("sensor_acce", "Sensor", "Acce", "xyz"),
    ("joint_velo", "Joint", "Velo", "xyz"),
    ("joint_posi", "Joint", "Posi", "xyz"),
    ("bone_quat", "Bone", "Quat", "xyzw"),
)

#: Names of the float32 per-segment fields, in wire and CSV order.
FLOAT_FIELDS: tuple[str, ...] = tuple(q[0] for q in QUANTITIES)

#: float32 values per segment besides Lost (4 + 3 + 3 + 3 + 3 + 4).
FLOATS_PER_SEGMENT = sum(len(q[3]) for q in QUANTITIES)

FRAME_DTYPE = np.dtype(
    [
        ("frame", np.int64),  # sender's frame number (CSV Frame-No, wire FrameIndex)
        ("recv_mono_ns", np.int64),  # time.monotonic_ns() when the packet was read; 0 = unknown
        ("recv_wall_ns", np.int64),  # time.time_ns() when the packet was read; 0 = unknown
        ("avatar", np.uint32),  # performer (AvatarIndex on the wire)
        ("lost", np.uint8, (N_SEGMENTS,)),  # 1 = sensor packet lost, values derived
        *((name, np.float32, (N_SEGMENTS, len(comps))) for name, _, _, comps in QUANTITIES),
    ],
    align=True,
)


def empty_frames(n: int, *, fill_nan: bool = True) -> np.ndarray:
    """A batch of ``n`` frames; floats NaN (absent, not zero) and Lost unknown unless told."""
    out = np.zeros(n, dtype=FRAME_DTYPE)
    if fill_nan:
        for name in FLOAT_FIELDS:
            out[name] = np.nan
        out["lost"] = LOST_UNKNOWN
    return out


def as_frames(frames: np.ndarray | np.void) -> np.ndarray:
    """One element or a batch of ``FRAME_DTYPE`` as a 1-d array (no copy when already one)."""
    arr = np.asarray(frames)
    if arr.dtype != FRAME_DTYPE:
        raise TypeError(f"expected an array of FRAME_DTYPE, got dtype {arr.dtype}")
    return arr.reshape(-1) if arr.ndim != 1 else arr


def check_out(out: np.ndarray, count: int) -> None:
    """A decoder's ``out`` argument: a 1-d FRAME_DTYPE array with room for ``count`` frames."""
    if out.dtype != FRAME_DTYPE or out.ndim != 1:
        raise TypeError("out must be a 1-d FRAME_DTYPE array")
    if len(out) < count:
        raise ValueError(f"out holds {len(out)} frames, the data holds {count}")


def by_avatar(frames: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """``(avatar, its records)`` for each avatar of a batch, in order of first appearance
    (what a per-avatar sink writes: each file gets its frames in the batch's order). A batch
    of one avatar is handed on whole, without a copy."""
    if not len(frames):
        return
    avatars = frames["avatar"]
    first = int(avatars[0])
    if not np.any(avatars != first):
        yield first, frames
        return
    uniq, first_at = np.unique(avatars, return_index=True)
    for a in uniq[np.argsort(first_at)].tolist():
        yield a, frames[avatars == a]


def concat(batches: Iterable[np.ndarray]) -> np.ndarray:
    parts = [as_frames(b) for b in batches]
    return np.concatenate(parts) if parts else np.empty(0, dtype=FRAME_DTYPE)


def segment(frames: np.ndarray, name: str, skeleton: Skeleton = AXIS_STUDIO) -> dict:
    """All of one segment's quantities, by identifier: ``segment(f, "RightForeArm")["joint_posi"]``.

    Values are views into ``frames``; the last axes are the quantity's components.
    """
    i = skeleton.index(name)
    out = {"lost": frames["lost"][..., i]}
    for field in FLOAT_FIELDS:
        out[field] = frames[field][..., i, :]
    return out


def lost_rate(frames: np.ndarray) -> np.ndarray:
    """Fraction of frames with Lost = 1, per segment; NaN where no frame says (unknown Lost)."""
    lost = as_frames(frames)["lost"]
    known = lost != LOST_UNKNOWN
    n = known.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (lost == 1).sum(axis=0) / np.maximum(n, 1), np.nan)


class LostTally:
    """Lost flags counted over a capture's batches, per segment, for ``info``: a percentage of
    the frames whose Lost is known (unknown is never counted as 0) and the frames with any
    unknown flag."""

    def __init__(self, segments: int = N_SEGMENTS) -> None:
        self.lost = np.zeros(segments, dtype=np.int64)
        self.known = np.zeros(segments, dtype=np.int64)
        self.unknown_frames = 0

    def add(self, lost: np.ndarray) -> None:
        """``lost``: a batch's ``frames["lost"]`` (frames x segments)."""
        known = lost != LOST_UNKNOWN
        self.lost += (lost == 1).sum(axis=0)
        self.known += known.sum(axis=0)
        self.unknown_frames += int((~known).any(axis=1).sum())

    def summary(self, names: Sequence[str]) -> dict:
        """``lost_percent`` ({segment: percent, or None when never known}),
        ``lost_percent_all`` (over every known segment-frame, or None) and
        ``lost_unknown_frames``."""
        with np.errstate(invalid="ignore", divide="ignore"):
            pct = np.where(self.known > 0, 100.0 * self.lost / np.maximum(self.known, 1), np.nan)
        total_known = int(self.known.sum())
        return {
            "lost_percent": {
                n: None if np.isnan(p) else round(float(p), 4)
                for n, p in zip(names, pct, strict=True)
            },
            "lost_percent_all": (
                round(100.0 * int(self.lost.sum()) / total_known, 4) if total_known else None
            ),
            "lost_unknown_frames": self.unknown_frames,
        }


__all__ = [
    "FLOATS_PER_SEGMENT",
    "FLOAT_FIELDS",
    "FRAME_DTYPE",
    "LOST_UNKNOWN",
    "QUANTITIES",
    "LostTally",
    "as_frames",
    "by_avatar",
    "check_out",
    "concat",
    "empty_frames",
    "lost_rate",
    "segment",
]
