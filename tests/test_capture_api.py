"""The one capture API: ``open_capture`` / ``create_capture`` on every kind, the kinds table, and
``mocapstream.convert`` as a library function."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import mocapstream
from mocapstream import CaptureError, convert, create_capture, open_capture
from mocapstream.capture.bvh_file import BvhSettingsError
from mocapstream.capture.csv import TornRowWarning
from mocapstream.capture.kinds import KINDS, capture_kind, split_name
from mocapstream.codecs.pose import POSE_DTYPE
from mocapstream.record import FRAME_DTYPE
from mocapstream.skeleton import AXIS_STUDIO, LEGACY
from mocapstream.synth import generate

from .conftest import REPO
from .test_bvh_file import write_bvh, zxy_with_positions

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "walk-60hz.csv.gz"


def same(a: np.ndarray, b: np.ndarray, fields: tuple[str, ...] = FRAME_DTYPE.names) -> None:
    """Bit for bit, field by field (NaN payloads included; the dtype's padding is not data)."""
    assert len(a) == len(b)
    for name in fields:
        assert a[name].tobytes() == b[name].tobytes(), name


def read_all(path: Path, **options) -> np.ndarray:
    with open_capture(path, **options) as cap:
        return np.concatenate(list(cap.frames(batch_size=100)))


def test_csv_mcap_csv_round_trip_is_bit_exact(tmp_path: Path) -> None:
    src = read_all(FIXTURE)
    assert len(src) == 360 and src.dtype == FRAME_DTYPE
    with create_capture(tmp_path / "a.mcap", rate_hz=60.0) as sink:
        for i in range(0, len(src), 64):
            sink.write(src[i : i + 64])
    via_mcap = read_all(tmp_path / "a.mcap")
    same(via_mcap, src)
    with create_capture(tmp_path / "b.csv.gz") as sink:
        sink.write(via_mcap)
    same(read_all(tmp_path / "b.csv.gz"), src)


def test_records_with_receive_times_round_trip_through_mcap(tmp_path: Path) -> None:
    frames = np.empty(600, FRAME_DTYPE)
    frames[0::2], frames[1::2] = generate(300, avatar=0), generate(300, avatar=2, seed=1)
    t = 1_000_000_000 + (np.arange(600) // 2) * (1e9 / 120)  # both avatars at 120 Hz
    frames["recv_mono_ns"] = t.astype(np.int64)
    frames["recv_wall_ns"] = frames["recv_mono_ns"] + 1_760_000_000_000_000_000
    with create_capture(tmp_path / "two.mcap", metadata={"take": "t1"}, skeleton="legacy",
                        names={2: "Bob"}, compression="zstd") as sink:
        sink.write(frames)
    with open_capture(tmp_path / "two.mcap") as cap:
        assert cap.kind == "mcap" and cap.avatars == [0, 2]
        assert (cap.rate_hz, cap.rate_origin) == (120.0, "recv times")
        meta = cap.metadata
        assert meta["format"] == "mcap" and meta["skeleton"] == "legacy"
        assert meta["session"]["take"] == "t1" and meta["compression"] == "zstd"
        assert meta["avatar_names"] == {2: "Bob"}
        assert cap.count() == 600
        same(np.concatenate(list(cap.frames(batch_size=77))), frames)
        assert cap.closed is True and cap.damage_summary() is None
    one = read_all(tmp_path / "two.mcap", avatar=2)
    same(one, frames[frames["avatar"] == 2])
    with open_capture(tmp_path / "two.mcap", avatar=2) as cap:
        assert cap.avatars == [2] and cap.count() == 300


def test_csv_reader_says_what_the_file_says(tmp_path: Path) -> None:
    with open_capture(FIXTURE) as cap:
        assert (cap.kind, cap.holds, cap.avatars) == ("csv", "records", [0])
        assert (cap.rate_hz, cap.rate_origin) == (60.0, "file name")  # walk-60hz
        assert cap.metadata == {"format": "csv", "skeleton": "axis-studio",
                                "declared_frames": None}
        assert cap.count() == 360
        with pytest.raises(CaptureError, match="holds records, not poses"):
            cap.poses()
    frames = generate(50, 96.0, skeleton=LEGACY)
    with create_capture(tmp_path / "legacy.csv", skeleton=LEGACY) as sink:
        sink.write(frames)
    with open_capture(tmp_path / "legacy.csv", avatar=3) as cap:
        assert cap.metadata["skeleton"] == "legacy" and cap.avatars == [3]
        assert cap.rate_hz is None  # a CSV keeps no receive times, the name says no rate
        got = np.concatenate(list(cap.frames()))
    assert (got["avatar"] == 3).all()
    same(got, frames, ("frame", "lost", "bone_quat", "joint_posi", "sensor_quat"))


def test_a_csv_sink_writes_one_file_per_avatar(tmp_path: Path) -> None:
    frames = np.concatenate([generate(20, avatar=1), generate(20, avatar=4)])
    with create_capture(tmp_path / "take.csv.gz") as sink:
        sink.write(frames)
    assert sink.files() == {1: str(tmp_path / "take.csv.gz"),
                            4: str(tmp_path / "take.avatar4.csv.gz")}
    same(read_all(tmp_path / "take.avatar4.csv.gz", avatar=4), frames[20:],
         ("frame", "avatar", "bone_quat", "joint_posi"))


def test_a_torn_csv_row_is_dropped_unless_strict(tmp_path: Path) -> None:
    path = tmp_path / "cut.csv"
    with create_capture(path) as sink:
        sink.write(generate(10))
    path.write_bytes(path.read_bytes()[:-300])  # the last row cut short, as a killed writer does
    with pytest.warns(TornRowWarning):
        assert len(read_all(path)) == 9
    from mocapstream.errors import CsvFormatError

    with pytest.raises(CsvFormatError):
        read_all(path, strict=True)


def bvh_file(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    values = rng.uniform(-60, 60, (40, 59 * 6)).round(3).astype(np.float32)
    return write_bvh(tmp_path / "take.bvh", AXIS_STUDIO, zxy_with_positions, values,
                     frame_time=0.008)


def test_bvh_frames_are_what_convert_writes(tmp_path: Path) -> None:
    path = bvh_file(tmp_path)
    with open_capture(path) as cap:
        assert (cap.kind, cap.holds, cap.avatars) == ("bvh", "poses", [0])
        assert (cap.rate_hz, cap.rate_origin) == (125.0, "BVH Frame Time")
        meta = cap.metadata
        assert (meta["skeleton"], meta["rotation_order"], meta["frames"]) == (
            "axis-studio", "ZXY", 40)
        assert meta["per_joint_translation"] is True and cap.count() == 40
        frames = np.concatenate(list(cap.frames(batch_size=16)))
        batches = list(cap.poses(batch_size=16))
    assert [len(b) for b in batches] == [16, 16, 8] and batches[0].dtype == POSE_DTYPE
    poses = np.concatenate(batches)
    assert poses["frame"].tolist() == list(range(40)) and (poses["avatar"] == 0).all()
    # the same values as the file's Pose objects (what the older API gave)
    with open_capture(path) as cap:
        objects = list(cap.motion.to_poses())
    assert objects[0].rotation_order == "ZXY" and objects[0].skeleton == "axis-studio"
    np.testing.assert_array_equal(poses["euler"], np.stack([p.euler for p in objects]))
    np.testing.assert_array_equal(poses["translation"], np.stack([p.translation for p in objects]))
    summary = convert(path, tmp_path / "take.mcap")
    assert summary["frames"] == 40 and summary["rotation_order"] == "ZXY"
    same(read_all(tmp_path / "take.mcap"), frames)
    with open_capture(tmp_path / "take.mcap") as cap:  # the rate the file stated goes along
        assert (cap.rate_hz, cap.rate_origin) == (125.0, "recorded rate")
        assert cap.metadata["skeleton"] == "axis-studio"
    with pytest.raises(BvhSettingsError, match="rotation order ZXY"):
        open_capture(path, rotation_order="YXZ")


def test_convert_is_a_library_function(tmp_path: Path) -> None:
    out = tmp_path / "walk.mcap"
    summary = mocapstream.convert(FIXTURE, out, avatar=5)
    assert summary["frames"] == 360 and summary["files"] == {"5": str(out)}
    assert "input_closed" not in summary  # said of MCAP input only
    with open_capture(out) as cap:
        assert cap.avatars == [5] and cap.metadata["session"]["rate_hz"] == "60"
        assert cap.metadata["session"]["converted_from"] == FIXTURE.name
    back = tmp_path / "back.csv"
    summary = convert(out, back)
    assert summary["input_closed"] is True and summary["damaged"] is None
    same(read_all(back), read_all(FIXTURE), ("frame", "lost", "bone_quat", "joint_posi"))
    with pytest.raises(FileExistsError):  # no clobbering
        convert(out, back)
    with pytest.raises(ValueError, match="unknown output format"):
        convert(out, tmp_path / "x.txt")


def test_unknown_kinds_and_options_are_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("# notes\n")
    with pytest.raises(CaptureError, match="unknown kind of capture"):
        open_capture(tmp_path / "notes.txt")
    with pytest.raises(CaptureError, match="unknown kind of capture"):
        open_capture(tmp_path / "missing.txt")
    with pytest.raises(CaptureError, match="no such file"):
        open_capture(tmp_path / "missing.mcap")
    with pytest.raises(CaptureError, match="unknown kind of capture"):
        create_capture(tmp_path / "out.txt")
    with pytest.raises(CaptureError, match=r"takes no compression= \(it applies to MCAP"):
        create_capture(tmp_path / "out.bvh", compression="zstd")
    with pytest.raises(CaptureError, match="takes no compression"):
        create_capture(tmp_path / "out.csv", compression="zstd")
    with pytest.raises(CaptureError, match=r"takes no rotation_order= \(it applies to BVH"):
        open_capture(FIXTURE, rotation_order="ZXY")
    with pytest.raises(CaptureError, match="unknown kind of capture 'avi'"):
        open_capture(FIXTURE, kind="avi")
    assert not (tmp_path / "out.csv").exists()


def test_a_renamed_capture_is_known_by_its_content(tmp_path: Path) -> None:
    renamed = tmp_path / "take.dat"
    renamed.write_bytes(FIXTURE.read_bytes())
    with open_capture(renamed) as cap:
        assert cap.kind == "csv" and len(np.concatenate(list(cap.frames()))) == 360
    assert capture_kind(renamed, sniff=True).name == "csv"
    with create_capture(tmp_path / "m.mcap") as sink:
        sink.write(generate(3))
    (tmp_path / "m.mcap").rename(tmp_path / "m.csv")  # the content wins over the name
    assert capture_kind(tmp_path / "m.csv", sniff=True).name == "mcap"
    assert capture_kind(tmp_path / "m.csv").name == "csv"


def test_the_table_keeps_extensions_whole() -> None:
    assert split_name(Path("d/take.csv.gz")) == ("take", ".csv.gz")
    assert split_name(Path("take.bvh.gz")) == ("take", ".bvh.gz")
    assert split_name(Path("take.tar.gz")) == ("take.tar", ".gz")
    assert [k for k in KINDS if KINDS[k].writer] == ["mcap", "bvh", "csv", "parquet"]


#: Testing a name's extension outside the kinds table (``name.endswith(".csv")``, ``suffix ==``).
_EXTENSION_TEST = re.compile(
    r"""(endswith|startswith)\(\s*\(?\s*(f?["'][^"']*\.(csv|mcap|bvh|gz)\b)|\.suffix(es)?\b\s*(==|in\b)"""
)


def test_nothing_outside_the_kinds_table_tests_a_file_extension() -> None:
    root = REPO / "src" / "mocapstream"  # the source tree (an install adds fixtures/)
    offenders = []
    for path in sorted(root.rglob("*.py")):
        if path.relative_to(root).as_posix() == "capture/kinds.py":
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if _EXTENSION_TEST.search(line):
                offenders.append(f"{path.relative_to(root)}:{n}: {line.strip()}")
    assert offenders == []


@pytest.mark.parametrize("out_name", ["again.mcap", "again.csv", "again.parquet"])
def test_a_legacy_capture_stays_legacy_through_convert(tmp_path: Path, out_name: str) -> None:
    frames = generate(6, 60.0, seed=3, skeleton=LEGACY)
    src = tmp_path / "legacy.mcap"
    with create_capture(src, skeleton="legacy") as sink:
        sink.write(frames)
    out = tmp_path / out_name
    convert(src, out)
    with open_capture(out) as cap:
        assert cap.metadata["skeleton"] == "legacy"
    if out.suffix == ".csv":  # the header names the legacy segments (Spine3, no Neck1)
        header = out.read_text().splitlines()[0].split(",")
        assert "Spine3-Sensor-Lost" in header and "Neck1-Sensor-Lost" not in header
    same(read_all(out), frames, ("frame", "lost", "bone_quat", "joint_posi"))
