"""The MCAP format is ours (capture/mcap_records, mcap_writer, mcap_reader): the mcap package is
the independent check. Every kind of file McapWriter writes is read by the package's readers with
CRC validation, its summary, indexes and statistics agree with the file, and our reader reads
what the package's Writer writes, whole or cut short."""

from __future__ import annotations

import io
import re
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import (
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Message,
    MessageIndex,
    Metadata,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader, get_chunk_data_stream

from mocapstream.capture.mcap import (
    SCHEMA_NAME,
    McapNotClosedWarning,
    McapWriter,
    avatar_topic,
    open_mcap,
)
from mocapstream.record import FRAME_DTYPE, concat

from .test_mcap import frames, same_records
from .test_mcap_integrity import write_package

SRC = Path(__file__).resolve().parents[1] / "src" / "mocapstream" / "capture"


def package_records(path: Path) -> list:
    """Every record, chunks whole, through the package's StreamReader with its CRC checks."""
    with open(path, "rb") as fh:
        return list(StreamReader(fh, emit_chunks=True, validate_crcs=True).records)


def check_with_package(path: Path, f: np.ndarray) -> None:
    """What an indexed MCAP tool relies on, checked with the package's own readers."""
    records = package_records(path)
    chunks = {i: r for i, r in enumerate(records) if isinstance(r, Chunk)}
    data = path.read_bytes()
    # every chunk: its CRC (the package's own check), then its message indexes right after it
    with open(path, "rb") as fh:
        summary = make_reader(fh, validate_crcs=True).get_summary()
    starts = sorted(c.chunk_start_offset for c in summary.chunk_indexes)
    assert len(starts) == len(chunks) == summary.statistics.chunk_count
    for index in summary.chunk_indexes:
        at = index.chunk_start_offset
        assert data[at] == 0x06 and index.chunk_length == 9 + int.from_bytes(data[at + 1 : at + 9],
                                                                                "little")
        chunk = Chunk.read(_stream(data[at + 9 : at + index.chunk_length]))
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        body = stream.read(size)
        assert (index.uncompressed_size, index.compressed_size) == (size, len(chunk.data))
        assert index.compression == chunk.compression
        end = index.chunk_start_offset + index.chunk_length
        assert sum(1 for _ in index.message_index_offsets) >= 1
        assert min(index.message_index_offsets.values()) == end
        for ch, off in index.message_index_offsets.items():
            rec = next(StreamReader(io.BytesIO(data[off:]), skip_magic=True).records)
            assert isinstance(rec, MessageIndex) and rec.channel_id == ch
            for log_time, p in rec.records:  # each entry points at a message of its channel
                msg = Message.read(_stream(body[p + 9 :]), int.from_bytes(body[p + 1 : p + 9],
                                                                          "little"))
                assert body[p] == 0x05 and msg.channel_id == ch and msg.log_time == log_time
        times = [m.log_time for m in _chunk_messages(body)]
        assert (index.message_start_time, index.message_end_time) == (min(times), max(times))
    # the data-section CRC (checked by StreamReader above), the summary CRC (not checked there)
    (data_end,) = [r for r in records if isinstance(r, DataEnd)]
    (footer,) = [r for r in records if isinstance(r, Footer)]
    assert data_end.data_section_crc != 0 and footer.summary_crc != 0
    footer_at = len(data) - 8 - 9 - 20
    assert zlib.crc32(data[footer.summary_start : footer_at + 9 + 16]) == footer.summary_crc
    # each summary group where its Summary Offset record says
    offsets = [r for r in records if isinstance(r, SummaryOffset)]
    want = {0x03, 0x0B, 0x0D} | ({0x04, 0x08} if len(f) else set())  # no frames: no channels
    assert {o.group_opcode for o in offsets} == want
    for o in offsets:
        group = _records_in(data[o.group_start : o.group_start + o.group_length])
        assert {type(r).__name__ for r in group} == {
            0x03: {"Schema"}, 0x04: {"Channel"}, 0x0B: {"Statistics"}, 0x08: {"ChunkIndex"},
            0x0D: {"MetadataIndex"}}[o.group_opcode]
    # statistics against the frames; the messages in file order, bit for bit
    stats = next(r for r in records if isinstance(r, Statistics))
    assert stats.message_count == len(f) and stats.channel_count == len(np.unique(f["avatar"]))
    assert (stats.schema_count, stats.metadata_count) == (1, 2)
    if len(f):
        assert stats.message_start_time == f["recv_wall_ns"].min()
        assert stats.message_end_time == f["recv_wall_ns"].max()
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        got = list(reader.iter_messages(log_time_order=False))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    topics = {c.id: c.topic for c in summary.channels.values()}
    assert [topics[m.channel_id] for _, _, m in got] == [avatar_topic(a) for a in f["avatar"]]
    assert [m.sequence for _, _, m in got] == (f["frame"] & 0xFFFFFFFF).tolist()
    assert {s.name for s in summary.schemas.values()} == {SCHEMA_NAME}
    assert set(meta) == {"mocapstream.session", "mocapstream.summary"}
    raw = b"".join(m.data for _, _, m in got)
    same_records(np.frombuffer(raw, dtype=FRAME_DTYPE) if raw else f[:0], f)
    # the records outside chunks: the schema, one channel per avatar, the two metadata
    outside = [type(r).__name__ for r in records if isinstance(r, Schema | Channel | Metadata)]
    assert outside.count("Schema") == 2 and outside.count("Metadata") == 2  # (+ summary copy)


def _stream(b: bytes):
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(io.BytesIO(b))


def _records_in(b: bytes) -> list:
    """The records of a run of whole records (a chunk's, a summary group's), by the package."""
    from mcap.exceptions import EndOfFile

    out = []
    try:
        for r in StreamReader(io.BytesIO(b), skip_magic=True).records:
            out.append(r)
    except EndOfFile:  # it reads on to a footer; the run ends before one
        pass
    return out


def _chunk_messages(body: bytes) -> list[Message]:
    recs = _records_in(body)
    assert all(isinstance(r, Message) for r in recs)  # definitions are outside chunks
    return recs


@pytest.mark.parametrize("compression", ["none", "zstd", "lz4"])
@pytest.mark.parametrize(("n", "avatars", "per"), [(200, 3, 50), (7, 1, 100), (130, 2, 1)])
def test_every_file_we_write_passes_the_packages_checks(tmp_path, compression, n, avatars,
                                                        per) -> None:
    f = frames(n, avatars)
    path = tmp_path / "take.mcap"
    with McapWriter(path, compression=compression, names={0: "Ann"}) as w:
        for i in range(0, n, per):
            w.write(f[i : i + per])
            w.flush()
    check_with_package(path, f)
    cap = open_mcap(path)
    same_records(concat(cap.batches()), f)
    assert cap.chunks == -(-n // per) and cap.data_crc == cap.summary_crc == "ok"


def test_an_empty_capture_is_a_valid_mcap_file(tmp_path) -> None:
    path = tmp_path / "empty.mcap"
    McapWriter(path).close()
    check_with_package(path, frames(0))
    cap = open_mcap(path)
    assert len(concat(cap.batches())) == 0 and cap.closed is True and cap.chunks == 0


def test_a_big_write_closes_a_chunk_past_chunk_size(tmp_path) -> None:
    """As the package's writer does: a chunk closes once it holds more than chunk_size bytes."""
    f = frames(100, avatars=2)
    path = tmp_path / "take.mcap"
    record = 31 + FRAME_DTYPE.itemsize
    with McapWriter(path, chunk_size=10 * record) as w:
        w.write(f[:3])
        estimate = w.size_estimate  # what is written, plus the chunk in progress uncompressed
        w.flush()
        assert path.stat().st_size == w.size_estimate
        assert 0 < w.size_estimate - estimate < 200  # the chunk's head and its message indexes
        w.write(f[3:])
    with open(path, "rb") as fh:
        sizes = [c.uncompressed_size for c in make_reader(fh).get_summary().chunk_indexes]
    assert sizes == [3 * record] + [11 * record] * 8 + [9 * record]
    check_with_package(path, f)


def test_zero_receive_times_and_odd_avatar_numbers(tmp_path) -> None:
    f = frames(40, avatars=4)
    f["avatar"] = np.array([7, 0, 255, 3])[f["avatar"]]
    f["recv_wall_ns"] = 0
    path = tmp_path / "take.mcap"
    with McapWriter(path, fallback_rate_hz=240.0) as w:
        w.write(f[:25])
        w.flush()
        w.write(f[25:])
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        chans = {c.topic: c.metadata for c in reader.get_summary().channels.values()}
        times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
    assert set(chans) == {"/avatar/7", "/avatar/0", "/avatar/255", "/avatar/3"}
    assert chans["/avatar/255"]["avatar"] == "255"
    assert np.all(np.diff(times) >= 0) and times[0] > 1_600_000_000 * 10**9
    same_records(concat(open_mcap(path).batches()), f)


def package_file(path: Path, f: np.ndarray, compression: str, per: int) -> list[int]:
    """A capture the package's Writer writes (``test_mcap_integrity.write_package``: schema
    and channels inside the first chunk); returns the end offset of each chunk's record."""
    write_package(path, f, compression, per)
    with open(path, "rb") as fh:
        idx = make_reader(fh).get_summary().chunk_indexes
    return sorted(c.chunk_start_offset + c.chunk_length for c in idx)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_package_written_file_cut_anywhere_reads_every_whole_chunk(tmp_path,
                                                                    compression) -> None:
    f = frames(120, avatars=2)
    path = tmp_path / "pkg.mcap"
    ends = package_file(path, f, compression, per=20)
    data = path.read_bytes()
    same_records(concat(open_mcap(path).batches()), f)
    rng = np.random.default_rng(11)
    for cut in [ends[0] - 1, ends[0], ends[2] + 3, *rng.integers(8, len(data), 6).tolist()]:
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            cap = open_mcap(cut_path)
            got = concat(cap.batches())
        whole = sum(e <= cut for e in ends)
        same_records(got, f[: 20 * whole])
        assert cap.closed is False or whole == len(ends)
        if cap.closed is False:
            assert any(issubclass(w.category, McapNotClosedWarning) for w in seen)


def test_the_mcap_modules_use_no_part_of_the_mcap_package() -> None:
    """The format is owned whole: nothing of the package (public or private) in src."""
    for path in SRC.glob("mcap*.py"):
        text = path.read_text()
        assert not re.search(r"^\s*(from|import) mcap\b", text, re.M), path.name
        assert "_Writer__" not in text, path.name


def test_frame_counts_come_from_the_summary_without_reading_the_frames(tmp_path) -> None:
    from mocapstream.capture.mcap import mcap_frame_counts

    f = frames(90, avatars=3)
    f["avatar"] = np.array([0, 4, 4])[f["avatar"]]
    ours = tmp_path / "ours.mcap"
    with McapWriter(ours) as w:
        w.write(f)
    assert mcap_frame_counts(ours) == {0: 30, 4: 60}
    pkg = tmp_path / "pkg.mcap"
    package_file(pkg, f, "none", per=25)
    assert mcap_frame_counts(pkg) == {0: 30, 4: 60}
    data = ours.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-1])
    assert mcap_frame_counts(cut) is None  # no footer: only reading can count
    bad = bytearray(data)
    bad[data.index(b"/avatar/4", len(data) - 2000) + 2] ^= 1  # in the summary: its CRC fails
    cut.write_bytes(bytes(bad))
    assert mcap_frame_counts(cut) is None


def test_a_strided_batch_is_written_as_its_frames(tmp_path) -> None:
    f = frames(60, avatars=2)
    path = tmp_path / "take.mcap"
    with McapWriter(path) as w:
        assert w.write(f[::3]) == 20 and w.write(f[0]) == 1
    same_records(concat(open_mcap(path).batches()), np.concatenate([f[::3], f[:1]]))
