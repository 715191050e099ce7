"""Parquet captures (docs/DATAFRAME.md): convert to and from every kind bit for bit, the flat
layout and session metadata a Parquet reader sees, one file per avatar, row groups that bound
memory, no file on a failure, open_capture / replay / info on it, and the extra's absence."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import mocapstream
from mocapstream import convert, create_capture, open_capture
from mocapstream.capture.synthetic import synthetic_frames
from mocapstream.cli import main
from mocapstream.record import FRAME_DTYPE, LOST_UNKNOWN

from .cli_helpers import ENV
from .test_dataframe import canonical

pq = pytest.importorskip("pyarrow.parquet")
pd = pytest.importorskip("pandas")

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "walk-240hz-lost.csv.gz"


def read_all(path: Path, **options: object) -> np.ndarray:
    with open_capture(path, **options) as cap:
        return np.concatenate(list(cap.frames(4096)) or [np.zeros(0, FRAME_DTYPE)])


def awkward(frames: np.ndarray) -> np.ndarray:
    """Records with what a real capture has besides Lost bursts: NaN fields, NaN payloads, -0.0,
    Lost unknown, a frame without receive times."""
    f = frames.copy()
    f["joint_posi"][5:9, 20:] = np.nan
    f["sensor_acce"][2, 3].view(np.uint32)[:] = [0x7FC0BEEF, 0xFF800001, 0x80000000]
    f["lost"][10:14, :] = LOST_UNKNOWN
    f["recv_wall_ns"][12] = 0
    f["recv_mono_ns"][12] = 0
    return f


@pytest.fixture
def take(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    """An MCAP of two performers with Lost bursts and NaN fields."""
    per = [awkward(a) for a in synthetic_frames(3, 60, performers=2, lost_bursts=3)]
    assert all((a["lost"] == 1).any() for a in per)
    path = tmp_path / "take.mcap"
    session = {"source": "udp 127.0.0.1:7001", "skeleton": "axis-studio", "wire_format": "calc",
               "rate_hz": "60"}
    with create_capture(path, metadata=session, rate_hz=60) as sink:
        for i in range(0, 180, 50):  # interleaved, as a recorder writes them
            sink.write(np.concatenate([a[i:i + 50] for a in per]))
    return path, per


def test_mcap_to_parquet_and_back_is_bit_exact(take, tmp_path: Path) -> None:
    path, per = take
    summary = convert(path, tmp_path / "take.parquet")
    files = {int(a): Path(p) for a, p in summary["files"].items()}
    assert files == {0: tmp_path / "take.parquet", 1: tmp_path / "take.avatar1.parquet"}
    for a, f in files.items():
        assert canonical(read_all(f)) == canonical(per[a])
        convert(f, tmp_path / f"back{a}.mcap")
        assert canonical(read_all(tmp_path / f"back{a}.mcap")) == canonical(per[a])


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast")  # the CSV of a sNaN
def test_csv_to_parquet_and_back_is_the_same_text(tmp_path: Path) -> None:
    frames = awkward(synthetic_frames(2, 60, lost_bursts=2)[0])
    frames["recv_wall_ns"] = frames["recv_mono_ns"] = 0  # a CSV has none
    src = tmp_path / "walk.csv"
    with create_capture(src) as sink:
        sink.write(frames)
    convert(src, tmp_path / "walk.parquet")
    assert canonical(read_all(tmp_path / "walk.parquet")) == canonical(read_all(src))
    convert(tmp_path / "walk.parquet", tmp_path / "again.csv")
    assert (tmp_path / "again.csv").read_bytes() == src.read_bytes()
    # and the bundled capture with real Lost bursts, through gzip
    convert(FIXTURE, tmp_path / "fixture.parquet")
    convert(tmp_path / "fixture.parquet", tmp_path / "fixture.csv.gz")
    assert canonical(read_all(tmp_path / "fixture.csv.gz")) == canonical(read_all(FIXTURE))


def test_a_parquet_reader_sees_flat_named_typed_columns_and_the_session(take,
                                                                       tmp_path: Path) -> None:
    path, per = take
    out = tmp_path / "take.parquet"
    convert(path, out)
    schema = pq.read_schema(out)
    assert schema.names[:6] == ["Avatar", "Frame-No", "Recv-Mono-ns", "Recv-Wall-ns",
                                "Hips-Sensor-Lost", "Hips-Sensor-Quat-x"]
    assert len(schema.names) == 4 + 59 * 21
    assert str(schema.field("Hips-Sensor-Lost").type) == "uint8"
    assert str(schema.field("RightForeArm-Joint-Posi-x").type) == "float"
    kv = {k.decode(): v.decode() for k, v in schema.metadata.items()}
    assert kv["skeleton"] == "axis-studio" and kv["rate_hz"] == "60"
    assert kv["source"] == "udp 127.0.0.1:7001" and kv["source.wire_format"] == "calc"
    assert kv["software"] == f"mocapstream {mocapstream.__version__}"
    assert kv["avatar"] == "0" and kv["mocapstream.format"] == "mocapstream.frames"
    df = pd.read_parquet(out)  # plain pandas: the types come back from the pandas metadata
    assert str(df["Hips-Sensor-Lost"].dtype) == "UInt8"
    assert int(df["Hips-Sensor-Lost"].isna().sum()) == int((per[0]["lost"][:, 0] == 255).sum())
    assert str(df["Recv-Wall-ns"].dtype) == "Int64" and df["Recv-Wall-ns"].isna().sum() == 1
    assert df["RightForeArm-Joint-Posi-x"].dtype == np.float32
    assert df["Frame-No"].tolist() == per[0]["frame"].tolist()
    assert mocapstream.to_dataframe(read_all(out)).shape == (len(df), 1 + 59 * 21)
    # and plain pandas' DataFrame of it goes back to the records, bit for bit
    assert canonical(mocapstream.from_dataframe(df)) == canonical(per[0])


def test_row_groups_bound_what_a_writer_holds(tmp_path: Path) -> None:
    frames = synthetic_frames(5, 60)[0]
    out = tmp_path / "rg.parquet"
    with create_capture(out) as sink:
        sink.row_group = 64
        for i in range(0, len(frames), 10):
            sink.write(frames[i:i + 10])
            assert all(f._n < 64 for f in sink._files.values())  # never a group's worth held
    meta = pq.ParquetFile(out).metadata
    sizes = [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]
    assert sizes == [64] * (300 // 64) + [300 % 64]
    assert canonical(read_all(out)) == canonical(frames)


def test_a_failure_leaves_no_file_and_an_old_one_untouched(tmp_path: Path, monkeypatch) -> None:
    from mocapstream.capture import parquet

    frames = synthetic_frames(1, 60)[0]
    out = tmp_path / "x.parquet"
    with pytest.raises(RuntimeError), create_capture(out) as sink:
        sink.write(frames)
        raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []
    out.write_bytes(b"old")
    bad = tmp_path / "bad.csv"
    with create_capture(bad) as sink:
        sink.write(synthetic_frames(20, 60)[0])  # 1200 rows: two batches of convert's reader
    lines = bad.read_text().splitlines()
    lines[1100] = "1,2,3"  # a row that does not parse, in the second batch
    bad.write_text("\n".join(lines) + "\n")
    groups: list[int] = []
    write_group = parquet._ParquetFile._write_group

    def counted(self: object, n: int) -> None:
        write_group(self, n)
        groups.append(n)

    class SmallGroups(parquet.ParquetSink):
        def __init__(self, *args: object, **kw: object) -> None:
            super().__init__(*args, row_group_frames=64, **kw)

    monkeypatch.setattr(parquet._ParquetFile, "_write_group", counted)
    monkeypatch.setattr(parquet, "ParquetSink", SmallGroups)
    with pytest.raises(mocapstream.CsvFormatError):
        convert(bad, out, overwrite=True)
    assert groups == [64] * 16  # the first batch's 1024 rows were written as row groups
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv", "x.parquet"]


def test_open_capture_and_info_read_it(take, tmp_path: Path, capsys) -> None:
    path, per = take
    out = tmp_path / "take.parquet"
    convert(path, out)
    renamed = tmp_path / "take.data"
    renamed.write_bytes(out.read_bytes())
    for p in (out, renamed):  # by name, and by its PAR1 magic
        with open_capture(p) as cap:
            assert cap.kind == "parquet" and cap.rate_hz == pytest.approx(60)
            assert cap.avatars == [0] and cap.count() == 180
            assert cap.metadata["skeleton"] == "axis-studio"
            assert cap.metadata["session"]["source"] == "udp 127.0.0.1:7001"
    assert main(["info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 180 and info["per_avatar"] == {"0": {"frames": 180}}
    assert info["rate_hz"] == pytest.approx(60) and info["session"]["skeleton"] == "axis-studio"
    lost = per[0]["lost"]
    known = lost != LOST_UNKNOWN
    assert info["lost_pct"] == pytest.approx(100 * (lost == 1).sum() / known.sum(), abs=1e-3)
    assert info["lost_unknown_frames"] == 4
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().err
    assert "Parquet" in text and "180" in text and "60 Hz" in text


async def test_replay_sends_a_parquet_capture(tmp_path: Path) -> None:
    from mocapstream import Receiver
    from mocapstream.testing import assert_frames_match, start_replay

    per = synthetic_frames(3, 60, lost_bursts=3)  # what a Calc stream carries (no NaN fields)
    out = tmp_path / "take.parquet"
    with create_capture(out) as sink:
        sink.write(per[0])
    got: list[np.ndarray] = []
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        rx.on_frame(lambda f: got.append(f.copy()))
        replay = start_replay(out, udp=rx.bound_address, speed=8)
        try:
            summary = await replay.wait_done_async()
            await rx.wait_for_frames(summary["frames_sent"], timeout=5)
        finally:
            replay.stop()
    assert summary["frames_sent"] == 180 and summary["rate_hz"] == pytest.approx(60)
    assert canonical(replay.frames) == canonical(per[0])
    assert_frames_match(got, replay.frames)


def test_record_refuses_a_parquet_output(tmp_path: Path) -> None:
    from mocapstream.capture.kinds import CaptureError
    from mocapstream.capture.recorder import open_sink

    with pytest.raises(CaptureError, match=r"record to \.mcap and convert"):
        open_sink(tmp_path / "x.parquet")
    done = subprocess.run([sys.executable, "-m", "mocapstream", "record", "--out",
                           str(tmp_path / "x.parquet"), "--udp", "127.0.0.1:0"],
                          capture_output=True, text=True, env=ENV, timeout=60)
    assert done.returncode == 2
    (line,) = done.stderr.splitlines()
    assert "readable only once complete" in line and "record to .mcap" in line
    assert list(tmp_path.iterdir()) == []


#: A Python whose imports of pandas and pyarrow fail, as where the dataframe extra is missing.
BLOCKED = ("import sys; sys.modules['pandas'] = None; sys.modules['pyarrow'] = None; "
           "sys.modules['pyarrow.parquet'] = None\n")


def blocked(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKED + code], capture_output=True,
                          text=True, env=ENV, timeout=120)


def test_without_the_extra_parquet_says_what_to_install_and_the_rest_works(
        tmp_path: Path) -> None:
    cli = "from mocapstream.cli import main; sys.exit(main(sys.argv[1:]))"
    hint = "python3 -m pip install 'mocapstream[dataframe]'"

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", BLOCKED + cli, *args], capture_output=True,
                              text=True, env=ENV, timeout=120)

    helped = run("--help")
    assert helped.returncode == 0 and "convert" in helped.stdout, helped.stderr
    assert run("convert", "--help").returncode == 0
    mcap, csv = tmp_path / "a.mcap", tmp_path / "a.csv"
    assert run("convert", str(FIXTURE), str(mcap)).returncode == 0
    assert run("convert", str(mcap), str(csv)).returncode == 0
    assert run("info", str(mcap)).returncode == 0
    done = run("convert", str(mcap), str(tmp_path / "a.parquet"))
    assert done.returncode == 1
    assert done.stderr.splitlines() == [f"mocapstream convert: writing Parquet needs pyarrow: "
                                        f"{hint}"]
    assert not (tmp_path / "a.parquet").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv", "a.mcap"]
    made = tmp_path / "made.parquet"
    convert(mcap, made)  # with the extra, here
    for command in (["info", str(made)], ["replay", str(made), "--udp", "127.0.0.1:9", "--max"],
                    ["convert", str(made), str(tmp_path / "b.mcap")]):
        done = run(*command)
        assert done.returncode == 1, done.stderr
        (line,) = done.stderr.splitlines()
        assert line.startswith(f"mocapstream {command[0]}: ") and line.endswith(hint)
    assert not (tmp_path / "b.mcap").exists()
    code = ("import mocapstream\nfrom mocapstream.errors import MissingExtra\n"
            "try:\n    mocapstream.to_dataframe(mocapstream.empty_frames(1))\n"
            "except MissingExtra as e:\n    print(e)")
    done = blocked(code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"mocapstream.to_dataframe needs pandas: {hint}"


def test_a_parquet_file_of_several_avatars_replays_each(tmp_path: Path) -> None:
    """Not what convert writes (a file per avatar), but what pandas makes of a concatenation."""
    import pyarrow as pa

    from mocapstream.capture.parquet import parquet_schema, record_batch
    from mocapstream.replay.sources import open_sources

    per = synthetic_frames(0.5, 60, performers=2)
    schema = parquet_schema()
    out = tmp_path / "both.parquet"
    pq.write_table(pa.Table.from_batches([record_batch(a, schema) for a in per]), out)
    with open_capture(out) as cap:
        assert cap.avatars == [0, 1]
    with open_capture(out, avatar=1) as cap:
        assert canonical(np.concatenate(list(cap.frames()))) == canonical(per[1])
    sources = open_sources(out)
    try:
        assert [s.avatar for s in sources] == [0, 1]
        for s, want in zip(sources, per, strict=True):
            got = np.concatenate([s.first, *s.rest])
            assert canonical(got) == canonical(want)
    finally:
        for s in sources:
            s.close()


def test_a_parquet_file_that_is_no_capture_is_one_line_and_status_1(tmp_path: Path) -> None:
    foreign, junk = tmp_path / "foreign.parquet", tmp_path / "junk.parquet"
    pd.DataFrame({"a": [1, 2]}).to_parquet(foreign)
    junk.write_bytes(b"PAR1 and no footer")
    for path, words in ((foreign, "1239 missing columns: Hips-Sensor-Lost"),
                        (junk, "not a readable Parquet file")):
        for command in (["info", str(path)], ["convert", str(path), str(tmp_path / "o.mcap")]):
            done = subprocess.run([sys.executable, "-m", "mocapstream", *command],
                                  capture_output=True, text=True, env=ENV, timeout=60)
            assert done.returncode == 1
            (line,) = done.stderr.splitlines()
            assert line.startswith(f"mocapstream {command[0]}: {path}: ") and words in line
    assert not (tmp_path / "o.mcap").exists()


def foreign_file(path: Path, frames: np.ndarray, **replace: object) -> Path:
    """A file another tool could write: our columns, with some replaced (``None``: dropped)."""
    import pyarrow as pa

    from mocapstream.capture.parquet import parquet_schema, record_batch

    table = pa.Table.from_batches([record_batch(frames, parquet_schema())])
    table = table.replace_schema_metadata(None)
    for name, values in replace.items():
        i = table.schema.get_field_index(name)
        table = table.remove_column(i)
        if values is not None:
            table = table.add_column(i, name, values if isinstance(values, pa.Array)
                                     else pa.array(values))
    pq.write_table(table, path)
    return path


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mocapstream", *args], capture_output=True,
                          text=True, env=ENV, timeout=60)


def test_foreign_columns_of_the_wrong_type_or_range_are_refused_by_name(tmp_path: Path) -> None:
    from mocapstream.capture.parquet import ParquetFormatError

    frames = synthetic_frames(0.1, 60)[0]
    n = len(frames)
    cases = {
        "str-frame": ({"Frame-No": [str(i) for i in range(n)]}, "column Frame-No is string"),
        "float-avatar": ({"Avatar": [0.5] * n}, "column Avatar is double, not an integer"),
        "float-lost": ({"Hips-Sensor-Lost": [0.0] * n}, "column Hips-Sensor-Lost is double"),
        "big-lost": ({"Head-Sensor-Lost": [300] + [0] * (n - 1)},
                     "column Head-Sensor-Lost holds 300, outside the record's 0..255"),
        "neg-avatar": ({"Avatar": [-1] * n}, "column Avatar holds -1, outside"),
        "str-float": ({"Hips-Joint-Posi-x": ["a"] * n}, "column Hips-Joint-Posi-x is string"),
    }
    for name, (replace, words) in cases.items():
        path = foreign_file(tmp_path / f"{name}.parquet", frames, **replace)
        with pytest.raises(ParquetFormatError, match=words):
            read_all(path)
        for command in (["info", str(path)], ["convert", str(path), str(tmp_path / "o.csv")]):
            done = cli(*command)
            assert done.returncode == 1, (name, done.stderr)
            (line,) = done.stderr.splitlines()
            assert line.startswith(f"mocapstream {command[0]}: {path}: ") and words in line
    assert not (tmp_path / "o.csv").exists()


def test_a_foreign_float64_beyond_float32_is_inf_without_a_warning(tmp_path: Path) -> None:
    """1e300 in another tool's float64 column is +inf (-1e300 -inf), as docs/DATAFRAME.md says:
    not numpy's "overflow encountered in cast" RuntimeWarning (an error under -W error)."""
    frames = synthetic_frames(0.1, 60)[0]
    n = len(frames)
    x = np.zeros(n)
    x[:3] = [1e300, -1e300, 1.5]
    path = foreign_file(tmp_path / "big.parquet", frames, **{"Hips-Joint-Posi-x": x})
    flat = pd.read_parquet(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = read_all(path)
        again = mocapstream.from_dataframe(flat)
    for records in (got, again):
        assert records["joint_posi"][:3, 0, 0].tolist() == [np.inf, -np.inf, 1.5]
        assert records["joint_posi"].dtype == np.float32


def test_null_frame_numbers_and_avatars_and_no_frame_column(tmp_path: Path) -> None:
    """A frame number the file lacks is the record's position in its avatar's records (as the
    docs say), in every output; a null avatar is the one the file states, else 0."""
    per = synthetic_frames(0.2, 60, performers=2)  # 12 frames each
    both = np.concatenate([per[0][:5], per[1][:7], per[0][5:], per[1][7:]])
    frame = both["frame"].tolist()
    frame[1] = frame[13] = None  # avatar 0's second record, avatar 1's 6th (positions 1 and 5)
    avatar = both["avatar"].tolist()
    avatar[2] = None
    path = foreign_file(tmp_path / "nulls.parquet", both, **{"Frame-No": frame,
                                                            "Avatar": avatar})
    got = read_all(path)
    assert got["avatar"].tolist() == both["avatar"].tolist()  # avatar 0 (none stated)
    assert got["frame"].tolist() == both["frame"].tolist()  # positions = the numbers here
    nums = foreign_file(tmp_path / "nonums.parquet", both, **{"Frame-No": None})
    both_renum = both.copy()
    both_renum["frame"] = [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 5, 6, 5, 6, 7, 8, 9, 10, 11,
                           7, 8, 9, 10, 11]
    assert canonical(read_all(nums)) == canonical(both_renum)
    with open_capture(nums, avatar=1) as cap:
        assert np.concatenate(list(cap.frames(5)))["frame"].tolist() == list(range(12))
    convert(nums, tmp_path / "n.mcap")
    convert(nums, tmp_path / "n.csv")
    assert read_all(tmp_path / "n.mcap")["frame"].tolist() == both_renum["frame"].tolist()
    assert read_all(tmp_path / "n.csv")["frame"].tolist() == list(range(12))


def test_avatar_names_survive_mcap_to_parquet_to_mcap_and_replay(tmp_path: Path) -> None:
    from mocapstream.replay.sources import open_source, open_sources

    per = synthetic_frames(0.5, 60, performers=2)
    src = tmp_path / "named.mcap"
    with create_capture(src, names={0: "Alice", 1: "Bob"}) as sink:
        sink.write(np.concatenate(per))
    summary = convert(src, tmp_path / "named.parquet")
    files = {int(a): Path(p) for a, p in summary["files"].items()}
    for a, name in ((0, "Alice"), (1, "Bob")):
        with open_capture(files[a]) as cap:
            assert cap.metadata["avatar_names"] == {a: name}
        assert pq.read_schema(files[a]).metadata[b"avatar_name"] == name.encode()
        convert(files[a], tmp_path / f"back{a}.mcap")
        with open_capture(tmp_path / f"back{a}.mcap") as cap:
            assert cap.metadata["avatar_names"] == {a: name}
        s = open_source(files[a])
        try:
            assert s.info["avatar_name"] == name
        finally:
            s.close()
    import pyarrow as pa

    from mocapstream.capture.parquet import parquet_schema, record_batch

    two = tmp_path / "two.parquet"  # two avatars in one file, its stated avatar named
    pq.write_table(pa.Table.from_batches(
        [record_batch(a, parquet_schema(metadata={"avatar": "1", "avatar_name": "Bob"}))
         for a in per]), two)
    sources = open_sources(two)
    try:
        assert [s.info["avatar_name"] for s in sources] == ["", "Bob"]
    finally:
        for s in sources:
            s.close()


def test_a_dataframe_saved_by_pandas_is_refused_with_the_way_to_read_it(tmp_path: Path) -> None:
    frames = synthetic_frames(0.1, 60)[0]
    df = mocapstream.to_dataframe(frames)
    path = tmp_path / "pandas.parquet"
    df.to_parquet(path)
    with pytest.raises(mocapstream.capture.parquet.ParquetFormatError,
                       match=r"from_dataframe\(pandas.read_parquet\(path\)\).*create_capture"):
        read_all(path)
    assert canonical(mocapstream.from_dataframe(pd.read_parquet(path))) == canonical(frames)


def test_provenance_is_one_level_through_conversions(take, tmp_path: Path) -> None:
    path, _ = take
    convert(path, tmp_path / "a.parquet")
    convert(tmp_path / "a.parquet", tmp_path / "b.parquet")
    convert(tmp_path / "b.parquet", tmp_path / "c.parquet")
    convert(tmp_path / "c.parquet", tmp_path / "d.mcap")
    convert(tmp_path / "d.mcap", tmp_path / "e.mcap")
    first = {k.decode(): v.decode() for k, v in pq.read_schema(tmp_path / "a.parquet")
             .metadata.items() if k.startswith(b"source")}
    assert first["source"] == first["source.source"] == "udp 127.0.0.1:7001"
    assert first["source.wire_format"] == "calc" and first["source.rate_hz"] == "60"
    for name in ("b.parquet", "c.parquet", "e.mcap"):
        with open_capture(tmp_path / name) as cap:
            session = cap.metadata["session"]
        assert not any(k.startswith("source.source.") for k in session), session
        # the first input's session stays the provenance, as it was
        assert {k: session.get(k) for k in first} == first or name == "e.mcap"
        assert {k: session.get(k) for k in first if k != "source"} == \
            {k: v for k, v in first.items() if k != "source"}
        assert "source.avatar" not in session and "source.converted_from" in session
        if name.endswith(".parquet"):
            assert session["converted_from"] == chr(ord(name[0]) - 1) + ".parquet"


def test_info_reads_the_footer_once_and_gives_the_lowest_and_highest_frame(
        tmp_path: Path, monkeypatch) -> None:
    from mocapstream.capture.parquet import parquet_info

    frames = synthetic_frames(0.1, 60)[0]
    frames["frame"] = [7, 8, 9, 2, 3, 4]
    out = tmp_path / "x.parquet"
    with create_capture(out) as sink:
        sink.write(frames)
    opened = []

    class Tracked(pq.ParquetFile):
        def __init__(self, *args: object, **kw: object) -> None:
            super().__init__(*args, **kw)
            opened.append(self)

    monkeypatch.setattr(pq, "ParquetFile", Tracked)
    info = parquet_info(out)
    assert (info["first_frame"], info["last_frame"]) == (2, 9)
    assert info["row_groups"] == 1 and info["columns"] == 4 + 59 * 21
    assert opened and all(f.closed for f in opened)


def test_a_damaged_page_is_one_line_naming_the_file_and_status_1(tmp_path: Path) -> None:
    out = tmp_path / "damaged.parquet"
    with create_capture(out) as sink:
        sink.write(synthetic_frames(2, 60)[0])
    data = bytearray(out.read_bytes())
    third = len(data) // 3
    data[third:third + 2000] = bytes(b ^ 0x55 for b in data[third:third + 2000])  # pages only
    out.write_bytes(bytes(data))
    for command in (["info", str(out)], ["convert", str(out), str(tmp_path / "o.csv")]):
        done = cli(*command)
        assert done.returncode == 1, done.stderr
        (line,) = done.stderr.splitlines()
        assert line.startswith(f"mocapstream {command[0]}: {out}: unreadable data ("), line
    assert not (tmp_path / "o.csv").exists()
