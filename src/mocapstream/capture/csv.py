"""The dataset's capture CSV: a streaming reader and a fast writer for FRAME_DTYPE records.

Layout: ``Frame-No``, then for each of the 59 segments in index order ``<Id>-Sensor-Lost`` and
its 20 float components (:mod:`.csv_columns`); 1240 columns.

Reading (:func:`read_csv`) streams batches with bounded memory, from ``.csv`` or gzip (found by
its magic bytes, whatever the name). Columns are mapped by header name, in any order. Accepted:
Axis Studio's frame-count first line (checked against the rows at the end), a header without
``Frame-No`` (frame number = 0-based row index), CRLF, a UTF-8 BOM, a last line without newline,
blank lines at the very end, and a trailing comma on every line *when the header has one too*.
An empty Lost field means unknown (``LOST_UNKNOWN``, an extension: the writer writes it for
streams that do not carry Lost). Anything else raises :class:`CsvFormatError` naming the file,
the 1-based physical line and the column; nothing is filled in. A header without rows gives
zero batches; an empty file is an error. Gzip is inflated with zlib (:class:`_Gunzip`, members
one after another), so a stream cut short still gives every whole row before the cut.

Speed: rows in the writer's own layout are checked byte by byte against a template and decoded
by integer arithmetic (:func:`.csv_text.parse_fixed`; :class:`.csv_text.RowLayout` for rows
with NaN, infinities or empty Lost, learned from one row and repeated, as in captures of
streams without Lost or sensor data); other rows go through ``numpy.loadtxt`` on a whole chunk;
only a chunk that fails there is re-read line by line, field by field, to name the bad place.
A row the fast paths refuse is never an error by itself: the slower paths decide.

Writing (:func:`write_csv`, :class:`CsvWriter`) formats whole batches with numpy
(:func:`.csv_text.format_rows`): 9 significant digits, so the reader gives back bit-identical
float32 values, frame numbers and Lost flags. ``recv_*_ns`` and ``avatar`` are not part of the
layout and are not written (the reader sets them to 0 and to its ``avatar`` argument).
"""

from __future__ import annotations

import contextlib
import gzip
import io
import itertools
import os
import re
import warnings
import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CsvFormatError
from ..record import FRAME_DTYPE, LOST_UNKNOWN, as_frames
from ..skeleton import AXIS_STUDIO, N_SEGMENTS, Skeleton
from ..skeleton import get as get_skeleton
from .csv_columns import COLUMNS_PER_SEGMENT, FIELD_SLICES, ColumnMap, header_line, map_header
from .csv_text import RowLayout, check_writable, format_rows, looks_fixed, parse_fixed
from .kinds import is_compressed_name

PathLike = str | os.PathLike

_GZIP_MAGIC = b"\x1f\x8b"
_BOM = b"\xef\xbb\xbf"
_READ_SIZE = 1 << 20
#: The most one read asks for: a batch larger than the file must not allocate what it asked
#: (``take`` reads on until it has its lines or the file ends).
_MAX_READ_SIZE = 16 << 20
#: Bytes searched for the first newline when learning a row layout (a row is ~20 KB).
_LAYOUT_PROBE = 1 << 16
#: A line longer than this is not a capture row (1240 columns are ~20 KB).
MAX_LINE_BYTES = 16 << 20
#: What an empty Lost field parses to before the checks turn it into LOST_UNKNOWN.
_EMPTY_VALUE = -7e300
_FLOAT_RE = re.compile(rb"[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|(?i:nan|inf|infinity))")
#: Finite values from here on round to float32 infinity (float32 max plus half an ulp).
_F32_OVERFLOW = 2.0**128 - 2.0**103


def _open_bytes(path: PathLike) -> tuple[Any, Any]:
    """(raw file, byte stream): gzip when the file starts with gzip's magic bytes."""
    raw = open(path, "rb")
    try:
        magic = raw.read(2)
        raw.seek(0)
        if magic == _GZIP_MAGIC:
            return raw, _Gunzip(raw)
        return raw, raw
    except BaseException:
        raw.close()
        raise


#: Compressed bytes read at a time.
_GZ_READ = 1 << 18


class _Gunzip:
    """``readinto`` over a gzip file (one member or several), inflated with zlib.

    Why not ``gzip.GzipFile``: on a stream that ends without its end (a writer killed before
    ``close``: no last block, CRC or length) it raises EOFError and loses what it had decoded
    in that read, so a recording cut anywhere read back nothing past its first read. Here the
    end of the file inside a member is a normal end of data with ``cut`` set, and everything
    inflated up to the cut is returned first. Corrupt data (a bad deflate block, CRC or length)
    raises zlib.error only after every byte decoded before it has been returned, so that the
    reader can name the line it reached: the decoder is copied before each call, and a call
    that fails is redone from the copy one compressed byte at a time (only on that error path).
    NUL padding after a member is skipped, as gzip does.
    """

    def __init__(self, raw: Any) -> None:
        self._raw = raw
        self._in = b""  # compressed bytes; those before _pos are inflated
        self._pos = 0
        self._d: Any = None  # the current member's decoder; None between members
        self._careful = False  # an error lies ahead in _in: one byte at a time
        self._error: zlib.error | None = None  # raised by the next call
        self.cut = False  # the file ended inside a member (set at the end of data)

    def readinto(self, out: memoryview) -> int:
        if self._error is not None:
            raise self._error
        size = len(out)
        got = 0
        while got < size:
            if self._pos >= len(self._in):
                self._in, self._pos = self._raw.read(_GZ_READ), 0
                if not self._in:
                    self.cut = self._d is not None
                    break
            d = self._d
            if d is None:  # a member starts here, or NUL padding
                self._in, self._pos = self._in[self._pos :].lstrip(b"\0"), 0
                if not self._in:
                    continue
                d = self._d = zlib.decompressobj(31)
            if self._careful:
                self._pos += 1
                try:
                    data = d.decompress(self._in[self._pos - 1 : self._pos], size - got)
                except zlib.error as exc:
                    if not got:
                        raise
                    self._error = exc.with_traceback(None)  # holds no view of out
                    return got
                self._pos -= len(d.unconsumed_tail)  # that byte again next time
            else:
                step = self._in[self._pos :] if self._pos else self._in
                saved = d.copy()
                try:
                    data = d.decompress(step, size - got)
                except zlib.error:
                    self._d, self._careful = saved, True
                    continue
                self._in, self._pos = d.unconsumed_tail, 0
            out[got : got + len(data)] = data
            got += len(data)
            if d.eof:
                self._in, self._pos = d.unused_data + self._in[self._pos :], 0
                self._d = None
        return got


class _Lines:
    """Whole lines from a byte stream, ``k`` at a time, with their 1-based line numbers.

    Reads straight into one reused buffer (``readinto``, no copies) that grows to about one
    chunk plus one read, whatever the file's size. Chunks are memoryviews into it, valid until
    the next ``take``. Blank lines are only allowed at the end of the file (an exported file
    may end with several newlines); one in the middle is an error. A gzip stream cut short
    (:class:`_Gunzip`) ends the data where it was cut when ``allow_cut`` (``stream_cut`` set),
    else raises; errors name the line reached: the one after the whole lines buffered.
    """

    def __init__(self, stream: Any, path: str, allow_cut: bool = False) -> None:
        self._stream = stream
        self._path = path
        self._allow_cut = allow_cut
        self.stream_cut = False  # a gzip stream ended inside a member
        self._buf = bytearray()
        self._start = 0  # unconsumed bytes are _buf[_start:_end]
        self._end = 0
        self._eof = False
        self._line_bytes = 0  # longest average line length seen, to size reads
        self.next_line = 1  # number of the next line to hand out
        self.unterminated = False  # the file's last line has no newline

    @property
    def at_end(self) -> bool:
        return self._eof and self._start >= self._end

    @property
    def buffered(self) -> int:
        """Bytes of buffer held (for tests of bounded memory)."""
        return len(self._buf)

    def _fill(self, want: int = 0) -> bool:
        """Read at least ``want`` more bytes (or a block); False when nothing was added."""
        if self._eof:
            return False
        buf, start, end = self._buf, self._start, self._end
        rest = end - start
        if start:
            buf[:rest] = buf[start:end]
            self._start, self._end = 0, rest
        size = max(_READ_SIZE, min(want, _MAX_READ_SIZE))
        if len(buf) < rest + size:
            buf.extend(bytes(rest + size - len(buf)))
        try:
            with memoryview(buf) as mv:
                got = self._stream.readinto(mv[rest : rest + size])
        except zlib.error as exc:
            raise CsvFormatError(
                f"corrupt gzip data ({exc})", path=self._path, line=self._line_reached(rest)
            ) from None
        except (EOFError, OSError) as exc:
            raise CsvFormatError(
                f"cannot read the file ({exc})", path=self._path, line=self._line_reached(rest)
            ) from None
        if not got:
            if getattr(self._stream, "cut", False):
                if not self._allow_cut:
                    raise CsvFormatError(
                        "the gzip stream is cut short (it ends without its end: a writer killed "
                        "before closing it?); read_csv(..., allow_torn_tail=True) reads every "
                        "whole row before the cut",
                        path=self._path,
                        line=self._line_reached(rest),
                    )
                self.stream_cut = True
            self._eof = True
            if rest and buf[rest - 1] != 10:
                buf[rest : rest + 1] = b"\n"  # last line without newline
                self._end = rest + 1
                self.unterminated = True
                return True
            return False
        self._end = rest + got
        return True

    def _line_reached(self, rest: int) -> int:
        """The line being read when the data stops: after the whole lines still buffered."""
        return self.next_line + self._buf.count(b"\n", 0, rest)

    def _skip_blank(self) -> None:
        """Drop blank lines at the front; error unless only blank lines follow to the end."""
        first_blank = None
        while True:
            if self._end - self._start < 2 and self._fill():
                continue
            head = bytes(self._buf[self._start : min(self._start + 2, self._end)])
            if head[:1] == b"\n" or head == b"\r\n":
                if first_blank is None:
                    first_blank = self.next_line
                self._start += 1 if head[:1] == b"\n" else 2
                self.next_line += 1
                continue
            break
        if first_blank is not None and self._start < self._end:
            raise CsvFormatError("empty line inside the data", path=self._path, line=first_blank)

    def take(self, k: int) -> tuple[memoryview, int, int]:
        """(chunk of up to ``k`` whole non-blank lines, their count, number of the first line).

        An empty chunk means the end of the file.
        """
        self._skip_blank()
        first = self.next_line
        buf = self._buf
        pos = self._start
        count = 0
        while count < k:
            j = buf.find(b"\n", pos, self._end)
            if j < 0:
                if self._end - pos > MAX_LINE_BYTES:
                    raise CsvFormatError(
                        f"line longer than {MAX_LINE_BYTES} bytes",
                        path=self._path,
                        line=first + count,
                    )
                shift = self._start
                more = self._fill((k - count) * self._line_bytes + self._line_bytes // 2)
                pos -= shift - self._start  # _fill moves the unconsumed bytes to the front
                buf = self._buf
                if not more:
                    break
                continue
            if j == pos or (j == pos + 1 and buf[pos] == 13):  # blank line: ends this chunk
                break
            pos = j + 1
            count += 1
        start = self._start
        self._start = pos
        self.next_line += count
        if count:
            self._line_bytes = max(self._line_bytes, (pos - start) // count)
        return memoryview(buf)[start:pos], count, first


def _frame_count_line(line: bytes) -> int | None:
    text = line.strip().rstrip(b",").strip()
    return int(text) if text.isdigit() else None


class TornRowWarning(UserWarning):
    """``allow_torn_tail=True`` read a file cut short: a last row cut short (a writer killed
    mid-row) was dropped, or a gzip stream ends without its end (a writer killed before closing
    it)."""


class CsvReader:
    """Iterator over FRAME_DTYPE batches of one capture CSV (what :func:`read_csv` returns).

    The header is read and checked when the reader is made. Attributes: ``path``,
    ``columns`` (the file's :class:`ColumnMap`), ``skeleton``, ``declared_frames`` (the
    frame-count first line, or None), ``rows_read``, ``torn_tail`` (a cut last row was
    dropped), ``stream_cut`` (a gzip stream ended without its end, set at the end of the data).
    Closes its file at the end, on error, or via ``close()`` / ``with``.
    """

    def __init__(
        self,
        path: PathLike,
        *,
        batch_size: int = 1024,
        skeleton: Skeleton | str | None = None,
        avatar: int = 0,
        check_count: bool = True,
        allow_torn_tail: bool = False,
    ) -> None:
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        self.path = str(path)
        self.batch_size = int(batch_size)
        self.avatar = int(avatar)
        self.check_count = check_count
        self.allow_torn_tail = allow_torn_tail
        self.torn_tail = False
        self._warned = False
        self._fast_rows = 0  # rows decoded by the fixed-layout paths so far
        self._layout: RowLayout | None = None  # the last layout learned from a row
        self.rows_read = 0
        self.declared_frames: int | None = None
        self._raw, stream = _open_bytes(path)
        self._closed = False
        try:
            self._lines = _Lines(stream, self.path, allow_cut=allow_torn_tail)
            self.columns = self._read_header(None if skeleton is None else get_skeleton(skeleton))
        except BaseException:
            self.close()
            raise
        self.skeleton = self.columns.skeleton
        self._trailing_comma = self._header_trailing_comma
        self._is_lost = self.columns.is_lost()

    # -- header ---------------------------------------------------------------------------------
    @property
    def stream_cut(self) -> bool:
        return self._lines.stream_cut

    def _take_header_line(self) -> tuple[bytes, int, int]:
        view, n, line = self._lines.take(1)
        lines = self._lines
        if lines.stream_cut and (n == 0 or (lines.unterminated and lines.at_end)):
            raise CsvFormatError(
                "the gzip stream is cut short before the end of the header",
                path=self.path,
                line=line,
            )
        return bytes(view), n, line

    def _read_header(self, skeleton: Skeleton | None) -> ColumnMap:
        chunk, n, line = self._take_header_line()
        if n == 0:
            raise CsvFormatError("empty file: no header", path=self.path, line=line)
        if chunk.startswith(_BOM):
            chunk = chunk[len(_BOM) :]
        count = _frame_count_line(chunk)
        if count is not None:
            self.declared_frames = count
            chunk, n, line = self._take_header_line()
            if n == 0:
                raise CsvFormatError(
                    "no header after the frame-count line", path=self.path, line=line
                )
        self.header_line = line
        try:
            text = chunk.rstrip(b"\r\n").decode("utf-8")
        except UnicodeDecodeError:
            raise CsvFormatError(
                "the header is not UTF-8 text", path=self.path, line=line
            ) from None
        names = [_unquote(x.strip()) for x in text.split(",")]
        self._header_trailing_comma = len(names) > 1 and names[-1] == ""
        if self._header_trailing_comma:
            names.pop()
        return map_header(names, skeleton=skeleton, path=self.path, line=line)

    # -- iteration ------------------------------------------------------------------------------
    def __iter__(self) -> CsvReader:
        return self

    def __next__(self) -> np.ndarray:
        if self._closed:
            raise StopIteration
        try:
            chunk, n, first = self._lines.take(self.batch_size)
            if n == 0:
                self._finish()
                raise StopIteration
            if self._cut_last_line(chunk, n):
                # a row cut short by a killed writer: drop it, say so in .torn_tail
                self._mark_torn()
                chunk = chunk[: bytes(chunk[:-1]).rfind(b"\n") + 1]
                n -= 1
                if n == 0:
                    self._finish()
                    raise StopIteration
            try:
                out = self._parse(chunk, n, first)
            except CsvFormatError as exc:
                if not self._torn(exc, first + n - 1):
                    raise
                self._mark_torn()
                chunk = chunk[: bytes(chunk[:-1]).rfind(b"\n") + 1]
                n -= 1
                if n == 0:
                    self._finish()
                    raise StopIteration from None
                out = self._parse(chunk, n, first)
        except BaseException:
            self.close()
            raise
        self.rows_read += n
        return out

    def _cut_last_line(self, chunk: memoryview, n: int) -> bool:
        """An unterminated last line, in a file of the writer's own rows, that is not one.

        (A cut inside the last number can leave text that parses: its length tells.)
        """
        if not (self.allow_torn_tail and self._lines.unterminated and self._lines.at_end):
            return False
        if self._lines.stream_cut:  # the cut is certain: an unterminated line is cut short
            return True
        start = bytes(chunk[:-1]).rfind(b"\n") + 1
        if self._fast_rows == 0:  # evidence from this chunk: its other rows are the writer's
            if start == 0 or self._fast(chunk[:start], n - 1) is None:
                return False
        last = bytes(chunk[start:])
        if parse_fixed(last, 1) is not None:
            return False
        try:
            return RowLayout(last).parse(last, 1) is None
        except ValueError:
            return True

    def _torn(self, exc: CsvFormatError, last_line: int) -> bool:
        return (
            self.allow_torn_tail
            and exc.line == last_line
            and self._lines.unterminated
            and self._lines.at_end
        )

    def _mark_torn(self) -> None:
        self.torn_tail = True
        self._warn_cut()

    def _warn_cut(self) -> None:
        if self._warned:
            return
        self._warned = True
        if self._lines.stream_cut:
            what = (
                "the gzip stream is cut short (a writer killed before closing it?): every whole "
                "row before the cut was read, "
            )
            what += "the cut last row was dropped" if self.torn_tail else "none was cut"
        else:
            what = "the last row is cut short (a writer killed mid-row?) and was dropped"
        warnings.warn(TornRowWarning(f"{self.path}: {what}"), stacklevel=5)

    def _finish(self) -> None:
        self.close()
        if self._lines.stream_cut:
            self._warn_cut()
        if (
            self.check_count
            and self.declared_frames is not None
            and self.declared_frames != self.rows_read
        ):
            raise CsvFormatError(
                f"the first line declares {self.declared_frames} frames but the file holds "
                f"{self.rows_read} rows",
                path=self.path,
                line=1,
            )

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._raw.close()

    def __enter__(self) -> CsvReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- parsing --------------------------------------------------------------------------------
    def _parse(self, chunk: memoryview, n: int, first: int) -> np.ndarray:
        if self.columns.canonical and not self._trailing_comma:
            out = self._fast(chunk, n)
            if out is not None:
                return out
            if n > 1 and (self._layout is not None or looks_fixed(chunk)):
                # Frame-No gaining a digit changes the row length: parse each run of equal length
                ends = np.flatnonzero(np.frombuffer(chunk, dtype=np.uint8) == 10)
                lengths = np.diff(ends, prepend=-1)
                cuts = np.flatnonzero(lengths[1:] != lengths[:-1]) + 1
                if len(ends) == n and 0 < len(cuts) <= 8:
                    parts = []
                    for a, b in itertools.pairwise([0, *cuts.tolist(), n]):
                        part = chunk[int(ends[a - 1]) + 1 if a else 0 : int(ends[b - 1]) + 1]
                        rows = self._fast(part, b - a)
                        if rows is None:
                            rows = self._parse_general(bytes(part), b - a, first + a)
                        parts.append(rows)
                    return np.concatenate(parts)
        return self._parse_general(bytes(chunk), n, first)

    def _fast(self, chunk: memoryview, n: int) -> np.ndarray | None:
        """Rows in the writer's own layouts, decoded by byte arithmetic; None if they are not."""
        out = parse_fixed(chunk, n)
        if out is None and self._layout is not None:
            out = self._layout.parse(chunk, n)
        if out is None:
            newline = bytes(chunk[:_LAYOUT_PROBE]).find(b"\n")
            if newline < 0:
                return None
            try:
                layout = RowLayout(bytes(chunk[: newline + 1]))
            except ValueError:
                return None
            out = layout.parse(chunk, n)
            if out is None:
                return None
            self._layout = layout
        out["avatar"] = self.avatar
        self._fast_rows += n
        return out

    def _parse_general(self, chunk: bytes, n: int, first: int) -> np.ndarray:
        vals = self._parse_numpy(chunk, n)
        if vals is not None:
            out = self._records(vals, None)
            if out is not None:
                return out
        frames, vals = self._parse_slow(chunk, n, first)
        out = self._records(vals, frames)
        if out is None:  # the slow pass checks everything the vectorised checks do
            raise AssertionError("CSV checks disagree")  # pragma: no cover
        return out

    def _parse_numpy(self, chunk: bytes, n: int) -> np.ndarray | None:
        """The chunk as an (n, columns) float64 array via numpy's C parser; None if it fails."""
        text = chunk
        if b"\r" in text:
            text = text.replace(b"\r\n", b"\n")
        if self._trailing_comma:
            text = text.replace(b",\n", b"\n")
        vals = _loadtxt(text)
        if vals is None:
            # empty Lost fields (unknown): Python converters for those 59 columns only
            vals = _loadtxt(text, {int(j): _lost_field for j in self.columns.lost})
        if vals is None or vals.shape != (n, self.columns.n_columns):
            return None
        return vals

    def _records(self, vals: np.ndarray, frames: np.ndarray | None) -> np.ndarray | None:
        """FRAME_DTYPE records from parsed values; None when a value breaks a rule."""
        cm = self.columns
        n = len(vals)
        out = np.zeros(n, dtype=FRAME_DTYPE)
        if cm.frame is None:
            out["frame"] = np.arange(self.rows_read, self.rows_read + n)
        elif frames is not None:
            out["frame"] = frames
        else:
            f = vals[:, cm.frame]
            if not ((f >= 0) & (f <= 2.0**53) & (np.floor(f) == f)).all():
                return None
            out["frame"] = f
        if cm.segment_base is not None:  # the dataset's column order: views, no gathers
            seg = vals[:, cm.segment_base :].reshape(n, N_SEGMENTS, COLUMNS_PER_SEGMENT)
            lost, fl = seg[:, :, 0], seg[:, :, 1:]
        else:
            lost, fl = vals[:, cm.lost], vals[:, cm.floats]
        unknown = lost == _EMPTY_VALUE
        if not ((lost == 0) | (lost == 1) | unknown).all():
            return None
        out["lost"] = np.where(unknown, LOST_UNKNOWN, lost)
        with np.errstate(over="ignore"):
            for name, first, count in FIELD_SLICES:
                src = fl[:, :, first : first + count]
                out[name] = src
                inf = np.isinf(out[name])
                if inf.any() and np.isfinite(src[inf]).any():
                    return None  # a finite value beyond float32
        out["avatar"] = self.avatar
        return out

    def _parse_slow(self, chunk: bytes, n: int, first: int) -> tuple[np.ndarray | None, np.ndarray]:
        """Line by line, field by field: raises CsvFormatError at the first bad field."""
        cm = self.columns
        ncols = cm.n_columns
        vals = np.empty((n, ncols), dtype=np.float64)
        frames = np.empty(n, dtype=np.int64) if cm.frame is not None else None
        is_lost = self._is_lost
        lines = chunk.split(b"\n")
        for i in range(n):
            line_no = first + i
            line = lines[i]
            if line.endswith(b"\r"):
                line = line[:-1]
            if self._trailing_comma and line.endswith(b","):
                line = line[:-1]
            fields = line.split(b",")
            if len(fields) != ncols:
                short = len(fields) < ncols
                col = len(fields) if short else ncols
                raise CsvFormatError(
                    f"{'short' if short else 'long'} row: {len(fields)} fields, the header has "
                    f"{ncols}",
                    path=self.path,
                    line=line_no,
                    column=cm.name(col),
                )
            row = vals[i]
            for j, raw in enumerate(fields):
                text = raw.strip()
                if j == cm.frame:
                    frames[i] = self._frame_value(text, line_no, j)  # type: ignore[index]
                    row[j] = 0.0
                elif is_lost[j]:
                    row[j] = self._lost_value(text, line_no, j)
                else:
                    row[j] = self._float_value(text, line_no, j)
        return frames, vals

    def _error(self, message: str, line: int, column: int) -> CsvFormatError:
        return CsvFormatError(message, path=self.path, line=line, column=self.columns.name(column))

    def _frame_value(self, text: bytes, line: int, j: int) -> int:
        if text.isdigit():
            return int(text)
        if _FLOAT_RE.fullmatch(text):
            v = float(text)
            if v >= 0 and v.is_integer():
                return int(v)
        what = "empty" if not text else repr(text.decode("utf-8", "replace"))
        raise self._error(f"Frame-No must be a non-negative integer, got {what}", line, j)

    def _lost_value(self, text: bytes, line: int, j: int) -> float:
        if not text:
            return _EMPTY_VALUE
        if _FLOAT_RE.fullmatch(text) and float(text) in (0.0, 1.0):
            return float(text)
        raise self._error(
            f"Lost must be 0 or 1 (or empty: unknown), got {text.decode('utf-8', 'replace')!r}",
            line,
            j,
        )

    def _float_value(self, text: bytes, line: int, j: int) -> float:
        if not text:
            raise self._error("empty value", line, j)
        if not _FLOAT_RE.fullmatch(text):
            raise self._error(f"non-numeric value {text.decode('utf-8', 'replace')!r}", line, j)
        v = float(text)
        if _F32_OVERFLOW <= abs(v) < float("inf"):
            raise self._error(f"value {text.decode()} is beyond the float32 range", line, j)
        return v


def _unquote(name: str) -> str:
    if len(name) >= 2 and name[0] == name[-1] == '"':
        return name[1:-1].strip()
    return name


def _lost_field(text: str) -> float:
    """Lost as loadtxt converter: empty is unknown; anything odd fails the 0/1 check later."""
    v = _LOST_TEXT.get(text.strip())
    if v is not None:
        return v
    try:
        return float(text)
    except ValueError:
        return 2.0


_LOST_TEXT = {"0": 0.0, "1": 1.0, "": _EMPTY_VALUE}


def _loadtxt(text: bytes, converters: dict | None = None) -> np.ndarray | None:
    try:
        return np.loadtxt(
            io.BytesIO(text),
            delimiter=",",
            comments=None,
            dtype=np.float64,
            ndmin=2,
            encoding="latin-1",
            converters=converters,
        )
    except ValueError:
        return None


def read_csv(
    path: PathLike,
    *,
    batch_size: int = 1024,
    skeleton: Skeleton | str | None = None,
    avatar: int = 0,
    check_count: bool = True,
    allow_torn_tail: bool = False,
) -> CsvReader:
    """Stream a capture CSV (``.csv`` or gzip) as FRAME_DTYPE batches of at most ``batch_size``.

    ``skeleton``: the segment names to expect (default: LEGACY if the header names Spine3 and
    no Neck1, else AXIS_STUDIO). ``avatar`` goes into every record's avatar field.
    ``check_count``: compare Axis Studio's frame-count first line with the rows read (raises
    at the end of the file on a mismatch). ``allow_torn_tail``: a last line without newline
    that does not parse, or that breaks the writer's fixed layout the rows before it follow, is
    dropped (``reader.torn_tail`` becomes True) instead of raising: what a writer killed
    mid-write (SIGKILL, power loss) leaves; no writer can prevent that for rows longer than a
    page. A gzip stream cut anywhere (no gzip end: a writer killed before closing, a full disk,
    ``head -c``) gives every whole row it holds and drops an unterminated last line, with a
    TornRowWarning (``reader.stream_cut``); without ``allow_torn_tail`` it is an error at the
    line where the data stops. Corrupt gzip data (a bad deflate block, CRC or length) is always
    an error naming the line reached. The header is checked before this returns.
    """
    return CsvReader(
        path,
        batch_size=batch_size,
        skeleton=skeleton,
        avatar=avatar,
        check_count=check_count,
        allow_torn_tail=allow_torn_tail,
    )


# ---- writing ---------------------------------------------------------------------------------


class _WriteAll:
    """What GzipFile writes to: it ignores how much a raw write took, which on a short write (a
    full disk) would leave a hole in the deflate stream, and nothing after it would inflate."""

    def __init__(self, writer: CsvWriter) -> None:
        self._writer = writer

    def write(self, data: Any) -> int:
        self._writer._write_all(data)
        return memoryview(data).nbytes

    def flush(self) -> None:
        pass


class CsvWriter:
    """Append FRAME_DTYPE batches to a capture CSV; ``.gz`` paths are gzip-compressed.

    Rows are only handed to the OS whole: records are formatted in blocks of up to 256 (small
    writes are gathered first) and written in whole-row buffers of about 1 MiB.
    ``flush(fsync=False)`` formats and hands over everything written so far (and, with
    ``fsync``, gets it to the disk), so a reader then sees only complete rows. A process killed
    *during* a write can still leave a cut last row (rows are longer than the page the kernel
    writes atomically): ``read_csv(..., allow_torn_tail=True)`` drops it. A ``.gz`` stream gets
    a zlib sync flush (Z_SYNC_FLUSH) at each ``flush``: the file, although it has no gzip end
    until ``close``, inflates up to the last flushed row (about 20 bytes a flush; a full flush or
    a gzip member per flush would only cost more, for nothing a reader needs).
    A write the OS refuses (a full disk) raises, and ends the file there: nothing more is written
    to it, not at ``close`` either, so that it reads back as a cut file does.
    ``compresslevel`` defaults to 1 for ``.gz``: level 6 formats+compresses only ~600 rows/s
    here, too slow to record 10 performers at 240 Hz.
    An existing file raises FileExistsError unless ``overwrite``. Not thread-safe: use one
    writer from one thread (a recorder's writer thread, off the event loop).
    """

    _BUFFER_BYTES = 1 << 20
    #: Rows formatted at a time: bounds the temporaries (~20 KB a row) whatever ``write`` gets.
    _ROWS_PER_FORMAT = 256

    def __init__(
        self,
        path: PathLike,
        *,
        overwrite: bool = False,
        skeleton: Skeleton | str = AXIS_STUDIO,
        compresslevel: int = 1,
    ) -> None:
        self.path = Path(path)
        self.skeleton = get_skeleton(skeleton)
        self.frames_written = 0
        self._raw = open(self.path, "wb" if overwrite else "xb", buffering=0)
        self._broken: OSError | None = None  # a write to the file failed: nothing more goes
        self._gz: gzip.GzipFile | None = None
        if is_compressed_name(self.path):  # the name asks for gzip (the kinds table says)
            # no name and mtime 0 in the gzip header: same frames, same bytes
            self._gz = gzip.GzipFile(
                filename="", mode="wb", fileobj=_WriteAll(self), compresslevel=compresslevel,
                mtime=0,
            )
        self._pending: list[Any] = []
        self._pending_bytes = 0
        self._drained_bytes = 0  # text handed to the file (or to gzip) so far
        self._hold = np.empty(self._ROWS_PER_FORMAT, dtype=FRAME_DTYPE)
        self._held = 0
        self._closed = False
        header = np.frombuffer(header_line(self.skeleton), dtype=np.uint8)
        self._header_bytes = header.nbytes
        self._append(header)

    def write(self, frames: np.ndarray) -> None:
        """Format and queue whole rows (written out once about 1 MiB is pending)."""
        if self._closed:
            raise ValueError("write to a closed CsvWriter")
        batch = as_frames(frames)
        if len(batch):
            check_writable(batch)  # fail in the caller's write, not in a later flush
        cap = self._ROWS_PER_FORMAT
        i = 0
        while i < len(batch):
            if self._held == 0 and len(batch) - i >= cap:  # whole blocks: no copy
                self._append(format_rows(batch[i : i + cap]))
                i += cap
            else:  # small writes are gathered so that formatting runs on blocks
                k = min(cap - self._held, len(batch) - i)
                self._hold[self._held : self._held + k] = batch[i : i + k]
                self._held += k
                i += k
                if self._held == cap:
                    self._format_held()
        self.frames_written += len(batch)

    def _format_held(self) -> None:
        if self._held:
            self._append(format_rows(self._hold[: self._held]))
            self._held = 0

    def _append(self, rows: np.ndarray) -> None:
        self._pending.append(rows)
        self._pending_bytes += rows.nbytes
        if self._pending_bytes >= self._BUFFER_BYTES:
            self._drain()

    def _drain(self) -> None:
        self._drained_bytes += self._pending_bytes
        pending, self._pending, self._pending_bytes = self._pending, [], 0
        for rows in pending:
            if self._gz is not None:
                self._gz.write(rows)
            else:
                self._write_all(rows)

    def _write_all(self, data: Any) -> None:
        """Every byte to the file: a raw write may take only a part (a disk filling up).

        After a write failed (ENOSPC, EIO) nothing more goes to the file, not even at close:
        what followed a lost part would be a torn row in the middle of a .csv, or a hole no
        reader inflates past in a .gz. The file ends where the failure cut it.
        """
        if self._broken is not None:
            raise OSError(f"{self.path}: an earlier write failed ({self._broken}); not written")
        view = memoryview(data).cast("B")
        try:
            while view:
                done = self._raw.write(view)
                view = view[done:]
        except OSError as exc:
            self._broken = exc
            raise

    @property
    def size_estimate(self) -> int:
        """Bytes the file holds once the rows written so far are flushed: what is on disk, plus
        the text still held, compressed at the ratio so far for ``.gz`` (an estimate that
        ``record --split-size`` decides by)."""
        if self._closed:
            return self.path.stat().st_size
        if self._held and self._held == self.frames_written:
            self._format_held()  # no row formatted yet: their length depends on the values
        on_disk = self._raw.tell()
        held = self._pending_bytes
        if self._held:
            text = self._drained_bytes + self._pending_bytes - self._header_bytes
            held += self._held * text // (self.frames_written - self._held)
        if self._gz is not None:
            ratio = on_disk / self._drained_bytes if self._drained_bytes and on_disk else 0.25
            held = int(held * ratio)
        return on_disk + held

    def flush(self, fsync: bool = False) -> None:
        """Hand every whole row written so far to the OS (a gzip stream gets a sync flush)."""
        if self._closed:
            return
        self._format_held()
        self._drain()
        if self._gz is not None:
            self._gz.flush(zlib.Z_SYNC_FLUSH)  # decodable up to here, before any gzip end
        if fsync:
            os.fsync(self._raw.fileno())

    def close(self) -> None:
        if self._closed:
            return
        try:
            if self._broken is None:
                self._format_held()
                self._drain()
                if self._gz is not None:
                    self._gz.close()
        finally:
            self._closed = True
            if self._gz is not None and self._broken is not None:
                with contextlib.suppress(OSError):
                    self._gz.close()  # writes nothing now: only so that it never tries again
            self._raw.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> CsvWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_csv(
    path: PathLike,
    frames: np.ndarray | Iterable[np.ndarray],
    *,
    skeleton: Skeleton | str = AXIS_STUDIO,
    overwrite: bool = False,
    compresslevel: int = 6,
) -> int:
    """Write records (one array, or an iterable of batches) as a capture CSV; returns the count.

    An existing file raises FileExistsError unless ``overwrite``. ``.gz`` paths are compressed
    at ``compresslevel`` 6 here (an offline write: smaller files over speed).
    """
    batches: Iterable[np.ndarray]
    if isinstance(frames, np.ndarray | np.void):
        batches = (frames,)
    else:
        batches = frames
    with CsvWriter(path, overwrite=overwrite, skeleton=skeleton, compresslevel=compresslevel) as w:
        for batch in batches:
            w.write(batch)
        return w.frames_written


def csv_info(
    path: PathLike, *, rate_hz: float | None = None, skeleton: Skeleton | str | None = None
) -> dict[str, Any]:
    """Summary of a capture (streams it): see :func:`mocapstream.capture.csv_info.csv_info`."""
    from .csv_info import csv_info as _csv_info

    return _csv_info(path, rate_hz=rate_hz, skeleton=skeleton)


__all__ = ["CsvReader", "CsvWriter", "TornRowWarning", "csv_info", "read_csv", "write_csv"]
