"""MCAP integrity: chunked recordings with CRCs, damaged chunks found by offset, skipped on
request and counted, data-section and summary CRCs checked, compression round trips."""

from __future__ import annotations

import json
import socket
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from mocapstream import read_csv, write_csv
from mocapstream.capture.mcap import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    SCHEMA_NAME,
    McapFormatError,
    McapNotClosed,
    McapNotClosedWarning,
    McapWriter,
    avatar_topic,
    open_mcap,
    read_mcap,
    schema_data,
)
from mocapstream.cli import main
from mocapstream.record import FRAME_DTYPE, concat

from .test_mcap import frames, same_records

PER_CHUNK = 50


def write_ours(path: Path, f: np.ndarray, compression: str = "none", per: int = PER_CHUNK) -> None:
    """A chunk per flush, as the recorder writes."""
    with McapWriter(path, compression=compression, metadata={"source": "udp://test"}) as w:
        for i in range(0, len(f), per):
            w.write(f[i : i + per])
            w.flush()


def write_package(path: Path, f: np.ndarray, compression: str, per: int = PER_CHUNK) -> None:
    """The mcap package's own chunked Writer (chunk CRCs and summary CRC by default)."""
    kind = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
            "zstd": CompressionType.ZSTD}[compression]
    with open(path, "wb") as fh:
        w = Writer(fh, compression=kind, chunk_size=1 << 30)
        w.start()
        s = w.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, schema_data())
        chans = {a: w.register_channel(avatar_topic(a), MESSAGE_ENCODING, s, {"avatar": str(a)})
                 for a in np.unique(f["avatar"]).tolist()}
        for i in range(len(f)):
            t = int(f["recv_wall_ns"][i])
            w.add_message(chans[int(f["avatar"][i])], t, f[i : i + 1].tobytes(), t, i)
            if i % per == per - 1:
                w.flush()
        w.finish()


def chunk_spans(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of each chunk record, from the summary's chunk index."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def flip(path: Path, pos: int, out: Path | None = None) -> Path:
    b = bytearray(path.read_bytes())
    b[pos] ^= 0x40
    out = out or path.with_name("damaged-" + path.name)
    out.write_bytes(bytes(b))
    return out


@pytest.mark.parametrize("compression", ["none", "zstd", "lz4"])
def test_our_recordings_are_chunked_with_crcs_and_mcap_reads_them(tmp_path, compression) -> None:
    f = frames(200, avatars=2)
    path = tmp_path / "take.mcap"
    write_ours(path, f, compression)
    with open(path, "rb") as fh:
        records = list(StreamReader(fh, emit_chunks=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    assert len(chunks) == 4  # one per flush
    assert all(c.uncompressed_crc != 0 for c in chunks)
    assert {c.compression for c in chunks} == {"" if compression == "none" else compression}
    (data_end,) = [r for r in records if isinstance(r, DataEnd)]
    (footer,) = [r for r in records if isinstance(r, Footer)]
    assert data_end.data_section_crc != 0 and footer.summary_crc != 0
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary().statistics.message_count == 200
        datas = [m.data for _, _, m in reader.iter_messages(log_time_order=False)]
    same_records(np.frombuffer(b"".join(datas), dtype=FRAME_DTYPE), f)
    cap = open_mcap(path)
    same_records(concat(cap.batches()), f)
    assert (cap.chunks, cap.chunks_with_crc, cap.data_crc, cap.summary_crc) == (4, 4, "ok", "ok")
    assert cap.session["compression"] == compression and cap.damage == []


WRITERS = [("ours", "none"), ("ours", "zstd"), ("package", "none"), ("package", "lz4")]


@pytest.mark.parametrize(("writer", "compression"), WRITERS)
def test_a_flipped_byte_in_a_chunk_names_its_offset_and_can_be_skipped(
    tmp_path, writer, compression
) -> None:
    f = frames(200, avatars=2)
    path = tmp_path / "take.mcap"
    (write_ours if writer == "ours" else write_package)(path, f, compression)
    spans = chunk_spans(path)
    assert len(spans) == 4
    offset, length = spans[1]
    bad = flip(path, offset + length - 100)  # inside the chunk's last message
    with pytest.raises(McapFormatError, match=f"chunk at byte {offset}:") as err:
        list(read_mcap(bad))
    assert err.value.offset == offset
    cap = open_mcap(bad)
    got = concat(cap.batches(skip_damaged=True))
    same_records(got, np.concatenate([f[:PER_CHUNK], f[2 * PER_CHUNK :]]))
    assert cap.damaged_chunks == 1 and cap.messages_lost == PER_CHUNK
    assert [d.offset for d in cap.damage] == [offset]
    assert cap.closed is True
    assert f"byte {offset}" in cap.damage_text() and "50 frames lost" in cap.damage_text()


def test_damage_in_the_chunk_that_defines_the_channels_costs_only_that_chunk(tmp_path) -> None:
    f = frames(200, avatars=2)
    path = tmp_path / "take.mcap"
    write_ours(path, f)
    offset, length = chunk_spans(path)[0]
    cap = open_mcap(flip(path, offset + length - 100))
    got = concat(cap.batches(skip_damaged=True))
    same_records(got, f[PER_CHUNK:])  # the summary section still names the channels
    assert cap.messages_lost == PER_CHUNK and cap.orphan_messages == 0


def test_corrupt_data_section_and_summary_crcs_are_detected(tmp_path) -> None:
    f = frames(100)
    path = tmp_path / "take.mcap"
    write_ours(path, f)
    data = path.read_bytes()
    with open(path, "rb") as fh:
        footer = next(r for r in StreamReader(fh).records if isinstance(r, Footer))
    data_end_at = footer.summary_start - 13  # DataEnd: opcode, length, CRC
    assert data[data_end_at] == 0x0F
    # a metadata value outside any chunk: only the data-section CRC covers it
    in_metadata = data.index(b"udp://test") + 2
    bad = flip(path, in_metadata, tmp_path / "data.mcap")
    with pytest.raises(McapFormatError, match=f"data section at byte {data_end_at}") as err:
        list(read_mcap(bad))
    assert err.value.offset == data_end_at
    cap = open_mcap(bad)
    same_records(concat(cap.batches(skip_damaged=True)), f)
    assert [d.what for d in cap.damage] == ["data section"] and cap.damaged_chunks == 0
    # a channel topic repeated in the summary section: the summary CRC covers it
    in_summary = data.index(b"/avatar/0", footer.summary_start) + 3
    bad = flip(path, in_summary, tmp_path / "summary.mcap")
    with pytest.raises(McapFormatError, match="summary CRC mismatch"):
        list(read_mcap(bad))
    cap = open_mcap(bad)
    same_records(concat(cap.batches(skip_damaged=True)), f)
    assert [d.what for d in cap.damage] == ["summary"]


def test_a_file_cut_anywhere_reads_every_whole_chunk(tmp_path) -> None:
    f = frames(200)
    path = tmp_path / "take.mcap"
    write_ours(path, f, per=20)
    data = path.read_bytes()
    ends = [o + n for o, n in chunk_spans(path)]
    assert len(ends) == 10
    rng = np.random.default_rng(3)
    cuts = [700, ends[0], ends[0] - 1, ends[4] + 5, len(data) - 30, *rng.integers(8, len(data), 8)]
    for cut in cuts:
        cut_path = tmp_path / f"cut{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            cap = open_mcap(cut_path)
            got = concat(cap.batches())
        assert cap.closed is False and cap.damage == []
        assert any(issubclass(w.category, McapNotClosedWarning) for w in seen)
        same_records(got, f[: 20 * sum(e <= cut for e in ends)])
        with pytest.raises(McapNotClosed, match="not closed"):
            list(read_mcap(cut_path, strict=True))


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 150),
    avatars=st.integers(1, 3),
    per=st.integers(1, 70),
    compression=st.sampled_from(["none", "zstd", "lz4"]),
    seed=st.integers(0, 2**16),
)
def test_compression_round_trips_bit_exact(tmp_path_factory, n, avatars, per, compression,
                                           seed) -> None:
    f = frames(n, avatars, seed)
    path = tmp_path_factory.mktemp("rt") / "take.mcap"
    write_ours(path, f, compression, per)
    cap = open_mcap(path)
    got = concat(cap.batches(batch_size=64))
    same_records(got, f)
    for name in FRAME_DTYPE.names:  # bit for bit (NaN payloads, -0.0), padding aside
        assert got[name].tobytes() == f[name].tobytes(), name
    assert cap.chunks == -(-n // per) == cap.chunks_with_crc and cap.data_crc == "ok"


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_mcap_to_csv_is_bit_exact(tmp_path, compression) -> None:
    from mocapstream.synth import generate

    f = generate(600, 240.0, seed=7)
    direct = tmp_path / "direct.csv"
    write_csv(direct, f)
    path = tmp_path / "take.mcap"
    write_ours(path, f, compression, per=128)
    out = tmp_path / "via-mcap.csv"
    assert main(["convert", str(path), str(out)]) == 0
    assert out.read_bytes() == direct.read_bytes()


@pytest.fixture(params=["ours", "package"])
def damaged(tmp_path, request) -> tuple[Path, int, np.ndarray]:
    """A 200-frame recording (4 chunks) with chunk 1 damaged: (path, its offset, frames)."""
    from mocapstream.synth import generate

    f = generate(200, 240.0, seed=5)
    path = tmp_path / "take.mcap"
    if request.param == "ours":
        write_ours(path, f)
    else:
        write_package(path, f, "none")
    offset, length = chunk_spans(path)[1]
    return flip(path, offset + length - 100), offset, f


def test_convert_refuses_a_damaged_chunk_unless_asked_to_skip(tmp_path, damaged, capsys) -> None:
    path, offset, f = damaged
    out = tmp_path / "out.csv"
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["convert", str(path), str(out)]) != 0
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # a refusal leaves no output
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"chunk at byte {offset}" in err[0] and "--skip-damaged" in err[0]
    assert main(["convert", str(path), str(out), "--skip-damaged", "--json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["frames"] == 150
    assert summary["damaged"]["chunks"] == 1 and summary["damaged"]["messages_lost"] == 50
    assert summary["damaged"]["parts"][0]["offset"] == offset
    assert f"skipped 1 damaged chunk (at byte {offset}; 50 frames lost)" in captured.err
    got = concat(list(read_csv(out)))
    kept = np.concatenate([f[:50], f[100:]])
    for name in ("frame", "joint_posi", "bone_quat", "lost"):
        np.testing.assert_array_equal(got[name], kept[name], err_msg=name)


def test_replay_refuses_a_damaged_chunk_unless_asked_to_skip(damaged, capsys) -> None:
    path, offset, _ = damaged
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        target = f"127.0.0.1:{rx.getsockname()[1]}"
        args = ["replay", str(path), "--udp", target, "--max", "--quiet", "--json"]
        assert main(args) == 1
        captured = capsys.readouterr()
        err = captured.err.strip().splitlines()
        assert len(err) == 1 and f"chunk at byte {offset}" in err[0], err
        assert main([*args, "--skip-damaged"]) == 0
        captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["frames"] == 150
    assert summary["damaged"]["chunks"] == 1 and summary["damaged"]["messages_lost"] == 50
    assert f"byte {offset}; 50 frames lost" in captured.err


def test_info_reports_the_damage_and_exits_1(damaged, capsys) -> None:
    path, offset, _ = damaged
    assert main(["info", str(path)]) == 1
    captured = capsys.readouterr()
    assert "DAMAGED" in captured.err and f"chunk at byte {offset}" in captured.err
    assert "damaged" in captured.err
    assert main(["info", str(path), "--json"]) == 1
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 150
    assert info["damaged"]["chunks"] == 1 and info["damaged"]["messages_lost"] == 50
    assert [p["offset"] for p in info["damaged"]["parts"]] == [offset]
    assert info["integrity"]["chunks"] == 3  # read whole


def test_info_on_a_whole_file_shows_its_crcs(tmp_path, capsys) -> None:
    path = tmp_path / "take.mcap"
    write_ours(path, frames(100), "lz4")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().err
    assert "2 chunks (lz4), 2 with CRC; data section CRC ok; summary CRC ok" in out


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_convert_writes_the_compression_asked_for(tmp_path, compression, capsys) -> None:
    from mocapstream.synth import generate

    f = generate(300, 240.0, seed=9)
    src = tmp_path / "take.mcap"
    write_ours(src, f)
    out = tmp_path / "packed.mcap"
    assert main(["convert", str(src), str(out), "--compression", compression]) == 0
    cap = open_mcap(out)
    same_records(concat(cap.batches()), f)
    assert cap.compressions == {compression} and cap.chunks_with_crc == cap.chunks >= 1
    assert cap.session["compression"] == compression
    assert out.stat().st_size < src.stat().st_size


def test_record_refuses_compression_for_csv(tmp_path, capsys) -> None:
    out = tmp_path / "take.csv"
    assert main(["record", "--udp", "127.0.0.1:0", "--out", str(out), "--compression", "zstd"]) == 2
    assert "--compression applies to .mcap output" in capsys.readouterr().err
    assert not out.exists()


def test_unchunked_files_still_read_and_their_data_crc_is_checked(tmp_path) -> None:
    """Recordings from before chunking (unchunked): read as before; with a data-section CRC
    (the mcap package's ``enable_data_crcs``) a flipped byte is found at the end."""
    f = frames(30, avatars=2)
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, use_chunking=False, compression=CompressionType.NONE,
                   enable_data_crcs=True)
        w.start()
        s = w.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, schema_data())
        chans = [w.register_channel(avatar_topic(a), MESSAGE_ENCODING, s, {"avatar": str(a)})
                 for a in (0, 1)]
        for i in range(30):
            t = int(f["recv_wall_ns"][i])
            w.add_message(chans[int(f["avatar"][i])], t, f[i : i + 1].tobytes(), t, i)
        w.finish()
    cap = open_mcap(path)
    same_records(concat(cap.batches(batch_size=7)), f)
    assert (cap.chunks, cap.data_crc, cap.summary_crc) == (0, "ok", "ok")
    bad = flip(path, path.read_bytes().index(f[12:13].tobytes()[100:140]) + 5)
    with pytest.raises(McapFormatError, match="data section CRC mismatch"):
        list(read_mcap(bad))


def test_an_lz4_chunk_cannot_inflate_past_the_size_it_states() -> None:
    import lz4.frame

    from mocapstream.capture.mcap_records import RecordError, decompress

    data = lz4.frame.compress(b"\x00" * 1_000_000)
    assert len(decompress("lz4", data, 1_000_000)) == 1_000_000
    with pytest.raises(RecordError, match="more than the 4096 bytes"):
        decompress("lz4", data, 4096)
