"""Bounded memory against any sender: the cap on avatar streams, and rings freed on close."""

from __future__ import annotations

import asyncio
import gc
import subprocess
import sys
import weakref

import numpy as np
import pytest

from mocapstream.codecs import calc
from mocapstream.live import DEFAULT_MAX_AVATARS, Receiver
from mocapstream.live import stream as stream_module

from .receiver_helpers import Sender, make_frames

LOCAL = ("127.0.0.1", 0)


async def until(predicate, timeout: float = 10.0) -> None:
    """Wait (yielding to the loop) until ``predicate()`` holds; TimeoutError after ``timeout``."""

    async def _wait() -> None:
        while not predicate():
            await asyncio.sleep(0.001)

    await asyncio.wait_for(_wait(), timeout)


@pytest.fixture
def rings_made(monkeypatch) -> list[int]:
    """Every ring a stream allocates is recorded (its avatar's slot count): the test counts
    allocations, not RSS."""
    made: list[int] = []
    real = stream_module.FrameRing

    class CountingRing(real):
        __slots__ = ()

        def __init__(self, capacity, dtype, *, scratch=1):
            made.append(capacity)
            super().__init__(capacity, dtype, scratch=scratch)

    monkeypatch.setattr(stream_module, "FrameRing", CountingRing)
    return made


def _flood(n_avatars: int, *, first: int, field_mask: int | None = None) -> list[bytes]:
    frames = make_frames(n_avatars)
    frames["avatar"] = np.arange(first, first + n_avatars)
    return [calc.encode(f, field_mask=field_mask) for f in frames]


async def _send_all(rx: Receiver, datagrams: list[bytes], *, step: int = 64) -> None:
    """Send in steps the socket buffer surely holds, waiting for each step to be read: the
    counts below must be exact, so no datagram may be lost on loopback."""
    sent = rx.stats()["receiver"]["udp"]["datagrams"]
    with Sender(rx.bound_address) as tx:
        for i in range(0, len(datagrams), step):
            part = datagrams[i : i + step]
            tx.send(*part)
            sent += len(part)
            await until(lambda s=sent: rx.stats()["receiver"]["udp"]["datagrams"] >= s)
    assert rx.stats()["receiver"]["udp"]["datagrams"] == sent


@pytest.mark.parametrize("shape", ["full PNS (staged batch)", "other mask (generic decode)"])
async def test_a_flood_of_avatar_indices_is_capped_counted_and_allocates_nothing(
    rings_made: list[int], shape: str
) -> None:
    mask = None if shape.startswith("full") else 0x0081
    cap = 5
    flood = _flood(3000, first=1, field_mask=mask)  # avatars 1..3000, one frame each
    async with Receiver(udp=LOCAL, max_avatars=cap) as rx:
        assert len(rings_made) == 1  # avatar 0, preallocated: it counts toward the cap
        await _send_all(rx, flood)
        # a second round: the admitted avatars' frames are kept, the others' counted again
        again = _flood(10, first=1, field_mask=mask)
        again.append(calc.encode(make_frames(1, start=9)[0], field_mask=mask))  # avatar 0
        await _send_all(rx, again)
        stats = rx.stats()
    admitted = {0, 1, 2, 3, 4}
    assert set(stats["streams"]) == admitted
    assert len(rings_made) == cap
    over = (3000 - 4) + (10 - 4)
    assert stats["receiver"]["malformed"] == {"avatar-limit": over}
    assert stats["receiver"]["max_avatars"] == cap
    assert stats["receiver"]["frames"] == 4 * 2 + 1  # avatars 1..4 twice, avatar 0 once
    assert stats["receiver"]["internal_errors"] == 0
    assert [stats["streams"][a]["frames"] for a in (0, 1, 2, 3, 4)] == [1, 2, 2, 2, 2]


async def test_the_avatar_limit_is_logged_once(caplog) -> None:
    async with Receiver(udp=LOCAL, max_avatars=1, preallocate=()) as rx:
        await _send_all(rx, _flood(50, first=7))
        stats = rx.stats()
    assert stats["receiver"]["malformed"] == {"avatar-limit": 49}
    warned = [r for r in caplog.records if "avatar-limit" in r.getMessage()]
    assert len(warned) == 1
    assert "max_avatars=1" in warned[0].getMessage()


def test_the_default_cap_is_documented_everywhere() -> None:
    assert Receiver(udp=LOCAL).max_avatars == DEFAULT_MAX_AVATARS == 16
    for command in ("listen", "record", "publish"):
        out = subprocess.run(
            [sys.executable, "-m", "mocapstream", command, "--help"],
            capture_output=True, text=True, check=True,
        ).stdout
        assert "--max-avatars" in out and f"(default {DEFAULT_MAX_AVATARS})" in out, command
    with pytest.raises(ValueError, match="max_avatars"):
        Receiver(udp=LOCAL, max_avatars=0)
    # the commands pass --max-avatars through to the receiver they build
    from mocapstream.cli import build_parser
    from mocapstream.cli.record import receiver_kwargs

    for argv in (["record", "--out", "x.mcap"], ["publish"]):
        args = build_parser().parse_args([*argv, "--max-avatars", "3"])
        assert receiver_kwargs(args)["max_avatars"] == 3
    with pytest.raises(SystemExit):
        build_parser().parse_args(["listen", "--max-avatars", "0"])
    assert "max_avatars" not in receiver_kwargs(build_parser().parse_args(["publish"]))


@pytest.mark.parametrize("reader", [None, "ring", "block", "callback", "tcp"])
async def test_rings_of_a_closed_receiver_are_freed_without_the_garbage_collector(
    reader: str | None,
) -> None:
    frames = make_frames(3)
    payload = b"".join(calc.encode(f) for f in frames)

    async def handle(reader_: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(payload)
        await writer.drain()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    gc.collect()
    gc.disable()
    try:
        if reader == "tcp":
            rx = Receiver(tcp=server.sockets[0].getsockname()[:2])
        else:
            rx = Receiver(udp=LOCAL)
        await rx.start()
        sub = rx.subscribe(reader) if reader in ("ring", "block") else None
        if reader == "callback":
            rx.on_frame(lambda f, rx=rx: rx.frames)  # a callback that refers to the receiver
        if reader != "tcp":
            with Sender(rx.bound_address) as tx:
                tx.send(*(calc.encode(f) for f in frames))
        await rx.wait_for_frames(3, timeout=5)
        stream = weakref.ref(rx._streams[0])
        mapping = weakref.ref(rx._streams[0].ring._map)
        await rx.close()
        if sub is not None:
            assert len(sub.read_nowait(10)) == 3  # what a reader holds is still readable
        del rx, sub
        assert stream() is None
        assert mapping() is None  # the ring's anonymous mapping is unmapped
    finally:
        gc.enable()
        server.close()
        await server.wait_closed()


def test_more_preallocated_avatars_than_the_cap_are_refused() -> None:
    from mocapstream import Receiver

    with pytest.raises(ValueError, match="max_avatars"):
        Receiver(udp=("127.0.0.1", 0), preallocate=range(20), max_avatars=16)
    assert Receiver(udp=("127.0.0.1", 0), preallocate=range(16), max_avatars=16).max_avatars == 16
