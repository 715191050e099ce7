"""Foxglove channels in MCAP recordings (``record --foxglove``, ``convert ... --foxglove``): read
back with the mcap package, decoded with the schemas the file carries (google.protobuf), checked
against the records' values computed here with plain numpy; the lossless channel unchanged
(bit-exact CSV back); nothing imports foxglove without the flag, and a missing SDK is one line."""

from __future__ import annotations

import io
import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import CRCValidationError, StreamReader

from mocapstream.capture.convert import convert
from mocapstream.capture.mcap import (
    McapNotClosedWarning,
    McapWriter,
    mcap_frame_counts,
    mcap_info,
    open_mcap,
)
from mocapstream.capture.open import create_capture, open_capture
from mocapstream.record import concat
from mocapstream.skeleton import AXIS_STUDIO
from mocapstream.zmq import Publisher

from .conftest import REPO
from .test_bvh_file import write_bvh, zxy_with_positions
from .test_cli_record import frames as zmq_frames
from .test_cli_record import recorder, wait_for_recorder
from .test_mcap import frames, same_records

pytest.importorskip("foxglove")
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

FIXTURE = REPO / "fixtures" / "walk-240hz-lost.csv.gz"
MEASURED, LOST, UNKNOWN = (0.15, 0.75, 1.0, 1.0), (1.0, 0.2, 0.1, 1.0), (0.75, 0.75, 0.75, 1.0)
NAMES = list(AXIS_STUDIO.names)


# ---- reading a recording back, independently of our code -----------------------------------


def _class_from(schema):
    """The message class of an MCAP Schema record: its FileDescriptorSet, by google.protobuf."""
    assert schema.encoding == "protobuf"
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def read_back(path: Path) -> dict:
    """Every message by topic, in log-time order (the package's indexed reader, CRCs checked):
    (log time, decoded message or raw frame bytes), and the summary's counts by topic."""
    classes: dict[int, object] = {}
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "protobuf":
                cls = classes.get(schema.id) or classes.setdefault(schema.id, _class_from(schema))
                value = cls.FromString(msg.data)
            else:
                value = msg.data
            out.setdefault(channel.topic, []).append((msg.log_time, value))
    counts = {summary.channels[c].topic: n
              for c, n in summary.statistics.channel_message_counts.items()}
    schemas = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
               for c in summary.channels}
    return {"messages": out, "counts": counts, "schemas": schemas}


def qmul(a, b):
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz],
                    -1)


def qconj(q):
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def rotate(q, v):
    return qmul(qmul(q, np.concatenate([v, [0.0]])), qconj(q))[:3]


def unit(q):
    return q / np.linalg.norm(q)


def expected_local(record, child: str, parent: str):
    """Noitom's tree: translation = rotate(conj(G_parent), p_child - p_parent),
    rotation = conj(G_parent) * G_child (G = Bone-Quat normalised, p = Joint-Posi)."""
    g = {s: unit(record["bone_quat"][NAMES.index(s)].astype(np.float64)) for s in (child, parent)}
    p = {s: record["joint_posi"][NAMES.index(s)].astype(np.float64) for s in (child, parent)}
    return rotate(qconj(g[parent]), p[child] - p[parent]), qmul(qconj(g[parent]), g[child])


def transform(msg, child: str):
    (t,) = [t for t in msg.transforms if t.child_frame_id == child]
    return t


def spheres_and_colours(scene):
    (entity,) = scene.entities
    return entity, [(s.pose.position, tuple(round(c, 6) for c in (s.color.r, s.color.g, s.color.b,
                                                                  s.color.a)))
                    for s in entity.spheres]


def csv_of(path: Path, out: Path) -> bytes:
    convert(path, out)
    return out.read_bytes()


# ---- convert --------------------------------------------------------------------------------


def test_convert_csv_gz_adds_the_channels_with_the_records_values(tmp_path) -> None:
    view = tmp_path / "view.mcap"
    summary = convert(FIXTURE, view, foxglove=True)
    with open_capture(FIXTURE) as cap:
        rec = concat(cap.frames(4096))
        rate = cap.rate_hz
    n = len(rec)
    assert summary["frames"] == n == 360 and rate == 240
    back = read_back(view)
    assert back["counts"] == {"/avatar/0": n, "/avatar/0/tf": n, "/avatar/0/skeleton": n}
    assert back["schemas"] == {"/avatar/0": "mocapstream.Frame",
                               "/avatar/0/tf": "foxglove.FrameTransforms",
                               "/avatar/0/skeleton": "foxglove.SceneUpdate"}
    tf, scene = back["messages"]["/avatar/0/tf"], back["messages"]["/avatar/0/skeleton"]
    frames_ = back["messages"]["/avatar/0"]
    # one log time per frame, on every channel: no receive times, so frame n at n / 240 s
    want = np.round(rec["frame"].astype(np.int64) * (1e9 / 240)).astype(np.int64).tolist()
    assert [t for t, _ in frames_] == [t for t, _ in tf] == [t for t, _ in scene] == want
    for i in (0, 7, n // 2, n - 1):
        r, (t, msg) = rec[i], tf[i]
        assert len(msg.transforms) == 60
        stamp = msg.transforms[5].timestamp
        assert stamp.seconds * 10**9 + stamp.nanos == t
        world = msg.transforms[0]
        assert (world.parent_frame_id, world.child_frame_id) == ("world", "noitom_world")
        hips = transform(msg, "avatar/0/Hips")
        assert hips.parent_frame_id == "noitom_world"
        np.testing.assert_allclose([hips.translation.x, hips.translation.y, hips.translation.z],
                                   r["joint_posi"][0], rtol=1e-6)
        for child, parent in (("RightForeArm", "RightArm"), ("RightShoulder", "Spine2"),
                              ("LeftUpLeg", "Hips"), ("Head", "Neck1")):
            t_ = transform(msg, f"avatar/0/{child}")
            assert t_.parent_frame_id == f"avatar/0/{parent}"
            trans, rot = expected_local(r, child, parent)
            got_rot = np.array([t_.rotation.x, t_.rotation.y, t_.rotation.z, t_.rotation.w])
            np.testing.assert_allclose(
                [t_.translation.x, t_.translation.y, t_.translation.z], trans, atol=1e-6)
            np.testing.assert_allclose(got_rot * np.sign(got_rot @ rot), rot, atol=1e-6)
    # spheres: one per joint, at its position, coloured by its Lost flag
    lost_rows = np.flatnonzero((rec["lost"] == 1).any(axis=1))
    assert len(lost_rows), "the fixture has Lost segments"
    for i in (int(lost_rows[0]), int(lost_rows[-1]), 0):
        entity, spheres = spheres_and_colours(scene[i][1])
        assert entity.id == "avatar/0/skeleton" and entity.frame_id == "noitom_world"
        assert len(spheres) == 59
        for k, (pos, colour) in enumerate(spheres):
            assert colour == {0: MEASURED, 1: LOST}[int(rec["lost"][i, k])]
            np.testing.assert_allclose([pos.x, pos.y, pos.z], rec["joint_posi"][i, k], rtol=1e-6)
    # the lossless channel: the frames, as without --foxglove, and bit-exactly back to CSV
    same_records(np.frombuffer(b"".join(d for _, d in frames_), rec.dtype), rec)
    plain = tmp_path / "plain.mcap"
    convert(FIXTURE, plain)
    from_view = csv_of(view, tmp_path / "from-view.csv")
    assert from_view == csv_of(plain, tmp_path / "from-plain.csv")
    direct = csv_of(FIXTURE, tmp_path / "direct.csv")
    assert from_view == direct
    # from a plain CSV too (Axis Studio's export, no rate in the name: --rate's 60 Hz)
    view2 = tmp_path / "view2.mcap"
    convert(tmp_path / "direct.csv", view2, foxglove=True)
    back2 = read_back(view2)
    want60 = np.round(rec["frame"].astype(np.int64) * (1e9 / 60)).astype(np.int64).tolist()
    assert [t for t, _ in back2["messages"]["/avatar/0/skeleton"]] == want60
    assert [t for t, _ in back2["messages"]["/avatar/0"]] == want60
    assert csv_of(view2, tmp_path / "from-view2.csv") == direct
    assert mcap_frame_counts(view) == {0: n}
    info = mcap_info(view)
    assert info["frames"] == n and info["channels"] == back["counts"]
    assert info["other_channels"] == {
        "/avatar/0/tf": {"schema": "foxglove.FrameTransforms", "messages": n},
        "/avatar/0/skeleton": {"schema": "foxglove.SceneUpdate", "messages": n}}
    r = subprocess.run([sys.executable, "-m", "mocapstream", "info", str(view)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"  channel    /avatar/0/tf: {n} messages (foxglove.FrameTransforms)" in r.stderr
    assert f"  channel    /avatar/0/skeleton: {n} messages (foxglove.SceneUpdate)" in r.stderr


def test_convert_mcap_keeps_receive_times_and_every_avatar(tmp_path) -> None:
    f = frames(600, avatars=2)  # receive times, two avatars, Lost 0/1 at random
    src, view = tmp_path / "take.mcap", tmp_path / "view.mcap"
    with McapWriter(src, names={1: "Bo"}) as w:
        for i in range(0, 600, 100):
            w.write(f[i : i + 100])
            w.flush()
    convert(src, view, foxglove=True, compression="zstd")
    back = read_back(view)
    assert back["counts"] == {f"/avatar/{a}{t}": 300 for a in (0, 1)
                              for t in ("", "/tf", "/skeleton")}
    for a in (0, 1):
        mine = f[f["avatar"] == a]
        for topic in (f"/avatar/{a}", f"/avatar/{a}/tf", f"/avatar/{a}/skeleton"):
            assert [t for t, _ in back["messages"][topic]] == mine["recv_wall_ns"].tolist()
        for i in (0, 299):
            _, spheres = spheres_and_colours(back["messages"][f"/avatar/{a}/skeleton"][i][1])
            assert [c for _, c in spheres] == [{0: MEASURED, 1: LOST}[int(x)]
                                               for x in mine["lost"][i]]
    same_records(concat(open_mcap(view).batches()), f)
    assert open_capture(view).metadata["avatar_names"] == {1: "Bo"}
    # MCAP -> MCAP --foxglove -> CSV: the same bytes as the original's CSV
    assert csv_of(view, tmp_path / "a.csv") == csv_of(src, tmp_path / "b.csv")
    assert (tmp_path / "a.avatar1.csv").read_bytes() == (tmp_path / "b.avatar1.csv").read_bytes()
    # and a recording that has them already converts to one with them once
    again = tmp_path / "again.mcap"
    convert(view, again, foxglove=True)
    assert read_back(again)["counts"] == back["counts"]


def test_convert_bvh_lost_is_unknown(tmp_path) -> None:
    rng = np.random.default_rng(3)
    values = rng.uniform(-40, 40, (12, 59 * 6)).astype(np.float32)
    bvh = write_bvh(tmp_path / "m.bvh", AXIS_STUDIO, zxy_with_positions, values,
                    frame_time=1 / 120)
    view = tmp_path / "m.mcap"
    summary = convert(bvh, view, foxglove=True)
    with open_capture(bvh) as cap:
        rec = concat(cap.frames())
    back = read_back(view)
    assert summary["frames"] == 12
    assert back["counts"] == {"/avatar/0": 12, "/avatar/0/tf": 12, "/avatar/0/skeleton": 12}
    want = np.round(np.arange(12) * (1e9 / 120)).astype(np.int64).tolist()
    assert [t for t, _ in back["messages"]["/avatar/0/tf"]] == want
    assert [t for t, _ in back["messages"]["/avatar/0"]] == want
    for i in (0, 11):
        _, spheres = spheres_and_colours(back["messages"]["/avatar/0/skeleton"][i][1])
        assert {c for _, c in spheres} == {UNKNOWN}
        trans, rot = expected_local(rec[i], "RightForeArm", "RightArm")
        t_ = transform(back["messages"]["/avatar/0/tf"][i][1], "avatar/0/RightForeArm")
        np.testing.assert_allclose([t_.translation.x, t_.translation.y, t_.translation.z], trans,
                                   atol=1e-5)
        got_rot = np.array([t_.rotation.x, t_.rotation.y, t_.rotation.z, t_.rotation.w])
        np.testing.assert_allclose(got_rot * np.sign(got_rot @ rot), rot, atol=1e-5)


def test_create_capture_foxglove_option(tmp_path) -> None:
    out = tmp_path / "t.mcap"
    f = frames(50)
    with create_capture(out, foxglove=True) as sink:
        sink.write(f[:20])
        sink.flush()
        sink.write(f[20:])
    back = read_back(out)
    assert back["counts"]["/avatar/0/skeleton"] == 50
    assert [t for t, _ in back["messages"]["/avatar/0/tf"]] == f["recv_wall_ns"].tolist()
    with pytest.raises(Exception, match="takes no foxglove"):
        create_capture(tmp_path / "t.csv", foxglove=True)


def test_split_parts_each_carry_their_frames_scene(tmp_path) -> None:
    """``record --split-size`` with ``--foxglove``: every part has its own frames' channels (the
    size counts them too)."""
    from mocapstream.capture.recorder import open_sink

    f = frames(400)
    sink = open_sink(tmp_path / "take.mcap", foxglove=True, split_size=3_000_000)
    for i in range(0, 400, 40):
        sink.write(f[i : i + 40])
        sink.flush()
    sink.close({})
    parts = sorted(tmp_path.glob("take_*.mcap"))
    assert len(parts) >= 3
    seen = []
    for part in parts:
        back = read_back(part)
        n = back["counts"]["/avatar/0"]
        assert back["counts"] == {"/avatar/0": n, "/avatar/0/tf": n, "/avatar/0/skeleton": n}
        assert [t for t, _ in back["messages"]["/avatar/0/tf"]] == \
            [t for t, _ in back["messages"]["/avatar/0"]]
        assert part.stat().st_size < 3_000_000 + 40 * 30_000  # a part ends at a batch
        seen += [t for t, _ in back["messages"]["/avatar/0/skeleton"]]
    assert seen == f["recv_wall_ns"].tolist()


# ---- record ----------------------------------------------------------------------------------


def test_record_foxglove_writes_the_channels_per_frame(tmp_path) -> None:
    out = tmp_path / "take.mcap"
    pub = Publisher("tcp://127.0.0.1:*")
    try:
        proc = recorder("--zmq", pub.endpoint, "--out", str(out), "--foxglove", "--frames",
                        "500", "--json", "--flush-interval", "0.2")
        try:
            wait_for_recorder(pub, proc)
            pub.publish(zmq_frames(300))
            pub.publish(zmq_frames(200, avatar=1), name="Bo")
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            proc.kill()
            proc.wait()
    finally:
        pub.close(0)
    assert proc.returncode == 0, stderr
    assert json.loads(stdout)["frames_written"] == 500
    back = read_back(out)
    assert back["counts"] == {"/avatar/0": 300, "/avatar/0/tf": 300, "/avatar/0/skeleton": 300,
                              "/avatar/1": 200, "/avatar/1/tf": 200, "/avatar/1/skeleton": 200}
    got = concat(open_mcap(out).batches())
    for a in (0, 1):
        mine = got[got["avatar"] == a]
        assert [t for t, _ in back["messages"][f"/avatar/{a}/tf"]] == \
            mine["recv_wall_ns"].tolist()  # the receive time
        i = 3
        _, spheres = spheres_and_colours(back["messages"][f"/avatar/{a}/skeleton"][i][1])
        assert [c for _, c in spheres] == [{0: MEASURED, 1: LOST}[int(x)] for x in mine["lost"][i]]


def scene_times(path: Path) -> dict[str, list[int]]:
    """Log times of the Foxglove messages in the whole chunks of a file that may be cut short
    (the package's streaming reader, CRCs checked, up to the cut)."""
    times: dict[str, list[int]] = {"/avatar/0/tf": [], "/avatar/0/skeleton": []}
    topics: dict[int, str] = {}
    if not path.exists():
        return times
    data = path.read_bytes()  # what is on disk now (the recorder may be writing on)
    fh = io.BytesIO(data)
    try:
        for r in StreamReader(fh, validate_crcs=True).records:
            if isinstance(r, Channel):
                topics[r.id] = r.topic
            elif isinstance(r, Message) and topics[r.channel_id] in times:
                times[topics[r.channel_id]].append(r.log_time)
    except EndOfFile:  # the cut (or the end of what is written so far)
        pass
    except (CRCValidationError, struct.error):
        # the package reads a record cut short by the end of the bytes as it is (a short read):
        # a chunk's CRC fails, a field does not unpack. That is the cut only when the read ran
        # to the end of the bytes
        if fh.tell() != len(data):
            raise
    return times


def test_sigkill_keeps_the_flushed_frames_and_their_scene(tmp_path) -> None:
    """A chunk holds a batch's frames and then their scene, and a flush closes it: a killed
    recorder keeps every whole chunk, each frame's scene messages with it or in the next."""
    out = tmp_path / "take.mcap"
    pub = Publisher("tcp://127.0.0.1:*")
    try:
        proc = recorder("--zmq", pub.endpoint, "--out", str(out), "--foxglove",
                        "--flush-interval", "0.2")
        try:
            wait_for_recorder(pub, proc)
            sent = 0
            deadline = time.monotonic() + 60
            while len(scene_times(out)["/avatar/0/skeleton"]) < 600:
                assert time.monotonic() < deadline, "recorder did not flush"
                pub.publish(zmq_frames(60, start=sent))
                sent += 60
                time.sleep(0.01)
            on_disk = len(scene_times(out)["/avatar/0/skeleton"])
            for _ in range(5):  # more in flight while it dies
                pub.publish(zmq_frames(60, start=sent))
                sent += 60
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
        finally:
            proc.kill()
            proc.wait()
    finally:
        pub.close(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", McapNotClosedWarning)
        got = concat(open_mcap(out).batches())
    assert got["frame"].tolist() == list(range(len(got)))
    times = scene_times(out)
    tf, scene = times["/avatar/0/tf"], times["/avatar/0/skeleton"]
    assert on_disk <= len(scene) <= len(got) <= sent  # what was on disk whole stayed
    assert scene == tf[: len(scene)] and len(tf) - len(scene) in (0, 1)  # tf, skeleton, tf...
    assert tf == got["recv_wall_ns"][: len(tf)].tolist()  # each the frame's receive time


def test_record_foxglove_to_csv_is_a_usage_error(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "mocapstream", "record", "--udp", "127.0.0.1:0",
                        "--out", str(tmp_path / "t.csv"), "--foxglove"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--foxglove applies to .mcap output" in r.stderr
    r = subprocess.run([sys.executable, "-m", "mocapstream", "convert", str(FIXTURE),
                        str(tmp_path / "t.csv"), "--foxglove"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "--foxglove applies to .mcap output" in r.stderr
    assert list(tmp_path.iterdir()) == []


# ---- without foxglove-sdk ---------------------------------------------------------------------

BLOCK = textwrap.dedent("""
    import importlib.abc, sys
    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "foxglove":
                sys.stderr.write("IMPORTED foxglove\\n") if "--foxglove" not in sys.argv else None
                raise ImportError(f"No module named {name!r}", name=name)
    sys.meta_path.insert(0, Block())
    from mocapstream.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def run_blocked(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK, *args], capture_output=True, text=True,
                          timeout=60)


def test_without_the_sdk_foxglove_is_one_line_and_nothing_is_written(tmp_path) -> None:
    out = tmp_path / "view.mcap"
    r = run_blocked("convert", str(FIXTURE), str(out), "--foxglove")
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip() == ("mocapstream convert: convert --foxglove needs foxglove: "
                                "python3 -m pip install 'mocapstream[foxglove]'")
    r = run_blocked("record", "--udp", "127.0.0.1:0", "--out", str(tmp_path / "t.mcap"),
                    "--foxglove")
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip() == ("mocapstream record: record --foxglove needs foxglove: "
                                "python3 -m pip install 'mocapstream[foxglove]'")
    assert list(tmp_path.iterdir()) == []


def test_without_the_flag_nothing_imports_foxglove(tmp_path) -> None:
    out = tmp_path / "plain.mcap"
    r = run_blocked("convert", str(FIXTURE), str(out))
    assert r.returncode == 0 and "IMPORTED" not in r.stderr, r.stderr
    pub = Publisher("tcp://127.0.0.1:*")
    try:
        proc = subprocess.Popen([sys.executable, "-c", BLOCK, "record", "--zmq", pub.endpoint,
                                 "--out", str(tmp_path / "take.mcap"), "--frames", "50"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_for_recorder(pub, proc)
            pub.publish(zmq_frames(50))
            _, stderr = proc.communicate(timeout=60)
        finally:
            proc.kill()
            proc.wait()
    finally:
        pub.close(0)
    assert proc.returncode == 0 and "IMPORTED" not in stderr, stderr
    assert len(concat(open_mcap(tmp_path / "take.mcap").batches())) == 50
    assert read_back(out)["counts"] == {"/avatar/0": 360}
