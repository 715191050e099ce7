"""Lossless captures in MCAP (https://mcap.dev), the container rosbag2 and Foxglove use.

Layout, so that any MCAP tool can list and read a capture:

- one channel per avatar, topic ``/avatar/<index>``, message encoding ``MESSAGE_ENCODING``,
  channel metadata ``{"avatar": "<index>", "name": "<avatar name>"}``;
- one schema, name ``SCHEMA_NAME``, encoding ``SCHEMA_ENCODING`` (a custom encoding: the messages
  are neither JSON nor protobuf, so claiming a well-known one would mislead decoders). Its data is
  JSON: ``{"format": "mocapstream.frame", "version": 1, "byteorder": "little", "itemsize": 4808,
  "descr": <numpy array-protocol descr of FRAME_DTYPE>}``;
- each message is one frame's ``FRAME_DTYPE`` record as its raw 4808 bytes, log time and
  publish time = the receive wall time (ns since the Unix epoch; when a frame has none, see
  ``McapWriter``), sequence = frame number mod 2**32;
- a metadata record ``mocapstream.session`` (source address, wire format, skeleton, software
  version, ...) written first, and ``mocapstream.summary`` (frames per avatar, loss counters)
  written on close.

Chunks and crash safety: the file is chunked with CRCs (the ``mcap`` package's public
``Writer``): ``McapWriter.flush()`` - which the recorder calls at least every flush interval -
closes the chunk in progress and hands it to the OS, so a SIGKILL keeps every chunk up to the
last flush (a chunk also closes once it exceeds ``CHUNK_SIZE``, 1 MiB). Chunks are compressed
with ``compression`` (``none``, the default; ``zstd`` or ``lz4``), also written in the session
metadata. A file cut short has no summary or footer: ``read_mcap`` streams every whole chunk and
then reports that the file was not closed (``McapNotClosedWarning``, or ``McapNotClosed`` with
``strict=True``).

Integrity checks on read (any MCAP file): each chunk's uncompressed CRC (when not 0), its size
and that it decompresses and parses; the data-section CRC in the DataEnd record and the summary
CRC in the footer (when not 0); a record of a closed file that runs past its end. A failure
raises ``McapFormatError`` naming the byte offset of the chunk / record (``.offset``). With
``skip_damaged=True`` damaged chunks are skipped instead and listed in ``McapCapture.damage``
(offset, reason, and the frames lost, from the message index records after the chunk);
``damage_text()`` says it in words. The data-section CRC covers records outside chunks too
(metadata, unchunked messages), so for an unchunked file a mismatch is only known at the end,
after its frames were read. Schemas and channels come from the summary section when the file is
closed, so a damaged chunk that held a channel's definition costs only its own frames.
"""

from __future__ import annotations

import io
import json
import mmap
import os
import struct
import time
import warnings
import zlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Footer, Header, Metadata, Schema
from mcap.writer import CompressionType, IndexType, Writer

from ..errors import MocapstreamError
from ..record import FRAME_DTYPE, as_frames
from ..skeleton import N_SEGMENTS

#: Version of our schema's layout; a reader refuses newer versions by name.
MCAP_FORMAT_VERSION = 1
SCHEMA_NAME = "mocapstream.Frame"
SCHEMA_ENCODING = "mocapstream.numpy-dtype"
MESSAGE_ENCODING = "mocapstream.frame"
SESSION_METADATA = "mocapstream.session"
SUMMARY_METADATA = "mocapstream.summary"
MAGIC = b"\x89MCAP0\r\n"

#: Chunk compressions a recording can use (``--compression``); "none" writes plain chunks.
COMPRESSIONS = ("none", "zstd", "lz4")
DEFAULT_COMPRESSION = "none"
#: A chunk closes at every flush, or earlier once it holds this many bytes.
CHUNK_SIZE = 1 << 20
_COMPRESSION_TYPES = {
    "none": CompressionType.NONE,
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
}

_ITEMSIZE = FRAME_DTYPE.itemsize
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end time, uncompressed size, CRC, name length
_FOOTER_BODY = struct.Struct("<QQI")  # summary start, summary offset start, summary CRC
_MSG_INDEX_HEAD = struct.Struct("<HI")  # channel id, bytes of (time, offset) pairs
_RAW = np.dtype((np.void, _ITEMSIZE))
#: A Message record holding one frame: opcode, length, channel, sequence, 2 times, then the frame.
_MSG_RECORD = np.dtype({"names": ["data"], "formats": [_RAW], "offsets": [31],
                        "itemsize": 31 + _ITEMSIZE})
#: The head of such a record: opcode, length, channel.
_MSG_HEAD_VIEW = np.dtype({"names": ["opcode", "length", "channel"],
                           "formats": ["u1", "<u8", "<u2"], "offsets": [0, 1, 9],
                           "itemsize": 31 + _ITEMSIZE})
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


def schema_data() -> bytes:
    return json.dumps(
        {
            "format": "mocapstream.frame",
            "version": MCAP_FORMAT_VERSION,
            "byteorder": "little",
            "itemsize": _ITEMSIZE,
            "descr": np.lib.format.dtype_to_descr(FRAME_DTYPE),
        },
        separators=(",", ":"),
    ).encode()


def avatar_topic(avatar: int) -> str:
    return f"/avatar/{int(avatar)}"


class McapFormatError(MocapstreamError, ValueError):
    """An MCAP file whose frames we cannot read (bad magic, newer schema, bad size) or that is
    damaged (a chunk or section whose CRC does not match, a chunk that does not decode);
    ``offset`` is the byte offset of the damaged record when known."""

    def __init__(
        self, message: str, offset: int | None = None, *, skippable: bool = False
    ) -> None:
        super().__init__(message)
        self.offset = offset
        #: ``skip_damaged=True`` (``--skip-damaged``) would read on past this damage.
        self.skippable = skippable


class McapNotClosed(MocapstreamError):
    """The file ends without a footer: the recorder was killed or the file is still open."""


class McapNotClosedWarning(UserWarning):
    """Same as ``McapNotClosed``, as a warning: every whole message was still read."""


def _version_text() -> str:
    try:
        from .. import __version__
    except ImportError:  # pragma: no cover
        __version__ = "unknown"
    return f"mocapstream {__version__}"


class McapWriter:
    """Write frames to an MCAP capture; ``write(frames)``, ``flush()``, ``close()``.

    Chunked with CRCs through the ``mcap`` package's public ``Writer``: every ``flush()`` closes
    the chunk in progress and hands it to the OS, so a killed recorder keeps every frame up to
    its last flush (a chunk also closes when it exceeds ``chunk_size`` bytes). ``compression``
    is ``"none"`` (default), ``"zstd"`` or ``"lz4"``, per chunk; it is also written in the
    session metadata.

    Log time is the frame's ``recv_wall_ns``. A frame without one (0: converted from a CSV, or
    synthetic) gets ``fallback_rate_hz`` spacing from the writer's start time when that is given,
    else the wall time when it was written, so log times stay meaningful and non-decreasing.
    An existing ``path`` is refused unless ``overwrite=True``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, str] | None = None,
        names: Mapping[int, str] | None = None,
        overwrite: bool = False,
        fallback_rate_hz: float | None = None,
        compression: str = DEFAULT_COMPRESSION,
        chunk_size: int = CHUNK_SIZE,
    ) -> None:
        if compression not in _COMPRESSION_TYPES:
            raise ValueError(
                f"unknown MCAP compression {compression!r}: expected one of "
                + ", ".join(COMPRESSIONS)
            )
        self.path = Path(path)
        self.compression = compression
        self._file = open(self.path, "wb" if overwrite else "xb")
        self._w = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=_COMPRESSION_TYPES[compression],
            index_types=IndexType.ALL,
            use_chunking=True,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._chunk_size = chunk_size
        self._pending = 0  # record bytes written since the last flush (for ``size_estimate``)
        self._tell_at_flush = 0
        self._w.start(profile="", library=_version_text())
        self._schema = self._w.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, schema_data())
        self._channels: dict[int, int] = {}
        self._names = dict(names or {})
        self.frames_written = 0
        self.per_avatar: dict[int, int] = {}
        self._start_ns = time.time_ns()
        self._rate = fallback_rate_hz
        self._first_frame: int | None = None
        self._closed = False
        session = {
            "software": _version_text(),
            "format_version": str(MCAP_FORMAT_VERSION),
            "record_dtype_itemsize": str(_ITEMSIZE),
            "created_wall_ns": str(self._start_ns),
            "compression": compression,
        }
        session.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._w.add_metadata(SESSION_METADATA, session)
        self._file.flush()

    def _channel(self, avatar: int) -> int:
        ch = self._channels.get(avatar)
        if ch is None:
            ch = self._w.register_channel(
                avatar_topic(avatar),
                MESSAGE_ENCODING,
                self._schema,
                {"avatar": str(avatar), "name": self._names.get(avatar, "")},
            )
            self._channels[avatar] = ch
        return ch

    def set_name(self, avatar: int, name: str) -> None:
        """Name an avatar before its first frame (channel metadata is written once)."""
        self._names.setdefault(int(avatar), name)

    def _log_times(self, arr: np.ndarray) -> np.ndarray:
        walls = arr["recv_wall_ns"]
        if len(walls) and walls.min() > 0:
            times = walls
        else:
            times = walls.copy()
            missing = times <= 0
            if self._rate:
                if self._first_frame is None:
                    self._first_frame = int(arr["frame"][0])
                rel = (arr["frame"][missing] - self._first_frame).astype(np.float64)
                times[missing] = self._start_ns + np.round(
                    np.maximum(rel, 0) * (1e9 / self._rate)
                ).astype(np.int64)
            else:
                times[missing] = time.time_ns()
        return times

    def write(self, frames: np.ndarray | np.void) -> int:
        """Append frames (any avatars, in order); returns how many were written."""
        arr = as_frames(frames)
        n = len(arr)
        if n == 0:
            return 0
        if not arr.flags.c_contiguous:
            arr = np.ascontiguousarray(arr)
        times = self._log_times(arr).tolist()
        seqs = (arr["frame"] & 0xFFFFFFFF).tolist()
        avatars = arr["avatar"]
        a0 = int(avatars[0])
        if n == 1 or not np.any(avatars != a0):
            chans: list[int] = [self._channel(a0)] * n
            self.per_avatar[a0] = self.per_avatar.get(a0, 0) + n
        else:
            uniq, inverse, counts = np.unique(avatars, return_inverse=True, return_counts=True)
            ids = np.array([self._channel(int(a)) for a in uniq], dtype=np.uint16)
            chans = ids[inverse].tolist()
            for a, c in zip(uniq.tolist(), counts.tolist(), strict=True):
                self.per_avatar[a] = self.per_avatar.get(a, 0) + c
        raw = memoryview(arr.view(np.uint8).reshape(-1))
        add = self._w.add_message
        for i in range(n):
            t = times[i]
            add(chans[i], t, raw[i * _ITEMSIZE : (i + 1) * _ITEMSIZE], t, seqs[i])
        self.frames_written += n
        self._pending += n * (31 + _ITEMSIZE)
        return n

    @property
    def size_estimate(self) -> int:
        """Bytes the file holds once what was written so far is flushed: what is on disk, plus
        the chunk in progress counted uncompressed (``record --split-size`` decides by it)."""
        if self._closed:
            return self.path.stat().st_size
        tell = self._file.tell()
        pending = self._pending
        if tell != self._tell_at_flush:  # chunks closed on their own (chunk_size) since
            pending %= self._chunk_size
        return tell + pending

    def flush(self, fsync: bool = False) -> None:
        """Close the chunk in progress and hand it to the OS (whole, CRC-checked chunks only)."""
        self._w.flush()
        self._pending = 0
        self._tell_at_flush = self._file.tell()
        if fsync:
            os.fsync(self._file.fileno())

    def close(self, summary: Mapping[str, object] | None = None) -> None:
        """Write the summary metadata, indexes and footer; the file is then 'closed' for readers."""
        if self._closed:
            return
        self._closed = True
        info = {
            "frames": str(self.frames_written),
            "per_avatar": json.dumps({str(k): v for k, v in sorted(self.per_avatar.items())}),
        }
        info.update(
            {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in (summary or {}).items()}
        )
        self._w.flush()  # the last chunk, then the summary metadata after it
        self._w.add_metadata(SUMMARY_METADATA, info)
        self._w.finish()
        self._file.close()

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class ChannelInfo:
    id: int
    topic: str
    avatar: int | None
    name: str
    ours: bool
    messages: int = 0


@dataclass
class Damage:
    """One damaged part of a file: ``what`` is ``"chunk"``, ``"data section"`` or ``"summary"``;
    ``offset`` the byte offset of its record; ``messages`` how many of our messages a skipped
    chunk held (from the message index records after it; None when it has none)."""

    what: str
    offset: int
    reason: str
    messages: int | None = None

    def as_dict(self) -> dict:
        return {"what": self.what, "offset": self.offset, "reason": self.reason,
                "messages": self.messages}


@dataclass
class McapCapture:
    """What a read found: metadata by name, channels, integrity, and whether it was closed."""

    path: Path
    library: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    messages: int = 0
    skipped_messages: int = 0  # on channels that are not ours
    orphan_messages: int = 0  # on channels never defined (their chunk was damaged)
    closed: bool | None = None  # None until the read reached the end
    torn_bytes: int = 0  # bytes of a record cut short at the end
    chunks: int = 0  # chunks read whole
    chunks_with_crc: int = 0
    compressions: set[str] = field(default_factory=set)
    data_crc: str = "absent"  # "ok", "mismatch" or "absent" (0 or no DataEnd record)
    summary_crc: str = "absent"
    damage: list[Damage] = field(default_factory=list)  # what ``skip_damaged`` skipped

    @property
    def session(self) -> dict[str, str]:
        return self.metadata.get(SESSION_METADATA, {})

    @property
    def damaged_chunks(self) -> int:
        return sum(1 for d in self.damage if d.what == "chunk")

    @property
    def messages_lost(self) -> int | None:
        """Messages in skipped chunks; None when a skipped chunk had no message index."""
        counts = [d.messages for d in self.damage if d.what == "chunk"]
        return None if None in counts else sum(counts)  # type: ignore[arg-type]

    def damage_summary(self) -> dict:
        """The damage as JSON: chunk count, messages lost, and every damaged part."""
        return {
            "chunks": self.damaged_chunks,
            "messages_lost": self.messages_lost,
            "orphan_messages": self.orphan_messages,
            "parts": [d.as_dict() for d in self.damage],
        }

    def damage_text(self) -> str:
        """The damage in words, for stderr; "" when there is none."""
        if not self.damage and not self.orphan_messages:
            return ""
        parts = []
        n = self.damaged_chunks
        if n:
            lost = self.messages_lost
            at = ", ".join(str(d.offset) for d in self.damage if d.what == "chunk")
            parts.append(
                f"skipped {n} damaged chunk{'s' if n != 1 else ''} (at byte{'s' if n != 1 else ''}"
                f" {at}; {'an unknown number of' if lost is None else lost} frames lost)"
            )
        for d in self.damage:
            if d.what != "chunk":
                parts.append(f"{d.what} damaged at byte {d.offset} ({d.reason})")
        if self.orphan_messages:
            parts.append(f"{self.orphan_messages} messages on channels whose definition was lost")
        return f"{self.path}: " + "; ".join(parts)

    def batches(
        self, batch_size: int = 1024, *, strict: bool = False, skip_damaged: bool = False
    ) -> Iterator[np.ndarray]:
        """Stream the frames as ``FRAME_DTYPE`` batches, in file order.

        A damaged chunk (CRC mismatch, undecodable) raises ``McapFormatError`` naming its byte
        offset; with ``skip_damaged`` it is skipped and recorded in ``damage`` instead.
        """
        yield from _read(self, batch_size, strict, skip_damaged)


def open_mcap(path: str | os.PathLike[str]) -> McapCapture:
    """A capture to read with ``.batches()``; metadata fills in as the read goes."""
    return McapCapture(path=Path(path))


def read_mcap(
    path: str | os.PathLike[str],
    *,
    batch_size: int = 1024,
    strict: bool = False,
    skip_damaged: bool = False,
) -> Iterator[np.ndarray]:
    """Every frame of an MCAP capture as ``FRAME_DTYPE`` batches (any avatars, file order).

    A file that was not closed (killed recorder) yields every whole chunk / message, then warns
    with ``McapNotClosedWarning`` (raises ``McapNotClosed`` when ``strict``). A damaged chunk
    or CRC raises ``McapFormatError``; ``skip_damaged`` skips damaged chunks (``open_mcap``
    then ``.batches()`` says which, in ``McapCapture.damage``).
    """
    yield from open_mcap(path).batches(batch_size, strict=strict, skip_damaged=skip_damaged)


def _check_schema(schema: Schema, path: Path) -> bool:
    if schema.name != SCHEMA_NAME or schema.encoding != SCHEMA_ENCODING:
        return False
    try:
        spec = json.loads(schema.data)
        version = int(spec["version"])
        itemsize = int(spec["itemsize"])
    except (ValueError, KeyError, TypeError):
        raise McapFormatError(f"{path}: schema {SCHEMA_NAME} has unreadable data") from None
    if version != MCAP_FORMAT_VERSION:
        raise McapFormatError(
            f"{path}: capture format version {version} is not supported: this mocapstream "
            f"reads version {MCAP_FORMAT_VERSION}"
        )
    if itemsize != _ITEMSIZE or spec.get("byteorder", "little") != "little":
        raise McapFormatError(f"{path}: records of {itemsize} bytes, expected {_ITEMSIZE}")
    return True


class _Damaged(Exception):
    """Inside the reader: the chunk being read is damaged (why)."""


#: What a corrupt record body makes the mcap record parsers (or ours) raise.
_PARSE_ERRORS = (McapError, UnicodeDecodeError, ValueError, struct.error, KeyError, IndexError,
                 OverflowError, EOFError)


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    try:
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame

            # bounded like zstd: a forged chunk cannot make the reader allocate past its size
            d = lz4.frame.LZ4FrameDecompressor()
            out = d.decompress(data, max_length=size + 1)
            whole = d.eof
    except Exception as exc:  # each library raises its own kinds on corrupt input
        raise _Damaged(f"{compression} data does not decompress: {exc}") from None
    if compression == "lz4":
        if len(out) > size or not whole:
            raise _Damaged(f"lz4 data holds more than the {size} bytes the chunk states")
        return out
    raise _Damaged(f"unsupported chunk compression {compression!r}")


def _chunk_data(mm: mmap.mmap, start: int, end: int) -> tuple[bytes, str, int]:
    """A Chunk record's uncompressed records, checked against its size and CRC."""
    if end - start < _CHUNK_HEAD.size + 8:
        raise _Damaged("chunk record too short")
    _t0, _t1, usize, crc, clen = _CHUNK_HEAD.unpack_from(mm, start)
    p = start + _CHUNK_HEAD.size
    if p + clen + 8 > end:
        raise _Damaged("compression name runs past the record")
    try:
        compression = mm[p : p + clen].decode()
    except UnicodeDecodeError:
        raise _Damaged("compression name is not text") from None
    p += clen
    (rlen,) = _U64.unpack_from(mm, p)
    p += 8
    if p + rlen > end:
        raise _Damaged(f"records ({rlen} bytes) run past the record")
    data = _decompress(compression, mm[p : p + rlen], usize)
    if len(data) != usize:
        raise _Damaged(f"{len(data)} bytes uncompressed, the chunk says {usize}")
    if crc:
        got = zlib.crc32(data)
        if got != crc:
            raise _Damaged(f"CRC mismatch (stored {crc:#010x}, computed {got:#010x})")
    return data, compression, crc


def _read(
    cap: McapCapture, batch_size: int, strict: bool, skip_damaged: bool
) -> Iterator[np.ndarray]:
    path = cap.path
    cap.damage = []
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC):
            if size == 0 or MAGIC.startswith(f.read()):
                cap.closed = False
                _not_closed(cap, strict)
                return
            raise McapFormatError(f"{path}: not an MCAP file (bad magic)")
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        if mm[: len(MAGIC)] != MAGIC:
            raise McapFormatError(f"{path}: not an MCAP file (bad magic)")
        ours: dict[int, bool] = {}  # schema id -> ours
        channel_ours: dict[int, bool] = {}
        out = np.empty(batch_size, dtype=FRAME_DTYPE)  # the batch being filled, then yielded
        outraw = out.view(_RAW)
        k = 0
        pos = len(MAGIC)
        closed = False
        lost_to: Damage | None = None  # the skipped chunk the next message indexes belong to

        def damaged(what: str, offset: int, reason: str) -> Damage:
            if not skip_damaged:
                raise McapFormatError(
                    f"{path}: damaged {what} at byte {offset}: {reason}",
                    offset=offset,
                    skippable=True,
                )
            d = Damage(what, offset, reason)
            cap.damage.append(d)
            return d

        def on_record(opcode: int, body: bytes | None, rec: object = None) -> None:
            if opcode == Opcode.SCHEMA:
                s = rec or Schema.read(_stream(body))
                ours[s.id] = _check_schema(s, path)
            elif opcode == Opcode.CHANNEL:
                c = rec or Channel.read(_stream(body))
                if c.id in cap.channels:  # channels are repeated in the summary section
                    return
                mine = ours.get(c.schema_id, False)
                channel_ours[c.id] = mine
                avatar = c.metadata.get("avatar")
                cap.channels[c.id] = ChannelInfo(
                    id=c.id,
                    topic=c.topic,
                    avatar=int(avatar) if avatar and avatar.isdigit() else None,
                    name=c.metadata.get("name", ""),
                    ours=mine,
                )
            elif opcode == Opcode.METADATA:
                m = Metadata.read(_stream(body))
                cap.metadata[m.name] = dict(m.metadata)
            elif opcode == Opcode.HEADER:
                cap.library = Header.read(_stream(body)).library

        footer = _footer(mm, size)
        if footer is not None:
            _read_summary(cap, mm, footer, on_record, damaged)

        def take(data: mmap.mmap, s: int, e: int) -> bool:
            """One Message record's frame into the batch buffer; True when the batch is full."""
            nonlocal k
            ch = _U16.unpack_from(data, s)[0]
            mine = channel_ours.get(ch)
            if not mine:
                if mine is None:
                    cap.orphan_messages += 1
                else:
                    cap.skipped_messages += 1
                return False
            outraw[k] = data[s + 22 : e]
            cap.channels[ch].messages += 1
            cap.messages += 1
            k += 1
            return k == batch_size

        while True:
            if pos + 9 > size:
                cap.torn_bytes = size - pos
                break
            opcode, length = _RECORD_HEAD.unpack_from(mm, pos)
            start = pos + 9
            end = start + length
            if end > size:
                if footer is not None:  # a closed file: this is no cut, the record is damaged
                    raise McapFormatError(
                        f"{path}: damaged record at byte {pos}: it claims {length} bytes, past "
                        "the end of the file", offset=pos)
                cap.torn_bytes = size - pos
                break
            if opcode != Opcode.MESSAGE_INDEX:
                lost_to = None
            try:
                if opcode == Opcode.MESSAGE:
                    ch = _U16.unpack_from(mm, start)[0] if length >= 22 else None
                    if ch is None or (channel_ours.get(ch) and length - 22 != _ITEMSIZE):
                        raise McapFormatError(
                            f"{path}: message at byte {pos} holds {length - 22} bytes, "
                            f"expected {_ITEMSIZE}", offset=pos)
                    if take(mm, start, end):
                        yield out
                        out = np.empty(batch_size, dtype=FRAME_DTYPE)
                        outraw = out.view(_RAW)
                        k = 0
                elif opcode == Opcode.CHUNK:
                    try:
                        data, compression, crc = _chunk_data(mm, start, end)
                        msgs = _chunk_records(data, on_record, channel_ours)
                    except McapFormatError:
                        raise
                    except _Damaged as exc:
                        lost_to = damaged("chunk", pos, str(exc))
                    except _PARSE_ERRORS as exc:
                        lost_to = damaged("chunk", pos, f"records do not parse: {exc}")
                    else:
                        cap.chunks += 1
                        cap.chunks_with_crc += bool(crc)
                        cap.compressions.add(compression or "none")
                        starts, chans, skipped, orphans = msgs
                        cap.skipped_messages += skipped
                        cap.orphan_messages += orphans
                        if starts:
                            ids, counts = np.unique(chans, return_counts=True)
                            for ch, c in zip(ids.tolist(), counts.tolist(), strict=True):
                                cap.channels[ch].messages += c
                            cap.messages += len(starts)
                            raw = _payloads(data, starts)
                            i = 0
                            while i < len(raw):  # into the batch buffer, whole batches out
                                m = min(batch_size - k, len(raw) - i)
                                outraw[k : k + m] = raw[i : i + m]
                                k += m
                                i += m
                                if k == batch_size:
                                    yield out
                                    out = np.empty(batch_size, dtype=FRAME_DTYPE)
                                    outraw = out.view(_RAW)
                                    k = 0
                elif opcode == Opcode.MESSAGE_INDEX:
                    if lost_to is not None and length >= 6:
                        ch, rlen = _MSG_INDEX_HEAD.unpack_from(mm, start)
                        if channel_ours.get(ch, True):
                            lost_to.messages = (lost_to.messages or 0) + rlen // 16
                elif opcode == Opcode.DATA_END:
                    _check_data_crc(cap, mm, pos, start, length, damaged)
                    if footer is not None:  # the summary was read from the footer
                        closed = True
                        break
                elif opcode == Opcode.FOOTER:
                    Footer.read(_stream(mm[start:end]))
                    closed = mm[end : end + len(MAGIC)] == MAGIC
                    if not closed:
                        cap.torn_bytes = size - end
                    break
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.HEADER):
                    on_record(opcode, mm[start:end])
            except McapFormatError:
                raise
            except _PARSE_ERRORS as exc:
                # a corrupt record body: say where, as our own error, not the library's
                raise McapFormatError(
                    f"{path}: corrupt record (opcode {opcode:#x}) at byte {pos}: {exc}",
                    offset=pos,
                ) from exc
            pos = end
        if k:
            yield out[:k]
    finally:
        mm.close()
    cap.closed = closed
    if not closed:
        _not_closed(cap, strict)


def _chunk_records(
    data: bytes, on_record: Callable[..., None], channel_ours: Mapping[int, bool]
) -> tuple[list[int], list[int], int, int]:
    """Parse a chunk's records whole before any is used: schemas and channels go to
    ``on_record``. Returns the record offsets and channels of our messages, and how many
    messages were on foreign and on undefined channels."""
    starts: list[int] = []
    chans: list[int] = []
    skipped = orphans = 0
    p, n = 0, len(data)
    while p < n:
        if p + 9 > n:
            raise _Damaged(f"a record header is cut short at chunk byte {p}")
        opcode, length = _RECORD_HEAD.unpack_from(data, p)
        s, e = p + 9, p + 9 + length
        if e > n:
            raise _Damaged(f"the record at chunk byte {p} runs past the chunk")
        if opcode == Opcode.MESSAGE and length == 22 + _ITEMSIZE:
            run = _message_run(data, p, channel_ours)
            if len(run):  # a run of whole frame messages on our channels, checked at once
                starts.extend(range(p, p + len(run) * _MSG_RECORD.itemsize, _MSG_RECORD.itemsize))
                chans.extend(run.tolist())
                p += len(run) * _MSG_RECORD.itemsize
                continue
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise _Damaged(f"the message at chunk byte {p} is too short")
            ch = _U16.unpack_from(data, s)[0]
            mine = channel_ours.get(ch)
            if mine:
                if length - 22 != _ITEMSIZE:
                    raise _Damaged(f"the message at chunk byte {p} holds {length - 22} bytes, "
                                   f"expected {_ITEMSIZE}")
                starts.append(p)
                chans.append(ch)
            elif mine is None:
                orphans += 1
            else:
                skipped += 1
        elif opcode == Opcode.SCHEMA:
            on_record(opcode, None, Schema.read(_stream(data[s:e])))
        elif opcode == Opcode.CHANNEL:
            on_record(opcode, None, Channel.read(_stream(data[s:e])))
        p = e
    return starts, chans, skipped, orphans


def _message_run(data: bytes, p: int, channel_ours: Mapping[int, bool]) -> np.ndarray:
    """The channel ids of the Message records that follow each other from ``p``, each one frame
    long and on one of our channels (empty when the first is not)."""
    m = (len(data) - p) // _MSG_RECORD.itemsize
    head = np.frombuffer(data, dtype=_MSG_HEAD_VIEW, count=m, offset=p)
    mine = np.array([c for c, v in channel_ours.items() if v], dtype=np.uint16)
    ok = (head["opcode"] == Opcode.MESSAGE) & (head["length"] == 22 + _ITEMSIZE)
    ok &= np.isin(head["channel"], mine)
    n = m if ok.all() else int(np.argmin(ok))
    return head["channel"][:n]


def _payloads(data: bytes, starts: list[int]) -> np.ndarray:
    """The frames of the Message records at ``starts`` (record offsets in ``data``), as one
    array of raw records: a strided view when the records follow each other (our files, and
    any one-channel file of frames), else gathered one by one."""
    n = len(starts)
    if starts[-1] - starts[0] == (n - 1) * _MSG_RECORD.itemsize and (
        n < 3 or np.all(np.diff(starts) == _MSG_RECORD.itemsize)
    ):
        return np.frombuffer(data, dtype=_MSG_RECORD, count=n, offset=starts[0])["data"]
    return np.frombuffer(b"".join(data[p + 31 : p + 31 + _ITEMSIZE] for p in starts), _RAW)


def _footer(mm: mmap.mmap, size: int) -> tuple[int, int, int] | None:
    """(footer offset, summary start, summary CRC) when the file ends with a footer and magic."""
    at = size - len(MAGIC) - 9 - _FOOTER_BODY.size
    if at < len(MAGIC) or mm[size - len(MAGIC) :] != MAGIC:
        return None
    opcode, length = _RECORD_HEAD.unpack_from(mm, at)
    if opcode != Opcode.FOOTER or length != _FOOTER_BODY.size:
        return None
    summary_start, _offsets, crc = _FOOTER_BODY.unpack_from(mm, at + 9)
    return at, summary_start, crc


def _read_summary(
    cap: McapCapture,
    mm: mmap.mmap,
    footer: tuple[int, int, int],
    on_record: Callable[..., None],
    damaged: Callable[[str, int, str], Damage],
) -> None:
    """Check the summary CRC and learn the schemas and channels from the summary section, so
    that a damaged chunk holding a channel's definition costs only its own frames."""
    at, start, crc = footer
    if start and not len(MAGIC) <= start <= at:
        damaged("summary", at, f"the footer's summary start {start} is outside the file")
        return
    if crc:
        got = zlib.crc32(mm[start or at : at + 9 + 16])
        if got != crc:
            cap.summary_crc = "mismatch"
            damaged("summary", start or at,
                    f"summary CRC mismatch (stored {crc:#010x}, computed {got:#010x})")
            return
        cap.summary_crc = "ok"
    pos = start
    try:
        while start and pos + 9 <= at:
            opcode, length = _RECORD_HEAD.unpack_from(mm, pos)
            end = pos + 9 + length
            if end > at:
                raise _Damaged(f"the record at byte {pos} runs past the footer")
            if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                on_record(opcode, mm[pos + 9 : end])
            pos = end
    except McapFormatError:
        raise
    except (_Damaged, *_PARSE_ERRORS) as exc:
        damaged("summary", pos, f"summary records do not parse: {exc}")


def _check_data_crc(
    cap: McapCapture,
    mm: mmap.mmap,
    pos: int,
    start: int,
    length: int,
    damaged: Callable[[str, int, str], Damage],
) -> None:
    """The DataEnd record's CRC of every byte before it (checked when not 0). A mismatch is
    damage of its own only when no skipped chunk explains it."""
    crc = _U32.unpack_from(mm, start)[0] if length >= 4 else 0
    if not crc:
        return
    with memoryview(mm) as view:
        got = zlib.crc32(view[:pos])
    if got == crc:
        cap.data_crc = "ok"
        return
    cap.data_crc = "mismatch"
    if cap.damaged_chunks:  # the skipped chunks explain it: not counted twice
        return
    damaged("data section", pos,
            f"data section CRC mismatch (stored {crc:#010x}, computed {got:#010x})")


def _stream(body: bytes | None) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body or b""))


def _not_closed(cap: McapCapture, strict: bool) -> None:
    msg = (
        f"{cap.path}: MCAP file was not closed (no footer; the recorder was probably killed): "
        f"read {cap.messages} whole messages"
        + (f", ignored {cap.torn_bytes} bytes of a record cut short" if cap.torn_bytes else "")
    )
    if strict:
        raise McapNotClosed(msg)
    warnings.warn(McapNotClosedWarning(msg), stacklevel=3)


def mcap_info(path: str | os.PathLike[str]) -> dict:
    """Frames per avatar, session metadata, closed state and integrity, from one pass over the
    file. Damaged chunks are skipped and listed under ``damaged`` (nothing raises for them).
    ``rate_hz`` per avatar: what replay takes from the receive times (``replay.sources.
    infer_rate`` over the avatar's first ``RATE_SAMPLE`` frames), None without them."""
    from ..replay.sources import RATE_SAMPLE, infer_rate

    cap = open_mcap(path)
    frames: dict[int, int] = {}
    samples: dict[int, list[np.ndarray]] = {}
    first = last = None
    posi_seen = np.zeros(N_SEGMENTS, dtype=bool)  # segments with a joint position somewhere
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", McapNotClosedWarning)
        for batch in cap.batches(4096, skip_damaged=True):
            posi_seen |= np.isfinite(batch["joint_posi"]).all(axis=2).any(axis=0)
            for a, c in zip(*np.unique(batch["avatar"], return_counts=True), strict=True):
                n = frames.get(int(a), 0)
                if n < RATE_SAMPLE:
                    samples.setdefault(int(a), []).append(batch[batch["avatar"] == a])
                frames[int(a)] = n + int(c)
            walls = batch["recv_wall_ns"]
            if first is None:
                first = int(walls[0])
            last = int(walls[-1])
    return {
        "path": str(cap.path),
        "frames": sum(frames.values()),
        "per_avatar": {str(a): n for a, n in sorted(frames.items())},
        "rate_hz": {
            str(a): infer_rate(np.concatenate(samples[a])[:RATE_SAMPLE]) for a in sorted(samples)
        },
        "channels": {c.topic: c.messages for c in cap.channels.values()},
        "closed": cap.closed,
        "session": cap.session,
        "summary": cap.metadata.get(SUMMARY_METADATA, {}),
        "duration_s": (last - first) / 1e9 if first and last else None,
        "joint_posi_segments": int(posi_seen.sum()) if frames else None,
        "integrity": {
            "chunks": cap.chunks,
            "chunks_with_crc": cap.chunks_with_crc,
            "compression": sorted(cap.compressions),
            "data_crc": cap.data_crc,
            "summary_crc": cap.summary_crc,
        },
        "damaged": cap.damage_summary() if cap.damage or cap.orphan_messages else None,
    }


__all__ = [
    "COMPRESSIONS",
    "MCAP_FORMAT_VERSION",
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "SCHEMA_NAME",
    "Damage",
    "McapCapture",
    "McapFormatError",
    "McapNotClosed",
    "McapNotClosedWarning",
    "McapWriter",
    "avatar_topic",
    "mcap_info",
    "open_mcap",
    "read_mcap",
]
