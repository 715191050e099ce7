"""The capture CSV: round trips, the accepted variants of the layout, and every bad input."""

from __future__ import annotations

import gzip
import random
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapstream import CsvFormatError
from mocapstream.capture.csv import CsvWriter, read_csv, write_csv
from mocapstream.capture.csv_columns import N_COLUMNS, column_names, header_line
from mocapstream.record import FLOAT_FIELDS, FRAME_DTYPE, LOST_UNKNOWN, concat
from mocapstream.skeleton import AXIS_STUDIO, LEGACY

SPECIALS = np.array(
    [
        0.0,
        -0.0,
        np.nan,
        np.inf,
        -np.inf,
        1e-45,
        -1e-45,
        1.1754942e-38,
        3.4028235e38,
        -3.4028235e38,
        1.0,
        -1.0,
        0.1,
        1e-10,
        123456.789,
        9.999999e-5,
        1e38,
    ],
    dtype=np.float32,
)


def random_frames(n: int, seed: int = 0, *, first: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.zeros(n, dtype=FRAME_DTYPE)
    out["frame"] = np.arange(first, first + n)
    for name in FLOAT_FIELDS:
        shape = out[name].shape
        out[name] = (rng.standard_normal(shape) * np.exp(rng.uniform(-5, 5, shape))).astype(
            np.float32
        )
    out["lost"] = rng.integers(0, 2, out["lost"].shape)
    return out


def assert_same(a: np.ndarray, b: np.ndarray) -> None:
    assert len(a) == len(b)
    np.testing.assert_array_equal(a["frame"], b["frame"])
    np.testing.assert_array_equal(a["lost"], b["lost"])
    for name in FLOAT_FIELDS:  # bit for bit: NaN, -0.0 and subnormals included
        np.testing.assert_array_equal(a[name].view(np.uint32), b[name].view(np.uint32), name)


def read_all(path: Path, **kw) -> np.ndarray:
    return concat(read_csv(path, **kw))


def rows_text(frames: np.ndarray, tmp_path: Path) -> list[str]:
    """The writer's lines for ``frames`` (header first), to build variants from."""
    p = tmp_path / "_base.csv"
    write_csv(p, frames, overwrite=True)
    return p.read_text().splitlines()


def error_of(path: Path, **kw) -> CsvFormatError:
    with pytest.raises(CsvFormatError) as info:
        read_all(path, **kw)
    return info.value


# ---- layout and round trips -----------------------------------------------------------------


def test_header_has_1240_columns_in_seed_order() -> None:
    names = column_names()
    assert len(names) == N_COLUMNS == 1240
    assert names[:8] == [
        "Frame-No",
        "Hips-Sensor-Lost",
        "Hips-Sensor-Quat-x",
        "Hips-Sensor-Quat-y",
        "Hips-Sensor-Quat-z",
        "Hips-Sensor-Quat-w",
        "Hips-Sensor-Gyro-x",
        "Hips-Sensor-Gyro-y",
    ]
    assert names[18:22] == [
        "Hips-Bone-Quat-x",
        "Hips-Bone-Quat-y",
        "Hips-Bone-Quat-z",
        "Hips-Bone-Quat-w",
    ]
    assert names[22] == "RightUpLeg-Sensor-Lost"
    assert names[-1] == "LeftHandPinky3-Bone-Quat-w"
    assert "Neck1-Joint-Posi-x" in names
    legacy = column_names(LEGACY)
    assert "Spine3-Joint-Posi-x" in legacy and "Neck1-Joint-Posi-x" not in legacy


def test_round_trip_specials_exact(tmp_path: Path) -> None:
    frames = random_frames(40, 1, first=7)
    flat = frames["bone_quat"].reshape(len(frames), -1)
    flat[:, : len(SPECIALS)] = SPECIALS
    frames["sensor_acce"][5] = np.float32(-0.0)
    frames["lost"][3] = LOST_UNKNOWN
    frames["lost"][4, ::2] = LOST_UNKNOWN
    p = tmp_path / "c.csv"
    assert write_csv(p, frames) == 40
    assert_same(read_all(p), frames)
    text = p.read_text().splitlines()
    assert text[0] == header_line().decode().rstrip("\n")
    fields = text[1].split(",")
    assert len(fields) == 1240 and fields[0] == "7"
    # the special values as the contract spells them
    first_bone = 1 + 17  # Hips-Bone-Quat-x
    assert fields[first_bone : first_bone + 4] == [
        "+0.00000000e+00",
        "-0.00000000e+00",
        "nan",
        "inf",
    ]
    assert text[4].split(",")[1] == ""  # Lost unknown -> empty field


@settings(deadline=None)
@given(
    n=st.integers(1, 70),
    batch=st.integers(1, 40),
    seed=st.integers(0, 2**32 - 1),
    frame_mode=st.sampled_from(["sequential", "random", "big"]),
)
def test_round_trip_property(tmp_path_factory, n, batch, seed, frame_mode) -> None:
    rng = np.random.default_rng(seed)
    frames = np.zeros(n, dtype=FRAME_DTYPE)
    bits = rng.integers(0, 2**32, size=(n, 59, 20), dtype=np.uint64).astype(np.uint32)
    vals = bits.view(np.float32)  # every bit pattern: NaNs, infinities, subnormals, -0.0
    pick = rng.random((n, 59, 20))
    vals = np.where(pick < 0.2, SPECIALS[rng.integers(0, len(SPECIALS), (n, 59, 20))], vals)
    vals = np.where(np.isnan(vals), np.float32(np.nan), vals)  # the CSV keeps NaN, not payloads
    start = 0
    for name in FLOAT_FIELDS:
        width = frames[name].shape[-1]
        frames[name] = vals[:, :, start : start + width]
        start += width
    frames["lost"] = rng.choice(np.array([0, 1, LOST_UNKNOWN], np.uint8), size=(n, 59))
    if frame_mode == "sequential":
        frames["frame"] = np.arange(n) + int(rng.integers(0, 10**6))
    elif frame_mode == "random":
        frames["frame"] = rng.integers(0, 10**12, n)
    else:
        frames["frame"] = rng.integers(2**60, 2**62, n)
    d = tmp_path_factory.mktemp("rt")
    path = d / ("c.csv.gz" if seed % 3 == 0 else "c.csv")
    with CsvWriter(path) as w:  # in pieces, across the reader's batch boundaries
        for i in range(0, n, 17):
            w.write(frames[i : i + 17])
    batches = list(read_csv(path, batch_size=batch))
    assert all(1 <= len(b) <= batch for b in batches)
    assert_same(concat(batches), frames)


def test_nan_payloads_read_back_as_nan(tmp_path: Path) -> None:
    frames = random_frames(2)
    frames["joint_posi"][0, 0, 0] = np.uint32(0x7FC12345).view(np.float32)
    p = tmp_path / "c.csv"
    write_csv(p, frames)
    assert np.isnan(read_all(p)["joint_posi"][0, 0, 0])


def test_write_iterable_of_batches_and_empty(tmp_path: Path) -> None:
    frames = random_frames(30)
    p = tmp_path / "c.csv"
    assert write_csv(p, (frames[i : i + 7] for i in range(0, 30, 7))) == 30
    assert_same(read_all(p), frames)
    q = tmp_path / "empty.csv"
    assert write_csv(q, np.zeros(0, FRAME_DTYPE)) == 0
    assert list(read_csv(q)) == []  # header only: zero batches


def test_legacy_skeleton_written_and_detected(tmp_path: Path) -> None:
    frames = random_frames(5)
    p = tmp_path / "legacy.csv"
    write_csv(p, frames, skeleton=LEGACY)
    assert "Spine3-Sensor-Lost" in p.read_text().splitlines()[0]
    reader = read_csv(p)
    assert reader.skeleton is LEGACY
    assert_same(concat(reader), frames)
    e = error_of(p, skeleton=AXIS_STUDIO)
    assert e.line == 1 and e.column == "Spine3-Sensor-Lost"
    assert "legacy" in str(e)


def test_avatar_argument(tmp_path: Path) -> None:
    p = tmp_path / "c.csv"
    write_csv(p, random_frames(3))
    out = read_all(p, avatar=4)
    assert (out["avatar"] == 4).all()
    assert (out["recv_mono_ns"] == 0).all() and (out["recv_wall_ns"] == 0).all()


# ---- accepted variants ----------------------------------------------------------------------


def test_shuffled_columns_and_other_number_formats(tmp_path: Path) -> None:
    frames = random_frames(25, 3)
    frames["lost"][2] = LOST_UNKNOWN
    lines = rows_text(frames, tmp_path)
    rows = [line.split(",") for line in lines]
    order = list(range(N_COLUMNS))
    random.Random(5).shuffle(order)
    shuffled = [",".join(r[j] for j in order) for r in rows]
    p = tmp_path / "shuffled.csv"
    p.write_text("\n".join(shuffled) + "\n")
    assert_same(read_all(p, batch_size=8), frames)
    # other writers' number styles read back to the same float32 values
    reformatted = [lines[0]] + [
        ",".join([r[0]] + [f"{float(x):.9g}" if x not in ("", "0", "1") else x for x in r[1:]])
        for r in rows[1:]
    ]
    q = tmp_path / "g.csv"
    q.write_text("\n".join(reformatted))  # and no final newline
    assert_same(read_all(q), frames)


def test_frame_count_first_line(tmp_path: Path) -> None:
    frames = random_frames(12)
    lines = rows_text(frames, tmp_path)
    p = tmp_path / "export.csv"
    p.write_text("12\n" + "\n".join(lines) + "\n")
    reader = read_csv(p)
    assert reader.declared_frames == 12 and reader.header_line == 2
    assert_same(concat(reader), frames)
    bad = tmp_path / "short.csv"
    bad.write_text("13\n" + "\n".join(lines) + "\n")
    e = error_of(bad)
    assert e.line == 1 and "declares 13 frames" in str(e) and "12 rows" in str(e)
    assert len(read_all(bad, check_count=False)) == 12
    # a line error in such a file counts physical lines: the header is line 2
    lines2 = list(lines)
    lines2[3] = lines2[3].replace("+", "x", 1)
    bad2 = tmp_path / "bad2.csv"
    bad2.write_text("12\n" + "\n".join(lines2) + "\n")
    assert error_of(bad2).line == 5


def test_missing_frame_no_uses_row_index(tmp_path: Path) -> None:
    frames = random_frames(30, first=100)
    lines = rows_text(frames, tmp_path)
    p = tmp_path / "nofn.csv"
    p.write_text("\n".join(line.split(",", 1)[1] for line in lines) + "\n")
    out = read_all(p, batch_size=7)
    np.testing.assert_array_equal(out["frame"], np.arange(30))
    frames["frame"] = np.arange(30)
    assert_same(out, frames)


def test_gzip_by_magic_bytes_crlf_bom_trailing_blank_lines(tmp_path: Path) -> None:
    frames = random_frames(9)
    lines = rows_text(frames, tmp_path)
    data = ("\ufeff" + "\r\n".join(lines) + "\r\n\r\n\n").encode("utf-8")
    p = tmp_path / "export.txt"  # gzip, whatever the name says
    p.write_bytes(gzip.compress(data))
    assert_same(read_all(p), frames)
    q = tmp_path / "plain.csv"
    q.write_bytes(data)
    assert_same(read_all(q, batch_size=4), frames)


def test_trailing_comma_when_the_header_has_one(tmp_path: Path) -> None:
    frames = random_frames(6)
    lines = rows_text(frames, tmp_path)
    p = tmp_path / "tc.csv"
    p.write_text("\n".join(line + "," for line in lines) + "\n")
    assert_same(read_all(p), frames)
    q = tmp_path / "tc_rows_only.csv"  # rows with a comma the header lacks: long rows
    q.write_text("\n".join([lines[0]] + [line + "," for line in lines[1:]]) + "\n")
    e = error_of(q)
    assert e.line == 2 and "long row" in str(e)


def test_gzip_written_by_extension(tmp_path: Path) -> None:
    frames = random_frames(50)
    p = tmp_path / "c.csv.gz"
    write_csv(p, frames)
    assert p.read_bytes()[:2] == b"\x1f\x8b"
    assert_same(read_all(p), frames)


# ---- bad input: file, line and column named -------------------------------------------------


def write_variant(tmp_path: Path, lines: list[str], name: str = "bad.csv") -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def field_index(name: str) -> int:
    return column_names().index(name)


@pytest.fixture
def base_lines(tmp_path: Path) -> list[str]:
    frames = random_frames(40, 9)
    frames["lost"][:, 5] = 0
    return rows_text(frames, tmp_path)


def set_field(lines: list[str], row: int, column: str, value: str) -> list[str]:
    out = list(lines)
    fields = out[row].split(",")
    fields[field_index(column)] = value
    out[row] = ",".join(fields)
    return out


@pytest.mark.parametrize(
    ("column", "value", "words"),
    [
        ("RightArm-Joint-Posi-y", "abc", "non-numeric value 'abc'"),
        ("RightArm-Joint-Posi-y", "1.5.2", "non-numeric"),
        ("RightArm-Joint-Posi-y", "", "empty value"),
        ("RightArm-Joint-Posi-y", "1e39", "beyond the float32 range"),
        ("Hips-Bone-Quat-w", "0x10", "non-numeric"),
        ("Spine-Sensor-Lost", "2", "Lost must be 0 or 1"),
        ("Spine-Sensor-Lost", "255", "Lost must be 0 or 1"),
        ("Spine-Sensor-Lost", "-1", "Lost must be 0 or 1"),
        ("Spine-Sensor-Lost", "x", "Lost must be 0 or 1"),
        ("Frame-No", "1.5", "Frame-No must be a non-negative integer"),
        ("Frame-No", "-3", "Frame-No must be a non-negative integer"),
        ("Frame-No", "", "Frame-No must be a non-negative integer"),
        ("Frame-No", "abc", "Frame-No must be a non-negative integer"),
    ],
)
def test_bad_value_names_line_and_column(tmp_path, base_lines, column, value, words) -> None:
    row = 23  # line 24 of the file: inside the second batch of 16 rows
    p = write_variant(tmp_path, set_field(base_lines, row, column, value))
    e = error_of(p, batch_size=16)
    assert e.path == str(p) and e.line == row + 1 and e.column == column
    assert words in str(e)
    assert str(p) in str(e) and f"line {row + 1}" in str(e) and column in str(e)


def test_bad_value_in_shuffled_file(tmp_path, base_lines) -> None:
    rows = [line.split(",") for line in set_field(base_lines, 3, "LeftHand-Sensor-Gyro-z", "?")]
    order = list(range(N_COLUMNS))
    random.Random(1).shuffle(order)
    p = write_variant(tmp_path, [",".join(r[j] for j in order) for r in rows])
    e = error_of(p)
    assert (e.line, e.column) == (4, "LeftHand-Sensor-Gyro-z")


def test_short_and_long_rows(tmp_path, base_lines) -> None:
    lines = list(base_lines)
    lines[10] = lines[10].rsplit(",", 3)[0]  # three fields fewer
    e = error_of(write_variant(tmp_path, lines))
    assert e.line == 11 and "short row: 1237 fields" in str(e)
    assert e.column == "LeftHandPinky3-Bone-Quat-y"  # the first missing one
    lines = list(base_lines)
    lines[30] += ",0.5"
    e = error_of(write_variant(tmp_path, lines, "long.csv"))
    assert e.line == 31 and "long row: 1241 fields" in str(e) and e.column.startswith("#1241")


def test_empty_line_inside_the_data(tmp_path, base_lines) -> None:
    lines = [*base_lines[:6], "", *base_lines[6:]]
    e = error_of(write_variant(tmp_path, lines))
    assert e.line == 7 and "empty line" in str(e)


def test_whitespace_line_is_a_short_row(tmp_path, base_lines) -> None:
    lines = [*base_lines[:6], "   ", *base_lines[6:]]
    e = error_of(write_variant(tmp_path, lines))
    assert e.line == 7 and "short row" in str(e)


def test_truncated_last_row(tmp_path, base_lines) -> None:
    p = tmp_path / "cut.csv"
    text = "\n".join(base_lines)
    p.write_text(text[: len(text) - 4000])  # as a killed writer could leave it
    e = error_of(p)
    assert e.line == len(base_lines) and "short row" in str(e)


def test_truncated_gzip(tmp_path, base_lines) -> None:
    p = tmp_path / "cut.csv.gz"
    data = gzip.compress(("\n".join(base_lines) + "\n").encode())
    p.write_bytes(data[: len(data) // 2])
    e = error_of(p)
    assert e.path == str(p) and "gzip stream is cut short" in str(e)
    assert e.line == zlib.decompressobj(31).decompress(data[: len(data) // 2]).count(b"\n") + 1


def test_duplicate_column(tmp_path, base_lines) -> None:
    lines = list(base_lines)
    header = lines[0].split(",")
    header[field_index("Head-Joint-Velo-z")] = "Head-Joint-Velo-x"
    lines[0] = ",".join(header)
    e = error_of(write_variant(tmp_path, lines))
    assert e.line == 1 and e.column == "Head-Joint-Velo-x" and "duplicate" in str(e)


def test_unknown_column(tmp_path, base_lines) -> None:
    lines = list(base_lines)
    header = lines[0].split(",")
    header[field_index("Head-Joint-Velo-z")] = "Head-Joint-Speed-z"
    lines[0] = ",".join(header)
    e = error_of(write_variant(tmp_path, lines))
    assert e.line == 1 and e.column == "Head-Joint-Speed-z" and "unknown column" in str(e)


def test_missing_columns_all_listed(tmp_path, base_lines) -> None:
    drop = {
        field_index(n)
        for n in ("Hips-Sensor-Gyro-y", "LeftFoot-Sensor-Lost", "LeftHandPinky3-Bone-Quat-w")
    }
    lines = [
        ",".join(f for j, f in enumerate(line.split(",")) if j not in drop) for line in base_lines
    ]
    p = write_variant(tmp_path, ["7", *lines])  # with a frame-count line: header on line 2
    e = error_of(p)
    assert e.line == 2 and e.column == "Hips-Sensor-Gyro-y"
    assert (
        "3 missing columns: Hips-Sensor-Gyro-y, LeftFoot-Sensor-Lost, "
        "LeftHandPinky3-Bone-Quat-w" in str(e)
    )


def test_empty_file_and_count_line_only(tmp_path: Path) -> None:
    p = tmp_path / "empty.csv"
    p.write_bytes(b"")
    e = error_of(p)
    assert e.line == 1 and "empty file" in str(e)
    q = tmp_path / "count.csv"
    q.write_text("0\n")
    assert error_of(q).line == 2


def test_lost_column_must_be_numbers_even_in_fast_layout(tmp_path, base_lines) -> None:
    # a '2' has the writer's layout byte for byte except for its value
    p = write_variant(tmp_path, set_field(base_lines, 1, "Hips-Sensor-Lost", "2"))
    e = error_of(p)
    assert (e.line, e.column) == (2, "Hips-Sensor-Lost")


# ---- writer behaviour -----------------------------------------------------------------------


def test_existing_file_not_overwritten(tmp_path: Path) -> None:
    p = tmp_path / "c.csv"
    p.write_text("keep me")
    with pytest.raises(FileExistsError):
        CsvWriter(p)
    with pytest.raises(FileExistsError):
        write_csv(p, random_frames(2))
    assert p.read_text() == "keep me"
    write_csv(p, random_frames(2), overwrite=True)
    assert len(read_all(p)) == 2


def test_flush_leaves_whole_rows_readable(tmp_path: Path) -> None:
    frames = random_frames(25)
    for name in ("live.csv", "live.csv.gz"):
        p = tmp_path / name
        with CsvWriter(p) as w:
            w.write(frames[:10])
            w.flush(fsync=True)
            if name.endswith(".gz"):
                # a sync-flushed stream: everything so far decompresses (end marker still missing)
                text = zlib.decompressobj(wbits=31).decompress(p.read_bytes())
            else:
                text = p.read_bytes()
            assert text.count(b"\n") == 11 and text.endswith(b"\n")
            w.write(frames[10:])
            assert w.frames_written == 25
        assert_same(read_all(p), frames)


def test_writer_rejects_what_the_reader_would_not_give_back(tmp_path: Path) -> None:
    frames = random_frames(3)
    frames["lost"][1, 2] = 7
    with pytest.raises(ValueError, match="Lost"):
        write_csv(tmp_path / "a.csv", frames)
    frames = random_frames(3)
    frames["frame"][2] = -1
    with pytest.raises(ValueError, match="frame"):
        write_csv(tmp_path / "b.csv", frames)
    with pytest.raises(TypeError):
        write_csv(tmp_path / "c.csv", np.zeros(3))


# ---- streaming ------------------------------------------------------------------------------


def test_large_file_streams_in_bounded_batches(tmp_path: Path) -> None:
    p = tmp_path / "big.csv"
    n = 5000
    with CsvWriter(p) as w:
        for i in range(0, n, 1000):
            w.write(random_frames(1000, i, first=i))
    reader = read_csv(p, batch_size=256)
    sizes = []
    last = -1
    for batch in reader:
        sizes.append(len(batch))
        assert batch["frame"][0] == last + 1
        last = int(batch["frame"][-1])
        # the reader holds one chunk plus one read block, never the file
        assert reader._lines.buffered <= 256 * 20_000 + (4 << 20)
    assert max(sizes) == 256 and sum(sizes) == n and all(s == 256 for s in sizes[:-1])
    assert last == n - 1 and reader.rows_read == n


def test_all_lost_unknown_layout(tmp_path: Path) -> None:
    """Streams without Lost (BVH) write empty Lost fields everywhere; they read back, fast."""
    frames = random_frames(50, 4)
    frames["lost"] = LOST_UNKNOWN
    frames["sensor_gyro"][::3] = np.nan
    p = tmp_path / "bvh.csv"
    write_csv(p, frames)
    assert_same(read_all(p, batch_size=20), frames)
    frames["sensor_gyro"] = 0.5
    q = tmp_path / "bvh2.csv"
    write_csv(q, frames)
    assert_same(read_all(q), frames)
    lines = q.read_text().splitlines()
    p2 = write_variant(tmp_path, set_field(lines, 9, "Head-Bone-Quat-z", "1,5"), "b2.csv")
    e = error_of(p2)
    assert e.line == 10 and "long row" in str(e)
    p3 = write_variant(tmp_path, set_field(lines, 9, "Head-Sensor-Lost", "3"), "b3.csv")
    e = error_of(p3)
    assert (e.line, e.column) == (10, "Head-Sensor-Lost")


@pytest.mark.parametrize("n", [1, 255, 256, 257, 1100])
def test_valid_files_never_take_the_slow_path(tmp_path: Path, monkeypatch, n: int) -> None:
    """The per-field pass is for naming errors; chunk boundaries must not send rows there."""
    from mocapstream.capture import csv as csv_module

    def refuse(self, chunk, n_lines, first):
        raise AssertionError(f"slow path for a valid chunk at line {first}")

    monkeypatch.setattr(csv_module.CsvReader, "_parse_slow", refuse)
    monkeypatch.setattr(csv_module, "_READ_SIZE", 1 << 16)  # many refills
    frames = random_frames(n, n, first=9990)  # crosses 10000: Frame-No gains a digit
    p = tmp_path / "c.csv"
    write_csv(p, frames)
    assert_same(read_all(p, batch_size=256), frames)
    lines = rows_text(frames, tmp_path)
    rows = [line.split(",") for line in lines]
    q = tmp_path / "g.csv"  # the loadtxt path too
    q.write_text("\n".join(",".join(x.lstrip("+") for x in r) for r in rows) + "\n")
    assert_same(read_all(q, batch_size=256), frames)


@pytest.mark.filterwarnings("ignore::mocapstream.capture.csv.TornRowWarning")
def test_torn_last_row(tmp_path: Path) -> None:
    """A writer killed mid-write leaves a cut last row: an error, or dropped when allowed."""
    frames = random_frames(300, 2)
    p = tmp_path / "c.csv"
    write_csv(p, frames)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 5000])
    e = error_of(p)
    assert e.line == 301 and "short row" in str(e)
    for batch in (256, 300, 7):
        reader = read_csv(p, batch_size=batch, allow_torn_tail=True)
        assert_same(concat(reader), frames[:299])
        assert reader.torn_tail and reader.rows_read == 299
    # only the very last line, and only without its newline
    lines = data.decode().splitlines()
    lines[100] = lines[100][:-5000]
    p.write_text("\n".join(lines))
    assert error_of(p, allow_torn_tail=True).line == 101
    # a cut inside the last number can leave text that parses: the row length still tells
    for rows, batch in ((2, 1), (2, 5), (300, 256), (300, 299)):
        two = tmp_path / "two.csv"
        write_csv(two, frames[:rows], overwrite=True)
        two.write_bytes(two.read_bytes()[:-10])  # "+1.2345" is a number, but not the value
        reader = read_csv(two, batch_size=batch, allow_torn_tail=True)
        assert_same(concat(reader), frames[: rows - 1])
        assert reader.torn_tail
    # other writers' files may end without a newline: their last row stays
    q = tmp_path / "g.csv"
    q.write_text("\n".join(line.replace("+", "") for line in lines[:5]))
    reader = read_csv(q, allow_torn_tail=True)
    assert len(concat(reader)) == 4 and not reader.torn_tail


def bvh_like(n: int, seed: int = 0, first: int = 0) -> np.ndarray:
    """What a stream without Lost and sensor data records: empty Lost, NaN sensor fields."""
    frames = random_frames(n, seed, first=first)
    frames["lost"] = LOST_UNKNOWN
    for name in ("sensor_quat", "sensor_gyro", "sensor_acce", "joint_velo"):
        frames[name] = np.nan
    frames["lost"][:, 3] = 1  # one segment that does say
    frames["joint_posi"][:, 7, 1] = np.inf
    frames["joint_posi"][:, 8, 2] = -np.inf
    return frames


def test_repeated_row_layout_is_decoded_without_numpy_parsers(tmp_path, monkeypatch) -> None:
    from mocapstream.capture import csv as csv_module

    def refuse(self, chunk, n_lines, first):
        raise AssertionError(f"general path for the writer's own rows at line {first}")

    monkeypatch.setattr(csv_module.CsvReader, "_parse_general", refuse)
    frames = bvh_like(700, 3, first=9500)  # Frame-No gains a digit inside a batch
    p = tmp_path / "bvh.csv"
    write_csv(p, frames)
    assert_same(read_all(p, batch_size=256), frames)
    assert_same(read_all(p, batch_size=3), frames)


@pytest.mark.filterwarnings("ignore::mocapstream.capture.csv.TornRowWarning")
def test_repeated_row_layout_errors_and_torn_tail(tmp_path) -> None:
    frames = bvh_like(40, 5)
    p = tmp_path / "bvh.csv"
    write_csv(p, frames)
    lines = p.read_text().splitlines()
    bad = write_variant(tmp_path, set_field(lines, 12, "Head-Sensor-Gyro-y", "nax"))
    e = error_of(bad)
    assert (e.line, e.column) == (13, "Head-Sensor-Gyro-y") and "non-numeric" in str(e)
    bad = write_variant(tmp_path, set_field(lines, 12, "Hips-Sensor-Lost", "7"), "b2.csv")
    assert (error_of(bad).line, error_of(bad).column) == (13, "Hips-Sensor-Lost")
    data = p.read_bytes()
    for cut in (1, 3, 10, 5000):  # 1: only the newline is missing, the row is whole
        t = tmp_path / f"torn{cut}.csv"
        t.write_bytes(data[:-cut])
        reader = read_csv(t, batch_size=16, allow_torn_tail=True)
        assert_same(concat(reader), frames[: 40 if cut == 1 else 39])
        assert reader.torn_tail == (cut != 1)


def test_a_batch_larger_than_the_file_allocates_only_what_the_file_holds() -> None:
    """batch_size=10**7 on a 360-row file: the read buffer stays near the file's size (it used
    to be sized by the batch asked for: gigabytes, seconds to allocate)."""
    from mocapstream.capture.csv import CsvReader

    path = Path(__file__).resolve().parents[1] / "fixtures" / "walk-240hz-lost.csv.gz"
    small = CsvReader(path, batch_size=1000)
    want = np.concatenate(list(small))
    with CsvReader(path, batch_size=10**7) as reader:
        got = np.concatenate(list(reader))
        held = reader._lines.buffered
    for name in want.dtype.names:  # field by field, bit for bit (padding bytes are not data)
        assert got[name].tobytes() == want[name].tobytes(), name
    raw = len(gzip.decompress(path.read_bytes()))
    assert held < raw + (32 << 20), (held, raw)
