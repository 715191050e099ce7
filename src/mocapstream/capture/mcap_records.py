"""The MCAP container's bytes (https://mcap.dev/spec), sans-IO: record framing, the record kinds
a capture writes and reads, and bounded chunk (de)compression.

Only what captures need: every record kind we write is built here, and the ones we read
(Header, Schema, Channel, Metadata, Chunk, Message Index, Data End, Footer) are parsed here; any
other record is skipped by its length, as the spec allows. A body that does not parse raises
``RecordError`` (or ``struct.error``), never a partial value.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Mapping
from enum import IntEnum


class Op(IntEnum):
    """Record opcodes (the spec's numbering)."""

    HEADER = 0x01
    FOOTER = 0x02
    SCHEMA = 0x03
    CHANNEL = 0x04
    MESSAGE = 0x05
    CHUNK = 0x06
    MESSAGE_INDEX = 0x07
    CHUNK_INDEX = 0x08
    ATTACHMENT = 0x09
    ATTACHMENT_INDEX = 0x0A
    STATISTICS = 0x0B
    METADATA = 0x0C
    METADATA_INDEX = 0x0D
    SUMMARY_OFFSET = 0x0E
    DATA_END = 0x0F


MAGIC = b"\x89MCAP0\r\n"
RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
#: A Message body before its data: channel id, sequence, log time, publish time.
MESSAGE_HEAD = struct.Struct("<HIQQ")
CHUNK_HEAD = struct.Struct("<QQQII")  # start, end time, uncompressed size, CRC, name length
FOOTER_BODY = struct.Struct("<QQI")  # summary start, summary offset start, summary CRC
MESSAGE_INDEX_HEAD = struct.Struct("<HI")  # channel id, bytes of (time, offset) pairs
#: Bytes from a Footer record's start to the end of the file.
FOOTER_TAIL = RECORD_HEAD.size + FOOTER_BODY.size + len(MAGIC)
COMPRESSIONS = ("none", "zstd", "lz4")

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


class RecordError(ValueError):
    """A record body that does not parse, or chunk data that does not decompress (why)."""


# ---- building records ---------------------------------------------------------------------------


def record(op: Op, *parts: bytes) -> bytes:
    """One whole record: opcode, length, body."""
    body = b"".join(parts)
    return RECORD_HEAD.pack(op, len(body)) + body


def string(s: str) -> bytes:
    b = s.encode()
    return _U32.pack(len(b)) + b


def string_map(m: Mapping[str, str]) -> bytes:
    body = b"".join(string(k) + string(v) for k, v in m.items())
    return _U32.pack(len(body)) + body


def header(library: str, profile: str = "") -> bytes:
    return record(Op.HEADER, string(profile), string(library))


def schema(id_: int, name: str, encoding: str, data: bytes) -> bytes:
    return record(Op.SCHEMA, _U16.pack(id_), string(name), string(encoding), _U32.pack(len(data)),
                  data)


def channel(id_: int, schema_id: int, topic: str, encoding: str,
            metadata: Mapping[str, str]) -> bytes:
    return record(Op.CHANNEL, _U16.pack(id_), _U16.pack(schema_id), string(topic),
                  string(encoding), string_map(metadata))


def metadata(name: str, values: Mapping[str, str]) -> bytes:
    return record(Op.METADATA, string(name), string_map(values))


def chunk_head(start: int, end: int, usize: int, crc: int, compression: str, size: int) -> bytes:
    """A Chunk record up to its (compressed) records, which follow: ``size`` bytes of them."""
    name = compression.encode()
    body = CHUNK_HEAD.pack(start, end, usize, crc, len(name)) + name + _U64.pack(size)
    return RECORD_HEAD.pack(Op.CHUNK, len(body) + size) + body


def message_index(channel_id: int, pairs: bytes) -> bytes:
    """``pairs``: little-endian u64 (log time, offset in the chunk's records), 16 bytes each."""
    return record(Op.MESSAGE_INDEX, MESSAGE_INDEX_HEAD.pack(channel_id, len(pairs)), pairs)


def chunk_index(start: int, end: int, offset: int, length: int,
                index_offsets: Mapping[int, int], index_length: int, compression: str,
                compressed: int, uncompressed: int) -> bytes:
    offsets = b"".join(_U16.pack(c) + _U64.pack(o) for c, o in index_offsets.items())
    return record(Op.CHUNK_INDEX, struct.pack("<QQQQ", start, end, offset, length),
                  _U32.pack(len(offsets)), offsets, _U64.pack(index_length), string(compression),
                  struct.pack("<QQ", compressed, uncompressed))


def statistics(messages: int, schemas: int, channels: int, metadata_count: int, chunks: int,
               start: int, end: int, per_channel: Mapping[int, int]) -> bytes:
    counts = b"".join(_U16.pack(c) + _U64.pack(n) for c, n in per_channel.items())
    return record(Op.STATISTICS,
                  struct.pack("<QHIIIIQQ", messages, schemas, channels, 0, metadata_count, chunks,
                              start, end),
                  _U32.pack(len(counts)), counts)


def metadata_index(offset: int, length: int, name: str) -> bytes:
    return record(Op.METADATA_INDEX, struct.pack("<QQ", offset, length), string(name))


def summary_offset(op: Op, start: int, length: int) -> bytes:
    return record(Op.SUMMARY_OFFSET, struct.pack("<BQQ", op, start, length))


def data_end(crc: int) -> bytes:
    return record(Op.DATA_END, _U32.pack(crc))


def footer_prefix(summary_start: int, summary_offset_start: int) -> bytes:
    """The Footer record up to its CRC: the summary CRC covers these bytes too."""
    return RECORD_HEAD.pack(Op.FOOTER, FOOTER_BODY.size) + struct.pack(
        "<QQ", summary_start, summary_offset_start)


# ---- parsing records ----------------------------------------------------------------------------


class Body:
    """A cursor over one record body; reading past its end raises ``RecordError``."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: bytes | memoryview, start: int = 0, end: int | None = None) -> None:
        self.buf, self.pos = buf, start
        self.end = len(buf) if end is None else end

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > self.end:
            raise RecordError(f"a field of {n} bytes runs past the record")
        b = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return b

    def u16(self) -> int:
        return _U16.unpack(self.take(2))[0]

    def u32(self) -> int:
        return _U32.unpack(self.take(4))[0]

    def u64(self) -> int:
        return _U64.unpack(self.take(8))[0]

    def string(self) -> str:
        try:
            return self.take(self.u32()).decode()
        except UnicodeDecodeError as exc:
            raise RecordError(f"a string is not UTF-8: {exc}") from None

    def string_map(self) -> dict[str, str]:
        n = self.u32()
        end = self.pos + n
        if end > self.end:
            raise RecordError("a map runs past the record")
        out: dict[str, str] = {}
        while self.pos < end:
            k = self.string()
            out[k] = self.string()
        if self.pos != end:
            raise RecordError("a map's entries overrun its stated length")
        return out


def parse_header(body: bytes | memoryview) -> tuple[str, str]:
    """(profile, library)."""
    b = Body(body)
    return b.string(), b.string()


def parse_schema(body: bytes | memoryview) -> tuple[int, str, str, bytes]:
    """(id, name, encoding, data)."""
    b = Body(body)
    return b.u16(), b.string(), b.string(), b.take(b.u32())


def parse_channel(body: bytes | memoryview) -> tuple[int, int, str, str, dict[str, str]]:
    """(id, schema id, topic, message encoding, metadata)."""
    b = Body(body)
    return b.u16(), b.u16(), b.string(), b.string(), b.string_map()


def parse_metadata(body: bytes | memoryview) -> tuple[str, dict[str, str]]:
    b = Body(body)
    return b.string(), b.string_map()


def parse_statistics(body: bytes | memoryview) -> tuple[int, dict[int, int]]:
    """(message count, messages per channel id)."""
    b = Body(body)
    messages = b.u64()
    b.take(2 + 4 * 4 + 8 * 2)  # schema, channel, attachment, metadata, chunk counts; times
    end = b.pos + b.u32()
    per: dict[int, int] = {}
    while b.pos < end:
        ch = b.u16()
        per[ch] = b.u64()
    return messages, per


def parse_chunk(buf: bytes | memoryview, start: int, end: int) -> tuple[str, int, int, int, int]:
    """The Chunk body at ``buf[start:end]``: (compression, uncompressed size, CRC, offset and
    length of its compressed records in ``buf``)."""
    if end - start < CHUNK_HEAD.size + 8:
        raise RecordError("chunk record too short")
    _t0, _t1, usize, crc, clen = CHUNK_HEAD.unpack_from(buf, start)
    p = start + CHUNK_HEAD.size
    if p + clen + 8 > end:
        raise RecordError("compression name runs past the record")
    try:
        compression = bytes(buf[p : p + clen]).decode()
    except UnicodeDecodeError:
        raise RecordError("compression name is not text") from None
    p += clen
    (size,) = _U64.unpack_from(buf, p)
    p += 8
    if p + size > end:
        raise RecordError(f"records ({size} bytes) run past the record")
    return compression, usize, crc, p, size


def iter_records(buf: bytes | memoryview, start: int, end: int) -> Iterable[tuple[int, int, int]]:
    """(opcode, body start, body end) of each record in ``buf[start:end]``, which must hold
    whole records only."""
    p = start
    while p < end:
        if p + RECORD_HEAD.size > end:
            raise RecordError(f"a record header is cut short at byte {p}")
        op, length = RECORD_HEAD.unpack_from(buf, p)
        s = p + RECORD_HEAD.size
        if s + length > end:
            raise RecordError(f"the record at byte {p} runs past its section")
        yield op, s, s + length
        p = s + length


# ---- chunk compression ---------------------------------------------------------------------


def compress(compression: str, data: bytes | memoryview) -> bytes | memoryview:
    """``data`` as a chunk stores it (``compression`` is one of ``COMPRESSIONS``)."""
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor().compress(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.compress(data)
    return data


def decompress(compression: str, data: bytes | memoryview, size: int) -> bytes | memoryview:
    """A chunk's records, inflated to at most ``size`` bytes (the size the chunk states), so a
    forged chunk cannot make the reader allocate past it. ``compression`` "" is none."""
    if compression == "":
        return data
    try:
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame

            d = lz4.frame.LZ4FrameDecompressor()
            out = d.decompress(data, max_length=size + 1)
            whole = d.eof
    except Exception as exc:  # each library raises its own kinds on corrupt input
        raise RecordError(f"{compression} data does not decompress: {exc}") from None
    if compression == "lz4":
        if len(out) > size or not whole:
            raise RecordError(f"lz4 data holds more than the {size} bytes the chunk states")
        return out
    raise RecordError(f"unsupported chunk compression {compression!r}")
