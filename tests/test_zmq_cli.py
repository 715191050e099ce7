"""``mocapstream publish`` and ``mocapstream subscribe`` as real processes."""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys

import numpy as np

from mocapstream.synth import generate
from mocapstream.zmq import subscribe


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def test_publish_process_fans_out_every_frame() -> None:
    from mocapstream import ReplayServer

    udp, zport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    url = f"tcp://127.0.0.1:{zport}"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mocapstream",
            "publish",
            "--udp",
            f"127.0.0.1:{udp}",
            "--bind",
            url,
            "--quiet",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    watcher = subprocess.Popen(
        [sys.executable, "-m", "mocapstream", "subscribe", url, "--frames", "500", "--json"],
        stdout=subprocess.PIPE,
        text=True,
    )
    source = generate(480, 240.0, seed=5)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stderr.readline), 30)
        assert "->" in line and url in line, line
        async with subscribe(url) as sub:
            # loop the capture until this subscriber is joined; then count 1500 in a row
            async with ReplayServer(source, udp=("127.0.0.1", udp), fps=2000.0, loop=True):
                first = await sub.read(1, timeout=30)
                got = [first]
                have = 1
                while have < 1500:
                    b = await sub.read(1500 - have, timeout=30)
                    got.append(b)
                    have += len(b)
                stats = sub.stats()
                out, _ = await asyncio.to_thread(watcher.communicate, timeout=60)
    finally:
        proc.terminate()
        watcher.kill()
        proc.wait(30)
    got = np.concatenate(got)
    numbers = got["frame"]
    assert np.all(np.diff(numbers) == 1)
    assert stats["gaps"] == 0 and stats["dropped"] == 0 and stats["malformed"] == 0
    np.testing.assert_array_equal(got["joint_posi"], source["joint_posi"][numbers % 480])
    watched = json.loads(out.strip().splitlines()[-1])
    assert watched["receiver"]["frames"] >= 500 and watched["receiver"]["malformed_total"] == 0
    assert watched["receiver"]["dropped"] == 0
    assert watched["streams"]["0"]["gaps"] == 0
    assert proc.returncode == 0
