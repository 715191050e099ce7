"""The one receive path: ``Receiver.feed`` / ``end_batch`` (what every transport calls),
``Stream.append`` (the only writer of a stream) and the UDP transport's own socket loop."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest

from mocapstream.codecs import calc
from mocapstream.live import Receiver
from mocapstream.live.stream import Stream
from mocapstream.live.subscription import Cursor
from mocapstream.live.udp import UdpTransport
from mocapstream.record import FRAME_DTYPE

from .receiver_helpers import assert_frames_equal, make_frames, with_frame_numbers

LOCAL = ("127.0.0.1", 0)
NUMBERS = [5, 6, 7, 9, 9, 8, 10, 11, 40, 41, 42, 3, 4, 5, 6, 7]  # gap, duplicate, late, restart


def _feed(rx: Receiver, datagrams: list[bytes], per_batch: int, stamp0: int = 1000) -> None:
    """Feed datagrams as a transport would, ``per_batch`` per wake-up; stamps 1000, 1001, ..."""
    for i in range(0, len(datagrams), per_batch):
        for j, d in enumerate(datagrams[i : i + per_batch]):
            rx.feed(d, len(d), stamp0 + i + j, 10 * (stamp0 + i + j))
        rx.end_batch()


@pytest.mark.parametrize("per_batch", [1, 3, 64, 100])
async def test_every_batch_size_gives_the_codecs_frames_and_the_same_counts(per_batch) -> None:
    sent = with_frame_numbers(make_frames(len(NUMBERS)), NUMBERS)
    datagrams = [calc.encode(f) for f in sent]
    rx = Receiver(udp=LOCAL, preallocate=())
    _feed(rx, datagrams, per_batch)
    got = rx.latest(len(sent), avatar=0)
    assert_frames_equal(got, calc.decode(b"".join(datagrams)))
    assert got["recv_mono_ns"].tolist() == list(range(1000, 1000 + len(sent)))
    assert got["recv_wall_ns"].tolist() == [10 * t for t in range(1000, 1000 + len(sent))]
    s = rx.stats()["streams"][0]
    counts = {k: s[k] for k in ("gaps", "duplicates", "reordered", "restarts", "last_frame")}
    assert counts == {"gaps": 28, "duplicates": 1, "reordered": 1, "restarts": 1,
                      "last_frame": 7}
    assert rx.frames == len(sent)
    await rx.close()


async def test_odd_packets_keep_arrival_order_among_staged_ones() -> None:
    """A frame the batched decode does not take (here a partial field mask) decodes at once
    through the codec, after the full frames staged before it, so each stream stays in order;
    an all-avatar reader gets every frame in receive-stamp order."""
    a0, a1 = make_frames(6), make_frames(6, avatar=1, seed=3)
    datagrams, expect0 = [], []
    for i in range(6):
        partial = i == 2
        datagrams.append(calc.encode(a0[i], field_mask=0x81) if partial else calc.encode(a0[i]))
        datagrams.append(calc.encode(a1[i]))
    expect0 = calc.decode(b"".join(datagrams[0::2]))
    rx = Receiver(udp=LOCAL, preallocate=())
    rx.stream(0), rx.stream(1)
    sub = rx.subscribe("ring")
    _feed(rx, datagrams, per_batch=len(datagrams))
    assert_frames_equal(rx.latest(6, avatar=0), expect0)
    assert_frames_equal(rx.latest(6, avatar=1), a1)
    both = sub.read_nowait(100)
    assert both["recv_mono_ns"].tolist() == list(range(1000, 1012))
    assert both["avatar"].tolist() == [0, 1] * 6
    assert rx.stats()["receiver"]["malformed"] == {}
    await rx.close()


async def test_feed_never_raises_and_counts_by_kind() -> None:
    good = make_frames(3)
    rx = Receiver(udp=LOCAL, preallocate=())
    junk = [b"", b"\x00" * 7, calc.encode(good[0])[:-1], b"\xcf\xdc" + b"\x00" * 5254]
    _feed(rx, [calc.encode(good[0]), *junk, calc.encode(good[1])], per_batch=8)
    assert rx.frames == 2
    kinds = rx.stats()["receiver"]["malformed"]
    assert sum(kinds.values()) == len(junk)
    assert rx.internal_errors == 0
    await rx.close()


def test_stream_append_spills_for_block_readers_and_numbers_by_arrival() -> None:
    stream = Stream(0, FRAME_DTYPE, 4, scratch=2)
    cursor = Cursor(stream, "block", 16, start=0)
    stream.cursors.append(cursor)
    stream.block.append(cursor)
    recs = np.zeros(7, FRAME_DTYPE)
    recs["frame"] = -1  # a wire without frame indices
    recs["recv_mono_ns"] = np.arange(7)
    assert stream.append(recs) is True  # more than scratch: written in parts; flush due
    assert (stream.ring.start, stream.ring.end) == (3, 7)
    assert stream.by_arrival and not stream.numbers.numbered
    assert stream.ring.get(3, 7)["frame"].tolist() == [3, 4, 5, 6]
    assert cursor.spill is not None
    assert cursor.spill.get(0, 3)["recv_mono_ns"].tolist() == [0, 1, 2]  # evicted, kept


async def test_udp_transport_owns_the_loop_and_hands_stamped_datagrams_over() -> None:
    class Intake:
        def __init__(self) -> None:
            self.receive_rows = [memoryview(bytearray(65536)) for _ in range(2)]
            self.got: list[tuple[int, bytes, int, int]] = []
            self.batches = 0
            self.done = asyncio.Event()

        def feed(self, data, nbytes, recv_mono_ns, recv_wall_ns) -> int:
            row = self.receive_rows.index(data)
            self.got.append((row, bytes(data[:nbytes]), recv_mono_ns, recv_wall_ns))
            return 1 - row  # alternate rows, as a staging intake would

        def end_batch(self) -> None:
            self.batches += 1
            if len(self.got) >= 3:
                self.done.set()

    intake = Intake()
    transport = UdpTransport("127.0.0.1", 0, intake)
    transport.open(asyncio.get_running_loop())
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for payload in (b"one", b"two", b"three"):
                tx.sendto(payload, transport.bound_address)
        await asyncio.wait_for(intake.done.wait(), 5)
    finally:
        transport.close()
    assert [g[1] for g in intake.got] == [b"one", b"two", b"three"]
    assert [g[0] for g in intake.got] == [0, 1, 0]
    monos = [g[2] for g in intake.got]
    assert monos == sorted(monos) and all(g[3] > 10**18 for g in intake.got)
    stats = transport.stats()
    assert (stats["datagrams"], stats["bytes"]) == (3, 11)
    assert stats["batches"] == intake.batches >= 1


@pytest.mark.parametrize("capacity", [4096, 20])  # 20: batches of 10, reserved slots may wrap
async def test_large_one_performer_batches_decode_in_place_and_refuse_bad_frames(capacity):
    sent = make_frames(100)
    sent["sensor_acce"][37, 3, 0] = np.inf
    datagrams = [calc.encode(f, allow_nonfinite=True) for f in sent]
    rx = Receiver(udp=LOCAL, capacity=capacity, preallocate=(0,))
    rx.stream(0)
    sub = rx.subscribe("block", avatar=0, spill=200)
    _feed(rx, datagrams, per_batch=64)
    got = sub.read_nowait(200)
    keep = [i for i in range(100) if i != 37]
    assert_frames_equal(got, sent[keep])
    assert got["recv_mono_ns"].tolist() == [1000 + i for i in keep]
    stats = rx.stats()
    assert stats["receiver"]["malformed"] == {"non-finite": 1}
    assert stats["streams"][0]["gaps"] == 1
    await rx.close()
