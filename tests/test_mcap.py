"""MCAP captures: lossless round trips, readable by the mcap package, crash-cut files."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from mcap.reader import make_reader

from mocapstream.capture.mcap import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    SCHEMA_NAME,
    McapFormatError,
    McapNotClosedWarning,
    McapWriter,
    mcap_info,
    open_mcap,
    read_mcap,
)
from mocapstream.record import FRAME_DTYPE, concat, empty_frames


def frames(n: int, avatars: int = 1, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = empty_frames(n)
    f["frame"] = np.arange(n) // avatars
    f["avatar"] = np.arange(n) % avatars
    f["recv_mono_ns"] = 5_000 + np.arange(n)
    f["recv_wall_ns"] = 1_760_000_000_000_000_000 + np.arange(n) * 4_166_667
    f["lost"] = rng.integers(0, 2, (n, 59))
    f["sensor_quat"] = rng.standard_normal((n, 59, 4))
    f["joint_posi"] = rng.standard_normal((n, 59, 3))
    f["bone_quat"][:, :3] = np.nan
    return f


def same_records(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype == FRAME_DTYPE and len(a) == len(b)
    for name in FRAME_DTYPE.names:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_round_trip_is_lossless_with_metadata(tmp_path) -> None:
    f = frames(1000, avatars=3)
    path = tmp_path / "take.mcap"
    with McapWriter(
        path, metadata={"source": "udp://0.0.0.0:7012", "wire_format": "calc"}, names={1: "Bob"}
    ) as w:
        for i in range(0, 1000, 77):
            w.write(f[i : i + 77])
    cap = open_mcap(path)
    got = concat(cap.batches(batch_size=100))
    same_records(got, f)
    assert cap.closed is True
    assert cap.session["source"] == "udp://0.0.0.0:7012"
    assert cap.session["wire_format"] == "calc"
    assert cap.session["software"].startswith("mocapstream ")
    assert {c.topic for c in cap.channels.values()} == {"/avatar/0", "/avatar/1", "/avatar/2"}
    assert [c.name for c in cap.channels.values() if c.avatar == 1] == ["Bob"]
    info = mcap_info(path)
    assert info["frames"] == 1000 and info["per_avatar"] == {"0": 334, "1": 333, "2": 333}
    assert json.loads(info["summary"]["per_avatar"]) == {"0": 334, "1": 333, "2": 333}


def test_other_mcap_tools_can_list_and_read_it(tmp_path) -> None:
    f = frames(50, avatars=2)
    path = tmp_path / "take.mcap"
    with McapWriter(path) as w:
        w.write(f)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 50
        by_topic = {
            summary.channels[ch].topic: n
            for ch, n in summary.statistics.channel_message_counts.items()
        }
        assert by_topic == {"/avatar/0": 25, "/avatar/1": 25}
        assert summary.statistics.message_start_time == f["recv_wall_ns"].min()
        assert summary.statistics.message_end_time == f["recv_wall_ns"].max()
        assert {c.topic for c in summary.channels.values()} == {"/avatar/0", "/avatar/1"}
        (schema,) = summary.schemas.values()
        assert schema.name == SCHEMA_NAME and schema.encoding == SCHEMA_ENCODING
        spec = json.loads(schema.data)
        assert np.lib.format.descr_to_dtype([tuple(x) for x in spec["descr"]]) == FRAME_DTYPE
        msgs = list(reader.iter_messages())
    assert len(msgs) == 50
    assert [c.topic for _, c, _ in msgs] == [f"/avatar/{a}" for a in f["avatar"]]
    _, channel, message = msgs[7]
    assert channel.message_encoding == MESSAGE_ENCODING
    rec = np.frombuffer(message.data, dtype=FRAME_DTYPE)[0]
    assert rec["frame"] == f[7]["frame"]
    assert message.log_time == f[7]["recv_wall_ns"]  # log time = receive time
    assert message.sequence == f[7]["frame"]


def test_zero_receive_time_falls_back_to_rate_spacing(tmp_path) -> None:
    f = frames(10)
    f["recv_wall_ns"] = 0
    path = tmp_path / "t.mcap"
    with McapWriter(path, fallback_rate_hz=100.0) as w:
        w.write(f)
    with open(path, "rb") as fh:
        times = [m.log_time for _, _, m in make_reader(fh).iter_messages()]
    steps = np.diff(times)
    assert times[0] > 1_600_000_000 * 10**9 and np.all(steps == 10_000_000)
    same_records(concat(read_mcap(path)), f)  # the record itself keeps its 0


def test_never_overwrites_unless_asked(tmp_path) -> None:
    path = tmp_path / "t.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError):
        McapWriter(path)
    assert path.read_bytes() == b"precious"
    with McapWriter(path, overwrite=True) as w:
        w.write(frames(3))
    assert len(concat(read_mcap(path))) == 3


def test_not_mcap_and_newer_versions_are_refused(tmp_path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"Frame-No,Hips" * 10)
    with pytest.raises(McapFormatError, match="not an MCAP"):
        list(read_mcap(bad))
    from mcap.writer import CompressionType, Writer

    newer = tmp_path / "newer.mcap"
    with open(newer, "wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE)
        w.start()
        s = w.register_schema(
            SCHEMA_NAME, SCHEMA_ENCODING, json.dumps({"version": 9, "itemsize": 4808}).encode()
        )
        w.register_channel("/avatar/0", MESSAGE_ENCODING, s)
        w.finish()
    with pytest.raises(McapFormatError, match=r"version 9 .* version 1"):
        list(read_mcap(newer))


def test_reads_chunked_files_and_skips_foreign_channels(tmp_path) -> None:
    """A capture rewritten by another tool (chunked, zstd) with an extra channel still reads."""
    from mcap.writer import Writer

    from mocapstream.capture.mcap import schema_data

    f = frames(30)
    path = tmp_path / "chunked.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=20_000)
        w.start()
        s = w.register_schema(SCHEMA_NAME, SCHEMA_ENCODING, schema_data())
        c = w.register_channel("/avatar/0", MESSAGE_ENCODING, s, {"avatar": "0"})
        other = w.register_channel("/log", "json", 0)
        for i in range(30):
            w.add_message(c, i, f[i : i + 1].tobytes(), i)
            w.add_message(other, i, b"{}", i)
        w.finish()
    cap = open_mcap(path)
    same_records(concat(cap.batches()), f)
    assert cap.skipped_messages == 30 and cap.closed is True


def test_corrupt_files_raise_our_error_or_read_exact(tmp_path) -> None:
    """Mutated recordings: every outcome is McapFormatError, or the exact frames (all of them,
    or every whole chunk when the footer was hit and the file reads as not closed); never
    altered values, the mcap library's own exceptions or a UnicodeDecodeError."""
    path = tmp_path / "take.mcap"
    f = frames(40, avatars=2)
    with McapWriter(path, metadata={"source": "udp 127.0.0.1:7012"}, names={0: "Ann"}) as w:
        for i in range(0, 40, 10):
            w.write(f[i : i + 10])
            w.flush()
    data = path.read_bytes()
    rng = np.random.default_rng(5)
    outcomes = {"ok": 0, "error": 0}
    for i in range(300):
        b = bytearray(data)
        for pos in rng.integers(8, len(b), size=int(rng.integers(1, 6))):
            b[pos] = int(rng.integers(0, 256))
        bad = tmp_path / f"bad{i}.mcap"
        bad.write_bytes(bytes(b))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", McapNotClosedWarning)
            try:
                got = concat(read_mcap(bad))
            except McapFormatError:
                outcomes["error"] += 1
                continue
        same_records(got, f[: len(got)])
        assert len(got) % 10 == 0
        outcomes["ok"] += 1
    assert outcomes["error"] > 250
