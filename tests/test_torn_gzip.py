"""A ``.csv.gz`` recording cut anywhere (SIGKILL, a full disk, ``head -c``) reads back every
whole row it holds; a corrupt one is an error naming the line the data was good up to."""

from __future__ import annotations

import gzip
import json
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream import CsvFormatError, read_csv, write_csv
from mocapstream.capture.csv import CsvWriter, TornRowWarning
from mocapstream.capture.mcap import read_mcap
from mocapstream.record import concat
from mocapstream.synth import generate

from .cli_helpers import start

N = 12
FLUSH_EVERY = 3  # rows between flushes, as the recorder's writer thread flushes


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[bytes, np.ndarray, list[int]]:
    """The bytes of a closed .csv.gz written and flushed as a recorder does, the frames, and
    the file's size after each flush."""
    frames = generate(N, 60.0, seed=7)
    path = tmp_path_factory.mktemp("gz") / "take.csv.gz"
    flushed = []
    with CsvWriter(path, compresslevel=1) as w:
        for i in range(0, N, FLUSH_EVERY):
            w.write(frames[i : i + FLUSH_EVERY])
            w.flush()
            flushed.append(path.stat().st_size)
    return path.read_bytes(), frames, flushed


def inflated(data: bytes) -> bytes:
    """What zlib gives back from (possibly cut) gzip bytes: the reference for the reader."""
    return zlib.decompressobj(31).decompress(data)


def read_cut(path: Path, **kw) -> tuple[np.ndarray, object, list[warnings.WarningMessage]]:
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        reader = read_csv(path, allow_torn_tail=True, **kw)
        got = concat(list(reader))
    return got, reader, [w for w in seen if issubclass(w.category, TornRowWarning)]


def assert_rows(got: np.ndarray, frames: np.ndarray) -> None:
    assert got["frame"].tolist() == frames["frame"].tolist()
    for name in ("lost", "joint_posi", "bone_quat", "sensor_acce"):
        np.testing.assert_array_equal(got[name], frames[name], err_msg=name)


def check_cut(tmp_path: Path, data: bytes, frames: np.ndarray, cut: int) -> None:
    """The file cut after ``cut`` bytes gives exactly the whole rows zlib recovers from it."""
    path = tmp_path / f"cut{cut}.csv.gz"
    path.write_bytes(data[:cut])
    text = inflated(data[:cut])
    if b"\n" not in text:  # not even the header: nothing to read
        why = "cut short before the end of the header" if cut >= 2 else None  # 2: the magic
        with pytest.raises(CsvFormatError, match=why):
            read_csv(path, allow_torn_tail=True)
        return
    whole = text.count(b"\n") - 1
    for batch in (1024, 5):
        got, reader, warned = read_cut(path, batch_size=batch)
        assert_rows(got, frames[:whole])
        assert reader.stream_cut == (cut < len(data))
        assert reader.torn_tail == (not text.endswith(b"\n"))
        assert len(warned) == (cut < len(data))
    # without allow_torn_tail: an error at the line where the data stops, not a short read
    if cut < len(data):
        with pytest.raises(CsvFormatError, match="gzip stream is cut short") as info:
            concat(read_csv(path))
        assert info.value.line == whole + 2 and info.value.path == str(path)


def test_every_flush_leaves_a_stream_zlib_decodes_up_to_it(recording) -> None:
    data, _, flushed = recording
    for k, size in enumerate(flushed, 1):
        text = inflated(data[:size])
        assert text.endswith(b"\n") and text.count(b"\n") == 1 + k * FLUSH_EVERY


def test_cut_at_every_byte_near_the_header_flushes_and_trailer(tmp_path, recording) -> None:
    data, frames, flushed = recording
    offsets = set(range(0, 48))  # in the gzip header and the header line's first block
    for size in flushed:  # around each flush point
        offsets.update(range(size - 24, min(size + 24, len(data) + 1)))
    offsets.update(range(len(data) - 24, len(data) + 1))  # the last block, CRC and length
    for cut in sorted(offsets):
        check_cut(tmp_path, data, frames, cut)


@settings(max_examples=60, deadline=None)
@given(fraction=st.floats(0.0, 1.0))
def test_cut_anywhere(tmp_path_factory, recording, fraction) -> None:
    data, frames, _ = recording
    check_cut(tmp_path_factory.mktemp("any"), data, frames, int(fraction * len(data)))


def test_multi_member_gzip_reads_fully_and_cut_in_the_second(tmp_path) -> None:
    frames = generate(9, 60.0, seed=2)
    plain = tmp_path / "take.csv"
    write_csv(plain, frames)
    text = plain.read_bytes()
    split = text.index(b"\n", len(text) // 2) + 1  # a member boundary between two rows
    data = gzip.compress(text[:split]) + b"\0" * 3 + gzip.compress(text[split:]) + b"\0"
    path = tmp_path / "members.csv.gz"
    path.write_bytes(data)
    got, reader, warned = read_cut(path)
    assert_rows(got, frames)
    assert not reader.stream_cut and not warned
    first = len(gzip.compress(text[:split]))
    whole = text[:split].count(b"\n") - 1
    for cut in (first + 3, first + 5, first + 12, len(data) - 9, len(data) - 1):
        path.write_bytes(data[:cut])
        got, reader, warned = read_cut(path)
        rows = whole if cut < len(data) - 9 else len(frames)
        assert_rows(got, frames[:rows])
        assert reader.stream_cut == (first + 3 < cut < len(data) - 1) and len(warned) <= 1


def reached(data: bytes) -> bytes:
    """What zlib inflates before it finds corrupt data, fed one byte at a time."""
    d = zlib.decompressobj(31)
    out = []
    for i in range(len(data)):
        try:
            out.append(d.decompress(data[i : i + 1]))
        except zlib.error:
            return b"".join(out)
    raise AssertionError("the data is not corrupt")


@pytest.mark.parametrize("where", [0.4, 0.5, 0.6, 0.75])
def test_corrupt_byte_names_the_line_reached(tmp_path, recording, where) -> None:
    data, _, _ = recording
    bad = bytearray(data)
    pos = int(len(data) * where)
    bad[pos] ^= 0x55
    path = tmp_path / "bad.csv.gz"
    path.write_bytes(bad)
    line = reached(bytes(bad)).count(b"\n") + 1
    assert line > 3  # well past the header: the error is not at "line 2"
    for torn in (False, True):
        with pytest.raises(CsvFormatError, match="corrupt gzip data") as info:
            concat(read_csv(path, allow_torn_tail=torn))
        assert (info.value.path, info.value.line) == (str(path), line)


def test_bad_crc_or_length_is_an_error_at_the_end(tmp_path, recording) -> None:
    data, _, _ = recording
    for pos in (len(data) - 8, len(data) - 2):  # CRC32, then ISIZE
        bad = bytearray(data)
        bad[pos] ^= 1
        path = tmp_path / "crc.csv.gz"
        path.write_bytes(bad)
        with pytest.raises(CsvFormatError, match="corrupt gzip data") as info:
            concat(read_csv(path, allow_torn_tail=True))
        assert info.value.line == N + 2  # every row decoded; the check fails after the last


# ---- the commands on a cut recording ------------------------------------------------------


@pytest.fixture
def cut_file(tmp_path, recording) -> tuple[Path, np.ndarray, int]:
    data, frames, flushed = recording
    cut = (flushed[1] + flushed[2]) // 2  # after the second flush, inside a row
    text = inflated(data[:cut])
    whole = text.count(b"\n") - 1
    assert whole >= 2 * FLUSH_EVERY and not text.endswith(b"\n")
    path = tmp_path / "killed-60hz.csv.gz"
    path.write_bytes(data[:cut])
    return path, frames, whole


def run(*args: str) -> tuple[int, str, str]:
    proc = start(*args)
    out, err = proc.communicate(timeout=60)
    return proc.returncode, out, err


def test_info_counts_the_whole_rows_of_a_cut_gzip(cut_file) -> None:
    path, _, whole = cut_file
    rc, out, err = run("info", str(path), "--json")
    assert rc == 0, err
    info = json.loads(out)
    assert info["frames"] == whole and info["last_frame"] == whole - 1
    assert info["torn_last_row"] is True and info["stream_cut"] is True
    rc, out, err = run("info", str(path))
    assert rc == 0 and "cut short" in err and out == ""  # human text: stderr


def test_convert_a_cut_gzip_takes_every_whole_row_and_warns(cut_file, tmp_path) -> None:
    path, frames, whole = cut_file
    dst = tmp_path / "out.mcap"
    rc, _, err = run("convert", str(path), str(dst))
    assert rc == 0, err
    assert "warning" in err and "cut short" in err
    assert_rows(concat(read_mcap(dst)), frames[:whole])


def test_replay_a_cut_gzip_sends_every_whole_row(cut_file) -> None:
    import socket

    from mocapstream.codecs import calc

    path, frames, whole = cut_file
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        host, port = rx.getsockname()
        rc, out, err = run("replay", str(path), "--udp", f"{host}:{port}", "--fps", "600",
                           "--json", "--quiet")
        assert rc == 0, err
        assert json.loads(out)["frames_sent"] == whole
        assert "cut short" in err
        rx.settimeout(10)
        got = np.concatenate([calc.decode(rx.recv(65536)) for _ in range(whole)])
    assert got["frame"].tolist() == list(range(whole))
    np.testing.assert_array_equal(got["bone_quat"], frames["bone_quat"][:whole])


class ShortWrites:
    """A file whose writes take at most 1000 bytes each, as write(2) may on a disk filling up."""

    def __init__(self, raw) -> None:
        self._raw = raw

    def write(self, data) -> int:
        return self._raw.write(memoryview(data).cast("B")[:1000])

    def __getattr__(self, name: str):
        return getattr(self._raw, name)


def test_short_raw_writes_leave_no_hole_in_the_stream(tmp_path, monkeypatch) -> None:
    from mocapstream.capture import csv as csv_module

    def short_open(path, mode="r", *args, **kw):
        f = open(path, mode, *args, **kw)
        return ShortWrites(f) if "w" in mode or "x" in mode else f

    monkeypatch.setattr(csv_module, "open", short_open, raising=False)
    frames = generate(N, 60.0, seed=5)
    path = tmp_path / "short.csv.gz"
    with CsvWriter(path, compresslevel=1) as w:
        w.write(frames[:5])
        w.flush()
        got, reader, _ = read_cut(path)  # not closed yet: cut after the flush
        assert reader.stream_cut and not reader.torn_tail
        assert_rows(got, frames[:5])
        w.write(frames[5:])
    assert_rows(concat(read_csv(path)), frames)


class FillingDisk(ShortWrites):
    """Takes writes until ``room`` bytes are used, then a short write and ENOSPC (as write(2)
    does on a full disk); ``room = None`` frees the space again."""

    room: int | None = None

    def write(self, data) -> int:
        import errno

        data = memoryview(data).cast("B")
        if self.room is None:
            return self._raw.write(data)
        if self.room == 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        done = self._raw.write(data[: self.room])
        self.room -= done
        return done


@pytest.mark.parametrize("name", ["full.csv.gz", "full.csv"])
def test_a_full_disk_ends_the_file_where_it_failed(tmp_path, monkeypatch, name) -> None:
    """Space freed after the failure: close() must not append what would follow a lost part
    (a hole in the deflate stream, a torn row mid-file)."""
    from mocapstream.capture import csv as csv_module

    files = []

    def filling_open(path, mode="r", *args, **kw):
        f = open(path, mode, *args, **kw)
        if "w" in mode or "x" in mode:
            files.append(FillingDisk(f))
            return files[-1]
        return f

    monkeypatch.setattr(csv_module, "open", filling_open, raising=False)
    frames = generate(N, 60.0, seed=6)
    path = tmp_path / name
    w = CsvWriter(path, compresslevel=1)
    w.write(frames[:4])
    w.flush()
    files[0].room = 30_000  # about one more row and a half
    w.write(frames[4:])
    with pytest.raises(OSError, match="No space"):
        w.flush()
    w.write(frames[:2])
    with pytest.raises(OSError):  # still full
        w.flush()
    files[0].room = None  # space again: still nothing more in this file
    w.write(frames[2:4])
    with pytest.raises(OSError, match="earlier write failed"):
        w.flush()
    size = path.stat().st_size
    w.close()
    assert path.stat().st_size == size
    got, reader, warned = read_cut(path)
    assert 4 <= len(got) < N and (reader.stream_cut or reader.torn_tail) and warned
    assert_rows(got, frames[: len(got)])
