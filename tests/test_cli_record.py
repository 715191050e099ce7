"""``mocapstream record`` as a real process: SIGKILL safety, clean stops, summaries, end to end."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from mocapstream.capture.mcap import McapNotClosedWarning, open_mcap, read_mcap
from mocapstream.record import concat, empty_frames
from mocapstream.zmq import Publisher


def frames(n: int, start: int = 0, avatar: int = 0) -> np.ndarray:
    f = empty_frames(n)
    f["frame"] = np.arange(start, start + n)
    f["avatar"] = avatar
    f["recv_wall_ns"] = 1_760_000_000_000_000_000 + f["frame"] * 4_166_667
    f["lost"] = (f["frame"][:, None] + np.arange(59)) % 2
    f["joint_posi"] = f["frame"][:, None, None] * 0.5 + np.arange(3)
    f["bone_quat"] = f["frame"][:, None, None] % 7
    return f


def check_values(got: np.ndarray) -> None:
    exp = frames(len(got), start=int(got["frame"][0]) if len(got) else 0)
    for name in ("frame", "avatar", "lost", "joint_posi", "bone_quat", "recv_wall_ns"):
        np.testing.assert_array_equal(got[name], exp[name], err_msg=name)


def recorder(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mocapstream", "record", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_recorder(pub: Publisher, proc: subprocess.Popen, timeout: float = 30) -> None:
    """Until the recorder subscribed; a recorder that died says why instead of timing out."""
    deadline = time.monotonic() + timeout
    while not pub.wait_for_subscriber(0.2):
        if proc.poll() is not None:
            raise AssertionError(f"recorder exited {proc.returncode}: {proc.stderr.read()}")
        if time.monotonic() > deadline:
            raise AssertionError("the recorder did not subscribe in time")


def readable_frames(path: Path) -> int:
    if not path.exists():
        return 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", McapNotClosedWarning)
        return sum(len(b) for b in read_mcap(path))


def wait_until(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def pub():
    p = Publisher("tcp://127.0.0.1:*")
    yield p
    p.close(0)


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_sigkill_leaves_every_flushed_frame_whole(tmp_path, pub: Publisher, compression) -> None:
    """Each flush closes an MCAP chunk (with its CRC): a SIGKILL keeps every flushed chunk."""
    out = tmp_path / "take.mcap"
    proc = recorder("--zmq", pub.endpoint, "--out", str(out), "--flush-interval", "0.2",
                    "--compression", compression)
    try:
        wait_for_recorder(pub, proc)
        sent = 0
        deadline = time.monotonic() + 60
        # keep the recorder busy, and wait until at least 2000 frames are known flushed
        while readable_frames(out) < 2000:
            assert time.monotonic() < deadline, "recorder did not flush"
            pub.publish(frames(120, start=sent))
            sent += 120
            time.sleep(0.01)
        flushed = readable_frames(out)
        for _ in range(5):  # more frames in flight while it dies
            pub.publish(frames(120, start=sent))
            sent += 120
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
        proc.wait()
    cap = open_mcap(out)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        got = concat(cap.batches())
    assert cap.closed is False
    assert any("not closed" in str(w.message) for w in seen)
    assert flushed <= len(got) <= sent
    assert got["frame"].tolist() == list(range(len(got)))  # whole messages, none missing
    check_values(got)
    assert cap.session["source"] == pub.endpoint  # metadata was written first
    assert cap.chunks >= 2 and cap.chunks_with_crc == cap.chunks and cap.damage == []
    assert cap.compressions == {compression} and cap.session["compression"] == compression


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_flushes_and_closes_with_json_summary(tmp_path, pub: Publisher, sig) -> None:
    out = tmp_path / "take.mcap"
    proc = recorder("--zmq", pub.endpoint, "--out", str(out), "--json")
    try:
        wait_for_recorder(pub, proc)
        pub.publish(frames(500))
        pub.publish(frames(300, avatar=1), name="Bo")
        wait_until(lambda: readable_frames(out) == 800, 30, "800 frames on disk")
        proc.send_signal(sig)  # SIGINT: what Ctrl-C sends
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["frames_written"] == 800 and summary["stop_reason"] == "stopped"
    assert summary["gaps"] == 0 and summary["malformed_total"] == 0 and summary["malformed"] == {}
    assert summary["per_avatar"]["0"]["frames"] == 500
    assert summary["per_avatar"]["1"] == {
        **summary["per_avatar"]["1"],
        "frames": 300,
        "name": "Bo",
        "file": str(out),
    }
    cap = open_mcap(out)
    got = concat(cap.batches())
    assert cap.closed is True and len(got) == 800
    check_values(got[got["avatar"] == 0])


def test_frame_limit_and_no_overwrite(tmp_path, pub: Publisher) -> None:
    out = tmp_path / "take.mcap"
    proc = recorder("--zmq", pub.endpoint, "--out", str(out), "--frames", "250", "--json")
    try:
        wait_for_recorder(pub, proc)
        pub.publish(frames(400))
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert json.loads(stdout)["frames_written"] == 250
    assert len(concat(read_mcap(out))) == 250
    before = out.read_bytes()
    again = subprocess.run(
        [sys.executable, "-m", "mocapstream", "record", "--zmq", pub.endpoint, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert again.returncode != 0 and "exists" in again.stderr
    assert out.read_bytes() == before


def csv_rows(path: Path) -> int:
    """Complete data rows on disk (lines after the header)."""
    if not path.exists():
        return 0
    return max(0, path.read_bytes().count(b"\n") - 1)


def kill_mid_recording(
    out: Path, pub: Publisher, rows_on_disk: Callable[[Path], int], at_least: int
) -> tuple[int, int]:
    """Record from ``pub`` into ``out`` until ``at_least`` rows are readable, publish more, then
    SIGKILL the recorder: (rows flushed before the kill, frames sent)."""
    proc = recorder("--zmq", pub.endpoint, "--out", str(out), "--flush-interval", "0.2")
    try:
        wait_for_recorder(pub, proc)
        sent = 0
        deadline = time.monotonic() + 60
        while rows_on_disk(out) < at_least:
            assert time.monotonic() < deadline, "recorder did not flush"
            pub.publish(frames(60, start=sent))
            sent += 60
            time.sleep(0.01)  # pacing the publisher, not waiting for an outcome
        flushed = rows_on_disk(out)
        pub.publish(frames(240, start=sent))
        sent += 240
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
        proc.wait()
    return flushed, sent


@pytest.mark.filterwarnings("ignore::mocapstream.capture.csv.TornRowWarning")
def test_sigkill_leaves_whole_csv_rows(tmp_path, pub: Publisher) -> None:
    from mocapstream.capture.csv import read_csv

    out = tmp_path / "take.csv"
    flushed, sent = kill_mid_recording(out, pub, csv_rows, 1000)
    # The writer hands whole rows to each write(2), but SIGKILL can stop a write of many rows
    # between pages: a cut last row is legitimate, and the reader drops it when asked to.
    reader = read_csv(out, allow_torn_tail=True)
    got = concat(list(reader))
    assert reader.torn_tail == (not out.read_bytes().endswith(b"\n"))  # only a cut last row
    assert flushed <= len(got) <= sent
    assert got["frame"].tolist() == list(range(len(got)))
    exp = frames(len(got))
    for name in ("lost", "joint_posi", "bone_quat"):
        np.testing.assert_array_equal(got[name], exp[name], err_msg=name)


def gz_rows(path: Path) -> int:
    """Complete data rows zlib inflates from a .csv.gz being written (no end yet)."""
    if not path.exists():
        return 0
    return max(0, zlib.decompressobj(31).decompress(path.read_bytes()).count(b"\n") - 1)


def test_sigkill_leaves_every_flushed_csv_gz_row(tmp_path, pub: Publisher) -> None:
    """A killed .csv.gz recording has no gzip end (last block, CRC, length): every row up to
    the last flush reads back, the reader says the stream is cut short."""
    from mocapstream.capture.csv import TornRowWarning, read_csv

    out = tmp_path / "take.csv.gz"
    flushed, sent = kill_mid_recording(out, pub, gz_rows, 600)
    with pytest.warns(TornRowWarning, match="gzip stream is cut short"):
        reader = read_csv(out, allow_torn_tail=True)
        got = concat(list(reader))
    assert reader.stream_cut
    assert len(got) == gz_rows(out) and flushed <= len(got) <= sent
    assert got["frame"].tolist() == list(range(len(got)))
    exp = frames(len(got))
    for name in ("lost", "joint_posi", "bone_quat"):
        np.testing.assert_array_equal(got[name], exp[name], err_msg=name)


def test_csv_one_file_per_avatar(tmp_path, pub: Publisher) -> None:
    from mocapstream.capture.csv import read_csv

    out = tmp_path / "take.csv.gz"
    proc = recorder("--zmq", pub.endpoint, "--out", str(out), "--frames", "300", "--json")
    try:
        wait_for_recorder(pub, proc)
        pub.publish(frames(100, avatar=4))
        pub.publish(frames(200, avatar=1))
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    second = tmp_path / "take.avatar1.csv.gz"
    assert summary["per_avatar"]["4"]["file"] == str(out)  # the first avatar seen: --out
    assert summary["per_avatar"]["1"]["file"] == str(second)
    assert len(concat(read_csv(out))) == 100
    got = concat(read_csv(second))
    assert got["frame"].tolist() == list(range(200))
    np.testing.assert_array_equal(got["joint_posi"], frames(200)["joint_posi"])


def test_convert_mcap_to_csv_and_back(tmp_path) -> None:
    from mocapstream.capture.mcap import McapWriter

    src = tmp_path / "a.mcap"
    f = frames(500)
    with McapWriter(src) as w:
        w.write(f)
    csv_path, back = tmp_path / "a.csv", tmp_path / "b.mcap"
    for a, b in ((src, csv_path), (csv_path, back)):
        r = subprocess.run(
            [sys.executable, "-m", "mocapstream", "convert", str(a), str(b), "--json"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["frames"] == 500
    got = concat(read_mcap(back))
    for name in ("frame", "lost", "joint_posi", "bone_quat", "sensor_quat"):
        np.testing.assert_array_equal(got[name], f[name], err_msg=name)
    r = subprocess.run(
        [sys.executable, "-m", "mocapstream", "convert", str(src), str(csv_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "exists" in r.stderr


async def test_record_udp_from_the_replay_server(tmp_path) -> None:
    import asyncio
    import socket

    from mocapstream import ReplayServer
    from mocapstream.synth import generate

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "udp.mcap"
    proc = recorder("--udp", f"127.0.0.1:{port}", "--out", str(out), "--frames", "400", "--json")
    source = generate(400, 240.0, seed=9)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stderr.readline), 30)
        assert "->" in line, line
        async with ReplayServer(source, udp=("127.0.0.1", port), fps=800.0) as server:
            await server.wait_done(timeout=30)
        stdout, stderr = await asyncio.to_thread(proc.communicate, timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["frames_written"] == 400 and summary["gaps"] == 0
    cap = open_mcap(out)
    got = concat(cap.batches())
    assert cap.session["source"] == f"udp://127.0.0.1:{port}"
    assert cap.session["wire_format"] == "calc" and cap.session["skeleton"] == "axis-studio"
    np.testing.assert_array_equal(got["frame"], source["frame"])
    np.testing.assert_array_equal(got["bone_quat"], source["bone_quat"])
    assert np.all(got["recv_wall_ns"] > 0)


def test_record_reports_an_address_in_use(tmp_path) -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        r = subprocess.run(
            [
                *[sys.executable, "-m", "mocapstream", "record"],
                "--udp",
                f"127.0.0.1:{port}",
                "--out",
                str(tmp_path / "x.mcap"),
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert r.returncode == 1 and "cannot receive" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.mcap").exists()  # no empty capture left in the way


async def test_record_tcp_from_the_replay_server(tmp_path) -> None:
    import asyncio

    from mocapstream import ReplayServer
    from mocapstream.capture.csv import read_csv
    from mocapstream.synth import generate

    source = generate(300, 240.0, seed=11)
    out = tmp_path / "tcp.csv"
    async with ReplayServer(
        source, tcp_listen=("127.0.0.1", 0), fps=600.0, wait_for_clients=1
    ) as server:
        host, port = server.tcp_address
        proc = recorder("--tcp", f"{host}:{port}", "--out", str(out), "--frames", "300", "--json")
        try:
            await server.wait_done(timeout=60)
            stdout, stderr = await asyncio.to_thread(proc.communicate, timeout=60)
        finally:
            proc.kill()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["frames_written"] == 300 and summary["gaps"] == 0
    assert summary["source"] == f"tcp://{host}:{port}"
    got = concat(read_csv(out))
    np.testing.assert_array_equal(got["frame"], source["frame"])
    np.testing.assert_array_equal(got["joint_posi"], source["joint_posi"])


def test_record_stops_on_a_newer_envelope_and_closes_the_file(tmp_path) -> None:
    import msgpack
    import zmq

    from mocapstream.zmq import pack, topic

    sock = zmq.Context.instance().socket(zmq.XPUB)
    sock.bind("tcp://127.0.0.1:*")
    url = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    out = tmp_path / "v.mcap"
    proc = recorder("--zmq", url, "--out", str(out))
    try:
        assert sock.poll(30_000)
        sock.recv()
        sock.send_multipart([topic(0), pack(frames(10))])
        newer = msgpack.unpackb(pack(frames(1, start=10)))
        newer["v"] = 2
        sock.send_multipart([topic(0), msgpack.packb(newer, use_bin_type=True)])
        _, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
        sock.close(0)
    assert proc.returncode == 1
    assert "version 2" in stderr and "version 1" in stderr and "Traceback" not in stderr
    cap = open_mcap(out)
    got = concat(cap.batches())
    assert len(got) == 10 and cap.closed is True


async def test_record_a_bvh_broadcast_as_records(tmp_path) -> None:
    import asyncio
    import socket

    from mocapstream import ReplayServer
    from mocapstream.quat import canonical
    from mocapstream.synth import generate

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "bvh.mcap"
    proc = recorder(
        "--udp",
        f"127.0.0.1:{port}",
        "--format",
        "bvh",
        "--out",
        str(out),
        "--frames",
        "120",
        "--json",
    )
    source = generate(120, 240.0, seed=2)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stderr.readline), 30)
        assert "->" in line, line
        async with ReplayServer(source, udp=("127.0.0.1", port), format="bvh", fps=600.0) as srv:
            await srv.wait_done(timeout=30)
        stdout, stderr = await asyncio.to_thread(proc.communicate, timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert json.loads(stdout)["frames_written"] == 120
    cap = open_mcap(out)
    got = concat(cap.batches())
    assert "forward kinematics" in cap.session["records_from"]
    np.testing.assert_array_equal(got["frame"], source["frame"])
    np.testing.assert_allclose(
        canonical(got["bone_quat"]), canonical(source["bone_quat"]), atol=2e-4
    )
    np.testing.assert_allclose(got["joint_posi"], source["joint_posi"], atol=1e-4)
    assert np.all(np.isnan(got["sensor_quat"])) and np.all(got["lost"] == 255)


@pytest.mark.parametrize("fmt", ["bvh-legacy", "bvh-string"])
async def test_record_a_stream_without_frame_index_to_csv(tmp_path, fmt) -> None:
    """Axis Neuron's BVH header and the BVH string carry no frame index: the receiver numbers
    the frames by arrival, so the CSV (whose Frame-No must be a number) gets every frame."""
    import asyncio
    import socket

    from mocapstream import ReplayServer
    from mocapstream.capture.csv import read_csv
    from mocapstream.synth import generate

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "take.csv"
    proc = recorder("--udp", f"127.0.0.1:{port}", "--format", fmt, "--out", str(out),
                    "--frames", "90", "--json")
    source = generate(90, 240.0, seed=4, start_frame=500)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stderr.readline), 30)
        assert "->" in line, line
        async with ReplayServer(source, udp=("127.0.0.1", port), format=fmt, fps=600.0) as srv:
            await srv.wait_done(timeout=30)
        stdout, stderr = await asyncio.to_thread(proc.communicate, timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["frames_written"] == 90
    assert summary["gaps"] == 0 and summary.get("duplicates", 0) == 0
    got = concat(list(read_csv(out)))
    assert got["frame"].tolist() == list(range(90))  # by arrival, not the sender's 500...
    np.testing.assert_allclose(got["joint_posi"], source["joint_posi"], atol=1e-4)


def test_convert_an_mcap_without_frame_numbers(tmp_path) -> None:
    """An MCAP recorded before such streams were numbered holds frame -1: convert numbers its
    records by their position in their avatar's stream, in every output format."""
    from mocapstream.capture.csv import read_csv
    from mocapstream.capture.mcap import McapWriter

    src = tmp_path / "old.mcap"
    a0, a1 = frames(300), frames(300, avatar=1)
    mixed = np.empty(600, dtype=a0.dtype)
    mixed[0::2], mixed[1::2] = a0, a1
    mixed["frame"] = -1
    with McapWriter(src) as w:
        w.write(mixed)
    for out in ("a.csv", "a.csv.gz", "a.mcap"):
        r = subprocess.run(
            [sys.executable, "-m", "mocapstream", "convert", str(src), str(tmp_path / out),
             "--json"],
            capture_output=True, text=True, timeout=60,
        )
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["frames"] == 600
    for avatar, exp in ((0, a0), (1, a1)):
        for name in ("a.csv", "a.csv.gz"):
            p = tmp_path / name
            path = p if avatar == 0 else p.with_name(p.name.replace("a.", "a.avatar1.", 1))
            got = concat(list(read_csv(path)))
            assert got["frame"].tolist() == list(range(300)), path
            np.testing.assert_array_equal(got["joint_posi"], exp["joint_posi"])
    got = concat(read_mcap(tmp_path / "a.mcap"))
    for avatar in (0, 1):
        assert got["frame"][got["avatar"] == avatar].tolist() == list(range(300))
