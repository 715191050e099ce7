"""Remote commands end to end: ``Receiver(tcp=...)`` against the real replay server over
loopback TCP, for every command (docs/PROTOCOL.md, "Remote commands"), and the replay server
against raw frames written byte by byte, as a MocapApi application sends them."""

from __future__ import annotations

import asyncio
import socket
import struct

import numpy as np
import pytest

from mocapstream import Receiver, open_capture
from mocapstream.codecs import command
from mocapstream.live import CommandError, CommandFailed, CommandTimeout, NoCommandChannel
from mocapstream.replay import ReplayServer
from mocapstream.synth import generate

SOURCE = generate(600, 60.0, seed=5)


def _server(**kw) -> ReplayServer:
    return ReplayServer(SOURCE, tcp_listen=("127.0.0.1", 0), fps=200, loop=True,
                        wait_for_clients=1, **kw)


def _rx(srv: ReplayServer) -> Receiver:
    return Receiver(udp=None, tcp=srv.tcp_address, idle_timeout=None)


async def _until(cond, timeout: float = 10.0) -> None:
    """Wait for a condition the server's own thread makes true (checked each loop turn)."""
    async def _wait() -> None:
        while not cond():
            await asyncio.sleep(0.005)
    await asyncio.wait_for(_wait(), timeout)


async def test_every_command_round_trips_and_is_counted(tmp_path):
    async with _server(record_dir=tmp_path) as srv, _rx(srv) as rx:
        await rx.wait_for_frames(5, timeout=10)
        results = [
            await rx.start_capture(),
            await rx.stop_capture(extra="PowerOff"),
            await rx.start_capture(device_radio=2471),
            await rx.start_recording("take1"),
            await rx.stop_recording(),
            await rx.zero_position("Avatar00"),
            await rx.calibrate("Avatar00"),
            await rx.resume_original_posture("Avatar00"),
            await rx.command("StopCapture", ExtraFlag="Hibernate"),
        ]
        assert [r.command for r in results] == [
            "StartCapture", "StopCapture", "StartCapture", "StartRecored", "StopRecored",
            "ZeroPosition", "CalibrateMotion", "ResumeOriginalPosture", "StopCapture"]
        assert all(r.code == command.SUCCESS and r.ok for r in results)
        assert [r.index for r in results] == list(range(1, 10))  # a per-client counter
        assert all(isinstance(r.timestamp, float) for r in results)
        stats = rx.stats()["receiver"]["tcp"]["commands"]
        assert stats["received"] == {"Response": 9, "Result": 9, "Notify": 2}
        assert stats["unmatched"] == 0 and stats["pending"] == 0
        summary = srv.summary()
    counted = summary["tcp"]["commands"]
    assert counted["received"] == 9 and counted["failures"] == 0
    assert counted["by_command"] == {"StartCapture": 2, "StopCapture": 2, "StartRecored": 1,
                                     "StopRecored": 1, "ZeroPosition": 1,
                                     "CalibrateMotion": 1, "ResumeOriginalPosture": 1}
    assert counted["replies"] == {"Response": 9, "Result": 9, "Notify": 2}


async def test_unknown_command_gets_a_failure_result():
    async with _server() as srv, _rx(srv) as rx:
        with pytest.raises(CommandFailed) as e:
            await rx.command("MakeCoffee", Strength=3)
        assert e.value.result.code == command.FAILURE
        assert "unknown command 'MakeCoffee'" in e.value.result.message
        res = await rx.command("MakeCoffee", check=False)
        assert not res.ok and res.index == 2
        assert srv.summary()["tcp"]["commands"]["failures"] == 2


async def test_stop_capture_pauses_that_client_and_start_capture_resumes():
    async with _server() as srv, _rx(srv) as rx, _rx(srv) as other:
        await rx.wait_for_frames(5, timeout=10)
        await rx.stop_capture()
        # every frame sent before the pause came before its Result, in the same stream
        held = rx.frames
        client = next(c for c in srv._tcp.all_clients if c.paused)
        await _until(lambda: client.paused_packets >= 20)
        await rx.zero_position("Avatar00")  # a round trip: a frame sent meanwhile is ahead
        assert rx.frames == held
        n_other = other.frames
        await other.wait_for_frames(n_other + 20, timeout=10)  # the other client goes on
        await rx.start_capture()
        await rx.wait_for_frames(held + 20, timeout=10)
        assert not client.paused


async def test_recording_writes_what_the_server_streams(tmp_path):
    async with _server(record_dir=tmp_path) as srv, _rx(srv) as rx:
        await rx.wait_for_frames(5, timeout=10)
        start = await rx.start_recording("take1")
        assert str(tmp_path / "take1.mcap") in start.message
        started = await rx.wait_notification("RecordStarted")
        assert started.body["TakeName"] == "take1"
        first = rx.frames
        await rx.wait_for_frames(first + 50, timeout=10)
        stop = await rx.stop_recording()
        finished = await rx.wait_notification("RecordFinished")
        assert rx.received_notifications == [started, finished]
    n = finished.body["Frames"]
    assert finished.body["TakeName"] == "take1" and n >= 50
    with open_capture(tmp_path / "take1.mcap") as cap:
        got = np.concatenate(list(cap.frames()))
    assert len(got) == n and str(n) in stop.message
    frames = got["frame"]
    assert np.all(np.diff(frames) == 1), "a take holds consecutive frames"
    # looping continues the frame numbers: frame f is the source's frame f mod its length
    assert np.array_equal(SOURCE["frame"], np.arange(len(SOURCE)))
    idx = frames % len(SOURCE)
    np.testing.assert_array_equal(got["bone_quat"], SOURCE["bone_quat"][idx])


@pytest.mark.parametrize("take", ["../escape", "a/b", "a\\b", "", ".."])
async def test_take_names_with_paths_are_refused(tmp_path, take):
    record = tmp_path / "takes"
    record.mkdir()
    async with _server(record_dir=record) as srv, _rx(srv) as rx:
        with pytest.raises(CommandFailed) as e:
            await rx.start_recording(take)
        assert e.value.result.code == command.FAILURE
        assert rx.received_notifications == []
    assert list(record.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == [
        "takes"]


async def test_recording_without_a_record_dir_and_stopping_when_not_recording_fail():
    async with _server() as srv, _rx(srv) as rx:
        with pytest.raises(CommandFailed, match="--record-dir"):
            await rx.start_recording("take1")
        with pytest.raises(CommandFailed, match="not recording"):
            await rx.stop_recording()


def test_an_empty_record_dir_is_refused_not_taken_as_the_current_directory():
    with pytest.raises(ValueError, match="must not be empty"):
        ReplayServer(SOURCE, tcp_listen=("127.0.0.1", 0), record_dir="")


async def test_notifications_can_be_iterated(tmp_path):
    async with _server(record_dir=tmp_path) as srv, _rx(srv) as rx:
        got: list = []
        ready = asyncio.Event()

        async def collect() -> None:
            it = rx.notifications()
            ready.set()
            async for note in it:
                got.append(note.event)
                if len(got) == 2:
                    return

        task = asyncio.ensure_future(collect())
        await ready.wait()  # the iterator exists: from here on nothing is missed
        await rx.start_recording("t")
        await rx.stop_recording()
        await asyncio.wait_for(task, 10)
    assert got == ["RecordStarted", "RecordFinished"]


async def test_over_udp_there_are_no_commands():
    async with Receiver(udp=("127.0.0.1", 0)) as rx:
        with pytest.raises(NoCommandChannel, match="TCP only"):
            await rx.start_capture()
        with pytest.raises(NoCommandChannel):
            await rx.wait_notification()


async def test_a_peer_that_never_answers_times_out():
    async def silent(reader, writer):
        await reader.read(1 << 16)
        await reader.read()
        writer.close()

    server = await asyncio.start_server(silent, "127.0.0.1", 0)
    async with server:
        addr = server.sockets[0].getsockname()[:2]
        async with Receiver(udp=None, tcp=addr, idle_timeout=None) as rx:
            with pytest.raises(CommandTimeout, match="no Result") as e:
                await rx.zero_position("Avatar00", timeout=0.3)
            assert e.value.response is False


# --- a MocapApi application's bytes, written out ------------------------------------------


def _frame(body: bytes) -> bytes:
    return b"\xdf\xd4\x4a\x00" + struct.pack("<I", len(body)) + body + b"\xdf\xe4"


def _read_replies(sock: socket.socket, n: int) -> list[bytes]:
    """The first ``n`` command frames in what the server sends (data frames skipped)."""
    from mocapstream.codecs import Framer

    fr = Framer("calc")
    out: list[bytes] = []
    while len(out) < n:
        data = sock.recv(65536)
        assert data, "server closed"
        fr.feed(data)
        out += fr.take_commands()
    return out[:n]


async def test_replay_answers_raw_mocapapi_frames_golden():
    async with _server() as srv:
        def client() -> list[bytes]:
            with socket.create_connection(srv.tcp_address, timeout=10) as s:
                s.sendall(_frame(b'{"AvatarName":"Avatar00","Command":"ZeroPosition",'
                                 b'"Index":1981205253,"TimeStamp":-1644310097.6857417,'
                                 b'"Type":"Command"}'))
                return _read_replies(s, 2)

        response, result = await asyncio.get_running_loop().run_in_executor(None, client)
    assert response == _frame(b'{"Command":"ZeroPosition","Index":1981205253,'
                              b'"Type":"Response"}')
    assert result[:4] == b"\xdf\xd4\x4a\x00" and result[-2:] == b"\xdf\xe4"
    res = command.decode(result)
    assert set(res) == {"Type", "Command", "Index", "Code", "Message", "TimeStamp"}
    assert (res["Type"], res["Command"], res["Index"], res["Code"]) == (
        "Result", "ZeroPosition", 1981205253, 0)
    assert isinstance(res["TimeStamp"], float)


async def test_a_bvh_string_replay_answers_commands_too():
    async with ReplayServer(SOURCE[:50], tcp_listen=("127.0.0.1", 0), format="bvh-string",
                            fps=100, loop=True) as srv:
        def client() -> list[bytes]:
            with socket.create_connection(srv.tcp_address, timeout=10) as s:
                s.sendall(_frame(b'{"Command":"StopRecored","Index":3,"TimeStamp":0.5,'
                                 b'"Type":"Command"}'))
                data = b""
                while data.count(b"\xdf\xe4") < 2:
                    chunk = s.recv(65536)
                    assert chunk
                    data += chunk
                return data

        data = await asyncio.get_running_loop().run_in_executor(None, client)
    resp = _frame(b'{"Command":"StopRecored","Index":3,"Type":"Response"}')
    assert resp in data


async def test_notifications_from_the_call_on_even_before_the_first_step(tmp_path):
    """The queue exists when notifications() returns, not at the first __anext__."""
    async with _server(record_dir=tmp_path) as srv, _rx(srv) as rx:
        it = rx.notifications()
        await rx.start_recording("early")
        note = await asyncio.wait_for(it.__anext__(), 10)
        assert note.event == "RecordStarted"
        await rx.stop_recording()
        await it.aclose()


async def test_fields_json_cannot_carry_are_a_command_error_and_leave_nothing_pending():
    async with _server() as srv, _rx(srv) as rx:
        await rx.wait_for_frames(1, timeout=10)
        for bad in (float("nan"), object()):
            with pytest.raises(CommandError, match="cannot be sent"):
                await rx.zero_position(bad)
        assert rx.stats()["receiver"]["tcp"]["commands"]["pending"] == 0


async def test_a_bvh_string_receiver_refuses_commands_at_once():
    """Its stream is cut as text: a reply would never come up and would corrupt a frame."""
    async with ReplayServer(SOURCE[:50], tcp_listen=("127.0.0.1", 0), format="bvh-string",
                            fps=100, loop=True, wait_for_clients=1) as srv:
        async with Receiver(udp=None, tcp=srv.tcp_address, format="bvh-string",
                            idle_timeout=None) as rx:
            await rx.wait_for_frames(3, timeout=10)
            with pytest.raises(NoCommandChannel, match="as text"):
                await rx.zero_position("A", timeout=3)
            await rx.wait_for_frames(6, timeout=10)
            assert rx.stats()["receiver"]["malformed"] == {}


async def test_a_connection_lost_fails_the_pending_command_at_once():
    """The peer reads the command and hangs up: no reply can come, so the command fails now
    (a CommandError naming the lost connection), not at its timeout."""
    got_command = asyncio.Event()

    async def peer(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.readexactly(len(command.COMMAND_HEAD))
        got_command.set()
        writer.close()

    server = await asyncio.start_server(peer, "127.0.0.1", 0)
    try:
        addr = server.sockets[0].getsockname()[:2]
        async with Receiver(udp=None, tcp=addr, idle_timeout=None) as rx:
            with pytest.raises(CommandError) as e:
                await rx.zero_position("A", timeout=30)
            assert not isinstance(e.value, CommandTimeout)
            assert "ZeroPosition: the connection to" in str(e.value)
            assert got_command.is_set()
    finally:
        server.close()
        await server.wait_closed()


# --- takes are the server's (docs/PROTOCOL.md, "Our replay server's answers") -------------


def _take_frames(path) -> np.ndarray:
    with open_capture(path) as cap:
        return np.concatenate(list(cap.frames()))


def _check_streamed(got: np.ndarray) -> None:
    """Every frame streamed, none missing: looping continues the frame numbers, and frame f
    is the source's frame f mod its length."""
    assert np.all(np.diff(got["frame"]) == 1), "a take holds every frame streamed"
    idx = got["frame"] % len(SOURCE)
    np.testing.assert_array_equal(got["bone_quat"], SOURCE["bone_quat"][idx])


async def test_a_take_records_the_stream_whoever_is_connected_and_any_client_stops_it(tmp_path):
    async with _server(record_dir=tmp_path) as srv:
        async with _rx(srv) as a, _rx(srv) as b:
            await b.wait_for_frames(5, timeout=10)
            await a.start_recording("t1")
            for rx in (a, b):  # a notification: to every client
                started = await rx.wait_notification("RecordStarted")
                assert started.body == {"TakeName": "t1", "Path": str(tmp_path / "t1.mcap")}
            with pytest.raises(CommandFailed, match="already recording take 't1'") as e:
                await b.start_recording("t2")  # one take at a time, whoever asks
            assert e.value.result.code == command.FAILURE
            await b.stop_capture()  # pauses b's stream, not the take
            held = srv.recording()["frames"]
            await _until(lambda: srv.recording()["frames"] >= held + 50)
        await _until(lambda: srv.clients == 0)  # nobody connected: the take goes on
        held = srv.recording()["frames"]
        await _until(lambda: srv.recording()["frames"] >= held + 50)
        assert srv.recording()["take"] == "t1"
        async with _rx(srv) as c:
            stop = await c.stop_recording()
            finished = await c.wait_notification("RecordFinished")
        summary = srv.summary()
    n = finished.body["Frames"]
    assert finished.body == {"TakeName": "t1", "Path": str(tmp_path / "t1.mcap"), "Frames": n,
                             "Dropped": 0}
    assert stop.ok and f"recorded {n} frames" in stop.message
    got = _take_frames(tmp_path / "t1.mcap")
    assert len(got) == n >= 100
    _check_streamed(got)
    commands = summary["tcp"]["commands"]
    assert commands["recording"] is None and commands["failures"] == 1
    [take] = commands["takes"]
    assert (take["take"], take["frames"], take["packets"], take["dropped"]) == ("t1", n, n, 0)
    assert commands["replies"]["Notify"] == 3  # RecordStarted to a and b, RecordFinished to c


async def test_a_take_ends_with_the_replay_and_its_file_is_complete(tmp_path):
    async with ReplayServer(SOURCE, tcp_listen=("127.0.0.1", 0), fps=200, wait_for_clients=1,
                            record_dir=tmp_path) as srv, _rx(srv) as rx:
        await rx.wait_for_frames(5, timeout=10)
        await rx.start_recording("tail")
        finished = await rx.wait_notification("RecordFinished", timeout=20)  # unasked
        summary = await srv.wait_done(10)
    assert summary["ended"] == "end of capture"
    got = _take_frames(tmp_path / "tail.mcap")
    assert len(got) == finished.body["Frames"] and got["frame"][-1] == len(SOURCE) - 1
    _check_streamed(got)
    [take] = summary["tcp"]["commands"]["takes"]
    assert take["frames"] == len(got) and take["ended"] == "the replay ended (end of capture)"


async def test_a_take_running_when_the_server_stops_is_closed_cleanly(tmp_path):
    async with _server(record_dir=tmp_path) as srv, _rx(srv) as rx:
        await rx.start_recording("cut")
        await rx.wait_for_frames(rx.frames + 30, timeout=10)
    summary = srv.summary()  # after close(): the take was finished by it
    [take] = summary["tcp"]["commands"]["takes"]
    assert take["ended"] == "the server stopped" and take["error"] is None
    got = _take_frames(tmp_path / "cut.mcap")
    assert len(got) == take["frames"] >= 30
    _check_streamed(got)


class _GatedSink:
    """A take's MCAP sink whose ``write`` / ``close`` wait for ``gate`` (a slow disk)."""

    def __init__(self, sink, gate: str, box: dict) -> None:
        self._sink, self._gate, self._box = sink, gate, box

    def _hold(self, what: str) -> None:
        if what == self._gate:
            self._box["entered"].set()
            assert self._box["release"].wait(30)

    def write(self, recs) -> None:
        self._hold("write")
        self._sink.write(recs)

    def close(self) -> None:
        self._hold("close")
        self._sink.close()


def _gate(monkeypatch, what: str) -> dict:
    import threading

    from mocapstream.capture import open as capture_open

    box = {"entered": threading.Event(), "release": threading.Event()}
    real = capture_open.create_capture
    monkeypatch.setattr(capture_open, "create_capture",
                        lambda path, *a, **kw: _GatedSink(real(path, *a, **kw), what, box))
    return box


async def test_the_loop_answers_commands_while_a_take_is_closing(tmp_path, monkeypatch):
    """StopRecored closes the file off the event loop: another command is answered while the
    take's file is still being finished (``close`` held by a gate only the test opens)."""
    import threading

    box = _gate(monkeypatch, "close")
    released = threading.Event()

    def release() -> None:  # a test that would hang the loop fails instead (see below)
        released.set()
        box["release"].set()

    safety = threading.Timer(10.0, release)
    safety.start()
    try:
        async with _server(record_dir=tmp_path) as srv, _rx(srv) as rx, _rx(srv) as other:
            await rx.start_recording("big")
            await rx.wait_for_frames(rx.frames + 30, timeout=10)
            stopping = asyncio.ensure_future(rx.stop_recording(timeout=30))
            await asyncio.to_thread(box["entered"].wait, 20)  # the file is being closed
            zero = await other.zero_position("Avatar00")  # from a second connection
            again = await rx.calibrate("Avatar00")  # and from the one that is waiting
            assert zero.ok and again.ok
            assert not released.is_set(), "the commands waited for the take's file"
            assert not stopping.done()
            box["release"].set()
            stop = await stopping
            finished = await rx.wait_notification("RecordFinished")
    finally:
        safety.cancel()
    assert stop.ok and finished.body["Frames"] == len(_take_frames(tmp_path / "big.mcap"))


async def test_a_full_take_queue_drops_and_counts_and_says_so(tmp_path, monkeypatch):
    """A writer that falls behind (its disk held by a gate) costs dropped frames, counted and
    said in RecordFinished, the StopRecored Result and the summary; the queue stays bounded."""
    from mocapstream.replay import control

    box = _gate(monkeypatch, "write")
    monkeypatch.setattr(control, "TAKE_QUEUE_PACKETS", 8)
    async with _server(record_dir=tmp_path) as srv, _rx(srv) as rx:
        await rx.start_recording("slow")
        await asyncio.to_thread(box["entered"].wait, 20)  # the writer is stuck in a write
        await _until(lambda: srv.recording()["dropped"] >= 40)
        assert srv.recording()["queued"] == 8
        box["release"].set()
        stop = await rx.stop_recording()
        finished = await rx.wait_notification("RecordFinished")
        summary = srv.summary()
    [take] = summary["tcp"]["commands"]["takes"]
    dropped = finished.body["Dropped"]
    assert dropped == take["dropped"] >= 40 and f"{dropped} dropped" in stop.message
    got = _take_frames(tmp_path / "slow.mcap")
    assert len(got) == finished.body["Frames"] == take["frames"]
    assert take["frames"] + take["dropped"] == take["packets"]  # every packet: one or other
    from mocapstream.cli.replay import format_summary

    assert (f"take slow: {take['frames']} frames to {tmp_path / 'slow.mcap'} (StopRecored from "
            f"127.0.0.1:") in format_summary(summary)
    assert f", {dropped} dropped: the writer fell behind" in format_summary(summary)


def test_take_recorder_queues_at_most_its_cap(tmp_path, monkeypatch):
    from mocapstream.codecs import FORMATS
    from mocapstream.replay.control import TakeRecorder

    box = _gate(monkeypatch, "write")
    packets = FORMATS["calc"].encode_batch(SOURCE[:21].copy())
    rec = TakeRecorder(tmp_path / "cap.mcap", "calc", max_queued=4)
    rec.put(packets[0])
    assert box["entered"].wait(10)  # the writer holds packet 0, the queue is empty
    for p in packets[1:]:
        rec.put(p)
    assert (rec.queued, rec.dropped, rec.offered) == (4, 16, 21)
    box["release"].set()
    assert rec.close() is None
    got = _take_frames(tmp_path / "cap.mcap")
    np.testing.assert_array_equal(got["frame"], SOURCE["frame"][:5])
    with pytest.raises(ValueError, match="at least 1"):
        TakeRecorder(tmp_path / "none.mcap", "calc", max_queued=0)
