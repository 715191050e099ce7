"""Captures in Apache Parquet (the ``dataframe`` extra: pyarrow, and pandas for its metadata).

Layout (docs/DATAFRAME.md), flat named columns that any Parquet reader shows as they are:

- ``Avatar`` (uint32), ``Frame-No`` (int64), ``Recv-Mono-ns`` and ``Recv-Wall-ns`` (int64, null
  where the receive time is unknown, the record's 0);
- then for each segment in index order the CSV's 21 columns: ``<Segment>-Sensor-Lost`` (uint8,
  null where Lost is unknown, the record's 255: never 0) and its float32 components
  ``<Segment>-<Group>-<Quantity>-<x|y|z|w>`` (NaN where absent, stored as their bits:
  ``BYTE_STREAM_SPLIT``, no dictionary, so NaN payloads and -0.0 come back as written);
- key-value metadata: the session, with the MCAP session's names (``skeleton``, ``rate_hz``,
  ``source``, ``software``, ...), and ``mocapstream.format`` / ``mocapstream.format_version``;
  the ``pandas`` metadata that makes ``pandas.read_parquet`` give Lost as ``UInt8`` and the
  receive times as ``Int64`` (NA where unknown) and keep the floats float32.

One file per avatar, as the CSV (``<stem>.avatar<k>.parquet`` for avatars after the first). A
file is written in row groups of ``ROW_GROUP_FRAMES`` records, so memory stays bounded whatever
the capture's size, and only appears, whole, when it is closed: it is written under a working
name and moved into place (``output_files.StagedOutputs``), so an error or an interruption
leaves no file (a Parquet file without its footer is unreadable anyway).
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import MocapstreamError, require_extra
from ..record import FRAME_DTYPE, LOST_UNKNOWN, QUANTITIES, LostTally, by_avatar
from ..skeleton import AXIS_STUDIO, LEGACY, N_SEGMENTS, Skeleton
from ..skeleton import get as get_skeleton
from .csv_columns import COLUMNS_PER_SEGMENT, column_names, detect_skeleton
from .dataframe import put_float_block
from .output_files import StagedOutputs
from .readers import CaptureReader, _check_file
from .sinks import _Sink, avatar_path

#: ``mocapstream.format`` of our files, and the version of the layout.
PARQUET_FORMAT = "mocapstream.frames"
PARQUET_FORMAT_VERSION = 1
#: Records per row group (about 39 MB of records): what a writer holds at most per avatar. Each
#: row group written also costs about 1 MB until the file closes (pyarrow keeps its 1243
#: column chunks' metadata for the footer), so fewer, larger groups keep memory lower.
ROW_GROUP_FRAMES = 8192
#: Column compression (zstd on byte-split floats: smaller than the CSV.gz, fast to read).
COMPRESSION = "zstd"
#: The per-frame columns before the segments'.
AVATAR, FRAME, RECV_MONO, RECV_WALL = "Avatar", "Frame-No", "Recv-Mono-ns", "Recv-Wall-ns"
FRAME_COLUMNS = (AVATAR, FRAME, RECV_MONO, RECV_WALL)


class ParquetFormatError(MocapstreamError, ValueError):
    """A Parquet file that is not a capture of this layout (says the file and what is wrong)."""


def _pyarrow(feature: str) -> tuple[Any, Any]:
    pa = require_extra("pyarrow", "dataframe", feature)
    pq = require_extra("pyarrow.parquet", "dataframe", feature)
    return pa, pq


def require_parquet(feature: str = "Parquet captures") -> None:
    """``MissingExtra`` (the one-line install hint) unless pyarrow and pandas import."""
    _pyarrow(feature)
    require_extra("pandas", "dataframe", feature)


def column_layout(skeleton: Skeleton = AXIS_STUDIO) -> list[str]:
    """Every column name in file order: the per-frame columns, then the CSV's segment columns."""
    return [*FRAME_COLUMNS, *column_names(skeleton)[1:]]


def _segment_names(skeleton: Skeleton) -> tuple[list[str], list[str]]:
    """(Lost columns, float columns in ``dataframe.float_labels`` order)."""
    seg = column_names(skeleton)[1:]
    lost = seg[::COLUMNS_PER_SEGMENT]
    floats = [n for i, n in enumerate(seg) if i % COLUMNS_PER_SEGMENT]
    return lost, floats


@functools.lru_cache(maxsize=4)
def _base_schema(name: str) -> Any:
    """The columns' arrow types and pandas' metadata for them (built once: it takes pandas
    most of a second for 1243 columns)."""
    pa, _ = _pyarrow("Parquet captures")
    pd = require_extra("pandas", "dataframe", "Parquet captures")
    skeleton = get_skeleton(name)
    lost, floats = _segment_names(skeleton)
    dtypes = {AVATAR: np.uint32, FRAME: np.int64, RECV_MONO: "Int64", RECV_WALL: "Int64",
              **dict.fromkeys(lost, "UInt8"), **dict.fromkeys(floats, np.float32)}
    empty = pd.DataFrame({c: pd.Series([], dtype=dtypes[c]) for c in column_layout(skeleton)})
    return pa.Schema.from_pandas(empty, preserve_index=False)


def parquet_schema(skeleton: Skeleton = AXIS_STUDIO,
                   metadata: Mapping[str, str] | None = None) -> Any:
    """The arrow schema of a capture file, with the session and the ``pandas`` metadata."""
    schema = _base_schema(skeleton.name)
    kv = dict(schema.metadata or {})
    kv.update({str(k).encode(): str(v).encode() for k, v in (metadata or {}).items()})
    kv[b"mocapstream.format"] = PARQUET_FORMAT.encode()
    kv[b"mocapstream.format_version"] = str(PARQUET_FORMAT_VERSION).encode()
    return schema.with_metadata(kv)


def record_batch(frames: np.ndarray, schema: Any, skeleton: Skeleton = AXIS_STUDIO) -> Any:
    """FRAME_DTYPE records as one arrow RecordBatch of ``schema`` (column operations only)."""
    pa, _ = _pyarrow("Parquet captures")
    arrays = [pa.array(np.ascontiguousarray(frames["avatar"])),
              pa.array(np.ascontiguousarray(frames["frame"]))]
    for field in ("recv_mono_ns", "recv_wall_ns"):
        v = np.ascontiguousarray(frames[field])
        arrays.append(pa.array(v, mask=v == 0))
    lost = np.ascontiguousarray(frames["lost"].T)  # (59, N): each column contiguous
    unknown = lost == LOST_UNKNOWN
    floats = float_columns(frames)  # (1180, N)
    per = COLUMNS_PER_SEGMENT - 1
    for i in range(N_SEGMENTS):
        arrays.append(pa.array(lost[i], mask=unknown[i]))
        arrays.extend(pa.array(floats[j]) for j in range(i * per, (i + 1) * per))
    return pa.RecordBatch.from_arrays(arrays, schema=schema)


def float_columns(frames: np.ndarray) -> np.ndarray:
    """(59 * 20, N) float32: row ``j`` is float column ``j`` (``dataframe.float_labels``
    order), contiguous, in one copy of the records' floats."""
    n = len(frames)
    out = np.empty((N_SEGMENTS, COLUMNS_PER_SEGMENT - 1, n), dtype=np.float32)
    start = 0
    for name, _, _, comps in QUANTITIES:
        out[:, start:start + len(comps), :] = frames[name].transpose(1, 2, 0)
        start += len(comps)
    return out.reshape(-1, n)


class _ParquetFile:
    """One avatar's file: records buffered up to a row group, written by ``pyarrow``."""

    def __init__(self, path: Path, schema: Any, skeleton: Skeleton, row_group: int) -> None:
        _, pq = _pyarrow("Parquet captures")
        lost, floats = _segment_names(skeleton)
        self.schema, self.skeleton, self.row_group = schema, skeleton, row_group
        self.writer = pq.ParquetWriter(
            path, schema, compression=COMPRESSION, use_dictionary=[AVATAR, *lost],
            use_byte_stream_split=floats,
            # row-group statistics where they prune a read (by avatar, frame or time)
            write_statistics=list(FRAME_COLUMNS))
        self._held: list[Any] = []  # RecordBatches of the row group being filled
        self._n = 0
        self.frames_written = 0
        self.bytes_estimate = 0

    def write(self, frames: np.ndarray) -> None:
        """Held as arrow columns (not as records too) until a row group is full."""
        self._held.append(record_batch(frames, self.schema, self.skeleton))
        self._n += len(frames)
        while self._n >= self.row_group:
            self._write_group(self.row_group)

    def _write_group(self, n: int) -> None:
        pa, _ = _pyarrow("Parquet output")
        table = pa.Table.from_batches(self._held, schema=self.schema)
        self.writer.write_table(table.slice(0, n), row_group_size=n)
        rest = table.slice(n)
        self._held = rest.to_batches() if rest.num_rows else []
        self._n = rest.num_rows
        self.frames_written += n
        self.bytes_estimate += n * FRAME_DTYPE.itemsize

    def flush(self) -> None:
        """Writes the held records as a row group (they are on disk only once it closes)."""
        if self._n:
            self._write_group(self._n)

    def close(self) -> None:
        self.flush()
        self.writer.close()


class ParquetSink(_Sink):
    """Write records to Parquet, one file per avatar as ``CsvSink`` (the first avatar seen, or
    ``main_avatar``, writes the path exactly). ``metadata``: the session (text values), stored
    in each file's key-value metadata with ``skeleton``, ``rate_hz`` (when given), ``software``,
    ``created_wall_ns``, ``avatar`` and ``avatar_name`` (from ``names``: avatar index -> name, or
    a callable giving them, asked when an avatar first appears; none when empty). Files appear
    only on ``close()`` (or ``staging``'s commit); leaving a ``with`` block by an exception
    leaves none. An existing file is refused unless ``overwrite``."""

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        overwrite: bool = False,
        skeleton: Any = None,
        staging: StagedOutputs | None = None,
        main_avatar: int | None = None,
        metadata: Mapping[str, Any] | None = None,
        rate_hz: float | None = None,
        row_group_frames: int = ROW_GROUP_FRAMES,
        names: Callable[[], Mapping[int, str]] | Mapping[int, str] | None = None,
    ) -> None:
        _pyarrow("Parquet output")
        require_extra("pandas", "dataframe", "Parquet output")
        from .mcap_layout import version_text

        self.out = Path(out)
        if self.out.exists() and not overwrite:
            raise FileExistsError(f"{self.out} exists (pass --overwrite to replace it)")
        self.skeleton = skeleton if isinstance(skeleton, Skeleton) else get_skeleton(
            skeleton or (metadata or {}).get("skeleton") or AXIS_STUDIO.name)
        self.main_avatar = main_avatar
        self._own = staging is None
        self.staging = staging if staging is not None else StagedOutputs(overwrite=overwrite)
        self.row_group = int(row_group_frames)
        self.session: dict[str, str] = {"software": version_text(),
                                        "created_wall_ns": str(time.time_ns())}
        self.session.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self.session["skeleton"] = self.skeleton.name
        if rate_hz:
            self.session.setdefault("rate_hz", f"{rate_hz:g}")
        self._names = names
        self._files: dict[int, _ParquetFile] = {}
        self._paths: dict[int, Path] = {}
        self._closed = False

    def _file(self, avatar: int) -> _ParquetFile:
        if self.main_avatar is None:
            self.main_avatar = avatar
        path = self.out if avatar == self.main_avatar else avatar_path(self.out, avatar)
        work = self.staging.stage(path)
        kv = {**self.session, "avatar": str(avatar)}
        if self._names is not None:
            names = (self._names() if callable(self._names) else self._names) or {}
            if names.get(avatar):
                kv["avatar_name"] = str(names[avatar])
        schema = parquet_schema(self.skeleton, kv)
        f = _ParquetFile(work, schema, self.skeleton, self.row_group)
        self._files[avatar], self._paths[avatar] = f, path
        return f

    def write(self, frames: np.ndarray) -> None:
        if not len(frames):
            return
        for a, part in by_avatar(frames):
            (self._files.get(a) or self._file(a)).write(part)

    def flush(self) -> None:
        for f in self._files.values():
            f.flush()

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Finish every file (footer) and, unless a ``staging`` was given, move them in."""
        if self._closed:
            return
        self._closed = True
        try:
            for f in self._files.values():
                f.close()
        except BaseException:
            if self._own:
                self.staging.abort()
            raise
        if self._own:
            self.staging.commit()

    def abort(self) -> None:
        """Stop without leaving a file (the working files are removed)."""
        if not self._closed:
            self._closed = True
            for f in self._files.values():
                try:
                    f.writer.close()
                except Exception:
                    pass
        self.staging.abort()

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def files(self) -> dict[int, str]:
        return {a: str(p) for a, p in self._paths.items()}

    def outputs(self) -> list[dict]:
        return [{"path": str(self._paths[a]), "frames": f.frames_written}
                for a, f in self._files.items()]

    def size(self) -> int:
        return sum(f.bytes_estimate for f in self._files.values())


def _session(kv: Mapping[bytes, bytes] | None) -> dict[str, str]:
    """The key-value metadata a writer stated, without arrow's and pandas' own entries."""
    out = {}
    for k, v in (kv or {}).items():
        key = k.decode("utf-8", "replace")
        if key in ("ARROW:schema", "pandas") or key.startswith("mocapstream."):
            continue
        out[key] = v.decode("utf-8", "replace")
    return out


#: The range of each per-frame column's values (the record field's), and of a Lost column's.
_RANGES = {AVATAR: (0, 2**32 - 1), FRAME: (-(2**63), 2**63 - 1),
           RECV_MONO: (-(2**63), 2**63 - 1), RECV_WALL: (-(2**63), 2**63 - 1)}
_LOST_RANGE = (0, 255)


class _Layout:
    """Where each record field is in a file's columns (by name: any order), and their types
    checked: what another tool wrote is refused by column (``ParquetFormatError``), never a
    raw arrow error."""

    def __init__(self, path: Path, schema: Any, skeleton: Skeleton | None,
                 stated_avatar: int = 0) -> None:
        pa, _ = _pyarrow("Parquet input")
        names = schema.names
        self.path = path
        if skeleton is None:
            skeleton = detect_skeleton(names)
        self.skeleton = skeleton
        self.lost, self.floats = _segment_names(skeleton)
        have = set(names)
        missing = [n for n in (*self.lost, *self.floats) if n not in have]
        tuples = [n for n in names if n.startswith("('")]
        if missing and tuples:
            raise ParquetFormatError(
                f"{path}: columns named like {tuples[0]}: a DataFrame of to_dataframe saved by "
                "pandas, not a capture; read it with from_dataframe(pandas.read_parquet(path)), "
                "and write captures with create_capture or mocapstream convert")
        if missing:
            raise ParquetFormatError(
                f"{path}: not a capture of the {skeleton.name} layout: {len(missing)} missing "
                f"column{'s' if len(missing) > 1 else ''}: {', '.join(missing[:5])}"
                + (" ..." if len(missing) > 5 else ""))
        self.optional = [c for c in FRAME_COLUMNS if c in have]
        self.columns = [*self.optional, *self.lost, *self.floats]
        for name in (*self.optional, *self.lost):
            t = schema.field(name).type
            if not (pa.types.is_integer(t) or pa.types.is_null(t)):
                raise ParquetFormatError(f"{path}: column {name} is {t}, not an integer")
        for name in self.floats:
            t = schema.field(name).type
            if not (pa.types.is_floating(t) or pa.types.is_integer(t) or pa.types.is_null(t)):
                raise ParquetFormatError(f"{path}: column {name} is {t}, not a float")
        self.stated_avatar = stated_avatar

    def _ints(self, arr: Any, name: str, lo: int, hi: int, fill: int,
              dtype: Any) -> tuple[np.ndarray, np.ndarray | None]:
        """An integer column as ``dtype`` (nulls ``fill``) and where it was null (None: nowhere);
        a value out of ``lo..hi`` (the record field's range) is refused."""
        pa, _ = _pyarrow("Parquet input")
        n = len(arr)
        if pa.types.is_null(arr.type):
            return np.full(n, fill, dtype=dtype), np.ones(n, dtype=bool)
        null = None
        if arr.null_count:
            null = arr.is_null().to_numpy(zero_copy_only=False)
            arr = arr.fill_null(0)
        v = arr.to_numpy()
        info = np.iinfo(v.dtype)
        if n and (info.min < lo or info.max > hi) and (v.min() < lo or v.max() > hi):
            bad = v[(v < lo) | (v > hi)][0]
            raise ParquetFormatError(f"{self.path}: column {name} holds {bad}, outside the "
                                     f"record's {lo}..{hi}")
        out = v.astype(dtype, copy=False)
        if null is not None:
            out = out.copy() if out is v else out
            out[null] = fill
        return out, null

    def records(self, rb: Any, avatar: int | None, seen: dict[int, int]) -> np.ndarray:
        """A batch as records. A frame number the file lacks (no ``Frame-No`` column, or null)
        becomes the record's position in its avatar's records in the file, counted in
        ``seen`` (avatar -> records so far) across the batches of a pass."""
        pa, _ = _pyarrow("Parquet input")
        n = rb.num_rows
        out = np.zeros(n, dtype=FRAME_DTYPE)
        col = {name: rb.column(i) for i, name in enumerate(rb.schema.names)}
        if AVATAR in col:  # a null avatar: the one the file states, else 0
            out["avatar"] = self._ints(col[AVATAR], AVATAR, *_RANGES[AVATAR],
                                       self.stated_avatar, np.uint32)[0]
        else:
            out["avatar"] = self.stated_avatar if avatar is None else avatar
        unnumbered: np.ndarray | None = np.ones(n, dtype=bool)
        if FRAME in col:
            out["frame"], unnumbered = self._ints(col[FRAME], FRAME, *_RANGES[FRAME], -1,
                                                  np.int64)
        avatars = out["avatar"]
        first = int(avatars[0]) if n else 0
        groups = ([(first, None)] if n and not (avatars != first).any()
                  else [(a, np.flatnonzero(avatars == a)) for a in np.unique(avatars).tolist()])
        for a, idx in groups:
            k = n if idx is None else len(idx)
            base = seen.get(a, 0)
            seen[a] = base + k
            if unnumbered is not None:
                pos = np.arange(base, base + k, dtype=np.int64)
                sel = unnumbered if idx is None else unnumbered[idx]
                if idx is None:
                    out["frame"][sel] = pos[sel]
                else:
                    out["frame"][idx[sel]] = pos[sel]
        for name, field in ((RECV_MONO, "recv_mono_ns"), (RECV_WALL, "recv_wall_ns")):
            if name in col:
                out[field] = self._ints(col[name], name, *_RANGES[name], 0, np.int64)[0]
        lost = np.empty((N_SEGMENTS, n), dtype=np.uint8)
        for i, name in enumerate(self.lost):
            lost[i] = self._ints(col[name], name, *_LOST_RANGE, LOST_UNKNOWN, np.uint8)[0]
        out["lost"] = lost.T
        block = np.empty((len(self.floats), n), dtype=np.float32)
        with np.errstate(over="ignore"):  # a float64 beyond float32's range is ±inf, no warning
            for j, name in enumerate(self.floats):
                c = col[name]
                if pa.types.is_null(c.type):
                    block[j] = np.nan
                else:  # a null (not ours) is NaN
                    block[j] = c.to_numpy(zero_copy_only=False)
        put_float_block(out, block.T)
        return out


class ParquetCaptureReader(CaptureReader):
    """A Parquet capture (``.parquet``): ours, or any file with the CSV's segment columns
    (``Avatar``, ``Frame-No`` and the receive times optional or null: a frame number the file
    lacks is the record's position among its avatar's records; docs/DATAFRAME.md). A column of
    the wrong type or range is a ``ParquetFormatError`` naming it. ``avatar``: read only that
    avatar's records (a file without an ``Avatar`` column: the avatar its records get, default
    the one the file states, else 0). ``skeleton``: the segment names to expect (default: the
    file's metadata, else its columns). ``metadata["avatar_names"]``: the stated avatar's name
    (``avatar_name``). Read in batches of its row groups: memory stays bounded."""

    kind = "parquet"

    def __init__(self, path: str | os.PathLike[str], *, avatar: int | None = None,
                 skeleton: Any = None) -> None:
        super().__init__(path)
        _check_file(self.path)
        _, pq = _pyarrow("Parquet input")
        try:
            pf = pq.ParquetFile(self.path)
        except Exception as exc:
            raise ParquetFormatError(f"{self.path}: not a readable Parquet file ({exc})") from None
        try:
            self.session = _session(pf.schema_arrow.metadata)
            stated = self.session.get("skeleton")
            if skeleton is None and stated in (AXIS_STUDIO.name, LEGACY.name):
                skeleton = stated
            skel = skeleton if isinstance(skeleton, Skeleton) or skeleton is None else \
                get_skeleton(skeleton)
            try:
                stated_avatar = int(self.session.get("avatar", "0"))
            except ValueError:
                stated_avatar = 0
            self.layout = _Layout(self.path, pf.schema_arrow, skel, stated_avatar)
            meta = pf.metadata
            self._metadata.update(row_groups=meta.num_row_groups, columns=meta.num_columns,
                                  created_by=meta.created_by)
        finally:
            pf.close()
        self.skeleton = self.layout.skeleton
        self.avatar = None if avatar is None else int(avatar)
        name = self.session.get("avatar_name")  # written by ParquetSink from the input's names
        self._metadata.update(skeleton=self.skeleton.name, session=dict(self.session),
                              avatar_names={stated_avatar: name} if name else {})

    def _open(self) -> Any:
        _, pq = _pyarrow("Parquet input")
        return pq.ParquetFile(self.path)

    def _batches(self, batch_size: int) -> Iterator[np.ndarray]:
        pa, _ = _pyarrow("Parquet input")
        pf = self._open()
        has_avatar = AVATAR in self.layout.optional
        seen: dict[int, int] = {}  # records per avatar so far: positions for missing numbers
        try:
            it = pf.iter_batches(batch_size=batch_size, columns=self.layout.columns,
                                 use_threads=False)
            while True:
                try:
                    rb = next(it, None)
                except (pa.ArrowException, OSError) as exc:  # a damaged page, an encoding
                    raise ParquetFormatError(f"{self.path}: unreadable data ({exc})") from None
                if rb is None:
                    break
                arr = self.layout.records(rb, self.avatar, seen)
                if self.avatar is not None and has_avatar:
                    arr = arr[arr["avatar"] == self.avatar]
                if len(arr):
                    yield arr
        finally:
            pf.close()

    def frames(self, batch_size: int = 1024) -> Iterator[np.ndarray]:
        return self._track(self._batches(batch_size))

    def _probe(self) -> None:
        from .rate import RATE_SAMPLE, infer_rate

        pa, _ = _pyarrow("Parquet input")
        pf = self._open()
        try:
            names = pf.schema_arrow.names
            if AVATAR in names:
                seen: set[int] = set()
                try:
                    for rb in pf.iter_batches(batch_size=1 << 16, columns=[AVATAR]):
                        values = self.layout._ints(rb.column(0), AVATAR, *_RANGES[AVATAR],
                                                   self.layout.stated_avatar, np.uint32)[0]
                        seen.update(np.unique(values).tolist())
                except (pa.ArrowException, OSError) as exc:
                    raise ParquetFormatError(f"{self.path}: unreadable data ({exc})") from None
            else:
                seen = {self.layout.stated_avatar if self.avatar is None else self.avatar}
        finally:
            pf.close()
        self._avatars = sorted(seen) if self.avatar is None else [self.avatar]
        it = self._batches(RATE_SAMPLE)
        try:
            first = next(it, None)
        finally:
            it.close()
        self._rate = infer_rate(first) if first is not None else None
        self._rate_origin = "recv times"
        if self._rate is None:
            try:
                rate = float(self.session.get("rate_hz", ""))
            except ValueError:
                rate = 0.0
            self._rate, self._rate_origin = (rate if rate > 0 else None), "recorded rate"

    def count(self) -> int | None:
        """The rows the footer states (nothing is read)."""
        if self.avatar is not None and AVATAR in self.layout.optional:
            return None
        pf = self._open()
        try:
            return int(pf.metadata.num_rows)
        finally:
            pf.close()


def parquet_info(path: str | os.PathLike[str], *, rate_hz: float | None = None,
                 skeleton: Any = None) -> dict:
    """What ``mocapstream info`` says of a Parquet capture, from one pass: frames per avatar,
    lowest and highest frame number, rate and duration (receive times, else the stated rate, else
    ``rate_hz``), Lost per segment, the session, row groups and columns."""
    from .rate import RATE_SAMPLE, infer_rate

    reader = ParquetCaptureReader(path, skeleton=skeleton)
    names = reader.skeleton.names
    per_avatar: dict[int, int] = {}
    tally = LostTally(len(names))
    first = last = None
    wall: list[int] = []
    sample: list[np.ndarray] = []
    n_sample = 0
    with reader:
        for batch in reader.frames(8192):
            lo, hi = int(batch["frame"].min()), int(batch["frame"].max())
            first = lo if first is None else min(first, lo)
            last = hi if last is None else max(last, hi)
            for a, c in zip(*np.unique(batch["avatar"], return_counts=True), strict=True):
                per_avatar[int(a)] = per_avatar.get(int(a), 0) + int(c)
            tally.add(batch["lost"])
            w = batch["recv_wall_ns"][batch["recv_wall_ns"] != 0]
            if len(w):
                wall = [min([*wall, int(w.min())]), max([*wall, int(w.max())])]
            if n_sample < RATE_SAMPLE:
                sample.append(batch[:RATE_SAMPLE])
                n_sample += len(sample[-1])
        session = reader.session
    frames = sum(per_avatar.values())
    rate = infer_rate(np.concatenate(sample)[:RATE_SAMPLE]) if sample else None
    origin = "recv times" if rate else None
    if rate is None:
        try:
            rate = float(session.get("rate_hz", "")) or None
            origin = "recorded rate"
        except ValueError:
            rate = None
    if rate is None and rate_hz is not None:
        rate, origin = rate_hz, "argument"
    duration = (wall[1] - wall[0]) / 1e9 if len(wall) == 2 and wall[1] > wall[0] else (
        frames / rate if rate and frames else None)
    meta = reader.metadata
    return {
        "path": str(path),
        "kind": "parquet",
        "skeleton": reader.skeleton.name,
        "frames": frames,
        "per_avatar": {str(a): n for a, n in sorted(per_avatar.items())},
        "first_frame": first,
        "last_frame": last,
        "rate_hz": rate,
        "rate_source": origin,
        "duration_s": duration,
        **tally.summary(names),
        "session": session,
        "row_groups": meta["row_groups"],
        "columns": meta["columns"],
        "created_by": meta["created_by"],
    }


def read_parquet_session(path: str | os.PathLike[str]) -> dict[str, str]:
    """A Parquet capture's session metadata (key-value metadata, as text)."""
    _, pq = _pyarrow("Parquet input")
    return _session(pq.read_schema(path).metadata)


__all__ = [
    "COMPRESSION",
    "FRAME_COLUMNS",
    "PARQUET_FORMAT",
    "PARQUET_FORMAT_VERSION",
    "ROW_GROUP_FRAMES",
    "ParquetCaptureReader",
    "ParquetFormatError",
    "ParquetSink",
    "column_layout",
    "parquet_info",
    "parquet_schema",
    "read_parquet_session",
    "record_batch",
    "require_parquet",
]
