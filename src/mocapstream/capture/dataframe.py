"""Records as a pandas DataFrame and back (the ``dataframe`` extra): captures for analysis.

Layout (docs/DATAFRAME.md), one row per record:

- **index**: a MultiIndex of ``avatar`` (uint32), ``frame`` (int64) and ``time``, the receive
  wall clock (``time.time_ns`` when the packet was read) as ``datetime64[ns, UTC]``, NaT where
  unknown (the record's 0); one frame of several performers is several rows
  (``df.xs(1, level="avatar")`` is performer 1's take);
- **columns**: a MultiIndex of ``segment``, ``field`` and ``component`` named like the CSV's
  columns: ``("RightForeArm", "Joint-Posi", "x")`` is ``RightForeArm-Joint-Posi-x``; each
  segment's Lost is ``(<segment>, "Sensor-Lost", "")``, a nullable ``UInt8`` (unknown Lost is
  NA, never 0); the floats stay float32 (NaN is absent, as in the record);
- the monotonic receive time, first: ``("Receive", "Mono", "ns")``, nullable ``Int64``
  nanoseconds (``time.monotonic_ns``; NA where unknown, the record's 0).

``from_dataframe`` is its inverse, bit for bit (NaN payloads and -0.0 included). Both are column
operations on the whole batch: no Python loop runs per row.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from ..errors import require_extra
from ..record import FLOATS_PER_SEGMENT, FRAME_DTYPE, LOST_UNKNOWN, QUANTITIES
from ..record import as_frames as _as_frames
from ..skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton
from ..skeleton import get as get_skeleton

#: Column labels of the receive times (level ``segment``, ``field``, ``component``).
RECV_MONO = ("Receive", "Mono", "ns")
RECV_WALL = ("Receive", "Wall", "ns")
#: The ``field`` label of a segment's Lost (component "").
LOST_FIELD = "Sensor-Lost"
INDEX_NAMES = ("avatar", "frame", "time")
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
    """Every column label in the frame's order: the monotonic receive time, then each segment's Lost
    and floats in the CSV's order."""
    floats = float_labels(skeleton)
    out = [RECV_MONO]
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
    legacy capture). The DataFrame owns its data (a copy: a receive buffer reused afterwards
    does not change it). Needs the ``dataframe`` extra (``MissingExtra`` otherwise).
    """
    pd = _pandas("mocapstream.to_dataframe")
    frames = _as_frames(frames)
    wall = np.array(frames["recv_wall_ns"], dtype=np.int64)
    time = pd.DatetimeIndex(np.where(wall == 0, np.datetime64("NaT", "ns"),
                                     wall.view("datetime64[ns]"))).tz_localize("UTC")
    index = pd.MultiIndex.from_arrays(
        [pd.Index(np.array(frames["avatar"], dtype=np.uint32), dtype=np.uint32),
         pd.Index(np.array(frames["frame"], dtype=np.int64), dtype=np.int64), time],
        names=list(INDEX_NAMES))
    # One 2-D float32 block (not 1180 columns: a DataFrame of 1240 blocks makes pandas warn
    # "highly fragmented" on reset_index() or any insert) beside the 60 nullable columns, then
    # one take into the CSV's order; every part is a new array, so the DataFrame owns its data.
    floats = pd.DataFrame(float_block(frames), copy=False)  # np.concatenate copies
    mono = np.array(frames["recv_mono_ns"], dtype=np.int64)
    lost = np.array(frames["lost"].T, dtype=np.uint8)  # (59, N), a copy: rows contiguous
    nullable = {0: pd.arrays.IntegerArray(mono, mono == 0)}
    for i in range(N_SEGMENTS):
        nullable[i + 1] = pd.arrays.IntegerArray(lost[i], lost[i] == LOST_UNKNOWN)
    labels = column_labels(skeleton)
    # positions in [floats..., mono, lost...] of each column in the CSV's order
    k = np.arange(N_SEGMENTS * FLOATS_PER_SEGMENT).reshape(N_SEGMENTS, FLOATS_PER_SEGMENT)
    lost_at = N_SEGMENTS * FLOATS_PER_SEGMENT + 1 + np.arange(N_SEGMENTS)
    order = np.concatenate([[N_SEGMENTS * FLOATS_PER_SEGMENT],
                            np.column_stack([lost_at, k]).ravel()])
    parts = pd.concat([floats, pd.DataFrame(nullable, copy=False)], axis=1, ignore_index=True)
    df = parts.take(order, axis=1)
    df.index = index
    df.columns = _in_order(pd, labels)
    return df


def _in_order(pd: Any, labels: list[tuple[str, str, str]]) -> Any:
    """The columns' MultiIndex with each level's values in the order they first appear (the
    CSV's), not sorted: its codes are then lexsorted in the CSV's order, so selecting a segment
    or a field (``df["RightForeArm"]``) is a fast, warning-free slice."""
    levels, codes = [], []
    for values in zip(*labels, strict=True):
        c, u = pd.factorize(pd.Index(values, dtype=object), sort=False)
        levels.append(u)
        codes.append(c)
    return pd.MultiIndex(levels=levels, codes=codes, names=list(COLUMN_NAMES))


#: Flat column names (a Parquet capture read by plain pandas, a CSV's header) and what they are.
_FLAT_FRAME = {"Avatar": "avatar", "Frame-No": "frame", "Recv-Mono-ns": RECV_MONO,
               "Recv-Wall-ns": RECV_WALL, "avatar": "avatar", "frame": "frame", "time": "time"}


@functools.lru_cache(maxsize=4)
def _flat_labels(name: str) -> dict[str, tuple[str, str, str]]:
    """``<Segment>-Sensor-Lost`` / ``<Segment>-<Group>-<Quantity>-<c>`` -> the column label."""
    from .csv_columns import column_names

    skeleton = get_skeleton(name)
    labels = [lb for lb in column_labels(skeleton) if lb != RECV_MONO]
    return dict(zip(column_names(skeleton)[1:], labels, strict=True))


_INT64 = (-(2**63), 2**63 - 1)
#: The record field's range of each integer column (docs/DATAFRAME.md), as a Parquet reader's.
_RANGES = {"avatar": (0, 2**32 - 1), "frame": _INT64, RECV_MONO: _INT64, RECV_WALL: _INT64,
           "time": _INT64}
_LOST_RANGE = (0, 255)


def _ints(values: Any, name: str, lo: int, hi: int, fill: int | None, dtype: Any,
          pd: Any) -> np.ndarray:
    """An integer column (or index level) as ``dtype``, NA as ``fill`` (None: NA refused).
    Floats, a value out of ``lo..hi`` (the record field's range) or a refused NA are a
    ``ValueError`` naming the column: a cast would wrap or truncate them silently."""
    arr = pd.array(values)
    if not pd.api.types.is_integer_dtype(arr.dtype):
        raise ValueError(f"column {name} is {arr.dtype}, not integers")
    null = np.asarray(arr.isna(), dtype=bool)
    if fill is None and null.any():
        raise ValueError(f"column {name} holds NA at row {int(np.flatnonzero(null)[0])}")
    v = arr.to_numpy(dtype=arr.dtype.numpy_dtype, na_value=0)
    info = np.iinfo(v.dtype)
    if len(v) and (info.min < lo or info.max > hi) and (v.min() < lo or v.max() > hi):
        bad = v[(v < lo) | (v > hi)][0]
        raise ValueError(f"column {name} holds {bad}, outside the record's {lo}..{hi}")
    out = np.array(v, dtype=dtype)
    if null.any():
        out[null] = fill
    return out


def _wall_ns(values: Any, pd: Any, name: str = "time") -> np.ndarray:
    """Receive wall times as the record's int64 ns (0 where unknown): from datetimes (naive ones
    taken as UTC; NaT is unknown) or from integer nanoseconds (NA is unknown)."""
    if pd.api.types.is_datetime64_any_dtype(values.dtype):
        dt = pd.DatetimeIndex(values)
        if dt.tz is not None:
            dt = dt.tz_convert("UTC").tz_localize(None)
        out = np.array(dt.as_unit("ns").asi8, dtype=np.int64)
        out[np.asarray(dt.isna())] = 0
        return out
    return _ints(values, name, *_RANGES["time"], 0, np.int64, pd)


def from_dataframe(df: Any, *, skeleton: Skeleton | None = None) -> np.ndarray:
    """A DataFrame of ``to_dataframe``'s layout back to FRAME_DTYPE records, bit for bit.

    Also takes the flat layout of a Parquet capture read by plain pandas
    (``pandas.read_parquet``: ``Avatar``, ``Frame-No``, ``Recv-Mono-ns``, ``Recv-Wall-ns`` and
    the CSV's segment names), and ``avatar`` / ``frame`` / ``time`` as columns instead of index
    levels (after ``reset_index()``). Columns may come in any order; a missing one is absent in
    every record (floats NaN, Lost unknown, receive time unknown). A column the layout does not
    have, a duplicate column label or an index level not named ``avatar``, ``frame`` or
    ``time``, one field under two names (``frame`` and ``Frame-No``), or an avatar, frame
    number, Lost or integer receive time that is not an integer in the record's range (a cast
    would wrap or truncate it; an NA avatar or frame number too) raises ``ValueError`` naming
    the column; anything but a DataFrame ``TypeError``. Without an avatar the records are
    avatar 0; without a frame number the frame numbers are the row positions.
    ``skeleton``: the segment names (default: Axis Studio's, else the legacy order when the
    columns name Spine3 and not Neck1).
    """
    pd = _pandas("mocapstream.from_dataframe")
    if not isinstance(df, pd.DataFrame):
        raise TypeError(f"from_dataframe takes a pandas DataFrame, not {type(df).__name__}")
    cols = df.columns
    if cols.has_duplicates:
        dup = cols[cols.duplicated()].unique().to_list()
        raise ValueError("duplicate column labels: " + ", ".join(map(str, dup[:5])))
    multi = isinstance(cols, pd.MultiIndex)
    if multi and cols.nlevels != 3:
        raise ValueError("expected the columns of to_dataframe: a MultiIndex of segment, field "
                         "and component (or the flat names of a Parquet capture)")
    names = [str(s) for s in (cols.get_level_values(0).unique() if multi else cols)]
    if skeleton is None:
        from .csv_columns import detect_skeleton

        skeleton = detect_skeleton(names)
    known = set(column_labels(skeleton)) | {RECV_WALL}
    flat = None if multi else _flat_labels(skeleton.name)
    where: dict[Any, int] = {}  # canonical label or "avatar" / "frame" / "time" -> position
    unknown = []
    labels_ = cols.to_list()
    for j, label in enumerate(labels_):
        if multi:
            key = label[0] if label[1:] == ("", "") and label[0] in INDEX_NAMES else label
        else:
            key = _FLAT_FRAME.get(label) or flat.get(label)  # type: ignore[union-attr]
        if key is None or (isinstance(key, tuple) and key not in known):
            unknown.append(label)
            continue
        if key in where:  # Frame-No and frame, Avatar and avatar: which one would be meant?
            raise ValueError(f"columns {labels_[where[key]]} and {label} are both {key}")
        where[key] = j
    if unknown:
        raise ValueError(f"columns not in the {skeleton.name} layout: "
                         + ", ".join(map(str, unknown[:5])) + (" ..." if len(unknown) > 5 else ""))
    n = len(df)
    levels: dict[str, Any] = {}
    if not (df.index.nlevels == 1 and df.index.names == [None]):  # a plain index: positions
        for k, name in enumerate(df.index.names):
            if name not in INDEX_NAMES or name in levels:
                raise ValueError(f"index levels must be named avatar, frame and time (as "
                                 f"to_dataframe's), not {list(df.index.names)}")
            levels[name] = (df.index.get_level_values(k), f"index level {name}")
    for name in INDEX_NAMES:
        if name in levels and name in where:
            raise ValueError(f"{name} is both an index level and a column")
        if name in where:
            j = where.pop(name)
            levels[name] = (df.iloc[:, j], str(labels_[j]))
    if "time" in levels and RECV_WALL in where:
        raise ValueError("the receive wall time is both the time level and a column")
    out = np.zeros(n, dtype=FRAME_DTYPE)
    for name, dtype in (("avatar", np.uint32), ("frame", np.int64)):
        if name in levels:
            out[name] = _ints(*levels[name], *_RANGES[name], None, dtype, pd)
    if "frame" not in levels:
        out["frame"] = np.arange(n)
    if "time" in levels:
        values, label = levels["time"]
        out["recv_wall_ns"] = _wall_ns(values, pd, label)

    def column(label: tuple[str, str, str], lo: int, hi: int, dtype: Any,
               na: int) -> np.ndarray | None:
        j = where.get(label)
        return None if j is None else _ints(df.iloc[:, j], str(labels_[j]), lo, hi, na, dtype,
                                            pd)

    for label, field in ((RECV_MONO, "recv_mono_ns"), (RECV_WALL, "recv_wall_ns")):
        values = column(label, *_RANGES[label], np.int64, 0)
        if values is not None:
            out[field] = values
    lost = np.full((n, N_SEGMENTS), LOST_UNKNOWN, dtype=np.uint8)
    for i, seg in enumerate(skeleton.names):
        values = column((seg, LOST_FIELD, ""), *_LOST_RANGE, np.uint8, LOST_UNKNOWN)
        if values is not None:
            lost[:, i] = values
    out["lost"] = lost
    labels = float_labels(skeleton)
    present = [where.get(label, -1) for label in labels]
    have = [j for j in present if j >= 0]
    block = np.full((n, len(labels)), np.nan, dtype=np.float32)
    if have:
        with np.errstate(over="ignore"):  # a float64 beyond float32's range is ±inf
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
