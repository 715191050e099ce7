"""Replay from a time (``start_time`` / ``--start-time``) and where a replay is (``progress()``,
the progress line)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import numpy as np
import pytest

from mocapstream.capture.csv import write_csv
from mocapstream.replay import ReplayServer
from mocapstream.synth import generate

from .test_record_long import Lines
from .test_replay_server import UdpSink, _decode_all


@pytest.fixture
async def udp_sink():
    import asyncio
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    transport, sink = await asyncio.get_running_loop().create_datagram_endpoint(UdpSink, sock=sock)
    sink.address = sock.getsockname()
    yield sink
    transport.close()


def _numbered(n: int, rate: float, *, recv: bool) -> np.ndarray:
    f = generate(n, rate, seed=4)
    f["frame"] = np.arange(1000, 1000 + n)
    if recv:
        # receive times 1 / rate apart, with the first one late: the time counts, not the index
        f["recv_mono_ns"] = 5_000_000_000 + (np.arange(n) * 1e9 / rate).astype(np.int64)
        f["recv_mono_ns"][1:] += 100_000_000
    else:
        f["recv_mono_ns"] = 0
        f["recv_wall_ns"] = 0
    return f


async def test_start_time_by_receive_times(udp_sink) -> None:
    frames = _numbered(300, 100.0, recv=True)
    # 1.0 s after the first frame: frame k (k >= 1) is at 0.1 + k / 100 s, so k = 90
    async with ReplayServer(frames, udp=udp_sink.address, start_time=1.0, max_speed=True) as srv:
        await srv.wait_done(timeout=30)
        got = _decode_all(await udp_sink.wait(210))
        progress = srv.progress()
    assert got["frame"].tolist() == list(range(1090, 1300))
    np.testing.assert_array_equal(got["joint_posi"], frames["joint_posi"][90:])
    assert progress["ticks"] == progress["total"] == 210


async def test_start_time_by_position_at_the_rate(tmp_path, udp_sink) -> None:
    path = tmp_path / "take-50hz.csv"  # no receive times: the rate from the file name
    write_csv(path, _numbered(120, 50.0, recv=False))
    async with ReplayServer(path, udp=udp_sink.address, start_time=0.5, max_speed=True) as srv:
        await srv.wait_done(timeout=30)
        got = _decode_all(await udp_sink.wait(95))
    assert got["frame"].tolist() == list(range(1025, 1120))  # 0.5 s at 50 Hz: position 25
    assert srv.summary()["frames"] == 95


async def test_start_time_in_a_bvh_file_keeps_positions_as_frame_numbers(tmp_path,
                                                                       udp_sink) -> None:
    from mocapstream.codecs import bvh

    from .test_replay_bvh import _small_bvh

    path = _small_bvh(tmp_path, 60)  # Frame Time 0.010: 100 Hz
    async with ReplayServer(path, udp=udp_sink.address, format="bvh", skeleton="legacy",
                            start_time=0.25, max_speed=True) as srv:
        await srv.wait_done(timeout=30)
        packets = await udp_sink.wait(35)
        progress = srv.progress()
    assert [bvh.parse_header(p).frame_index for p in packets] == list(range(25, 60))
    assert srv.summary()["frames"] == 35 and progress["total"] == 35


async def test_start_time_past_the_end_refuses_before_sending(udp_sink) -> None:
    from mocapstream.replay.server import StartTimeError

    frames = _numbered(100, 100.0, recv=True)
    server = ReplayServer(frames, udp=udp_sink.address, start_time=2.0)
    with pytest.raises(StartTimeError, match=r"past the end of array \(it ends at 1\.090 s\)"):
        async with server:
            pass
    assert udp_sink.packets == []


def test_cli_start_time_past_the_end_is_a_usage_error(tmp_path) -> None:
    path = tmp_path / "short-60hz.csv"
    write_csv(path, generate(60, 60.0, seed=1))
    r = subprocess.run(
        [sys.executable, "-m", "mocapstream", "replay", str(path), "--udp", "127.0.0.1:9",
         "--start-time", "1.5"],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 2
    assert r.stderr.splitlines() == [
        f"mocapstream replay: --start-time 1.5 s is past the end of {path} (it ends at 0.983 s)"
    ]
    assert "Traceback" not in r.stderr and r.stdout == ""


async def test_progress_counts_a_csv_and_ends_at_the_total(tmp_path, udp_sink) -> None:
    path = tmp_path / "count-60hz.csv.gz"
    write_csv(path, generate(150, 60.0, seed=2))
    async with ReplayServer(path, udp=udp_sink.address, frames=100, max_speed=True) as srv:
        await srv.wait_done(timeout=30)
        await udp_sink.wait(100)
        srv._count()  # the counting thread's work, done here so nothing races it
        p = srv.progress()
    assert p["ticks"] == p["total"] == 100 and p["left_s"] == 0
    assert p["position_s"] == pytest.approx(100 / 60) and p["total_s"] == p["position_s"]


def test_cli_progress_on_a_terminal_shows_position_total_and_time_left() -> None:
    master, slave = os.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapstream", "replay", "--udp", "127.0.0.1:9", "--speed", "10",
         "--start-time", "3"],
        stdout=subprocess.PIPE, stderr=slave,
    )
    os.close(slave)
    try:
        err = Lines(master)
        proc.wait(60)
        # the bundled walk: 360 frames at 60 Hz; from 3 s, 180 to send; the last state stays
        err.wait_for(rb"\r\x1b\[K180/180 frames \(100%\)  6\.0 s of 6\.0 s  0\.0 s left  "
                     rb"sent 180 frames[^\r\n]*\r?\n")
    finally:
        proc.kill()
        proc.wait()
        os.close(master)
    assert proc.returncode == 0
    assert re.findall(rb"\r\x1b\[K(\d+)/180 frames", err.text)  # redrawn in place


def test_cli_progress_off_a_terminal_with_an_interval(tmp_path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "mocapstream", "replay", "--udp", "127.0.0.1:9", "--loop",
         "--progress-interval", "0.1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        err = Lines(proc.stderr)
        # looping: no total, the position only
        err.wait_for(rb"\n[\d,]+ frames  at [\d.:]+( s)?  sent [\d,]+ frames[^\r\n]*\n")
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0
    assert b"\r" not in err.text and b"\x1b" not in err.text
