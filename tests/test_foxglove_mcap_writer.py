"""McapWriter's other channels (any schema, variable-length messages) in the chunks of the frames:
the mcap package reads every message back by its indexes with CRCs checked, the summary counts
them, and our frame readers read exactly the frames, as from a file without them."""

from __future__ import annotations

import io

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader

from mocapstream.capture.mcap import McapWriter, mcap_frame_counts, mcap_info, open_mcap
from mocapstream.record import concat

from .test_mcap import frames, same_records

T0 = 1_760_000_000_000_000_000


def _payload(i: int, size: int) -> bytes:
    return (i.to_bytes(4, "little") * (size // 4 + 1))[:size]


def write_mixed(path, f, sizes, *, chunk_size=1 << 20, per=50, compression="none"):
    """Frames of ``f`` in batches of ``per``; after each batch one message per frame on each of
    two other channels (payload lengths from ``sizes``), then a flush every other batch."""
    sent: dict[str, list[tuple[int, bytes]]] = {"/a": [], "/b": []}
    with McapWriter(path, chunk_size=chunk_size, compression=compression) as w:
        s_json = w.add_schema("test.Json", "jsonschema", b"{}")
        s_blob = w.add_schema("test.Blob", "protobuf", b"\x00\x01 not a descriptor")
        assert w.add_schema("test.Json", "jsonschema", b"{}") == s_json  # once per schema
        a = w.add_channel("/a", s_json, "json", {"avatar": "0"})  # metadata of its own
        b = w.add_channel("/b", s_blob, "protobuf")
        k = 0
        for i in range(0, len(f), per):
            batch = f[i : i + per]
            times = w.log_times(batch)
            w.write(batch, log_times=times)
            for ch, topic in ((a, "/a"), (b, "/b")):
                datas = [_payload(k + j, sizes[(k + j) % len(sizes)]) for j in range(len(batch))]
                w.write_messages(ch, times, datas, sequences=np.arange(k, k + len(batch)))
                sent[topic] += list(zip(times.tolist(), datas, strict=True))
            k += len(batch)
            if (i // per) % 2:
                w.flush()
    return sent


def check_indexes(path) -> None:
    """Every chunk index entry and message index entry points where it says (the package's
    own readers), with the log time it says."""
    data = path.read_bytes()
    with open(path, "rb") as fh:
        summary = make_reader(fh, validate_crcs=True).get_summary()
    for index in summary.chunk_indexes:
        recs = StreamReader(io.BytesIO(data[index.chunk_start_offset:]), skip_magic=True,
                            validate_crcs=True, emit_chunks=False)
        body_msgs = []
        for r in recs.records:
            if isinstance(r, Message):
                body_msgs.append(r)
            else:
                break
        times = [m.log_time for m in body_msgs]
        assert (index.message_start_time, index.message_end_time) == (min(times), max(times))
        counts = {}
        for m in body_msgs:
            counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
        assert set(index.message_index_offsets) == set(counts)
        for ch, off in index.message_index_offsets.items():
            mi = next(StreamReader(io.BytesIO(data[off:]), skip_magic=True).records)
            assert mi.channel_id == ch and len(mi.records) == counts[ch]
    assert summary.statistics.chunk_count == len(summary.chunk_indexes)


def test_other_channels_read_back_by_the_package_and_ignored_by_ours(tmp_path) -> None:
    f = frames(400, avatars=2)
    path = tmp_path / "mixed.mcap"
    sizes = [0, 1, 17, 5000, 70_000]  # empty, odd, larger than a frame, a tenth of a chunk
    sent = write_mixed(path, f, sizes, chunk_size=1 << 18)
    check_indexes(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        got: dict[str, list[tuple[int, bytes]]] = {}
        frames_back = []
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            if channel.topic in ("/a", "/b"):
                got.setdefault(channel.topic, []).append((msg.log_time, msg.data))
                assert schema.name == {"/a": "test.Json", "/b": "test.Blob"}[channel.topic]
            else:
                frames_back.append(msg.data)
    # log-time order across chunks is each channel's write order (times are increasing)
    assert got == sent
    stats = summary.statistics
    assert stats.message_count == 3 * len(f) and stats.schema_count == 3
    assert stats.channel_count == 4  # two avatars, /a, /b
    by_topic = {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()}
    assert by_topic == {"/avatar/0": 200, "/avatar/1": 200, "/a": 400, "/b": 400}
    assert {s.name for s in summary.schemas.values()} == {"mocapstream.Frame", "test.Json",
                                                          "test.Blob"}
    # ours: the frames exactly, as without the other channels
    same_records(concat(open_mcap(path).batches(64)), f)
    assert mcap_frame_counts(path) == {0: 200, 1: 200}  # "/a" says avatar 0: not a frame
    info = mcap_info(path)
    assert info["frames"] == 400 and info["per_avatar"] == {"0": 200, "1": 200}
    assert info["channels"] == by_topic
    assert info["integrity"]["data_crc"] == "ok" and info["integrity"]["summary_crc"] == "ok"


def test_log_times_says_what_write_gives(tmp_path) -> None:
    """``log_times(batch)`` is what ``write(batch)`` alone uses (receive times, else the rate's
    spacing), so other channels can carry the frames' own log times."""
    f = frames(300)
    f["recv_wall_ns"][100:] = 0  # the fallback's rate spacing
    path = tmp_path / "a.mcap"
    said = []
    with McapWriter(path, fallback_rate_hz=240.0) as w:
        for i in range(0, 300, 64):
            said.append(w.log_times(f[i : i + 64]))
            w.write(f[i : i + 64])
    with open(path, "rb") as fh:
        times = [m.log_time for _, _, m in make_reader(fh).iter_messages()]
    assert times == np.concatenate(said).tolist()
    assert times[:100] == f["recv_wall_ns"][:100].tolist()
    assert set(np.diff(times[100:]).tolist()) == {4_166_667, 4_166_666}


@settings(max_examples=25, deadline=None)
@given(sizes=st.lists(st.integers(0, 9000), min_size=1, max_size=8),
       chunk=st.sampled_from([1, 4096, 1 << 16]), n=st.integers(1, 120),
       compression=st.sampled_from(["none", "zstd", "lz4"]))
def test_any_message_sizes_round_trip(tmp_path_factory, sizes, chunk, n, compression) -> None:
    path = tmp_path_factory.mktemp("h") / "h.mcap"
    f = frames(n)
    sent = write_mixed(path, f, sizes, chunk_size=chunk, per=7, compression=compression)
    check_indexes(path)
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        got: dict[str, list] = {}
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append((msg.log_time, msg.data))
    assert got["/a"] == sent["/a"] and got["/b"] == sent["/b"]
    same_records(concat(open_mcap(path).batches(50)), f)
