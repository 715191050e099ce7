"""The receiver over real loopback TCP: framing, reconnection with backoff, state changes."""

from __future__ import annotations

import asyncio

import numpy as np

from mocapstream.live import Receiver

from .receiver_helpers import assert_frames_equal, make_frames, packets


class StateLog:
    """Collects on_state calls; lets a test wait for a given state without sleeping."""

    def __init__(self) -> None:
        self.changes: list[tuple[str, str]] = []
        self._event = asyncio.Event()

    def __call__(self, state: str, reason: str) -> None:
        self.changes.append((state, reason))
        self._event.set()

    async def wait_for(self, predicate, timeout: float = 10.0) -> None:
        async def _wait() -> None:
            while not predicate(self.changes):
                self._event.clear()
                await self._event.wait()

        await asyncio.wait_for(_wait(), timeout)

    def states(self) -> list[str]:
        return [s for s, _ in self.changes]


async def serve(data: bytes, *, chunk: int | None = None, port: int = 0, close: bool = True):
    """A server that sends ``data`` (in ``chunk``-byte writes) to each client, then closes."""
    done = asyncio.Event()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        step = chunk or len(data)
        try:
            for i in range(0, len(data), step):
                writer.write(data[i : i + step])
                await writer.drain()
            done.set()
            if not close:
                await reader.read()  # keep it open until the client goes
        finally:
            writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", port)
    return server, server.sockets[0].getsockname()[1], done


async def test_frames_split_across_reads_arrive_whole_and_equal() -> None:
    sent = make_frames(40)
    server, port, _ = await serve(b"".join(packets(sent)), chunk=997, close=False)
    async with server:
        async with Receiver(tcp=("127.0.0.1", port)) as rx:
            assert rx.bound_address is None
            await rx.wait_for_frames(40, timeout=10)
            got = rx.latest(40)
            stats = rx.stats()
    assert_frames_equal(got, sent)
    assert (got["recv_mono_ns"] > 0).all()
    assert stats["receiver"]["tcp"]["state"] == "connected"
    assert stats["receiver"]["malformed"] == {}
    assert stats["streams"][0]["gaps"] == 0


async def test_reconnects_after_server_restart_and_reports_every_state() -> None:
    first, second = make_frames(10), make_frames(10, start=10)
    log = StateLog()
    server, port, done = await serve(b"".join(packets(first)))
    async with Receiver(tcp=("127.0.0.1", port), on_state=log, backoff_initial=0.05) as rx:
        await rx.wait_for_frames(10, timeout=10)
        await done.wait()
        server.close()
        await server.wait_closed()
        await log.wait_for(lambda c: ("lost", "server closed the connection") in c)
        server2, _, _ = await serve(b"".join(packets(second)), port=port, close=False)
        async with server2:
            await rx.wait_for_frames(20, timeout=10)
            got = rx.latest(20)
            tcp = rx.stats()["receiver"]["tcp"]
    assert_frames_equal(got, np.concatenate([first, second]))
    states = log.states()
    assert states[:3] == ["connecting", "connected", "lost"]
    assert states.count("connected") == 2 and states[-1] == "closed"
    assert tcp["connects"] == 2 and tcp["disconnects"] == 1
    assert [c["state"] for c in tcp["state_changes"]][:3] == ["connecting", "connected", "lost"]


async def test_refused_connection_backs_off_exponentially() -> None:
    probe = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = probe.sockets[0].getsockname()[1]
    probe.close()
    await probe.wait_closed()  # nothing listens on ``port`` now
    log = StateLog()
    async with Receiver(
        tcp=("127.0.0.1", port), on_state=log, backoff_initial=0.01, backoff_max=0.04
    ) as rx:
        await log.wait_for(lambda c: sum(s == "lost" for s, _ in c) >= 4)
        tcp = rx.stats()["receiver"]["tcp"]
    lost = [r for s, r in log.changes if s == "lost"]
    assert all(r.startswith("connect failed") for r in lost)
    assert tcp["connect_failures"] >= 4 and tcp["connects"] == 0
    assert tcp["next_backoff_s"] == 0.04  # 0.01, 0.02, 0.04, capped


async def test_backoff_resets_once_a_connection_delivered_data() -> None:
    log = StateLog()
    server, port, _ = await serve(b"".join(packets(make_frames(3))))
    async with server:
        async with Receiver(
            tcp=("127.0.0.1", port), on_state=log, backoff_initial=0.01, backoff_max=1.0
        ) as rx:
            await rx.wait_for_frames(3, timeout=10)
            await log.wait_for(lambda c: c.count(("connected", f"127.0.0.1:{port}")) >= 2)
            # every connection delivered data, so every reconnect waited the initial delay
            assert rx.tcp.backoff <= 0.02


async def test_a_host_name_idna_rejects_is_a_lost_state_not_a_crash() -> None:
    log = StateLog()
    host = "a" * 70 + ".example"  # a 70-character label: the IDNA codec raises UnicodeError
    async with Receiver(tcp=(host, 7001), on_state=log, backoff_initial=0.01,
                        backoff_max=0.02) as rx:
        await log.wait_for(lambda c: sum(s == "lost" for s, _ in c) >= 2)
        tcp = rx.stats()["receiver"]["tcp"]
    lost = [r for s, r in log.changes if s == "lost"]
    assert all(r.startswith("connect failed") and "label" in r for r in lost), lost
    assert tcp["connect_failures"] >= 2 and tcp["connects"] == 0
