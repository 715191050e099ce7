"""Writing captures to MCAP: each batch of frames becomes its Message records in one numpy
assignment, each flush one Chunk (CRC, optional compression) with its message indexes, and
``close()`` the summary section (schemas, channels, statistics, chunk and metadata indexes)
and footer that indexed MCAP readers seek by.

Besides the frames (our schema, a channel per avatar), a writer takes channels of any other
schema and message encoding (``add_schema``, ``add_channel``) and their variable-length messages
(``write_messages``: log times and payloads). They go into the same chunks, with the same
guarantees: a chunk closed at each flush, CRCs, message indexes, counted in the statistics. The
writer knows nothing of what they hold (``capture.sinks`` adds the Foxglove scene with them)."""

from __future__ import annotations

import json
import os
import struct
import time
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ..record import as_frames
from . import mcap_records as rec
from .mcap_layout import (
    ITEMSIZE,
    MCAP_FORMAT_VERSION,
    MESSAGE_ENCODING,
    MESSAGE_PREFIX,
    MESSAGE_RECORD,
    MESSAGE_RECORD_SIZE,
    RAW,
    SCHEMA_ENCODING,
    SCHEMA_NAME,
    SESSION_METADATA,
    SUMMARY_METADATA,
    avatar_topic,
    schema_data,
    version_text,
)
from .mcap_records import Op

DEFAULT_COMPRESSION = "none"
#: A chunk closes at every flush, or earlier once it holds more than this many bytes.
CHUNK_SIZE = 1 << 20
_SCHEMA_ID = 1
#: A Message record up to its data: opcode, length, channel, sequence, log and publish time.
_MESSAGE_START = struct.Struct("<BQHIQQ")


class _Part:
    """Message records waiting for the chunk in progress: their bytes, and per message its
    channel, log time and offset in ``data``."""

    __slots__ = ("channels", "data", "offsets", "times")

    def __init__(self, data: bytes | memoryview, channels: np.ndarray, times: np.ndarray,
                 offsets: np.ndarray) -> None:
        self.data, self.channels, self.times, self.offsets = data, channels, times, offsets


class McapWriter:
    """Write frames to an MCAP capture; ``write(frames)``, ``flush()``, ``close()``.

    Chunked with CRCs: every ``flush()`` closes the chunk in progress and hands it to the OS,
    so a killed recorder keeps every frame up to its last flush (a chunk also closes once it
    holds more than ``chunk_size`` bytes). ``compression`` is ``"none"`` (default), ``"zstd"``
    or ``"lz4"``, per chunk; it is also written in the session metadata. Schema, channel and
    metadata records go outside chunks, so a damaged chunk never takes a channel's definition
    with it.

    Log time is the frame's ``recv_wall_ns``. A frame without one (0: converted from a CSV, or
    synthetic) gets ``fallback_rate_hz`` spacing from the writer's start time when that is given,
    else the wall time when it was written, so log times stay meaningful and non-decreasing;
    ``write(frames, log_times=...)`` gives them instead (``log_times`` says what it would use).
    An existing ``path`` is refused unless ``overwrite=True``.

    Other channels: ``add_schema(name, encoding, data)`` and ``add_channel(topic, schema_id,
    message_encoding, metadata)`` write their records at once (outside chunks, as ours), and
    ``write_messages(channel, log_times, payloads)`` appends messages of any length to the
    chunk in progress. The frames' readers (``mcap_reader``) skip them.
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
        if compression not in rec.COMPRESSIONS:
            raise ValueError(
                f"unknown MCAP compression {compression!r}: expected one of "
                + ", ".join(rec.COMPRESSIONS)
            )
        self.path = Path(path)
        self.compression = compression
        self._chunk_size = chunk_size
        self._names = dict(names or {})
        self._rate = fallback_rate_hz
        self._first_frame: int | None = None
        self._start_ns = time.time_ns()
        self.frames_written = 0
        self.per_avatar: dict[int, int] = {}
        self._channels: dict[int, int] = {}  # avatar -> channel id
        self._channel_ids: set[int] = set()  # every channel's id, ours and others
        self._channel_records: list[bytes] = []  # for the summary section
        self._schema_records: list[bytes] = []  # likewise, ours first
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._per_channel: dict[int, int] = {}  # channel id -> messages
        self.messages_written = 0  # frames and other messages
        self._times: tuple[int, int] | None = None  # first and last log time of the file
        self._pending: list[_Part] = []  # Message records of the chunk in progress
        self._pending_bytes = 0
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._closed = False
        self._file = open(self.path, "wb" if overwrite else "xb")
        self._pos = 0
        self._crc = 0  # of the data section so far
        session = {
            "software": version_text(),
            "format_version": str(MCAP_FORMAT_VERSION),
            "record_dtype_itemsize": str(ITEMSIZE),
            "created_wall_ns": str(self._start_ns),
            "compression": compression,
        }
        session.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._emit(rec.MAGIC, rec.header(version_text()))
        self.add_schema(SCHEMA_NAME, SCHEMA_ENCODING, schema_data())  # id 1 (_SCHEMA_ID)
        self._metadata(SESSION_METADATA, session)
        self._file.flush()

    # ---- bytes out ----

    def _emit(self, *parts: bytes | memoryview) -> None:
        for b in parts:
            self._file.write(b)
            self._crc = zlib.crc32(b, self._crc)
            self._pos += len(b)

    def _metadata(self, name: str, values: Mapping[str, str]) -> None:
        b = rec.metadata(name, values)
        self._metadata_indexes.append(rec.metadata_index(self._pos, len(b), name))
        self._emit(b)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """The id of a schema, its record written now (once per name, encoding and data)."""
        key = (name, encoding, bytes(data))
        id_ = self._schema_ids.get(key)
        if id_ is None:
            id_ = self._schema_ids[key] = len(self._schema_ids) + 1
            b = rec.schema(id_, name, encoding, key[2])
            self._schema_records.append(b)
            self._emit(b)
        return id_

    def add_channel(self, topic: str, schema_id: int, message_encoding: str,
                    metadata: Mapping[str, str] | None = None) -> int:
        """A new channel's id, its record written now: before the chunk that holds its first
        message, outside chunks (a damaged chunk cannot take its definition along)."""
        if schema_id not in self._schema_ids.values():
            raise ValueError(f"unknown schema id {schema_id}")
        ch = len(self._channel_ids) + 1
        self._channel_ids.add(ch)
        b = rec.channel(ch, schema_id, topic, message_encoding, dict(metadata or {}))
        self._channel_records.append(b)
        self._emit(b)
        return ch

    def _channel(self, avatar: int) -> int:
        ch = self._channels.get(avatar)
        if ch is None:
            ch = self._channels[avatar] = self.add_channel(
                avatar_topic(avatar), _SCHEMA_ID, MESSAGE_ENCODING,
                {"avatar": str(avatar), "name": self._names.get(avatar, "")})
        return ch

    def set_name(self, avatar: int, name: str) -> None:
        """Name an avatar before its first frame (channel metadata is written once)."""
        self._names.setdefault(int(avatar), name)

    def log_times(self, frames: np.ndarray) -> np.ndarray:
        """The log times ``write(frames)`` gives these frames (call it once per batch, just
        before writing them: the fallback depends on what was written first)."""
        return self._log_times(as_frames(frames))

    def _log_times(self, arr: np.ndarray) -> np.ndarray:
        walls = arr["recv_wall_ns"]
        if len(walls) and walls.min() > 0:
            return walls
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

    def write(self, frames: np.ndarray | np.void, log_times: np.ndarray | None = None) -> int:
        """Append frames (any avatars, in order); returns how many were written. ``log_times``
        (ns, one per frame): their log and publish times instead of the writer's rule."""
        arr = as_frames(frames)
        n = len(arr)
        if n == 0:
            return 0
        if log_times is not None and len(log_times) != n:
            raise ValueError(f"{len(log_times)} log times for {n} frames")
        avatars = arr["avatar"]
        uniq, counts = np.unique(avatars, return_counts=True)
        ids = {int(a): self._channel(int(a)) for a in uniq.tolist()}
        for a, c in zip(uniq.tolist(), counts.tolist(), strict=True):
            self.per_avatar[a] = self.per_avatar.get(a, 0) + c
        records = np.empty(n, dtype=MESSAGE_RECORD)
        records["opcode"] = Op.MESSAGE
        records["length"] = MESSAGE_RECORD_SIZE - rec.RECORD_HEAD.size
        if len(ids) == 1:
            records["channel"] = next(iter(ids.values()))
        else:
            lut = np.zeros(int(uniq.max()) - int(uniq.min()) + 1, dtype=np.uint16)
            lut[uniq - uniq.min()] = list(ids.values())
            records["channel"] = lut[avatars - uniq.min()]
        records["sequence"] = arr["frame"] & 0xFFFFFFFF
        times = self._log_times(arr) if log_times is None else log_times
        records["log_time"] = times
        records["publish_time"] = times
        records["data"] = arr.view(RAW) if arr.flags.c_contiguous else np.ascontiguousarray(
            arr).view(RAW)
        self.frames_written += n
        self.messages_written += n
        # a chunk closes once it holds more than chunk_size bytes, as the package's writer does
        i = 0
        while i < n:
            room = max(self._chunk_size - self._pending_bytes, 0) // MESSAGE_RECORD_SIZE + 1
            part = records[i : i + room]
            m = len(part)
            self._pending.append(_Part(memoryview(part).cast("B"), part["channel"],
                                       part["log_time"],
                                       np.arange(m, dtype=np.uint64) * MESSAGE_RECORD_SIZE))
            self._pending_bytes += m * MESSAGE_RECORD_SIZE
            i += m
            if self._pending_bytes > self._chunk_size:
                self._close_chunk()
        return n

    def write_messages(
        self,
        channel: int | Sequence[int] | np.ndarray,
        log_times: Sequence[int] | np.ndarray,
        payloads: Sequence[bytes],
        *,
        sequences: Sequence[int] | np.ndarray | None = None,
    ) -> int:
        """Append messages of ``add_channel`` channels: ``channel`` (one id, or one per
        message), log time = publish time (ns), the payloads as they are (any length),
        ``sequences`` (default 0). They go into the chunk in progress after what was written
        before; returns how many."""
        n = len(payloads)
        if n == 0:
            return 0
        chans = np.broadcast_to(np.asarray(channel, dtype=np.uint16), (n,))
        times = np.asarray(log_times, dtype=np.int64)
        seqs = np.zeros(n, np.uint32) if sequences is None else np.asarray(sequences) & 0xFFFFFFFF
        if len(times) != n or len(seqs) != n:
            raise ValueError(f"{n} payloads, {len(times)} log times, {len(seqs)} sequences")
        known = set(self._channel_ids) - set(self._channels.values())
        if not set(np.unique(chans).tolist()) <= known:
            raise ValueError("messages on a channel add_channel did not make")
        if times.min() < 0:
            raise ValueError("a log time before 1970 (negative)")
        lens = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
        sizes = lens + MESSAGE_PREFIX
        ends = np.cumsum(sizes)
        head = _MESSAGE_START.pack
        op, body = int(Op.MESSAGE), MESSAGE_PREFIX - rec.RECORD_HEAD.size
        self.messages_written += n
        i = 0
        while i < n:
            # as for frames: a chunk closes once it holds more than chunk_size bytes
            base = int(ends[i - 1]) if i else 0
            room = max(self._chunk_size - self._pending_bytes, 0)
            j = min(int(np.searchsorted(ends, base + room, side="right")) + 1, n)
            parts: list[bytes] = []
            for k in range(i, j):
                t = int(times[k])
                parts.append(head(op, body + int(lens[k]), int(chans[k]), int(seqs[k]), t, t))
                parts.append(payloads[k])
            data = b"".join(parts)
            offsets = (np.concatenate(([base], ends[i : j - 1])) - base).astype(np.uint64)
            self._pending.append(_Part(data, chans[i:j].copy(), times[i:j].astype(np.uint64),
                                       offsets))
            self._pending_bytes += len(data)
            i = j
            if self._pending_bytes > self._chunk_size:
                self._close_chunk()
        return n

    def _close_chunk(self) -> None:
        """The chunk in progress as a Chunk record, then one Message Index record per channel."""
        if not self._pending:
            return
        parts, self._pending, self._pending_bytes = self._pending, [], 0
        if len(parts) == 1:
            p = parts[0]
            data, chans, times, at = p.data, p.channels, p.times, p.offsets  # not a copy
        else:
            data = memoryview(b"".join(p.data for p in parts))
            chans = np.concatenate([p.channels for p in parts])
            times = np.concatenate([p.times for p in parts])
            starts = np.cumsum([0] + [len(p.data) for p in parts[:-1]], dtype=np.uint64)
            at = np.concatenate([p.offsets + s for p, s in zip(parts, starts, strict=True)])
        t0, t1 = int(times.min()), int(times.max())
        self._times = (t0, t1) if self._times is None else (
            min(self._times[0], t0), max(self._times[1], t1))
        stored = rec.compress(self.compression, data)
        name = "" if self.compression == "none" else self.compression
        head = rec.chunk_head(t0, t1, len(data), zlib.crc32(data), name, len(stored))
        chunk_at = self._pos
        self._emit(head, stored)
        chunk_length = self._pos - chunk_at
        ids, first = np.unique(chans, return_index=True)
        offsets: dict[int, int] = {}
        index_at = self._pos
        for ch in ids[np.argsort(first)].tolist():  # in order of first message, as mcap does
            where = np.flatnonzero(chans == ch)
            pairs = np.empty((len(where), 2), dtype="<u8")
            pairs[:, 0] = times[where]
            pairs[:, 1] = at[where]
            offsets[ch] = self._pos
            self._emit(rec.message_index(ch, pairs.tobytes()))
            self._per_channel[ch] = self._per_channel.get(ch, 0) + len(where)
        self._chunk_indexes.append(rec.chunk_index(
            t0, t1, chunk_at, chunk_length, offsets, self._pos - index_at, name, len(stored),
            len(data)))

    @property
    def size_estimate(self) -> int:
        """Bytes the file holds once what was written so far is flushed: what is on disk, plus
        the chunk in progress counted uncompressed (``record --split-size`` decides by it)."""
        if self._closed:
            return self.path.stat().st_size
        return self._pos + self._pending_bytes

    def flush(self, fsync: bool = False) -> None:
        """Close the chunk in progress and hand it to the OS (whole, CRC-checked chunks only)."""
        self._close_chunk()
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
        try:
            self._close_chunk()
            self._metadata(SUMMARY_METADATA, info)
            self._emit(rec.data_end(self._crc))
            self._file.write(self._summary_and_footer())
        finally:
            self._file.close()

    def _summary_and_footer(self) -> bytes:
        """The summary section (each group found by a Summary Offset record), footer, magic."""
        start = self._pos
        t0, t1 = self._times or (0, 0)
        groups = [
            (Op.SCHEMA, self._schema_records),
            (Op.CHANNEL, self._channel_records),
            (Op.STATISTICS, [rec.statistics(
                self.messages_written, len(self._schema_records), len(self._channel_ids),
                len(self._metadata_indexes),
                len(self._chunk_indexes), t0, t1, dict(sorted(self._per_channel.items())))]),
            (Op.CHUNK_INDEX, self._chunk_indexes),
            (Op.METADATA_INDEX, self._metadata_indexes),
        ]
        body, offsets = [], []
        at = start
        for op, records in groups:
            if records:
                b = b"".join(records)
                offsets.append(rec.summary_offset(op, at, len(b)))
                body.append(b)
                at += len(b)
        summary = b"".join(body) + b"".join(offsets)
        prefix = rec.footer_prefix(start, at)
        crc = zlib.crc32(prefix, zlib.crc32(summary))
        return summary + prefix + crc.to_bytes(4, "little") + rec.MAGIC

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["CHUNK_SIZE", "DEFAULT_COMPRESSION", "McapWriter"]
