"""``--duration`` on record, listen, publish and subscribe: real processes that stop by themselves.

Every process gets a generous ``communicate`` timeout; none of these tests measures time.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from mocapstream import ReplayServer, fixtures, read_csv
from mocapstream.capture.mcap import read_mcap
from mocapstream.record import concat
from mocapstream.zmq import Publisher, subscribe

from .cli_helpers import ENV, free_port, start, wait_udp_bound
from .receiver_helpers import make_frames, packets

EXIT_TIMEOUT = 60.0




def send_udp(port: int, frames: np.ndarray) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for p in packets(frames):
            tx.sendto(p, ("127.0.0.1", port))


def finish(proc: subprocess.Popen) -> tuple[str, str]:
    try:
        out, err = proc.communicate(timeout=EXIT_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"did not stop by itself: {err}") from None
    assert proc.returncode == 0, err
    return out, err


async def test_record_duration_stops_by_itself_with_a_summary(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_DGRAM)
    out = tmp_path / "x.mcap"
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "mocapstream",
        "record",
        "--udp",
        f"127.0.0.1:{port}",
        "--out",
        str(out),
        "--duration",
        "1",
        "--json",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env=ENV,
    )
    try:
        ready = await asyncio.wait_for(proc.stderr.readline(), 30)
        assert f"udp://127.0.0.1:{port} -> {out}" in ready.decode(), ready
        source = concat(list(read_csv(fixtures.path("walk-60hz.csv.gz"))))
        # the replay loops until the recorder has stopped by itself
        async with ReplayServer(source, udp=("127.0.0.1", port), fps=240.0, loop=True) as replay:
            stdout, stderr = await asyncio.wait_for(proc.communicate(), EXIT_TIMEOUT)
        sent = replay.summary()["frames_sent"]
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 0, stderr.decode()
    summary = json.loads(stdout.decode().strip().splitlines()[-1])
    assert summary["stop_reason"] == "duration reached"
    assert summary["duration_s"] >= 1.0
    assert summary["out"] == str(out) and summary["format"] == "mcap"
    assert summary["source"] == f"udp://127.0.0.1:{port}"
    assert summary["skipped_by_receiver"] == 0
    written = summary["frames_written"]
    assert 0 < written <= sent
    assert summary["per_avatar"]["0"]["frames"] == written

    got = concat(list(read_mcap(out, strict=True)))
    assert len(got) == written
    assert np.all(np.diff(got["frame"]) > 0)
    # what was written is the capture's content (looped): compare by position in the capture
    first = int(source["frame"][0])
    idx = (got["frame"] - first) % len(source)
    np.testing.assert_array_equal(got["bone_quat"], source["bone_quat"][idx])
    np.testing.assert_array_equal(got["joint_posi"], source["joint_posi"][idx])


def test_listen_duration_exits_zero_with_the_final_stats() -> None:
    port = free_port(socket.SOCK_DGRAM)
    proc = start(
        "listen", "--udp", f"127.0.0.1:{port}", "--duration", "2", "--json", "--interval", "0.2"
    )
    try:
        wait_udp_bound(port, proc)
        send_udp(port, make_frames(40, start=100))
        out, _err = finish(proc)
    finally:
        proc.kill()
    lines = [json.loads(line) for line in out.strip().splitlines()]
    last = lines[-1]
    assert last["receiver"]["udp"]["address"] == ["127.0.0.1", port]
    assert last["receiver"]["frames"] == 40
    stream = last["streams"]["0"]
    assert stream["frames"] == 40 and stream["gaps"] == 0
    assert stream["last_frame"] == 139


async def test_publish_duration_exits_zero_and_says_what_it_published() -> None:
    udp, zport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    url = f"tcp://127.0.0.1:{zport}"
    proc = start("publish", "--udp", f"127.0.0.1:{udp}", "--bind", url, "--duration", "3", "--json")
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stderr.readline), 30)
        assert f"udp://127.0.0.1:{udp} -> {url}" in line, line
        async with subscribe(url) as sub:
            # ZeroMQ joins late: send single frames until this subscriber sees one, then 50
            n = 0
            first = None
            deadline = time.monotonic() + 30
            while first is None:
                assert time.monotonic() < deadline, "the subscriber never joined"
                send_udp(udp, make_frames(1, start=n))
                n += 1
                try:
                    first = await sub.read(1, timeout=0.2)
                except TimeoutError:
                    pass
            send_udp(udp, make_frames(50, start=1000))
            got = await sub.read(50, timeout=30)
            while len(got) < 50:
                got = concat([got, await sub.read(50 - len(got), timeout=30)])
        out, _err = await asyncio.to_thread(finish, proc)
    finally:
        proc.kill()
    assert got["frame"].tolist() == list(range(1000, 1050))
    final = json.loads(out.strip().splitlines()[-1])
    assert final["published"]["endpoint"] == url
    assert final["published"]["frames_sent"] == n + 50
    assert final["receiver"]["frames"] == n + 50
    assert final["streams"]["0"]["last_frame"] == 1049


def test_subscribe_duration_exits_zero_with_what_it_received() -> None:
    pub = Publisher("tcp://127.0.0.1:*")
    try:
        proc = start("subscribe", pub.endpoint, "--duration", "2", "--json")
        try:
            deadline = time.monotonic() + 30
            while not pub.wait_for_subscriber(0.2):
                if proc.poll() is not None:
                    raise AssertionError(f"subscribe exited early: {proc.communicate()}")
                assert time.monotonic() < deadline, "subscribe never subscribed"
            pub.publish(make_frames(60, start=10))
            out, _err = finish(proc)
        finally:
            proc.kill()
    finally:
        pub.close(0)
    last = json.loads(out.strip().splitlines()[-1])
    assert last["receiver"]["frames"] == 60
    stream = last["streams"]["0"]
    assert stream["frames"] == 60 and stream["gaps"] == 0 and stream["last_frame"] == 69
