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

Crash safety: the file is written unchunked (a chunked file loses the chunk still in memory when
killed); every message is a complete record on disk once flushed. A file cut short has no summary
or footer: ``read_mcap`` streams every whole message and then reports that the file was not
closed (``McapNotClosedWarning``, or ``McapNotClosed`` with ``strict=True``).
"""

from __future__ import annotations

import io
import json
import mmap
import os
import struct
import time
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

from ..errors import MocapstreamError
from ..record import FRAME_DTYPE, as_frames

#: Version of our schema's layout; a reader refuses newer versions by name.
MCAP_FORMAT_VERSION = 1
SCHEMA_NAME = "mocapstream.Frame"
SCHEMA_ENCODING = "mocapstream.numpy-dtype"
MESSAGE_ENCODING = "mocapstream.frame"
SESSION_METADATA = "mocapstream.session"
SUMMARY_METADATA = "mocapstream.summary"
MAGIC = b"\x89MCAP0\r\n"

_ITEMSIZE = FRAME_DTYPE.itemsize
_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_U16 = struct.Struct("<H")
_RAW = np.dtype((np.void, _ITEMSIZE))
#: One MCAP Message record with a frame as its data (packed, 31 + 4808 bytes).
_MESSAGE_DTYPE = np.dtype(
    [
        ("opcode", "u1"),
        ("length", "<u8"),
        ("channel", "<u2"),
        ("sequence", "<u4"),
        ("log_time", "<u8"),
        ("publish_time", "<u8"),
        ("data", _RAW),
    ]
)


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
    """An MCAP file whose frame channels we cannot read (bad magic, newer schema, bad size)."""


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
    ) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb" if overwrite else "xb")
        self._w = Writer(
            self._file,
            use_chunking=False,
            compression=CompressionType.NONE,
            index_types=IndexType.METADATA,
        )
        self._w.start(profile="", library=_version_text())
        self._schema = self._w.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, schema_data())
        # The Writer's statistics, to account for the messages this class writes itself; None
        # (then every message goes through add_message) if a future mcap renames it.
        self._stats = getattr(self._w, "_Writer__statistics", None)
        if self._stats is not None and not hasattr(self._stats, "channel_message_counts"):
            self._stats = None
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
            self._w.flush()  # the channel record goes out before messages we write directly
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
        logs = self._log_times(arr)
        avatars = arr["avatar"]
        a0 = int(avatars[0])
        if n == 1 or not np.any(avatars != a0):
            channels: np.ndarray | int = self._channel(a0)
            self.per_avatar[a0] = self.per_avatar.get(a0, 0) + n
        else:
            uniq, inverse, counts = np.unique(avatars, return_inverse=True, return_counts=True)
            ids = np.array([self._channel(int(a)) for a in uniq], dtype=np.uint16)
            channels = ids[inverse]
            for a, c in zip(uniq.tolist(), counts.tolist(), strict=True):
                self.per_avatar[a] = self.per_avatar.get(a, 0) + c
        if self._stats is not None:
            self._write_records(arr, logs, channels)
        else:  # pragma: no cover - an mcap version whose Writer we cannot account for
            raw = memoryview(arr.view(np.uint8).reshape(-1))
            seqs = (arr["frame"] & 0xFFFFFFFF).tolist()
            chans = [channels] * n if isinstance(channels, int) else channels.tolist()
            times = logs.tolist()
            for i in range(n):
                self._w.add_message(
                    chans[i], times[i], raw[i * _ITEMSIZE : (i + 1) * _ITEMSIZE], times[i], seqs[i]
                )
        self.frames_written += n
        return n

    def _write_records(self, arr: np.ndarray, logs: np.ndarray, channels: np.ndarray | int) -> None:
        """All of a batch's Message records built at once with numpy and written in one call
        (the same bytes ``mcap.Writer.add_message`` writes, at a fraction of its per-message
        cost); the Writer's statistics are kept in step so its summary stays right."""
        n = len(arr)
        rec = np.empty(n, dtype=_MESSAGE_DTYPE)
        rec["opcode"] = Opcode.MESSAGE
        rec["length"] = 22 + _ITEMSIZE
        rec["channel"] = channels
        rec["sequence"] = arr["frame"] & 0xFFFFFFFF
        rec["log_time"] = logs
        rec["publish_time"] = logs
        rec["data"] = arr.view(_RAW)
        self._file.write(rec.view(np.uint8).data)
        st = self._stats
        lo, hi = int(logs.min()), int(logs.max())
        st.message_start_time = lo if st.message_count == 0 else min(lo, st.message_start_time)
        st.message_end_time = max(hi, st.message_end_time)
        st.message_count += n
        if isinstance(channels, int):
            st.channel_message_counts[channels] += n
        else:
            ids, counts = np.unique(channels, return_counts=True)
            for ch, c in zip(ids.tolist(), counts.tolist(), strict=True):
                st.channel_message_counts[ch] += c

    def flush(self, fsync: bool = False) -> None:
        """Hand everything written so far to the OS (whole records only)."""
        self._file.flush()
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
class McapCapture:
    """What a read found: metadata by name, channels, and whether the file was closed."""

    path: Path
    library: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    messages: int = 0
    skipped_messages: int = 0  # on channels that are not ours
    closed: bool | None = None  # None until the read reached the end
    torn_bytes: int = 0  # bytes of a record cut short at the end

    @property
    def session(self) -> dict[str, str]:
        return self.metadata.get(SESSION_METADATA, {})

    def batches(self, batch_size: int = 1024, *, strict: bool = False) -> Iterator[np.ndarray]:
        """Stream the frames as ``FRAME_DTYPE`` batches, in file order."""
        yield from _read(self, batch_size, strict)


def open_mcap(path: str | os.PathLike[str]) -> McapCapture:
    """A capture to read with ``.batches()``; metadata fills in as the read goes."""
    return McapCapture(path=Path(path))


def read_mcap(
    path: str | os.PathLike[str], *, batch_size: int = 1024, strict: bool = False
) -> Iterator[np.ndarray]:
    """Every frame of an MCAP capture as ``FRAME_DTYPE`` batches (any avatars, file order).

    A file that was not closed (killed recorder) yields every whole message, then warns with
    ``McapNotClosedWarning`` (raises ``McapNotClosed`` when ``strict``).
    """
    yield from open_mcap(path).batches(batch_size, strict=strict)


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


def _read(cap: McapCapture, batch_size: int, strict: bool) -> Iterator[np.ndarray]:
    path = cap.path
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
        buf = bytearray(batch_size * _ITEMSIZE)
        k = 0
        pos = len(MAGIC)
        closed = False

        def on_record(opcode: int, body: bytes | None, rec: object = None) -> None:
            if opcode == Opcode.SCHEMA:
                s = rec or Schema.read(_stream(body))
                ours[s.id] = _check_schema(s, path)
            elif opcode == Opcode.CHANNEL:
                c = rec or Channel.read(_stream(body))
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

        while True:
            if pos + 9 > size:
                cap.torn_bytes = size - pos
                break
            opcode, length = _RECORD_HEAD.unpack_from(mm, pos)
            start = pos + 9
            end = start + length
            if end > size:
                cap.torn_bytes = size - pos
                break
            try:
                if opcode == Opcode.MESSAGE:
                    ch = _MSG_HEAD.unpack_from(mm, start)[0]
                    if channel_ours.get(ch):
                        if length - 22 != _ITEMSIZE:
                            raise McapFormatError(
                                f"{path}: message at byte {pos} holds {length - 22} bytes, "
                                f"expected {_ITEMSIZE}"
                            )
                        buf[k * _ITEMSIZE : (k + 1) * _ITEMSIZE] = mm[start + 22 : end]
                        cap.channels[ch].messages += 1
                        cap.messages += 1
                        k += 1
                        if k == batch_size:
                            yield np.frombuffer(bytes(buf), dtype=FRAME_DTYPE)
                            k = 0
                    else:
                        cap.skipped_messages += 1
                elif opcode == Opcode.CHUNK:
                    chunk = Chunk.read(_stream(mm[start:end]))
                    for rec in breakup_chunk(chunk):
                        if isinstance(rec, Message):
                            if channel_ours.get(rec.channel_id):
                                if len(rec.data) != _ITEMSIZE:
                                    raise McapFormatError(
                                    f"{path}: message of {len(rec.data)} bytes"
                                )
                                buf[k * _ITEMSIZE : (k + 1) * _ITEMSIZE] = rec.data
                                cap.channels[rec.channel_id].messages += 1
                                cap.messages += 1
                                k += 1
                                if k == batch_size:
                                    yield np.frombuffer(bytes(buf), dtype=FRAME_DTYPE)
                                    k = 0
                            else:
                                cap.skipped_messages += 1
                        elif isinstance(rec, Schema):
                            on_record(Opcode.SCHEMA, None, rec)
                        elif isinstance(rec, Channel):
                            on_record(Opcode.CHANNEL, None, rec)
                elif opcode == Opcode.FOOTER:
                    Footer.read(_stream(mm[start:end]))
                    closed = mm[end : end + len(MAGIC)] == MAGIC
                    if not closed:
                        cap.torn_bytes = size - end
                    break
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.HEADER):
                    repeated = (
                        opcode == Opcode.CHANNEL and _U16.unpack_from(mm, start)[0] in cap.channels
                    )
                    if not repeated:  # channels are repeated in the summary section
                        on_record(opcode, mm[start:end])
            except McapFormatError:
                raise
            except (McapError, UnicodeDecodeError, ValueError, struct.error, KeyError,
                    IndexError, OverflowError) as exc:
                # a corrupt record body: say where, as our own error, not the library's
                raise McapFormatError(
                    f"{path}: corrupt record (opcode {opcode:#x}) at byte {pos}: {exc}"
                ) from exc
            pos = end
        if k:
            yield np.frombuffer(bytes(buf[: k * _ITEMSIZE]), dtype=FRAME_DTYPE)
    finally:
        mm.close()
    cap.closed = closed
    if not closed:
        _not_closed(cap, strict)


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
    """Frames per avatar, session metadata and closed state, from one pass over the file."""
    cap = open_mcap(path)
    frames: dict[int, int] = {}
    first = last = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", McapNotClosedWarning)
        for batch in cap.batches(4096):
            for a, c in zip(*np.unique(batch["avatar"], return_counts=True), strict=True):
                frames[int(a)] = frames.get(int(a), 0) + int(c)
            walls = batch["recv_wall_ns"]
            if first is None:
                first = int(walls[0])
            last = int(walls[-1])
    return {
        "path": str(cap.path),
        "frames": sum(frames.values()),
        "per_avatar": {str(a): n for a, n in sorted(frames.items())},
        "channels": {c.topic: c.messages for c in cap.channels.values()},
        "closed": cap.closed,
        "session": cap.session,
        "summary": cap.metadata.get(SUMMARY_METADATA, {}),
        "duration_s": (last - first) / 1e9 if first and last else None,
    }


__all__ = [
    "MCAP_FORMAT_VERSION",
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "SCHEMA_NAME",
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
