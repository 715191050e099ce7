"""Publisher and subscribers over real ZeroMQ on tcp://127.0.0.1 with OS-chosen ports."""

from __future__ import annotations

import json
import subprocess
import sys

import msgpack
import numpy as np
import pytest
import zmq

from mocapstream.record import FRAME_DTYPE, empty_frames
from mocapstream.zmq import (
    EnvelopeVersionError,
    Publisher,
    pack,
    subscribe,
    subscribe_blocking,
    topic,
)

ANY = "tcp://127.0.0.1:*"


def frames(numbers, avatar: int = 0) -> np.ndarray:
    numbers = np.asarray(list(numbers))
    f = empty_frames(len(numbers))
    f["frame"] = numbers
    f["avatar"] = avatar
    f["recv_wall_ns"] = 1_000 + numbers
    f["joint_posi"] = numbers[:, None, None] * 0.5
    return f


async def read_all(sub, n: int, timeout: float = 5.0) -> np.ndarray:
    parts, have = [], 0
    while have < n:
        b = await sub.read(n - have, timeout=timeout)
        parts.append(b)
        have += len(b)
    return np.concatenate(parts)


@pytest.fixture
def pub():
    p = Publisher(ANY)
    yield p
    p.close(0)


async def test_async_subscriber_gets_every_frame_with_values(pub: Publisher) -> None:
    sub = subscribe(pub.endpoint)
    assert pub.wait_for_subscriber(5)
    sent = frames(range(1000), avatar=2)
    pub.publish(sent, name="Alice")
    got = await read_all(sub, 1000)
    assert got.dtype == FRAME_DTYPE
    np.testing.assert_array_equal(got["frame"], np.arange(1000))
    np.testing.assert_array_equal(got["joint_posi"], sent["joint_posi"])
    s = sub.stats()
    assert s["received"] == 1000 and s["gaps"] == 0 and s["dropped"] == 0
    assert s["avatars"]["2"]["name"] == "Alice"
    # the single-record iterator yields the same record type as the in-process API
    pub.publish(frames([1000, 1001], avatar=2))
    seen = []
    async for rec in sub:
        assert isinstance(rec, np.void) and rec.dtype == FRAME_DTYPE
        seen.append(int(rec["frame"]))
        if len(seen) == 2:
            break
    assert seen == [1000, 1001]
    sub.close()


def test_blocking_subscriber(pub: Publisher) -> None:
    with subscribe_blocking(pub.endpoint) as sub:
        assert pub.wait_for_subscriber(5)
        pub.publish(frames(range(10)))
        got = []
        for rec in sub:
            got.append(int(rec["frame"]))
            if len(got) == 10:
                break
        assert got == list(range(10))
        with pytest.raises(TimeoutError):  # nothing more
            sub.read(10, timeout=0.05)
        assert sub.stats()["received"] == 10


async def test_avatar_selection_does_not_match_longer_indices(pub: Publisher) -> None:
    sub = subscribe(pub.endpoint, avatars=[1])
    assert pub.wait_for_subscriber(5)
    for a in (10, 11, 1, 100):
        pub.publish(frames(range(5), avatar=a))
    pub.publish(frames(range(5, 8), avatar=1))
    got = await read_all(sub, 8)
    assert set(got["avatar"].tolist()) == {1}
    assert got["frame"].tolist() == list(range(8))
    with pytest.raises(TimeoutError):
        await sub.read(10, timeout=0.1)
    sub.close()
    assert len(await sub.read(10)) == 0  # closed: empty, as the in-process subscription


async def test_gap_accounting_is_exact(pub: Publisher) -> None:
    sub = subscribe(pub.endpoint)
    assert pub.wait_for_subscriber(5)
    numbers = [n for n in range(100) if n not in (5, 6, 7, 50)]
    pub.publish(frames(numbers[:30]))
    pub.publish(frames(numbers[30:]))
    pub.publish(frames([0, 1, 2, 3, 4, 6, 7, 8, 9]))  # sender restarted: not a gap of -99
    pub.publish(frames([9]))  # a duplicate
    pub.publish(frames([5]))  # a late (reordered) frame: no longer missing
    await read_all(sub, len(numbers) + 11)
    s = sub.stats()
    assert s["gaps"] == 4
    assert s["restarts"] == 1
    assert s["duplicates"] == 1
    assert s["reordered"] == 1
    assert s["dropped"] == 0  # ZeroMQ lost nothing: these gaps came from the sender
    sub.close()


def raw_pub() -> tuple[zmq.Socket, str]:
    sock = zmq.Context.instance().socket(zmq.XPUB)
    sock.bind(ANY)
    return sock, sock.getsockopt_string(zmq.LAST_ENDPOINT)


def wait_sub(sock: zmq.Socket) -> None:
    assert sock.poll(5000)
    sock.recv()


async def test_dropped_counts_publisher_sequence_holes() -> None:
    sock, url = raw_pub()
    sub = subscribe(url)
    wait_sub(sock)
    t = topic(0)
    sock.send_multipart([t, pack(frames(range(0, 10)), pub=1, seq=0)])
    # the message with seq 10..19 never arrives (as if ZeroMQ dropped it at the HWM)
    sock.send_multipart([t, pack(frames(range(20, 30)), pub=1, seq=20)])
    await read_all(sub, 20)
    s = sub.stats()
    assert s["dropped"] == 10 and s["gaps"] == 10
    sub.close()
    sock.close(0)


async def test_malformed_messages_are_counted_and_skipped() -> None:
    sock, url = raw_pub()
    sub = subscribe(url)
    wait_sub(sock)
    sock.send_multipart([topic(0), b"\xc1 not msgpack"])
    sock.send_multipart([topic(0), pack(frames([1], avatar=4))])  # topic says avatar 0
    sock.send_multipart([b"avatar.0.", b"x", b"three parts"])
    sock.send_multipart([topic(0), pack(frames([1, 2]))])
    got = await read_all(sub, 2)
    assert got["frame"].tolist() == [1, 2]
    s = sub.stats()
    assert s["malformed"] == 3
    assert s["malformed_by_kind"] == {"not-msgpack": 1, "topic-mismatch": 1, "bad-parts": 1}
    sub.close()
    sock.close(0)


async def test_unknown_envelope_version_stops_with_both_versions() -> None:
    sock, url = raw_pub()
    sub = subscribe(url)
    wait_sub(sock)
    obj = msgpack.unpackb(pack(frames([1])))
    obj["v"] = 7
    sock.send_multipart([topic(0), msgpack.packb(obj, use_bin_type=True)])
    with pytest.raises(EnvelopeVersionError, match=r"version 7 .* version 1"):
        async for _ in sub:
            pass
    with pytest.raises(EnvelopeVersionError):  # it stays stopped
        await sub.read(1, timeout=0.1)
    sub.close()
    sock.close(0)


def test_publisher_binds_loopback_only_unless_asked() -> None:
    with pytest.raises(ValueError, match="loopback"):
        Publisher("tcp://*:0")
    with pytest.raises(ValueError, match="loopback"):
        Publisher("tcp://0.0.0.0:0")
    p = Publisher("tcp://*:*", allow_remote=True)
    assert p.endpoint.startswith("tcp://")
    p.close(0)
    p = Publisher("tcp://[::1]:*")
    p.close(0)


def test_publisher_splits_batches_and_mixed_avatars(pub: Publisher) -> None:
    sub = subscribe_blocking(pub.endpoint)
    assert pub.wait_for_subscriber(5)
    f = np.concatenate([frames(range(300), avatar=0), frames(range(300), avatar=1)])
    f = f[np.argsort(np.tile(np.arange(300), 2), kind="stable")]  # interleaved avatars
    sent = pub.publish(f, name={0: "A", 1: "B"})
    assert sent == 4  # two avatars x (256 + 44)
    got = []
    while sum(map(len, got)) < 600:
        got.append(sub.read(1000, timeout=5))
    g = np.concatenate(got)
    for a in (0, 1):
        assert g[g["avatar"] == a]["frame"].tolist() == list(range(300))
    s = sub.stats()
    assert s["gaps"] == 0 and s["avatars"]["1"]["name"] == "B"
    sub.close()


SUBSCRIBER_SCRIPT = """
import json, sys
from mocapstream.zmq import subscribe_blocking
sub = subscribe_blocking(sys.argv[1])
print("ready", flush=True)
n = 0
while n < int(sys.argv[2]):
    b = sub.read(4096, timeout=20)
    n += len(b)
    last = int(b["frame"][-1])
print(json.dumps({"n": n, "last": last, **sub.stats()}), flush=True)
"""


def test_subscriber_in_another_process(pub: Publisher) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER_SCRIPT, pub.endpoint, "2000"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        assert pub.wait_for_subscriber(20)
        for i in range(0, 2000, 100):
            pub.publish(frames(range(i, i + 100)))
        out = json.loads(proc.stdout.readline())
        assert proc.wait(20) == 0
    finally:
        proc.kill()
    assert out["n"] == 2000 and out["last"] == 1999
    assert out["gaps"] == 0 and out["dropped"] == 0 and out["malformed"] == 0


@pytest.mark.parametrize("form", ["async", "blocking"])
async def test_a_closed_subscription_never_closes_a_later_socket(
    pub: Publisher, form: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every socket a subscription made is closed through its own object: one closed through a
    shadow stays open on freed memory, and pyzmq closes that address again when the object is
    collected: by then often another socket's, as libzmq reuses it (a full suite run saw others'
    sockets closed under them)."""
    import gc

    closed_itself: set[int] = set()
    close = zmq.Socket.close

    def noting_close(self: zmq.Socket, linger: int | None = None) -> None:
        closed_itself.add(id(self))
        close(self, linger)

    monkeypatch.setattr(zmq.Socket, "close", noting_close)
    sub = subscribe(pub.endpoint) if form == "async" else subscribe_blocking(pub.endpoint)
    made = [sub._asock, sub._amon] if form == "async" else [sub._core.sock, sub._core.monitor]
    sub.close()
    assert [s for s in made if id(s) not in closed_itself] == []
    # and what that prevents, as far as malloc shows it: new sockets (it reuses by size: both
    # kinds) outlive the subscription's collection; this half catches the bug only when an
    # address is reused (often, not always); the assertion above is the one that always does
    ctx = zmq.Context.instance()
    later = [ctx.socket((zmq.SUB, zmq.PAIR)[i % 2]) for i in range(200)]
    try:
        del sub, made
        gc.collect()
        assert [s for s in later if s.closed] == []
    finally:
        for s in later:
            s.close(0)


async def test_close_from_another_task_ends_a_waiting_read_and_a_cancel_stays_a_cancel(
    pub: Publisher,
) -> None:
    """A read waiting when close() comes returns empty (and touches no closed socket); a read
    whose task is cancelled still raises CancelledError."""
    import asyncio

    sub = subscribe(pub.endpoint)
    try:
        reading = asyncio.create_task(sub.read(1, timeout=30))
        await asyncio.sleep(0)  # it waits in its poll
        sub.close()
        got = await asyncio.wait_for(reading, 10)
        assert len(got) == 0 and got.dtype == FRAME_DTYPE
    finally:
        sub.close()
    sub = subscribe(pub.endpoint)
    try:
        reading = asyncio.create_task(sub.read(1, timeout=30))
        await asyncio.sleep(0)
        reading.cancel()
        with pytest.raises(asyncio.CancelledError):
            await reading
        # the usual shutdown, cancel and close at once: the cancel is not lost (before, the
        # read returned empty without Task.cancelling(), Python 3.10, and a loop went on)
        reading = asyncio.create_task(sub.read(1, timeout=30))
        await asyncio.sleep(0)
        reading.cancel()
        sub.close()
        with pytest.raises(asyncio.CancelledError):
            await reading
        sub = subscribe(pub.endpoint)
        async def iterate() -> list:
            return [f async for f in sub]
        iterating = asyncio.create_task(iterate())
        await asyncio.sleep(0)
        sub.close()
        assert await asyncio.wait_for(iterating, 10) == []
    finally:
        sub.close()
