"""Reading captures from MCAP: one pass over the file in record order, frames out in batches,
every integrity check on the way (chunk CRCs and sizes, the data-section and summary CRCs),
damaged chunks named by byte offset and skippable, a file cut anywhere read up to the cut.

Messages are found the same way inside a chunk and outside one (``_scan``): a run of Message
records that each hold one frame on one of our channels is recognised with numpy over the
record headers, and its frames are a strided view of the buffer, copied once into the batch.
Messages on other channels (any schema: e.g. the Foxglove scene ``record --foxglove`` adds) are
passed over and counted per channel; they never change the frames read.
"""

from __future__ import annotations

import mmap
import os
import struct
import warnings
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..record import FRAME_DTYPE
from . import mcap_records as rec
from .mcap_layout import (
    ITEMSIZE,
    MESSAGE_PREFIX,
    MESSAGE_RECORD,
    MESSAGE_RECORD_SIZE,
    RAW,
    SCHEMA_ENCODING,
    SCHEMA_NAME,
    SESSION_METADATA,
    McapFormatError,
    McapNotClosed,
    McapNotClosedWarning,
    is_our_schema,
)
from .mcap_records import MAGIC, RECORD_HEAD, Op, RecordError

#: What records are read from: the mapped file, or a chunk's records (in place when stored plain).
Buffer = bytes | memoryview | mmap.mmap
_MESSAGE_LENGTH = MESSAGE_RECORD_SIZE - RECORD_HEAD.size
_U16 = struct.Struct("<H")
#: What a corrupt record body makes our parsers raise.
_PARSE_ERRORS = (RecordError, struct.error)


@dataclass
class ChannelInfo:
    """A channel of the file; ``avatar`` is set for our channels only (``ours``), ``messages``
    counts what the read passed (ours read, others skipped)."""

    id: int
    topic: str
    avatar: int | None
    name: str
    ours: bool
    messages: int = 0
    schema: str = ""  # its schema's name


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
        yield from _Read(self, batch_size, skip_damaged).frames(strict)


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


def mcap_frame_counts(path: str | os.PathLike[str]) -> dict[int, int] | None:
    """Frames per avatar from a closed capture's summary statistics, without reading its data;
    None when the file has no footer, summary or statistics, or its summary CRC fails (then
    only reading the frames can count them)."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC) + rec.FOOTER_TAIL:
            return None
        f.seek(size - rec.FOOTER_TAIL)
        tail = f.read(rec.FOOTER_TAIL)
        op, length = RECORD_HEAD.unpack_from(tail)
        if tail[-len(MAGIC) :] != MAGIC or op != Op.FOOTER or length != rec.FOOTER_BODY.size:
            return None
        start, _offsets, crc = rec.FOOTER_BODY.unpack_from(tail, RECORD_HEAD.size)
        at = size - rec.FOOTER_TAIL
        if not len(MAGIC) <= start <= at:
            return None
        f.seek(start)
        summary = f.read(at - start)
    if crc and zlib.crc32(tail[: RECORD_HEAD.size + 16], zlib.crc32(summary)) != crc:
        return None
    avatars: dict[int, int | None] = {}
    ours: set[int] = set()  # schema ids: only our channels hold frames
    per: dict[int, int] | None = None
    try:
        for op, s, e in rec.iter_records(summary, 0, len(summary)):
            if op == Op.SCHEMA:
                id_, name, encoding, _data = rec.parse_schema(summary[s:e])
                if (name, encoding) == (SCHEMA_NAME, SCHEMA_ENCODING):
                    ours.add(id_)
            elif op == Op.CHANNEL:
                id_, schema, _topic, _enc, meta = rec.parse_channel(summary[s:e])
                a = meta.get("avatar", "")
                ok = schema in ours and a.isascii() and a.isdigit()
                avatars[id_] = int(a) if ok else None
            elif op == Op.STATISTICS:
                per = rec.parse_statistics(summary[s:e])[1]
    except _PARSE_ERRORS:
        return None
    if per is None:
        return None
    out: dict[int, int] = {}
    for ch, n in per.items():
        a = avatars.get(ch)
        if a is not None:
            out[a] = out.get(a, 0) + n
    return out


class _BadMessage(RecordError):
    """A Message record we cannot take; ``at`` is its offset in the buffer scanned."""

    def __init__(self, why: str, at: int) -> None:
        super().__init__(why)
        self.at = at


@dataclass
class _Found:
    """What a scan found: our messages' record offsets and channels, and what it passed over."""

    starts: list[int] = field(default_factory=list)
    chans: list[int] = field(default_factory=list)
    skipped: int = 0  # on foreign channels
    foreign: dict[int, int] = field(default_factory=dict)  # their messages per channel id
    orphans: int = 0  # on channels never defined


class _Read:
    """One read of a capture: the record loop, the batch being filled, what was learnt."""

    def __init__(self, cap: McapCapture, batch_size: int, skip_damaged: bool) -> None:
        self.cap, self.path, self.batch_size = cap, cap.path, batch_size
        self.skip_damaged = skip_damaged
        self.ours: dict[int, bool] = {}  # schema id -> ours
        self.schema_names: dict[int, str] = {}
        self.channel_ours: dict[int, bool] = {}  # channel id -> ours
        self.mine = np.zeros(0, dtype=np.uint16)  # our channel ids, for numpy
        self._new_batch()

    def _new_batch(self) -> None:
        self.out = np.empty(self.batch_size, dtype=FRAME_DTYPE)
        self.outraw = self.out.view(RAW)
        self.k = 0

    def damaged(self, what: str, offset: int, reason: str) -> Damage:
        if not self.skip_damaged:
            raise McapFormatError(
                f"{self.path}: damaged {what} at byte {offset}: {reason}",
                offset=offset,
                skippable=True,
            )
        d = Damage(what, offset, reason)
        self.cap.damage.append(d)
        return d

    def on_record(self, op: int, body: bytes) -> None:
        """A Schema, Channel, Metadata or Header record, wherever it was found."""
        cap = self.cap
        if op == Op.SCHEMA:
            id_, name, encoding, data = rec.parse_schema(body)
            self.ours[id_] = is_our_schema(name, encoding, data, self.path)
            self.schema_names[id_] = name
        elif op == Op.CHANNEL:
            id_, schema_id, topic, _encoding, meta = rec.parse_channel(body)
            if id_ in cap.channels:  # channels are repeated in the summary section
                return
            mine = self.ours.get(schema_id, False)
            self.channel_ours[id_] = mine
            if mine:
                self.mine = np.append(self.mine, np.uint16(id_))
            avatar = meta.get("avatar")
            cap.channels[id_] = ChannelInfo(
                id=id_,
                topic=topic,
                avatar=int(avatar) if mine and avatar and avatar.isascii() and avatar.isdigit()
                else None,
                name=meta.get("name", ""),
                ours=mine,
                schema=self.schema_names.get(schema_id, ""),
            )
        elif op == Op.METADATA:
            name, values = rec.parse_metadata(body)
            cap.metadata[name] = values
        elif op == Op.HEADER:
            cap.library = rec.parse_header(body)[1]

    def scan(self, buf: Buffer, p: int, end: int, *, top: bool,
             limit: int | None = None) -> tuple[_Found, int]:
        """Walk the records of ``buf`` from ``p``: our messages are found, definitions and
        metadata go to ``on_record``. Inside a chunk (``top`` False) the walk covers all of
        ``buf[p:end]`` and other records are skipped; at the top level it stops at any other
        record, at a record cut short, or after ``limit`` messages. Returns where it stopped."""
        found = _Found()
        while p < end and (limit is None or len(found.starts) < limit):
            if p + RECORD_HEAD.size > end:
                if top:
                    break
                raise RecordError(f"a record header is cut short at chunk byte {p}")
            op, length = RECORD_HEAD.unpack_from(buf, p)
            s, e = p + RECORD_HEAD.size, p + RECORD_HEAD.size + length
            if e > end:
                if top:
                    break
                raise RecordError(f"the record at chunk byte {p} runs past the chunk")
            if op == Op.MESSAGE:
                if length == _MESSAGE_LENGTH and len(self.mine):
                    n = self._run(buf, p, end, None if limit is None else limit - len(found.starts))
                    if n:  # a run of whole frame messages on our channels, checked at once
                        step = MESSAGE_RECORD_SIZE
                        heads = np.frombuffer(buf, MESSAGE_RECORD, count=n, offset=p)
                        found.chans.extend(heads["channel"].tolist())
                        del heads
                        found.starts.extend(range(p, p + n * step, step))
                        p += n * step
                        continue
                where = "byte" if top else "chunk byte"
                if length < MESSAGE_PREFIX - RECORD_HEAD.size:
                    raise _BadMessage(f"message at {where} {p} is too short", p)
                ch = _U16.unpack_from(buf, s)[0]
                mine = self.channel_ours.get(ch)
                if mine:
                    raise _BadMessage(f"message at {where} {p} holds "
                                      f"{length + RECORD_HEAD.size - MESSAGE_PREFIX} bytes, "
                                      f"expected {ITEMSIZE}", p)
                if mine is None:
                    found.orphans += 1
                else:
                    found.skipped += 1
                    found.foreign[ch] = found.foreign.get(ch, 0) + 1
            elif op in (Op.SCHEMA, Op.CHANNEL, Op.METADATA, Op.HEADER):
                self.on_record(op, buf[s:e])
            elif top:
                break
            p = e
        return found, p

    def _run(self, buf: Buffer, p: int, end: int, limit: int | None) -> int:
        """How many Message records follow each other from ``p``, each one frame long and on
        one of our channels."""
        m = (end - p) // MESSAGE_RECORD_SIZE
        if limit is not None:
            m = min(m, limit)
        head = np.frombuffer(buf, dtype=MESSAGE_RECORD, count=m, offset=p)
        ok = (head["opcode"] == Op.MESSAGE) & (head["length"] == _MESSAGE_LENGTH)
        ok &= np.isin(head["channel"], self.mine)
        del head
        return m if ok.all() else int(np.argmin(ok))

    def take(self, buf: Buffer, found: _Found) -> Iterator[np.ndarray]:
        """The frames of the messages found, into the batch buffer; whole batches out."""
        cap = self.cap
        cap.skipped_messages += found.skipped
        cap.orphan_messages += found.orphans
        for ch, c in found.foreign.items():
            cap.channels[ch].messages += c
        starts = found.starts
        if not starts:
            return
        ids, counts = np.unique(found.chans, return_counts=True)
        for ch, c in zip(ids.tolist(), counts.tolist(), strict=True):
            cap.channels[ch].messages += c
        cap.messages += len(starts)
        n = len(starts)
        if starts[-1] - starts[0] == (n - 1) * MESSAGE_RECORD_SIZE:  # back to back: a view
            raw = np.frombuffer(buf, dtype=MESSAGE_RECORD, count=n, offset=starts[0])["data"]
        else:
            raw = np.frombuffer(
                b"".join(buf[p + MESSAGE_PREFIX : p + MESSAGE_RECORD_SIZE] for p in starts), RAW)
        i = 0
        while i < n:
            m = min(self.batch_size - self.k, n - i)
            self.outraw[self.k : self.k + m] = raw[i : i + m]
            self.k += m
            i += m
            if self.k == self.batch_size:
                out = self.out
                self._new_batch()
                yield out

    def chunk(self, mm: mmap.mmap, start: int, end: int) -> tuple[Buffer, _Found]:
        """A Chunk record's records, checked against its size and CRC, and scanned whole before
        any frame is used (a chunk is taken whole or not at all)."""
        compression, usize, crc, p, size = rec.parse_chunk(mm, start, end)
        # an uncompressed chunk's records are read in place
        stored = memoryview(mm)[p : p + size] if compression == "" else mm[p : p + size]
        data = rec.decompress(compression, stored, usize)
        if len(data) != usize:
            raise RecordError(f"{len(data)} bytes uncompressed, the chunk says {usize}")
        if crc:
            got = zlib.crc32(data)
            if got != crc:
                raise RecordError(f"CRC mismatch (stored {crc:#010x}, computed {got:#010x})")
        found, _ = self.scan(data, 0, len(data), top=False)
        cap = self.cap
        cap.chunks += 1
        cap.chunks_with_crc += bool(crc)
        cap.compressions.add(compression or "none")
        return data, found

    def frames(self, strict: bool) -> Iterator[np.ndarray]:
        cap, path = self.cap, self.path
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
            footer = _footer(mm, size)
            if footer is not None:
                self.summary(mm, footer)
            closed = yield from self.records(mm, size, footer is not None)
        finally:
            try:
                mm.close()
            except BufferError:  # a view of it outlives an abandoned read: closed when freed
                pass
        if k := self.k:
            yield self.out[:k]
        cap.closed = closed
        if not closed:
            _not_closed(cap, strict)

    def records(self, mm: mmap.mmap, size: int, has_footer: bool) -> Iterator[np.ndarray]:
        """The data section, record by record; returns whether the file was closed."""
        cap, path = self.cap, self.path
        pos = len(MAGIC)
        lost_to: Damage | None = None  # the skipped chunk the next message indexes belong to
        while True:
            if pos + RECORD_HEAD.size > size:
                cap.torn_bytes = size - pos
                return False
            op, length = RECORD_HEAD.unpack_from(mm, pos)
            start = pos + RECORD_HEAD.size
            end = start + length
            if end > size:
                if has_footer:  # a closed file: this is no cut, the record is damaged
                    raise McapFormatError(
                        f"{path}: damaged record at byte {pos}: it claims {length} bytes, past "
                        "the end of the file", offset=pos)
                cap.torn_bytes = size - pos
                return False
            if op != Op.MESSAGE_INDEX:
                lost_to = None
            try:
                if op in (Op.MESSAGE, Op.SCHEMA, Op.CHANNEL, Op.METADATA, Op.HEADER):
                    found, end = self.scan(mm, pos, size, top=True, limit=self.batch_size)
                    yield from self.take(mm, found)
                elif op == Op.CHUNK:
                    try:
                        data, found = self.chunk(mm, start, end)
                    except McapFormatError:
                        raise
                    except _PARSE_ERRORS as exc:
                        lost_to = self.damaged("chunk", pos, _why(exc))
                    else:
                        yield from self.take(data, found)
                elif op == Op.MESSAGE_INDEX:
                    if lost_to is not None and length >= rec.MESSAGE_INDEX_HEAD.size:
                        ch, pairs = rec.MESSAGE_INDEX_HEAD.unpack_from(mm, start)
                        if self.channel_ours.get(ch, True):
                            lost_to.messages = (lost_to.messages or 0) + pairs // 16
                elif op == Op.DATA_END:
                    self.data_crc(mm, pos, start, length)
                    if has_footer:  # the summary was read from the footer
                        return True
                elif op == Op.FOOTER:
                    rec.FOOTER_BODY.unpack_from(mm[start:end])
                    if mm[end : end + len(MAGIC)] == MAGIC:
                        return True
                    cap.torn_bytes = size - end
                    return False
            except McapFormatError:
                raise
            except _BadMessage as exc:
                raise McapFormatError(f"{path}: {exc}", offset=exc.at) from None
            except _PARSE_ERRORS as exc:
                # a corrupt record body: say where, as our own error
                raise McapFormatError(
                    f"{path}: corrupt record (opcode {op:#x}) at byte {pos}: {exc}", offset=pos
                ) from exc
            pos = end

    def summary(self, mm: mmap.mmap, footer: tuple[int, int, int]) -> None:
        """Check the summary CRC and learn the schemas and channels from the summary section,
        so that a damaged chunk holding a channel's definition costs only its own frames."""
        at, start, crc = footer
        if start and not len(MAGIC) <= start <= at:
            self.damaged("summary", at, f"the footer's summary start {start} is outside the file")
            return
        if crc:
            got = zlib.crc32(mm[start or at : at + RECORD_HEAD.size + 16])
            if got != crc:
                self.cap.summary_crc = "mismatch"
                self.damaged("summary", start or at,
                             f"summary CRC mismatch (stored {crc:#010x}, computed {got:#010x})")
                return
            self.cap.summary_crc = "ok"
        if not start:
            return
        pos = start
        try:
            for op, s, e in rec.iter_records(mm, start, at):
                pos = s - RECORD_HEAD.size
                if op in (Op.SCHEMA, Op.CHANNEL):
                    self.on_record(op, mm[s:e])
        except _PARSE_ERRORS as exc:
            self.damaged("summary", pos, f"summary records do not parse: {exc}")

    def data_crc(self, mm: mmap.mmap, pos: int, start: int, length: int) -> None:
        """The DataEnd record's CRC of every byte before it (checked when not 0). A mismatch is
        damage of its own only when no skipped chunk explains it."""
        crc = struct.unpack_from("<I", mm, start)[0] if length >= 4 else 0
        if not crc:
            return
        with memoryview(mm) as view:
            got = zlib.crc32(view[:pos])
        cap = self.cap
        if got == crc:
            cap.data_crc = "ok"
            return
        cap.data_crc = "mismatch"
        if cap.damaged_chunks:  # the skipped chunks explain it: not counted twice
            return
        self.damaged("data section", pos,
                     f"data section CRC mismatch (stored {crc:#010x}, computed {got:#010x})")


def _why(exc: Exception) -> str:
    if isinstance(exc, RecordError):
        return str(exc)
    return f"records do not parse: {exc}"


def _footer(mm: mmap.mmap, size: int) -> tuple[int, int, int] | None:
    """(footer offset, summary start, summary CRC) when the file ends with a footer and magic."""
    at = size - rec.FOOTER_TAIL
    if at < len(MAGIC) or mm[size - len(MAGIC) :] != MAGIC:
        return None
    op, length = RECORD_HEAD.unpack_from(mm, at)
    if op != Op.FOOTER or length != rec.FOOTER_BODY.size:
        return None
    summary_start, _offsets, crc = rec.FOOTER_BODY.unpack_from(mm, at + RECORD_HEAD.size)
    return at, summary_start, crc


def _not_closed(cap: McapCapture, strict: bool) -> None:
    msg = (
        f"{cap.path}: MCAP file was not closed (no footer; the recorder was probably killed): "
        f"read {cap.messages} whole messages"
        + (f", ignored {cap.torn_bytes} bytes of a record cut short" if cap.torn_bytes else "")
    )
    if strict:
        raise McapNotClosed(msg)
    warnings.warn(McapNotClosedWarning(msg), stacklevel=4)


__all__ = ["ChannelInfo", "Damage", "McapCapture", "mcap_frame_counts", "open_mcap", "read_mcap"]

