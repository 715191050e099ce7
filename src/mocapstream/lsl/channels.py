"""LSL channels of a record (pure numpy): which values, in which order, with which labels, types
and units; records -> (N, C) float32 samples and back; the stream's ``desc`` as data.

The order (docs/LSL.md): segment by segment in skeleton (wire) order, each segment's values in
the order of a capture's CSV columns (docs/RECORD.md): Lost, Sensor-Quat x y z w, Sensor-Gyro
x y z, Sensor-Acce x y z, Joint-Velo x y z, Joint-Posi x y z, Bone-Quat x y z w; then two frame
number channels. All 59 segments x 21 values + 2 = 1241 channels by default.

The sender's frame number (int64 in the record, u32 on the wire) does not fit a float32 exactly
past 2^24, and an LSL stream has one channel format, so it travels as two float32 channels:
``FrameNumberHigh`` = frame >> 16 and ``FrameNumberLow`` = frame & 0xFFFF, both exact integers;
frame = high * 65536 + low (exact for |frame| < 2^40, i.e. every u32 number and -1).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..record import FLOAT_FIELDS, FRAME_DTYPE, LOST_UNKNOWN, QUANTITIES, empty_frames
from ..skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton

#: The stream type of every mocapstream outlet (the XDF meta-data conventions' motion capture).
STREAM_TYPE = "MoCap"

#: Per-segment fields a stream may carry, in channel order: Lost first, as in the CSV.
FIELDS: tuple[str, ...] = ("lost", *FLOAT_FIELDS)

#: The two frame-number channels (see the module docstring).
FRAME_HIGH = "FrameNumberHigh"
FRAME_LOW = "FrameNumberLow"
FRAME_SPLIT = 1 << 16

_COMPONENTS = {q[0]: q[3] for q in QUANTITIES}
_QUANTITY = {q[0]: q[1] + q[2] for q in QUANTITIES}  # sensor_quat -> SensorQuat
_TYPE = {
    "sensor_quat": "Orientation",
    "bone_quat": "Orientation",
    "sensor_gyro": "AngularVelocity",
    "sensor_acce": "Acceleration",
    "joint_velo": "Velocity",
    "joint_posi": "Position",
}
_UNIT = {
    "sensor_quat": "normalized",  # a unit quaternion's component
    "bone_quat": "normalized",
    "sensor_gyro": "rad/s",
    "sensor_acce": "m/s^2",
    "joint_velo": "m/s",
    "joint_posi": "metres",
}
_BY_QUANTITY = {v: k for k, v in _QUANTITY.items()}


@dataclass(frozen=True)
class Channel:
    """One LSL channel: ``field`` of the record (``lost``, a float field, or ``frame_high`` /
    ``frame_low``), its segment index (-1 for the frame number) and component index."""

    field: str
    segment: int
    component: int
    label: str
    type: str
    unit: str
    marker: str  # the segment's name (the XDF convention's marker / rigid body)


def _component_channel(field: str, seg: int, comp: int, skeleton: Skeleton) -> Channel:
    name = skeleton.name_of(seg)
    if field == "lost":
        return Channel("lost", seg, 0, f"{name}_Lost", "Lost", "flag", name)
    c = _COMPONENTS[field][comp].upper()
    return Channel(field, seg, comp, f"{name}_{_QUANTITY[field]}_{c}", f"{_TYPE[field]}{c}",
                   _UNIT[field], name)


_FRAME_CHANNELS = (
    Channel("frame_high", -1, 0, FRAME_HIGH, "FrameNumber", "frames/65536", ""),
    Channel("frame_low", -1, 0, FRAME_LOW, "FrameNumber", "frames", ""),
)


def _width(field: str) -> int:
    return N_SEGMENTS * len(_COMPONENTS.get(field, "x"))


class Layout:
    """A list of channels and the numpy gathers that turn records into samples and back."""

    def __init__(self, channels: Sequence[Channel], skeleton: Skeleton = AXIS_STUDIO) -> None:
        self.channels = tuple(channels)
        self.skeleton = skeleton
        self.labels = tuple(c.label for c in self.channels)
        # per field: output columns and flat (segment * components + component) source indices
        gather: dict[str, tuple[list[int], list[int]]] = {}
        for col, ch in enumerate(self.channels):
            width = len(_COMPONENTS.get(ch.field, "x"))
            cols, src = gather.setdefault(ch.field, ([], []))
            cols.append(col)
            src.append(max(ch.segment, 0) * width + ch.component)
        self._gather = {f: (np.array(c, np.intp), np.array(s, np.intp))
                        for f, (c, s) in gather.items()}
        # the float fields lie back to back in a record: one gather over that block instead of
        # one per field (a push of a few frames is dominated by numpy's per-call cost)
        self._float_cols = self._float_src = None
        offsets = [FRAME_DTYPE.fields[f][1] for f in FLOAT_FIELDS]
        sizes = [FRAME_DTYPE.fields[f][0].itemsize for f in FLOAT_FIELDS]
        pairs = zip(offsets[:-1], sizes[:-1], offsets[1:], strict=True)
        if all(o + n == nxt for o, n, nxt in pairs):
            base = {f: (o - offsets[0]) // 4 for f, o in zip(FLOAT_FIELDS, offsets, strict=True)}
            cols = [c for f in FLOAT_FIELDS if f in self._gather for c in self._gather[f][0]]
            src = [base[f] + i for f in FLOAT_FIELDS if f in self._gather
                   for i in self._gather[f][1]]
            self._float_cols = np.array(cols, np.intp)
            self._float_src = np.array(src, np.intp)
            self._float_offset = offsets[0]
            self._float_width = (offsets[-1] + sizes[-1] - offsets[0]) // 4

    @classmethod
    def select(cls, fields: Iterable[str] | None = None, segments: Iterable[str] | None = None,
               skeleton: Skeleton = AXIS_STUDIO) -> Layout:
        """The outlet's layout: ``fields`` (of ``FIELDS``) and ``segments`` (names of
        ``skeleton``), each in the documented order whatever order they are given in; None is
        all of them. The two frame-number channels always come last."""
        chosen = FIELDS if fields is None else tuple(fields)
        unknown = [f for f in chosen if f not in FIELDS]
        if unknown:
            raise ValueError(f"unknown field {unknown[0]!r}; choose from {', '.join(FIELDS)}")
        if not chosen:
            raise ValueError("no field chosen")
        if segments is None:
            segs = list(range(N_SEGMENTS))
        else:
            try:
                segs = sorted({skeleton.index(s) for s in segments})
            except (KeyError, ValueError) as exc:
                raise ValueError(f"unknown segment: {exc}") from None
            if not segs:
                raise ValueError("no segment chosen")
        channels = [
            _component_channel(f, s, k, skeleton)
            for s in segs
            for f in FIELDS if f in chosen
            for k in range(len(_COMPONENTS.get(f, "x")))
        ]
        return cls([*channels, *_FRAME_CHANNELS], skeleton)

    @classmethod
    def from_labels(cls, labels: Sequence[str], skeleton: Skeleton = AXIS_STUDIO) -> tuple[
        Layout, list[int]
    ]:
        """The inlet's mapping of a stream's channel labels: (layout of the labels it knows,
        their column indices in the stream's samples). Unknown labels are left out."""
        known, cols = [], []
        for col, label in enumerate(labels):
            ch = parse_label(label, skeleton)
            if ch is not None:
                known.append(ch)
                cols.append(col)
        return cls(known, skeleton), cols

    def __len__(self) -> int:
        return len(self.channels)

    @property
    def has_frame_numbers(self) -> bool:
        return "frame_high" in self._gather and "frame_low" in self._gather

    def digest(self) -> str:
        """8 hex digits naming the layout (labels and skeleton): part of the source_id, so that
        an inlet never reconnects to a stream whose channels mean something else."""
        text = "\n".join((self.skeleton.name, *self.labels))
        return hashlib.sha1(text.encode()).hexdigest()[:8]

    # -- records -> samples --------------------------------------------------------------------
    def to_samples(self, frames: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """(N, C) float32 samples of a FRAME_DTYPE batch (values bit-equal as float32)."""
        n = len(frames)
        if out is None:
            out = np.empty((n, len(self.channels)), np.float32)
        fast = self._float_cols is not None and frames.flags.c_contiguous and n
        if fast:
            block = np.ndarray((n, self._float_width), np.float32, buffer=frames,
                               offset=self._float_offset, strides=(FRAME_DTYPE.itemsize, 4))
            out[:, self._float_cols] = block[:, self._float_src]
        for field, (cols, src) in self._gather.items():
            if fast and field in FLOAT_FIELDS:
                continue
            if field == "frame_high":
                out[:, cols[0]] = frames["frame"] >> 16
            elif field == "frame_low":
                out[:, cols[0]] = frames["frame"] & (FRAME_SPLIT - 1)
            else:
                out[:, cols] = frames[field].reshape(n, _width(field))[:, src]
        return out

    # -- samples -> records --------------------------------------------------------------------
    def to_frames(self, samples: np.ndarray, *, avatar: int = 0) -> np.ndarray:
        """FRAME_DTYPE records of (N, C) samples in this layout's columns. Values the layout lacks
        are NaN and Lost ``LOST_UNKNOWN`` (never 0); frame -1 (unnumbered) without the frame
        channels. Receive stamps are left 0 (the caller maps the LSL time stamps)."""
        samples = np.asarray(samples, np.float32).reshape(-1, len(self.channels))
        n = len(samples)
        frames = empty_frames(n)
        frames["avatar"] = avatar
        frames["frame"] = -1
        for field, (cols, src) in self._gather.items():
            if field in ("frame_high", "frame_low"):
                continue
            view = frames[field].reshape(n, _width(field))
            values = samples[:, cols]
            if field == "lost":
                ok = (values == 0) | (values == 1)  # anything else (NaN, 255, junk) is unknown
                view[:, src] = np.where(ok, values, LOST_UNKNOWN).astype(np.uint8)
            else:
                view[:, src] = values
        if self.has_frame_numbers:
            hi = samples[:, self._gather["frame_high"][0][0]]
            lo = samples[:, self._gather["frame_low"][0][0]]
            good = np.isfinite(hi) & np.isfinite(lo)
            number = np.where(good, hi, 0).astype(np.int64) * FRAME_SPLIT
            number += np.where(good, lo, 0).astype(np.int64)
            frames["frame"] = np.where(good, number, -1)
        return frames


_LABEL = re.compile(r"^(?P<seg>[A-Za-z0-9]+)_(?:(?P<q>[A-Za-z]+)_(?P<c>[XYZW])|Lost)$")


def parse_label(label: str, skeleton: Skeleton = AXIS_STUDIO) -> Channel | None:
    """The channel a label names (``RightForeArm_JointPosi_X``, ``Hips_Lost``,
    ``FrameNumberHigh``), or None."""
    for ch in _FRAME_CHANNELS:
        if label == ch.label:
            return ch
    m = _LABEL.match(label)
    if m is None or m["seg"] not in skeleton:
        return None
    seg = skeleton.index(m["seg"])
    if m["q"] is None:
        return _component_channel("lost", seg, 0, skeleton)
    field = _BY_QUANTITY.get(m["q"])
    if field is None or m["c"].lower() not in _COMPONENTS[field]:
        return None
    return _component_channel(field, seg, _COMPONENTS[field].index(m["c"].lower()), skeleton)


#: A desc element as data: (tag, text) or (tag, [elements]); the outlet builds it into XML.
Element = tuple[str, "str | list[Element]"]


def describe(layout: Layout, *, avatar: int, avatar_name: str = "", source: str = "",
             wire_format: str = "", software: str = "") -> list[Element]:
    """The stream's ``desc`` (docs/LSL.md): channels, the skeleton (segment hierarchy), the
    rotation convention, the acquisition, and mocapstream's own facts."""
    sk = layout.skeleton
    channels: list[Element] = [
        ("channel", [("label", c.label), ("marker", c.marker), ("type", c.type),
                     ("unit", c.unit)])
        for c in layout.channels
    ]
    used = sorted({c.segment for c in layout.channels if c.segment >= 0})
    segments: list[Element] = [
        ("segment", [("name", sk.name_of(i)), ("label", sk.label_of(i)),
                     ("parent", "" if sk.parent(i) < 0 else sk.name_of(sk.parent(i))),
                     ("index", str(i))])
        for i in range(len(sk))
    ]
    return [
        ("channels", channels),
        ("setup", [
            ("skeleton", [("name", sk.name), ("segments", segments)]),
            ("markers", [("marker", [("label", sk.name_of(i))]) for i in used]),
        ]),
        ("rotation", [("representation", "quaternion"), ("order", "x,y,z,w"),
                      ("convention", "Hamilton")]),
        ("acquisition", [("manufacturer", "Noitom"), ("model", "Perception Neuron"),
                         ("software", software)]),
        ("mocapstream", [
            ("avatar", str(avatar)),
            ("avatar_name", avatar_name),
            ("source", source),
            ("wire_format", wire_format),
            ("frame_number", f"{FRAME_HIGH} * 65536 + {FRAME_LOW}"),
            ("layout", layout.digest()),
        ]),
    ]


__all__ = ["FIELDS", "FRAME_DTYPE", "FRAME_HIGH", "FRAME_LOW", "STREAM_TYPE", "Channel",
           "Element", "Layout", "describe", "parse_label"]
