"""Bad input over real sockets: every fault is counted by kind, logged once, and survived."""

from __future__ import annotations

import asyncio
import logging
import struct
from collections import Counter

import numpy as np
import pytest

from mocapstream.codecs import calc
from mocapstream.errors import DecodeError
from mocapstream.live import Receiver

from .receiver_helpers import Sender, assert_frames_equal, make_frames, packets

LOCAL = ("127.0.0.1", 0)


def kind_of(data: bytes) -> str:
    try:
        calc.decode(data)
    except DecodeError as exc:
        return exc.kind
    raise AssertionError("expected a malformed packet")


def faulty_packets() -> dict[str, bytes]:
    frames = make_frames(2)
    good = calc.encode(frames[0])
    nan = frames[1].copy()
    nan["bone_quat"][5, 2] = np.nan
    wrong_count = bytearray(good)
    struct.pack_into("<I", wrong_count, 6, 5191)
    huge_count = bytearray(good)
    struct.pack_into("<I", huge_count, 6, 60 * 88)
    bad_end = bytearray(good)
    bad_end[62:64] = b"\x00\x00"
    return {
        "truncated header": good[:30],
        "truncated payload": good[:2000],
        "oversized (trailing bytes)": good + bytes(300),
        "oversized (too many segments)": bytes(huge_count) + bytes(88),
        "wrong start token": b"\x00\x00" + good[2:],
        "wrong end token": bytes(bad_end),
        "wrong count": bytes(wrong_count),
        "garbage": np.random.default_rng(7).integers(0, 256, 4000, dtype=np.uint8).tobytes(),
        "empty": b"",
        "nan": calc.encode(nan, allow_nonfinite=True),
    }


async def test_every_udp_fault_is_counted_by_kind_logged_once_and_survived(caplog) -> None:
    faults = faulty_packets()
    expected = Counter(kind_of(p) for p in faults.values())
    assert {"too-short", "bad-data-count", "bad-start-token", "bad-end-token", "non-finite",
            "too-many-segments"} <= set(expected)
    good = make_frames(3, start=100)
    with caplog.at_level(logging.WARNING, logger="mocapstream.live"):
        async with Receiver(udp=LOCAL) as rx:
            with Sender(rx.bound_address) as tx:
                for _ in range(3):  # three rounds: logged once per kind, counted every time
                    tx.send(*faults.values())
                tx.send(*packets(good))
            await rx.wait_for_frames(3, timeout=5)
            stats = rx.stats()
            got = rx.latest(3)
    assert_frames_equal(got, good)
    assert stats["receiver"]["malformed"] == {k: 3 * n for k, n in expected.items()}
    assert stats["receiver"]["internal_errors"] == 0
    warned = [r.getMessage() for r in caplog.records if "malformed packet" in r.getMessage()]
    assert sorted(w.split("(")[1].split(")")[0] for w in warned) == sorted(expected)
    assert stats["streams"][0]["frames"] == 3


async def test_bad_packets_with_new_avatar_words_create_no_streams() -> None:
    """Whatever avatar word a malformed packet carries, no ring is made for it: only frames
    that decode create a stream (a garbage flood must not allocate rings for phantoms)."""
    bad = []
    for k, (_name, packet) in enumerate(sorted(faulty_packets().items())):
        if len(packet) >= 14:
            for avatar in range(1000 + 10 * k, 1005 + 10 * k):
                b = bytearray(packet)
                struct.pack_into("<I", b, 10, avatar)
                bad.append(bytes(b))
    lost_word = bytearray(calc.encode(make_frames(1)[0]))
    struct.pack_into("<I", lost_word, 10, 4242)
    struct.pack_into("<I", lost_word, 64, 7)  # segment 0's Lost word: neither 0/1 nor 0.0/1.0
    bad.append(bytes(lost_word))
    good = make_frames(2, start=5)
    async with Receiver(udp=LOCAL) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*bad)
            tx.send(*packets(good))
        await rx.wait_for_frames(2, timeout=5)
        stats = rx.stats()
        assert rx.avatars == [0]
    assert set(stats["streams"]) == {0}
    assert sum(stats["receiver"]["malformed"].values()) == len(bad)
    assert stats["receiver"]["internal_errors"] == 0


async def test_nan_frames_are_kept_when_allowed() -> None:
    frame = make_frames(1)
    frame["joint_posi"][0, 3] = np.nan
    async with Receiver(udp=LOCAL, allow_nonfinite=True) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(calc.encode(frame[0], allow_nonfinite=True))
        await rx.wait_for_frames(1, timeout=5)
        assert_frames_equal(rx.latest(1), frame)
        assert rx.stats()["receiver"]["malformed"] == {}


async def test_two_frames_in_one_datagram_take_the_generic_path() -> None:
    sent = make_frames(2)
    other = make_frames(1, avatar=3, start=7)
    async with Receiver(udp=LOCAL) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(b"".join(packets(sent)) + packets(other)[0])
        await rx.wait_for_frames(3, timeout=5)
        assert_frames_equal(rx.latest(2, avatar=0), sent)
        assert_frames_equal(rx.latest(1, avatar=3), other)
        assert rx.stats()["receiver"]["udp"]["datagrams"] == 1


async def _serve_once(payload: bytes, *, then_close: bool = True):
    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            writer.write(payload)
            await writer.drain()
            if not then_close:
                await reader.read()
        finally:
            writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    return server, server.sockets[0].getsockname()[1]


async def test_tcp_stream_cut_mid_frame_is_counted_and_whole_frames_kept() -> None:
    sent = make_frames(3)
    data = b"".join(packets(sent))
    server, port = await _serve_once(data[: 2 * 5256 + 1000])  # two frames and a piece
    states: list[tuple[str, str]] = []
    lost = asyncio.Event()

    def on_state(state: str, reason: str) -> None:
        states.append((state, reason))
        if state == "lost":
            lost.set()

    async with server:
        async with Receiver(tcp=("127.0.0.1", port), on_state=on_state) as rx:
            await rx.wait_for_frames(2, timeout=5)
            await asyncio.wait_for(lost.wait(), 5)
            stats = rx.stats()
            got = rx.latest(10)
    assert_frames_equal(got, sent[:2])
    assert stats["receiver"]["malformed"] == {"cut-mid-frame": 1}
    assert stats["receiver"]["tcp"]["cut_mid_frame"] == 1
    assert ("lost", "server closed the connection") in states


async def test_tcp_whole_last_frame_is_taken_when_the_connection_ends() -> None:
    """A frame whose last bytes could begin a frame is held until the bytes after it tell; when
    the connection ends instead it is whole, delivered, not counted as cut."""
    sent = make_frames(2)
    p = packets(sent)
    last = bytearray(p[1])
    last[-4:] = b"\x00\xcf\xdc\x00"  # the unread word of the last segment
    server, port = await _serve_once(p[0] + bytes(last))
    lost = asyncio.Event()

    def on_state(state: str, reason: str) -> None:
        if state == "lost":
            lost.set()

    async with server:
        async with Receiver(tcp=("127.0.0.1", port), on_state=on_state) as rx:
            await asyncio.wait_for(lost.wait(), 5)
            await rx.wait_for_frames(2, timeout=5)
            stats = rx.stats()
            got = rx.latest(10)
    assert_frames_equal(got, sent)
    assert stats["receiver"]["malformed"] == {}
    assert stats["receiver"]["tcp"]["cut_mid_frame"] == 0


async def test_tcp_garbage_between_frames_resyncs() -> None:
    sent = make_frames(4)
    p = packets(sent)
    junk = np.random.default_rng(3).integers(0, 256, 777, dtype=np.uint8).tobytes()
    junk = junk.replace(b"\xcf\xdc", b"\x00\x00")
    data = p[0] + junk + p[1] + p[3]
    server, port = await _serve_once(data, then_close=False)
    async with server:
        async with Receiver(tcp=("127.0.0.1", port)) as rx:
            await rx.wait_for_frames(3, timeout=5)
            got = rx.latest(10)
            tcp = rx.stats()["receiver"]["tcp"]
            malformed = rx.stats()["receiver"]["malformed"]
    assert_frames_equal(got, sent[[0, 1, 3]])
    assert tcp["skipped_bytes"] == len(junk)
    assert "cut-mid-frame" not in malformed


async def test_server_that_accepts_and_sends_nothing_times_out_and_reconnects() -> None:
    accepted = 0

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal accepted
        accepted += 1
        try:
            await reader.read()  # say nothing until the client gives up
        finally:
            writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    lost: list[str] = []
    twice = asyncio.Event()

    def on_state(state: str, reason: str) -> None:
        if state == "lost":
            lost.append(reason)
            if len(lost) >= 2:
                twice.set()

    async with server:
        async with Receiver(
            tcp=("127.0.0.1", port), idle_timeout=0.1, backoff_initial=0.01, on_state=on_state
        ) as rx:
            await asyncio.wait_for(twice.wait(), 10)
            tcp = rx.stats()["receiver"]["tcp"]
    assert lost[0] == "idle: server accepted but sent nothing for 0.1 s"
    assert tcp["idle_timeouts"] >= 2 and tcp["connects"] >= 2
    assert accepted >= 2


@pytest.mark.parametrize("policy", ["ring", "latest", "block"])
async def test_callback_and_subscriber_survive_malformed_bursts(policy: str) -> None:
    sent = make_frames(10)
    bad = faulty_packets()["garbage"]
    async with Receiver(udp=LOCAL) as rx:
        sub = rx.subscribe(policy)
        with Sender(rx.bound_address) as tx:
            for p in packets(sent):
                tx.send(bad, p)
        await rx.wait_for_frames(10, timeout=5)
        got = sub.read_nowait(100)
        assert rx.stats()["receiver"]["malformed_total"] == 10
    if policy == "latest":
        assert got["frame"].tolist() == [9]
    else:
        assert_frames_equal(got, sent)


async def test_bad_frames_among_several_performers_in_one_batch() -> None:
    a0, a1 = make_frames(6), make_frames(6, avatar=1, seed=4)
    a1["sensor_gyro"][2, 7, 1] = np.inf
    datagrams = []
    for i in range(6):
        datagrams.append(calc.encode(a0[i]))
        datagrams.append(calc.encode(a1[i], allow_nonfinite=True))
    async with Receiver(udp=LOCAL, preallocate=()) as rx:
        with Sender(rx.bound_address) as tx:
            tx.send(*datagrams)
        await rx.wait_for_frames(11, timeout=5)
        assert_frames_equal(rx.latest(6, avatar=0), a0)
        assert_frames_equal(rx.latest(6, avatar=1), a1[[0, 1, 3, 4, 5]])
        stats = rx.stats()
    assert stats["receiver"]["malformed"] == {"non-finite": 1}
    assert stats["streams"][1]["gaps"] == 1


async def test_a_preallocated_stream_shows_only_once_it_has_frames() -> None:
    async with Receiver(udp=LOCAL) as rx:  # avatar 0 preallocated by default
        with Sender(rx.bound_address) as tx:
            tx.send(*packets(make_frames(2, avatar=5)))
        await rx.wait_for_frames(2, timeout=5)
        assert rx.avatars == [5]
        assert set(rx.stats()["streams"]) == {5}
