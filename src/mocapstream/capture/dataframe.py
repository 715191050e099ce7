"""Records as a pandas DataFrame and back (the ``dataframe`` extra): captures for analysis.

Layout (docs/DATAFRAME.md), one row per record:

- **index**: a MultiIndex of ``avatar`` (uint32) and ``frame`` (int64), so one frame of several
  performers is several rows (``df.xs(1, level="avatar")`` is performer 1's take);
- **columns**: a MultiIndex of ``segment``, ``field`` and ``component`` named like the CSV's
  columns: ``("RightForeArm", "Joint-Posi", "x")`` is ``RightForeArm-Joint-Posi-x``; each
  segment's Lost is ``(<segment>, "Sensor-Lost", "")``, a nullable ``UInt8`` (unknown Lost is
  NA, never 0); the floats stay float32 (NaN is absent, as in the record);
- the receive times, first: ``("Receive", "Mono", "ns")`` and ``("Receive", "Wall", "ns")``,
  nullable ``Int64`` nanoseconds (``time.monotonic_ns`` / ``time.time_ns`` when the packet was
  read; NA where unknown, the record's 0).

``from_dataframe`` is its inverse, bit for bit (NaN payloads and -0.0 included). Both are column
operations on the whole batch: no Python loop runs per row.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import require_extra
from ..record import FLOATS_PER_SEGMENT, FRAME_DTYPE, LOST_UNKNOWN, QUANTITIES
from ..record import as_frames as _as_frames
from ..skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton

#: Column labels of the receive times (level ``segment``, ``field``, ``component``).
RECV_MONO = ("Receive", "Mono", "ns")
RECV_WALL = ("Receive", "Wall", "ns")
#: The ``field`` label of a segment's Lost (component "").
LOST_FIELD = "Sensor-Lost"
INDEX_NAMES = ("avatar", "frame")
COLUMN_NAMES = ("segment", "field", "component")


def _pandas(feature: str) -> Any:
    return require_extra("pandas", "dataframe", feature)


def float_labels(skeleton: Skeleton = AXIS_STUDIO) -> list[tuple[str, str, str]]:
    """The float columns' labels in record order: segment-major, then each quantity's
    components (the order of ``frames`` concatenated along its last axis)."""
    return [(seg, f"{group}-{quantity}", c)
            for seg in skeleton.names
            for _, group, quantity, comps in QUANTITIES for c in comps]


def column_labels(skeleton: Skeleton = AXIS_STUDIO) -> list[tuple[str, str, str]]:
    """Every column label in the frame's order: the receive times, then each segment's Lost
    and floats in the CSV's order."""
    floats = float_labels(skeleton)
    out = [RECV_MONO, RECV_WALL]
    for i, seg in enumerate(skeleton.names):
        out.append((seg, LOST_FIELD, ""))
        out.extend(floats[i * FLOATS_PER_SEGMENT:(i + 1) * FLOATS_PER_SEGMENT])
    return out


def float_block(frames: np.ndarray) -> np.ndarray:
    """(N, 59 * 20) float32: each record's floats in ``float_labels`` order."""
    n = len(frames)
    parts = [frames[f].reshape(n, N_SEGMENTS, len(comps)) for f, _, _, comps in QUANTITIES]
    return np.concatenate(parts, axis=2).reshape(n, N_SEGMENTS * FLOATS_PER_SEGMENT)


def put_float_block(out: np.ndarray, block: np.ndarray) -> None:
    """The inverse of ``float_block``: (N, 1180) float32 into ``out``'s float fields."""
    per_seg = block.reshape(len(out), N_SEGMENTS, FLOATS_PER_SEGMENT)
    start = 0
    for name, _, _, comps in QUANTITIES:
        out[name] = per_seg[:, :, start:start + len(comps)]
        start += len(comps)


def to_dataframe(frames: np.ndarray, *, skeleton: Skeleton = AXIS_STUDIO) -> Any:
    """FRAME_DTYPE records as a ``pandas.DataFrame`` (the layout in this module's docstring).

    ``skeleton`` names the segments (Axis Studio's by default; ``skeleton.LEGACY`` for a
    legacy capture). Needs the ``dataframe`` extra (``MissingExtra`` otherwise).
    """
    pd = _pandas("mocapstream.to_dataframe")
    frames = _as_frames(frames)
    index = pd.MultiIndex.from_arrays(
        [pd.Index(frames["avatar"], dtype=np.uint32), pd.Index(frames["frame"], dtype=np.int64)],
        names=list(INDEX_NAMES))
    floats = float_block(frames)
    columns: dict[tuple[str, str, str], Any] = {}
    for label, field in ((RECV_MONO, "recv_mono_ns"), (RECV_WALL, "recv_wall_ns")):
        values = np.ascontiguousarray(frames[field])
        columns[label] = pd.arrays.IntegerArray(values, values == 0)
    lost = frames["lost"]
    labels = float_labels(skeleton)
    for i, seg in enumerate(skeleton.names):
        values = np.ascontiguousarray(lost[:, i])
        columns[(seg, LOST_FIELD, "")] = pd.arrays.IntegerArray(values, values == LOST_UNKNOWN)
        for j in range(i * FLOATS_PER_SEGMENT, (i + 1) * FLOATS_PER_SEGMENT):
            columns[labels[j]] = floats[:, j]
    df = pd.DataFrame(columns, index=index, copy=False)
    df.columns = pd.MultiIndex.from_tuples(list(columns), names=list(COLUMN_NAMES))
    return df


def from_dataframe(df: Any, *, skeleton: Skeleton | None = None) -> np.ndarray:
    """A DataFrame of ``to_dataframe``'s layout back to FRAME_DTYPE records, bit for bit.

    Columns may come in any order; a missing one is absent in every record (floats NaN, Lost
    unknown, receive time unknown), a column the layout does not have raises ``ValueError``.
    Without an ``avatar`` index level the records are avatar 0; without a ``frame`` level the
    frame numbers are the row positions. ``skeleton``: the segment names (default: Axis
    Studio's, else the legacy order when the columns name Spine3 and not Neck1).
    """
    pd = _pandas("mocapstream.from_dataframe")
    if not isinstance(df.columns, pd.MultiIndex) or df.columns.nlevels != 3:
        raise ValueError("expected the columns of to_dataframe: a MultiIndex of segment, field "
                         "and component")
    if skeleton is None:
        from .csv_columns import detect_skeleton

        skeleton = detect_skeleton([str(s) for s in df.columns.get_level_values(0).unique()])
    known = set(column_labels(skeleton))
    where = {label: j for j, label in enumerate(df.columns.to_list())}
    unknown = [label for label in where if label not in known]
    if unknown:
        raise ValueError(f"columns not in the {skeleton.name} layout: "
                         + ", ".join(map(str, unknown[:5])) + (" ..." if len(unknown) > 5 else ""))
    n = len(df)
    out = np.zeros(n, dtype=FRAME_DTYPE)
    names = list(df.index.names)
    out["avatar"] = (df.index.get_level_values("avatar").to_numpy(dtype=np.uint32)
                     if "avatar" in names else 0)
    out["frame"] = (df.index.get_level_values("frame").to_numpy(dtype=np.int64)
                    if "frame" in names else np.arange(n))

    def column(label: tuple[str, str, str], dtype: Any, na: Any) -> np.ndarray | None:
        j = where.get(label)
        return None if j is None else df.iloc[:, j].to_numpy(dtype=dtype, na_value=na)

    for label, field in ((RECV_MONO, "recv_mono_ns"), (RECV_WALL, "recv_wall_ns")):
        values = column(label, np.int64, 0)
        if values is not None:
            out[field] = values
    lost = np.full((n, N_SEGMENTS), LOST_UNKNOWN, dtype=np.uint8)
    for i, seg in enumerate(skeleton.names):
        values = column((seg, LOST_FIELD, ""), np.uint8, LOST_UNKNOWN)
        if values is not None:
            lost[:, i] = values
    out["lost"] = lost
    labels = float_labels(skeleton)
    present = [where.get(label, -1) for label in labels]
    have = [j for j in present if j >= 0]
    block = np.full((n, len(labels)), np.nan, dtype=np.float32)
    if have:
        got = df.iloc[:, have].to_numpy(dtype=np.float32)
        if len(have) == len(labels):
            block = got
        else:
            block[:, [k for k, j in enumerate(present) if j >= 0]] = got
    put_float_block(out, block)
    return out


__all__ = ["COLUMN_NAMES", "INDEX_NAMES", "LOST_FIELD", "RECV_MONO", "RECV_WALL",
           "column_labels", "float_block", "float_labels", "from_dataframe",
           "put_float_block", "to_dataframe"]
