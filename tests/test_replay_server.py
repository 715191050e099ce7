"""ReplayServer over real loopback sockets, received with plain sockets and the codecs."""

from __future__ import annotations

import asyncio
import itertools
import socket

import numpy as np
import pytest

from mocapstream.codecs import calc
from mocapstream.record import FRAME_DTYPE
from mocapstream.replay import CaptureError, FaultConfig, ReplayError, ReplayServer
from mocapstream.replay.packets import calc_masks
from mocapstream.synth import generate


class UdpSink(asyncio.DatagramProtocol):
    """Collects datagrams; ``wait(n)`` waits for n of them (with a timeout, never a sleep)."""

    def __init__(self) -> None:
        self.packets: list[bytes] = []
        self._tasks: set[asyncio.Future] = set()
        self._cond = asyncio.Condition()

    def datagram_received(self, data: bytes, addr) -> None:
        self.packets.append(data)
        self._tasks.add(asyncio.ensure_future(self._notify()))

    async def _notify(self) -> None:
        async with self._cond:
            self._cond.notify_all()
        self._tasks = {t for t in self._tasks if not t.done()}

    async def wait(self, n: int, timeout: float = 10.0) -> list[bytes]:
        async with self._cond:
            await asyncio.wait_for(self._cond.wait_for(lambda: len(self.packets) >= n), timeout)
        return self.packets


@pytest.fixture
async def udp_sink():
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    transport, sink = await loop.create_datagram_endpoint(UdpSink, sock=sock)
    sink.address = sock.getsockname()
    yield sink
    transport.close()


def _decode_all(packets: list[bytes]) -> np.ndarray:
    return np.concatenate([calc.decode(p) for p in packets])


async def test_udp_calc_packets_are_the_codec_bytes(udp_sink):
    frames = generate(120, 240.0, seed=1)
    async with ReplayServer(frames, udp=udp_sink.address, fps=1000) as srv:
        summary = await srv.wait_done(10)
    packets = await udp_sink.wait(120)
    assert len(packets) == 120
    masks = calc_masks(frames)
    expected = [calc.encode(frames[i], field_mask=int(masks[i])) for i in range(120)]
    assert packets == expected
    got = _decode_all(packets)
    np.testing.assert_array_equal(got["frame"], frames["frame"])
    np.testing.assert_array_equal(got["lost"], frames["lost"])
    for name in ("sensor_quat", "bone_quat", "joint_posi"):
        np.testing.assert_array_equal(got[name], frames[name])
    assert summary["frames"] == summary["frames_sent"] == summary["packets_sent"] == 120
    assert summary["rate_hz"] == 1000 and summary["rate_origin"] == "option"
    assert summary["ended"] == "end of capture"
    assert summary["jitter"]["count"] == 120


async def test_rate_from_recv_times_else_default_with_a_note(udp_sink):
    frames = generate(30, 60.0)
    frames["recv_mono_ns"] = 10**9 + np.arange(30) * (10**9 // 500)  # recorded at 500 Hz
    async with ReplayServer(frames, udp=udp_sink.address) as srv:
        s = await srv.wait_done(10)
    assert s["rate_hz"] == 500.0 and s["rate_origin"] == "recv times" and not s["notes"]
    async with ReplayServer(generate(3), udp=udp_sink.address, max_speed=True) as srv:
        s = await srv.wait_done(10)
    assert s["rate_hz"] == 60.0 and s["rate_origin"] == "default"
    assert "does not say its rate" in s["notes"][0]


async def test_absent_fields_are_left_out_not_sent_as_nan(udp_sink):
    frames = generate(4, 60.0)
    frames["joint_velo"] = np.nan
    frames["lost"][1, 3] = 255
    async with ReplayServer(frames, udp=udp_sink.address, max_speed=True) as srv:
        await srv.wait_done(10)
    got = _decode_all(await udp_sink.wait(4))
    assert np.isnan(got["joint_velo"]).all()
    np.testing.assert_array_equal(got["bone_quat"], frames["bone_quat"])
    assert (got["lost"][1] == 255).all() and (got["lost"][0] == frames["lost"][0]).all()


async def test_several_captures_go_out_as_one_avatar_each(udp_sink):
    a, b = generate(50, 60.0, seed=1), generate(30, 60.0, seed=2)
    async with ReplayServer([a, b], udp=udp_sink.address, fps=2000) as srv:
        s = await srv.wait_done(10)
    got = _decode_all(await udp_sink.wait(80))
    assert s["performers"] == 2 and s["frames"] == 80 and s["ticks"] == 50
    for avatar, src in ((0, a), (1, b)):
        mine = got[got["avatar"] == avatar]
        np.testing.assert_array_equal(mine["frame"], src["frame"])
        np.testing.assert_array_equal(mine["bone_quat"], src["bone_quat"])
    # both performers of a tick go out together: avatar 1's frame k right after avatar 0's
    assert list(got["avatar"][:6]) == [0, 1, 0, 1, 0, 1]


async def test_start_frames_and_loop_continue(udp_sink):
    frames = generate(10, 60.0)
    async with ReplayServer(frames, udp=udp_sink.address, max_speed=True, loop=True, start=7,
                            frames=8) as srv:
        s = await srv.wait_done(10)
    got = _decode_all(await udp_sink.wait(8))
    # plays 7, 8, 9, then loops from the start frame with numbers that keep increasing
    assert list(got["frame"]) == [7, 8, 9, 10, 11, 12, 13, 14]
    np.testing.assert_array_equal(got["bone_quat"][3], frames["bone_quat"][7])
    assert s["loops"] == 2 and s["frames"] == 8


async def test_loop_restart_sends_the_capture_numbers_again(udp_sink):
    frames = generate(4, 60.0)
    async with ReplayServer(frames, udp=udp_sink.address, max_speed=True, loop=True,
                            loop_frames="restart", frames=10) as srv:
        await srv.wait_done(10)
    got = _decode_all(await udp_sink.wait(10))
    assert list(got["frame"]) == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]


async def test_duration_bounds_the_schedule(udp_sink):
    frames = generate(100, 60.0)
    async with ReplayServer(frames, udp=udp_sink.address, fps=200, duration=0.1) as srv:
        s = await srv.wait_done(10)
    assert s["frames"] == 20 and s["ended"] == "duration"
    assert len(await udp_sink.wait(20)) == 20


async def test_injected_faults_match_what_a_receiver_sees(udp_sink):
    frames = generate(400, 60.0)
    cfg = FaultConfig(drop=0.05, duplicate=0.05, reorder=0.05, truncate=0.05, corrupt=0.05,
                      restart_every=150, seed=11)
    async with ReplayServer(frames, udp=udp_sink.address, fps=2000, faults=cfg) as srv:
        s = await srv.wait_done(10)
    f = s["faults"]
    packets = await udp_sink.wait(s["packets_sent"])
    assert len(packets) == s["packets_sent"] == 400 - f["dropped"] + f["duplicated"]
    good, bad = [], 0
    for p in packets:
        try:
            good.append(calc.decode(p)[0])
        except Exception:
            bad += 1
    assert bad == f["truncated"] + f["corrupted"]
    nums = [int(g["frame"]) for g in good]
    keys = [(int(g["frame"]), g["bone_quat"].tobytes()) for g in good]
    assert len(keys) - len(set(keys)) == f["duplicated"]
    assert len(set(keys)) == s["frames_sent"]
    restarts = sum(1 for x, y in itertools.pairwise(nums) if y < x - 100)
    assert restarts == f["restarts"] == 2
    assert all(v > 0 for v in f.values()), f


async def test_tcp_clients_each_get_the_stream_and_a_stalled_one_harms_nobody():
    n = 1500  # 7.9 MB: more than the stalled client's kernel buffers and its 256 KiB here
    frames = generate(n, 60.0)
    async with ReplayServer(frames, tcp_listen=("127.0.0.1", 0), fps=3000,
                            wait_for_clients=2, tcp_client_buffer=256 << 10) as srv:
        host, port = srv.tcp_address
        assert port != 0
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect((host, port))  # never reads
        reader, writer = await asyncio.open_connection(host, port)
        data = await asyncio.wait_for(reader.readexactly(n * 5256), 20)
        s = await srv.wait_done(10)
        writer.close()
        stalled.close()
    got = np.concatenate([calc.decode(data[i : i + 5256]) for i in range(0, len(data), 5256)])
    np.testing.assert_array_equal(got["frame"], frames["frame"])
    clients = s["tcp"]["clients"]
    assert s["tcp"]["clients_total"] == 2
    assert sorted(c["dropped"] > 0 for c in clients) == [False, True]
    slow = next(c for c in clients if c["dropped"])
    assert slow["packets"] + slow["dropped"] == n


async def test_tcp_client_that_joins_late_starts_at_a_packet_boundary():
    frames = generate(20, 60.0)
    async with ReplayServer(frames, tcp_listen=("127.0.0.1", 0), fps=100, loop=True) as srv:
        reader, writer = await asyncio.open_connection(*srv.tcp_address)
        data = await asyncio.wait_for(reader.readexactly(30 * 5256), 10)
        writer.close()
    got = np.concatenate([calc.decode(data[i : i + 5256]) for i in range(0, len(data), 5256)])
    assert (np.diff(got["frame"]) == 1).all()


async def test_port_in_use_and_unknown_host_fail_before_sending():
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    with pytest.raises(ReplayError, match=r"cannot listen on TCP 127\.0\.0\.1:"):
        async with ReplayServer(generate(2), tcp_listen=blocker.getsockname()):
            pass
    blocker.close()
    with pytest.raises(ReplayError, match=r"cannot resolve host 'no-such-host\.invalid'"):
        async with ReplayServer(generate(2), udp=("no-such-host.invalid", 7012)):
            pass


async def test_bad_captures_fail_before_sending(tmp_path, udp_sink):
    with pytest.raises(CaptureError, match="unknown kind of capture"):
        async with ReplayServer(tmp_path / "x.txt", udp=udp_sink.address):
            pass
    with pytest.raises(CaptureError, match="no such file"):
        async with ReplayServer(tmp_path / "x.csv", udp=udp_sink.address):
            pass
    with pytest.raises(CaptureError, match="no frames"):
        async with ReplayServer(np.zeros(0, FRAME_DTYPE), udp=udp_sink.address):
            pass
    with pytest.raises(ValueError, match="unknown format"):
        ReplayServer(generate(2), format="nope")
    assert udp_sink.packets == []


async def test_csv_streams_with_bounded_read_ahead(tmp_path, udp_sink):
    from mocapstream.capture.csv import write_csv
    from mocapstream.replay.planahead import PLAN_AHEAD_TICKS
    from mocapstream.replay.sources import BATCH_FRAMES

    n = 3000
    path = tmp_path / "long.csv"
    write_csv(path, generate(n, 60.0))
    async with ReplayServer(path, udp=udp_sink.address, fps=50) as srv:
        await udp_sink.wait(1)  # the first frame is out while most of the file is unread
        reader = srv.sources[0].reader
        # what was read is bounded by the ticks planned ahead of the schedule (and the
        # batch the core is in), not by the file's size
        bound = PLAN_AHEAD_TICKS + 4 * BATCH_FRAMES + len(udp_sink.packets)
        assert reader.rows_read <= bound < n
    assert srv.summary()["ended"] == "stopped"


async def test_a_tcp_client_that_leaves_does_not_disturb_the_other():
    frames = generate(400, 60.0)
    async with ReplayServer(frames, tcp_listen=("127.0.0.1", 0), fps=400,
                            wait_for_clients=2) as srv:
        leaver = socket.create_connection(srv.tcp_address)
        reader, writer = await asyncio.open_connection(*srv.tcp_address)
        first = await asyncio.wait_for(reader.readexactly(10 * 5256), 10)
        leaver.close()  # goes away mid-stream
        rest = await asyncio.wait_for(reader.readexactly(390 * 5256), 20)
        s = await srv.wait_done(10)
        writer.close()
    data = first + rest
    got = np.concatenate([calc.decode(data[i : i + 5256]) for i in range(0, len(data), 5256)])
    np.testing.assert_array_equal(got["frame"], frames["frame"])
    closed = [c for c in s["tcp"]["clients"] if c["closed"]]
    assert len(closed) == 1  # seen by the send or by the input drain, whichever came first
    assert closed[0]["closed"] in ("the client closed the connection",
                                   "send failed: Connection reset by peer",
                                   "send failed: Broken pipe",
                                   "receive failed: Connection reset by peer")


async def test_ipv6_udp_target_and_tcp_listen():
    if not socket.has_ipv6:
        pytest.skip("no IPv6 on this machine")
    rx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    try:
        rx.bind(("::1", 0))
    except OSError as exc:
        rx.close()
        pytest.skip(f"no IPv6 loopback: {exc}")
    rx.settimeout(10)
    frames = generate(3, 60.0)
    async with ReplayServer(frames, udp=("::1", rx.getsockname()[1]), max_speed=True) as srv:
        await srv.wait_done(10)
    got = [calc.decode(await asyncio.to_thread(rx.recv, 65536))[0] for _ in range(3)]
    rx.close()
    assert [int(g["frame"]) for g in got] == [0, 1, 2]
    async with ReplayServer(frames, tcp_listen=("::1", 0), max_speed=True,
                            wait_for_clients=1) as srv:
        assert srv.tcp_address[0] == "::1"
        reader, writer = await asyncio.open_connection(*srv.tcp_address)
        data = await asyncio.wait_for(reader.readexactly(3 * 5256), 10)
        writer.close()
    assert calc.decode(data)["frame"].tolist() == [0, 1, 2]


async def test_counts_are_of_what_went_out_not_what_was_queued(udp_sink):
    frames = generate(10, 60.0)
    cfg = FaultConfig(restart_every=10)
    async with ReplayServer(frames, udp=udp_sink.address, fps=200, duration=0.1, loop=True,
                            faults=cfg) as srv:
        s = await srv.wait_done(10)
    # 20 frames went out (two passes of 10, the producer was far ahead of that)
    assert s["frames"] == 20 and s["loops"] == 1 and s["faults"]["restarts"] == 1
    got = _decode_all(await udp_sink.wait(20))
    assert list(got["frame"]) == list(range(10)) * 2


async def test_tcp_server_reads_and_drops_client_input_and_notices_a_close():
    frames = generate(10, 60.0)
    async with ReplayServer(frames, tcp_listen=("127.0.0.1", 0), fps=100, loop=True) as srv:
        reader, writer = await asyncio.open_connection(*srv.tcp_address)
        await asyncio.wait_for(reader.readexactly(5256), 10)
        command = (b"\xdf\xd4\x4a\x00" + (20).to_bytes(4, "little")
                   + b'{"Command":"Zero"} ' + b"\xdf\xe4")
        for _ in range(500):  # far more than a socket buffer if nobody read it
            writer.write(command * 20)
        await asyncio.wait_for(writer.drain(), 10)
        writer.close()
        await writer.wait_closed()

        async def closed() -> None:
            while srv.clients:
                await asyncio.sleep(0.01)

        await asyncio.wait_for(closed(), 10)
        c = srv.summary()["tcp"]["clients"][0]
    assert c["bytes_received"] == 500 * 20 * len(command)
    # the server now parses what it reads (remote commands): a frame it sends after the
    # client's close may be answered by a reset before the server reads the end of stream
    assert c["closed"] in ("the client closed the connection",
                           "receive failed: Connection reset by peer",
                           "send failed: Connection reset by peer")  # the reset, met sending
    # its length (20) is one more than its JSON (19): each frame is refused for its trailer,
    # the last one waits for a byte that never comes
    assert c["commands"]["errors"] == {"command-bad-trailer": 500 * 20 - 1}


@pytest.mark.parametrize("child", [True, False])
async def test_csv_read_in_a_child_process_or_a_thread_gives_the_same_packets(
        tmp_path, udp_sink, monkeypatch, child):
    from mocapstream.capture.csv import write_csv
    from mocapstream.replay import sources

    frames = generate(70, 60.0, seed=9)
    path = tmp_path / "take.csv.gz"
    write_csv(path, frames)
    monkeypatch.setattr(sources, "CHILD_READER", child)
    async with ReplayServer(path, udp=udp_sink.address, fps=1000, loop=True, frames=140) as srv:
        s = await srv.wait_done(20)
        assert (srv.sources[0].closer is not None) == child
    got = _decode_all(await udp_sink.wait(140))
    assert s["frames"] == 140 and s["loops"] == 1
    np.testing.assert_array_equal(got["bone_quat"][:70], frames["bone_quat"])
    np.testing.assert_array_equal(got["bone_quat"][70:], frames["bone_quat"])
    np.testing.assert_array_equal(got["frame"], np.arange(140))


async def test_a_client_stalled_for_too_long_is_disconnected():
    frames = generate(50, 60.0)
    async with ReplayServer(frames, tcp_listen=("127.0.0.1", 0), fps=1000, loop=True,
                            wait_for_clients=1, tcp_client_buffer=16 << 10,
                            tcp_stall_s=0.2) as srv:
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(srv.tcp_address)  # never reads

        async def gone() -> None:  # accepted (asynchronously), then disconnected
            while not [c for c in srv.summary()["tcp"]["clients"] if c["closed"]]:
                await asyncio.sleep(0.01)

        await asyncio.wait_for(gone(), 20)
        c = srv.summary()["tcp"]["clients"][0]
        stalled.close()
    assert c["closed"] == "stalled: its buffer stayed full for 0.2 s" and c["dropped"] > 0


def test_plan_ahead_gives_every_item_in_order_then_the_planners_error():
    import threading

    from mocapstream.replay.planahead import PlanAhead

    def plan(n: int, fail: bool):
        yield from range(n)
        if fail:
            raise ValueError("bad line 41")

    stop = threading.Event()
    assert list(PlanAhead(plan(100, False), stop, next_due_ns=lambda: None, step=16)) == \
        list(range(100))
    got = []
    with pytest.raises(ValueError, match="bad line 41"):
        for item in PlanAhead(plan(37, True), stop, next_due_ns=lambda: None, step=16):
            got.append(item)
    assert got == list(range(37))  # what was planned before the error, then the error
    ahead = PlanAhead(plan(10**6, False), stop, next_due_ns=lambda: None, depth=64, step=16)
    assert next(ahead) == 0
    stop.set()  # a stop ends the thread however far the plan goes
    ahead.thread.join(10)
    assert not ahead.thread.is_alive()
