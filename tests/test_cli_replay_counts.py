"""``mocapstream replay --frames/--duration --json``: the summary's count is what a receiver got."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading

import numpy as np

from mocapstream import Receiver, fixtures, read_csv
from mocapstream.codecs import calc
from mocapstream.record import concat

CAPTURE = fixtures.path("walk-60hz.csv.gz")


def replay_args(port: int, *args: str) -> list[str]:
    return [
        sys.executable, "-m", "mocapstream", "replay", str(CAPTURE),
        "--udp", f"127.0.0.1:{port}", "--json", "--quiet", *args,
    ]  # fmt: skip


class Collector:
    """A plain UDP socket read by a thread while the replay runs (its buffer never overflows)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.datagrams: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.datagrams.append(self.sock.recv(65536))
            except TimeoutError:
                continue

    def finish(self) -> list[bytes]:
        """After the sender exited: what it sent is in the buffer already; take all of it."""
        self._stop.set()
        self._thread.join()
        self.sock.setblocking(False)
        while True:
            try:
                self.datagrams.append(self.sock.recv(65536))
            except BlockingIOError:
                break
        self.sock.close()
        return self.datagrams


async def replay_json(port: int, *args: str) -> dict:
    """``mocapstream replay ... --json`` to ``port`` as a subprocess: its summary (status 0)."""
    proc = await asyncio.create_subprocess_exec(
        *replay_args(port, *args),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        out, err = await asyncio.wait_for(proc.communicate(), 60)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 0, err.decode()
    return json.loads(out)


def test_frames_n_json_counts_what_a_plain_socket_received() -> None:
    rx = Collector()
    try:
        r = subprocess.run(
            replay_args(rx.port, "--frames", "100", "--fps", "480"),
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        got = rx.finish()
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["frames"] == 100 and summary["frames_sent"] == 100
    assert summary["packets_sent"] == 100
    assert summary["faults"]["dropped"] == 0
    assert summary["udp"]["target"] == f"127.0.0.1:{rx.port}"
    # one Calc frame per datagram: the capture's first 100 frames, in order, values intact
    assert len(got) == summary["frames_sent"]
    frames = concat([calc.decode(d) for d in got])
    source = concat(list(read_csv(CAPTURE)))[:100]
    np.testing.assert_array_equal(frames["frame"], source["frame"])
    np.testing.assert_array_equal(frames["bone_quat"], source["bone_quat"])
    np.testing.assert_array_equal(frames["joint_posi"], source["joint_posi"])


async def test_duration_json_counts_what_a_receiver_counted() -> None:
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        port = rx.bound_address[1]
        summary = await replay_json(port, "--duration", "0.5", "--fps", "240")
        sent = summary["frames_sent"]
        # paced replays stop on the schedule: 0.5 s at 240 frames/s is 120 frames
        assert summary["ended"] == "duration"
        assert summary["frames"] == sent == 120
        await rx.wait_for_frames(sent, timeout=30)
        stats = rx.stats()
    assert stats["receiver"]["frames"] == sent
    assert stats["receiver"]["malformed_total"] == 0
    stream = stats["streams"][0]  # in process: int keys (JSON makes them strings)
    assert stream["frames"] == sent and stream["gaps"] == 0
    first = int(next(read_csv(CAPTURE))["frame"][0])
    assert stream["last_frame"] == first + sent - 1


async def test_json_says_what_a_receiver_is_expected_to_count() -> None:
    """--restart-every 20 with drops: the summary's "expected" is the receiver's counts."""
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        port = rx.bound_address[1]
        summary = await replay_json(port, "--frames", "300", "--fps", "1000",
                                    "--restart-every", "20", "--drop", "0.05", "--seed", "3")
        await rx.wait_for_frames(summary["frames_sent"], timeout=30)
        stream = rx.stats()["streams"][0]
    f = summary["faults"]
    assert f["restarts"] == 14 and f["dropped"] > 0
    assert summary["expected"] == {"gaps": f["dropped"], "duplicates": 0, "reordered": 0,
                                   "restarts": 14}
    assert {k: stream[k] for k in summary["expected"]} == summary["expected"]


def test_restart_every_1_is_refused_with_the_reason() -> None:
    r = subprocess.run(replay_args(9, "--frames", "5", "--restart-every", "1"),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--restart-every must be at least 2" in r.stderr and "duplicates" in r.stderr
