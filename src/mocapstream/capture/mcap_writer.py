"""Writing captures to MCAP: each batch of frames becomes its Message records in one numpy
assignment, each flush one Chunk (CRC, optional compression) with its message indexes, and
``close()`` the summary section (schemas, channels, statistics, chunk and metadata indexes)
and footer that indexed MCAP readers seek by."""

from __future__ import annotations

import json
import os
import time
import zlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..record import as_frames
from . import mcap_records as rec
from .mcap_layout import (
    ITEMSIZE,
    MCAP_FORMAT_VERSION,
    MESSAGE_ENCODING,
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
        self._channel_records: list[bytes] = []  # for the summary section
        self._per_channel: dict[int, int] = {}  # channel id -> messages
        self._times: tuple[int, int] | None = None  # first and last log time of the file
        self._pending: list[np.ndarray] = []  # Message records of the chunk in progress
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
        self._schema = rec.schema(_SCHEMA_ID, SCHEMA_NAME, SCHEMA_ENCODING, schema_data())
        self._emit(rec.MAGIC, rec.header(version_text()), self._schema)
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

    def _channel(self, avatar: int) -> int:
        ch = self._channels.get(avatar)
        if ch is None:
            ch = self._channels[avatar] = len(self._channels) + 1
            b = rec.channel(ch, _SCHEMA_ID, avatar_topic(avatar), MESSAGE_ENCODING,
                            {"avatar": str(avatar), "name": self._names.get(avatar, "")})
            self._channel_records.append(b)
            self._emit(b)  # before the chunk that holds its first message
        return ch

    def set_name(self, avatar: int, name: str) -> None:
        """Name an avatar before its first frame (channel metadata is written once)."""
        self._names.setdefault(int(avatar), name)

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

    def write(self, frames: np.ndarray | np.void) -> int:
        """Append frames (any avatars, in order); returns how many were written."""
        arr = as_frames(frames)
        n = len(arr)
        if n == 0:
            return 0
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
        times = self._log_times(arr)
        records["log_time"] = times
        records["publish_time"] = times
        records["data"] = arr.view(RAW) if arr.flags.c_contiguous else np.ascontiguousarray(
            arr).view(RAW)
        self.frames_written += n
        # a chunk closes once it holds more than chunk_size bytes, as the package's writer does
        i = 0
        while i < n:
            room = max(self._chunk_size - self._pending_bytes, 0) // MESSAGE_RECORD_SIZE + 1
            part = records[i : i + room]
            self._pending.append(part)
            self._pending_bytes += len(part) * MESSAGE_RECORD_SIZE
            i += len(part)
            if self._pending_bytes > self._chunk_size:
                self._close_chunk()
        return n

    def _close_chunk(self) -> None:
        """The chunk in progress as a Chunk record, then one Message Index record per channel."""
        if not self._pending:
            return
        records = self._pending[0] if len(self._pending) == 1 else np.concatenate(self._pending)
        self._pending, self._pending_bytes = [], 0
        data = memoryview(records).cast("B")  # the records' bytes, not a copy
        times = records["log_time"]
        t0, t1 = int(times.min()), int(times.max())
        self._times = (t0, t1) if self._times is None else (
            min(self._times[0], t0), max(self._times[1], t1))
        stored = rec.compress(self.compression, data)
        name = "" if self.compression == "none" else self.compression
        head = rec.chunk_head(t0, t1, len(data), zlib.crc32(data), name, len(stored))
        chunk_at = self._pos
        self._emit(head, stored)
        chunk_length = self._pos - chunk_at
        chans = records["channel"]
        ids, first = np.unique(chans, return_index=True)
        offsets: dict[int, int] = {}
        index_at = self._pos
        for ch in ids[np.argsort(first)].tolist():  # in order of first message, as mcap does
            where = np.flatnonzero(chans == ch)
            pairs = np.empty((len(where), 2), dtype="<u8")
            pairs[:, 0] = times[where]
            pairs[:, 1] = where * MESSAGE_RECORD_SIZE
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
            (Op.SCHEMA, [self._schema]),
            (Op.CHANNEL, self._channel_records),
            (Op.STATISTICS, [rec.statistics(
                self.frames_written, 1, len(self._channels), len(self._metadata_indexes),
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
