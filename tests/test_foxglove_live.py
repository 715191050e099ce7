"""``mocapstream foxglove`` as a real process, watched by a Foxglove WebSocket protocol client
(tests/foxglove_ws.py: websockets + google.protobuf, the schemas the server advertises)."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")
pytest.importorskip("google.protobuf")

from mocapstream.capture.csv import read_csv
from mocapstream.scene.foxglove import (
    COLOR_LOST,
    COLOR_MEASURED,
    NOITOM_FRAME,
    SCENE_SCHEMA,
    TF_SCHEMA,
    WORLD_FRAME,
    skeleton_topic,
    tf_topic,
)

from .cli_helpers import ENV, free_port
from .foxglove_ws import OLD_SUBPROTOCOL, FoxgloveClient

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
CAPTURE = FIXTURES / "walk-240hz-lost.csv.gz"  # Lost=1 segments (Head 32 %, RightFoot, ...)
WAIT_S = 60.0


class Served:
    """``mocapstream foxglove ...`` in a subprocess; its stderr lines collected by a thread."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mocapstream", "foxglove", "--quiet", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self.lines.append("<eof>")
            self._cond.notify_all()

    def _wait_line(self, match: Callable[[str], bool], timeout: float) -> str:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for line in self.lines:
                    if match(line):
                        return line
                if "<eof>" in self.lines:
                    raise AssertionError(f"exited without the line: {self.lines}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no such line within {timeout} s: {self.lines}")
                self._cond.wait(left)

    async def line(self, match: Callable[[str], bool], timeout: float = WAIT_S) -> str:
        return await asyncio.to_thread(self._wait_line, match, timeout)

    async def port(self) -> int:
        line = await self.line(lambda s: re.search(r"foxglove: port \d+$", s) is not None)
        return int(line.rsplit(" ", 1)[1])

    async def stop(self) -> tuple[int, list[str]]:
        """SIGINT (Ctrl-C), then the exit status and every stderr line."""
        self.proc.send_signal(signal.SIGINT)
        status = await asyncio.to_thread(self.proc.wait, WAIT_S)
        await asyncio.to_thread(self._reader.join, WAIT_S)
        return status, [s for s in self.lines if s != "<eof>"]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(WAIT_S)


def replay(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mocapstream", "replay", "--quiet", *args],
                          capture_output=True, text=True, env=ENV, timeout=120)


def summary_numbers(lines: list[str]) -> dict[str, int]:
    """The exit summary's figures, by their words."""
    text = next(s for s in lines if "frames received" in s)
    words = {
        "received": r"(\d+) frames received", "gaps": r"(\d+) gaps",
        "malformed": r"(\d+) malformed", "published": r"(\d+) frames published",
        "unviewed": r"(\d+) not viewed", "dropped": r"(\d+) subscriber drops",
    }
    return {k: int(re.search(p, text).group(1)) for k, p in words.items()}


def capture_records() -> np.ndarray:
    return np.concatenate(list(read_csv(CAPTURE)))


def rgba(color) -> tuple[float, ...]:
    return (color.r, color.g, color.b, color.a)


def stamp_ns(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


async def test_bundled_capture_every_frame_as_one_tf_and_one_scene_update() -> None:
    """The done-when of issue 12 (Live): the bundled capture replayed into the command reaches a
    WebSocket client as one FrameTransforms and one SceneUpdate per frame with the record's
    values. ``--avatars 1`` advertises avatar 0 at start, so the client subscribes before the
    replay begins and every frame counts."""
    records = capture_records()
    n = len(records)
    assert n == 360 and (records["lost"] == 1).any()
    udp = free_port()
    served = Served("--udp", f"127.0.0.1:{udp}", "--port", "0", "--avatars", "1",
                    "--backlog", "100000")
    client = None
    try:
        port = await served.port()
        client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
        tf, sk = tf_topic(0), skeleton_topic(0)
        await client.wait_until(lambda: {tf, sk} <= client.topics(), WAIT_S)
        assert client.server_info is not None and client.server_info["op"] == "serverInfo"
        assert client.channel(tf)["schemaName"] == TF_SCHEMA
        assert client.channel(sk)["schemaName"] == SCENE_SCHEMA
        await client.subscribe([client.channel(tf)["id"], client.channel(sk)["id"]])
        for topic in (tf, sk):  # the server says so when it takes the subscription
            await served.line(lambda s, t=topic: s.endswith(f"subscribed to {t}"))
        before = time.time_ns()
        done = await asyncio.to_thread(replay, str(CAPTURE), "--udp", f"127.0.0.1:{udp}")
        after = time.time_ns()
        assert done.returncode == 0, done.stderr
        await client.wait_until(
            lambda: client.counts.get(tf, 0) >= n and client.counts.get(sk, 0) >= n, WAIT_S)
        status, lines = await served.stop()
    finally:
        served.kill()
        if client is not None:
            await client.close()
    assert status == 0, lines
    tfs, scenes = client.of(tf), client.of(sk)
    assert len(tfs) == n and len(scenes) == n  # one of each per frame, nothing more
    times = [m.log_time_ns for m in tfs]
    assert times == [m.log_time_ns for m in scenes]  # a frame's two messages share its time
    assert before <= times[0] and times[-1] <= after and times == sorted(times)  # receive times
    for k, (mt, ms) in enumerate(zip(tfs, scenes, strict=True)):
        rec = records[k]
        msg = client.decode(mt)
        assert len(msg.transforms) == 60
        world = msg.transforms[0]
        assert (world.parent_frame_id, world.child_frame_id) == (WORLD_FRAME, NOITOM_FRAME)
        hips = msg.transforms[1]
        assert (hips.parent_frame_id, hips.child_frame_id) == (NOITOM_FRAME, "avatar/0/Hips")
        got = [hips.translation.x, hips.translation.y, hips.translation.z]
        np.testing.assert_allclose(got, rec["joint_posi"][0], rtol=0, atol=1e-6)
        assert stamp_ns(hips.timestamp) == mt.log_time_ns
        scene = client.decode(ms)
        (entity,) = scene.entities
        assert entity.id == "avatar/0/skeleton" and entity.frame_id == NOITOM_FRAME
        assert len(entity.spheres) == 59
        for j, sphere in enumerate(entity.spheres):
            want = COLOR_LOST if rec["lost"][j] == 1 else COLOR_MEASURED
            np.testing.assert_allclose(rgba(sphere.color), want, atol=1e-6)
            np.testing.assert_allclose(
                [sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z],
                rec["joint_posi"][j], atol=1e-6)
    got = summary_numbers(lines)
    assert got == {"received": n, "gaps": 0, "malformed": 0, "published": n, "unviewed": 0,
                   "dropped": 0}, lines
    assert any(f"-> ws://localhost:{port}" in s for s in lines)  # the viewer's address
    assert any(f"serving {tf}" in s for s in lines)


def _first_index(source: np.ndarray, hips: list[float]) -> int:
    d = np.abs(source["joint_posi"][:, 0].astype(np.float64) - np.asarray(hips)).max(axis=1)
    (idx,) = np.flatnonzero(d < 1e-6)[:1]
    return int(idx)


async def test_channels_appear_with_their_performers() -> None:
    """Without ``--avatars`` an avatar's channels are made when its first frame arrives: the
    client sees them advertised while the stream runs, subscribes, and from the first frame it
    gets, each performer's messages follow that performer's capture frame by frame."""
    from mocapstream import ReplayServer
    from mocapstream.synth import generate

    sources = [generate(600, 120.0, seed=s, avatar=a) for a, s in ((0, 11), (1, 12))]
    udp = free_port()
    served = Served("--udp", f"127.0.0.1:{udp}", "--port", "0", "--backlog", "100000")
    client = None
    want = 200
    topics = [t for a in (0, 1) for t in (tf_topic(a), skeleton_topic(a))]
    try:
        port = await served.port()
        client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}", auto_subscribe=True)
        await client.wait_until(lambda: client.server_info is not None, WAIT_S)
        assert client.topics() == set()  # nothing is advertised before a performer appears
        async with ReplayServer(sources, udp=("127.0.0.1", udp), fps=240.0, loop=True):
            try:
                await client.wait_until(
                    lambda: all(client.counts.get(t, 0) >= want for t in topics), WAIT_S)
            except TimeoutError as exc:
                raise AssertionError(f"{exc}; server said {served.lines}") from None
        status, lines = await served.stop()
    finally:
        served.kill()
        if client is not None:
            await client.close()
    assert status == 0, lines
    assert client.topics() == set(topics)
    for a, source in enumerate(sources):
        msgs = client.of(tf_topic(a))
        hips = [client.decode(m).transforms[1] for m in msgs]
        assert all(h.child_frame_id == f"avatar/{a}/Hips" for h in hips)
        first = _first_index(source, [hips[0].translation.x, hips[0].translation.y,
                                      hips[0].translation.z])
        got = np.array([[h.translation.x, h.translation.y, h.translation.z] for h in hips])
        expect = source["joint_posi"][(first + np.arange(len(hips))) % len(source), 0]
        np.testing.assert_allclose(got, expect, atol=1e-6)  # frame after frame, none missing
    numbers = summary_numbers(lines)
    assert numbers["gaps"] == 0 and numbers["malformed"] == 0 and numbers["dropped"] == 0
    assert numbers["published"] >= 2 * want
    assert numbers["received"] == numbers["published"] + numbers["unviewed"]


async def test_a_stalled_viewer_slows_neither_the_receiver_nor_another_viewer() -> None:
    """One client subscribes and then never reads (its TCP window closes, the SDK's queue for it
    fills); another reads. Every frame still reaches the receiver and the reading client."""
    import json

    import websockets

    from mocapstream import ReplayServer
    from mocapstream.synth import generate

    n = 3000  # about 30 MB of messages: far more than the stalled client's socket buffers hold
    source = generate(n, 240.0, seed=3)
    udp = free_port()
    served = Served("--udp", f"127.0.0.1:{udp}", "--port", "0", "--avatars", "1",
                    "--backlog", "20000")
    client = stalled = None
    tf, sk = tf_topic(0), skeleton_topic(0)
    try:
        port = await served.port()
        url = f"ws://127.0.0.1:{port}"
        stalled = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None,
                                           max_queue=1, close_timeout=1)
        info = json.loads(await stalled.recv())
        advertised = json.loads(await stalled.recv())
        assert info["op"] == "serverInfo" and advertised["op"] == "advertise"
        await stalled.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i + 1, "channelId": c["id"]} for i, c in enumerate(advertised["channels"])]}))
        client = await FoxgloveClient.connect(url, auto_subscribe=True, keep=False)
        for viewer in ("1", "2"):
            for topic in (tf, sk):
                await served.line(lambda s, v=viewer, t=topic: s.endswith(
                    f"viewer {v} subscribed to {t}") or False, WAIT_S)
        async with ReplayServer(source, udp=("127.0.0.1", udp), fps=1000.0) as rs:
            await rs.wait_done(WAIT_S)
        await client.wait_until(
            lambda: client.counts.get(tf, 0) >= n and client.counts.get(sk, 0) >= n, WAIT_S)
        status, lines = await served.stop()
    finally:
        served.kill()
        if client is not None:
            await client.close()
        if stalled is not None:
            await stalled.close()
    assert status == 0, lines
    assert client.counts == {tf: n, sk: n}
    numbers = summary_numbers(lines)
    assert numbers == {"received": n, "gaps": 0, "malformed": 0, "published": n, "unviewed": 0,
                       "dropped": 0}, lines


async def test_the_old_subprotocol_name_is_refused_by_the_sdk() -> None:
    """What docs/FOXGLOVE.md says about viewers: the SDK's server speaks ``foxglove.sdk.v1``
    only; a client asking for nothing but ``foxglove.websocket.v1`` is turned away."""
    import websockets

    served = Served("--udp", f"127.0.0.1:{free_port()}", "--port", "0")
    try:
        port = await served.port()
        with pytest.raises(websockets.InvalidStatus):
            await FoxgloveClient.connect(f"ws://127.0.0.1:{port}", subprotocol=OLD_SUBPROTOCOL)
        client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
        await client.wait_until(lambda: client.server_info is not None, WAIT_S)
        await client.close()
        status, _ = await served.stop()
    finally:
        served.kill()
    assert status == 0


async def test_a_bvh_broadcast_is_served_from_its_poses_with_the_json_summary() -> None:
    """``--format bvh``: the receiver's BVH poses go to the server process as poses and are
    encoded from their own rotations; the Lost flags are unknown (grey). ``--json``: the summary
    line follows the CLI's schema and counts what was served."""
    import json

    from mocapstream.cli.report import validate
    from mocapstream.scene.foxglove import COLOR_UNKNOWN

    n = 360
    udp = free_port()
    served = Served("--udp", f"127.0.0.1:{udp}", "--format", "bvh", "--port", "0",
                    "--avatars", "1", "--backlog", "100000", "--json")
    client = None
    tf, sk = tf_topic(0), skeleton_topic(0)
    try:
        port = await served.port()
        client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}", auto_subscribe=True)
        for topic in (tf, sk):
            await served.line(lambda s, t=topic: s.endswith(f"subscribed to {t}"))
        done = await asyncio.to_thread(replay, str(CAPTURE), "--format", "bvh", "--udp",
                                       f"127.0.0.1:{udp}")
        assert done.returncode == 0, done.stderr
        await client.wait_until(
            lambda: client.counts.get(tf, 0) >= n and client.counts.get(sk, 0) >= n, WAIT_S)
        status, lines = await served.stop()
        out = served.proc.stdout.read()
    finally:
        served.kill()
        if client is not None:
            await client.close()
    assert status == 0, lines
    assert client.counts == {tf: n, sk: n}
    msg = client.decode(client.of(tf)[0])
    assert [t.child_frame_id for t in msg.transforms[1:3]] == ["avatar/0/Hips",
                                                              "avatar/0/RightUpLeg"]
    (entity,) = client.decode(client.of(sk)[0]).entities
    for sphere in entity.spheres:
        np.testing.assert_allclose(rgba(sphere.color), COLOR_UNKNOWN, atol=1e-6)
    summary = json.loads(out.strip().splitlines()[-1])
    assert validate(summary) == [] and summary["type"] == "summary"
    assert summary["command"] == "foxglove"
    assert (summary["frames"], summary["gaps"], summary["frames_published"],
            summary["subscriber_dropped"], summary["frames_unviewed"]) == (n, 0, n, 0, 0)


async def test_a_zeromq_publisher_is_served_too() -> None:
    """``--zmq``: frames from ``mocapstream publish`` are served as from a receiver; from the
    first one the client gets, frame after frame of the capture."""
    from mocapstream import ReplayServer
    from mocapstream.synth import generate

    source = generate(480, 240.0, seed=21)
    udp, zport = free_port(), free_port(socket.SOCK_STREAM)
    url = f"tcp://127.0.0.1:{zport}"
    publisher = subprocess.Popen(
        [sys.executable, "-m", "mocapstream", "publish", "--udp", f"127.0.0.1:{udp}", "--bind",
         url, "--quiet"], stderr=subprocess.PIPE, text=True, env=ENV)
    served = client = None
    tf = tf_topic(0)
    want = 300
    try:
        line = await asyncio.wait_for(asyncio.to_thread(publisher.stderr.readline), WAIT_S)
        assert url in line, line
        served = Served("--zmq", url, "--port", "0", "--avatars", "1", "--backlog", "100000")
        port = await served.port()
        client = await FoxgloveClient.connect(f"ws://127.0.0.1:{port}", auto_subscribe=True)
        await served.line(lambda s: s.endswith(f"subscribed to {tf}"))
        async with ReplayServer(source, udp=("127.0.0.1", udp), fps=480.0, loop=True):
            await client.wait_until(lambda: client.counts.get(tf, 0) >= want, WAIT_S)
        status, lines = await served.stop()
    finally:
        if served is not None:
            served.kill()
        if client is not None:
            await client.close()
        publisher.terminate()
        publisher.wait(WAIT_S)
    assert status == 0, lines
    hips = [client.decode(m).transforms[1].translation for m in client.of(tf)]
    got = np.array([[h.x, h.y, h.z] for h in hips])
    first = _first_index(source, list(got[0]))
    expect = source["joint_posi"][(first + np.arange(len(got))) % len(source), 0]
    np.testing.assert_allclose(got, expect, atol=1e-6)
    numbers = summary_numbers(lines)
    assert numbers["dropped"] == 0 and numbers["malformed"] == 0


async def test_a_server_process_that_dies_ends_the_command_with_a_failure() -> None:
    """With no stream arriving, nothing would fail on the hand-over socket: the server process's
    end itself must stop the command (status 1, one line), not leave it printing forever."""
    udp = free_port()
    served = Served("--udp", f"127.0.0.1:{udp}", "--port", "0")
    try:
        await served.port()
        children = Path(f"/proc/{served.proc.pid}/task/{served.proc.pid}/children")
        (server_pid,) = [int(p) for p in children.read_text().split()]
        os.kill(server_pid, signal.SIGKILL)
        status = await asyncio.to_thread(served.proc.wait, WAIT_S)
        await asyncio.to_thread(served._reader.join, WAIT_S)
    finally:
        served.kill()
    assert status == 1, served.lines
    assert [s for s in served.lines if "serving failed" in s] == [
        "mocapstream foxglove: serving failed: the server process ended with status -9"]
