"""Bounded memory against any publisher: message size, queue bytes, forged sequence numbers.

Real ZeroMQ on tcp://127.0.0.1 with OS-chosen ports; the "publisher" is a raw XPUB socket so a
test sends exactly the messages it means (oversized ones, forged sequence numbers).
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
import zmq
import zmq.asyncio

from mocapstream.cli import build_parser
from mocapstream.framenumbers import RESTART_JUMP
from mocapstream.record import empty_frames
from mocapstream.zmq import pack, subscribe, subscribe_blocking, topic
from mocapstream.zmq.envelope import MAX_MESSAGE_BYTES
from mocapstream.zmq.subscriber import (
    DEFAULT_MAX_MESSAGE_BYTES,
    DEFAULT_RCVHWM,
    DRAIN_FRAMES,
    BlockingSubscription,
    Subscription,
)

ANY = "tcp://127.0.0.1:*"


def frames(numbers, avatar: int = 0) -> np.ndarray:
    numbers = np.asarray(list(numbers))
    f = empty_frames(len(numbers), fill_nan=False)
    f["frame"] = numbers
    f["avatar"] = avatar
    return f


def open_xpub(sndhwm: int = 1000) -> tuple[zmq.Socket, str]:
    sock = zmq.Context.instance().socket(zmq.XPUB)
    sock.setsockopt(zmq.XPUB_VERBOSE, 1)
    sock.setsockopt(zmq.SNDHWM, sndhwm)  # before bind: a listener keeps the options of then
    sock.bind(ANY)
    return sock, sock.getsockopt_string(zmq.LAST_ENDPOINT)


@pytest.fixture
def xpub():
    sock, url = open_xpub()
    yield sock, url
    sock.close(0)


def wait_subscribed(sock: zmq.Socket, timeout_ms: int = 10_000) -> None:
    """Until a subscription (not an unsubscription) reaches the publisher."""
    while True:
        assert sock.poll(timeout_ms), "no subscription arrived"
        if sock.recv()[:1] == b"\x01":
            return


def message(numbers, *, seq: int, pub: int = 1) -> list[bytes]:
    return [topic(0), pack(frames(numbers), pub=pub, seq=seq)]


async def read_n(sub, n: int, timeout: float = 10.0) -> np.ndarray:
    parts, have = [], 0
    while have < n:
        if isinstance(sub, BlockingSubscription):
            b = await asyncio.to_thread(sub.read, n - have, timeout)
        else:
            b = await sub.read(n - have, timeout=timeout)
        parts.append(b)
        have += len(b)
    return np.concatenate(parts)


FORMS = {"async": subscribe, "blocking": subscribe_blocking}


@pytest.mark.parametrize("form", FORMS)
async def test_an_oversized_message_between_valid_ones_is_counted_and_reading_goes_on(
    xpub, form: str
) -> None:
    sock, url = xpub
    sub = FORMS[form](url)
    try:
        wait_subscribed(sock)
        too_big = MAX_MESSAGE_BYTES + 1  # larger than any envelope, within max_message_bytes
        assert too_big < DEFAULT_MAX_MESSAGE_BYTES
        sock.send_multipart(message([1], seq=0))
        sock.send_multipart([topic(0), b"\x00" * too_big])
        sock.send_multipart(message([2, 3], seq=1))
        got = await read_n(sub, 3)
        assert got["frame"].tolist() == [1, 2, 3]
        s = sub.stats()
        assert s["malformed_by_kind"] == {"oversized": 1}
        assert (s["dropped"], s["gaps"], s["reconnects"]) == (0, 0, 0)
    finally:
        sub.close()


@pytest.mark.parametrize("form", FORMS)
async def test_a_message_libzmq_refuses_costs_the_connection_and_the_subscriber_reconnects(
    xpub, form: str
) -> None:
    """Over max_message_bytes libzmq closes the connection without reading the message and
    never reconnects by itself: the subscription used to wait forever, counting nothing."""
    sock, url = xpub
    sub = FORMS[form](url, max_message_bytes=MAX_MESSAGE_BYTES)
    try:
        wait_subscribed(sock)
        sock.send_multipart(message([1], seq=0))
        assert (await read_n(sub, 1))["frame"].tolist() == [1]
        sock.send_multipart([topic(0), b"\x00" * (MAX_MESSAGE_BYTES + 1)])
        reading = asyncio.ensure_future(read_n(sub, 2))  # the subscriber waits, notices, reconnects
        await asyncio.to_thread(wait_subscribed, sock)
        sock.send_multipart(message([2, 3], seq=1))
        got = await reading
        assert got["frame"].tolist() == [2, 3]
        s = sub.stats()
        assert s["reconnects"] == 1
        assert (s["dropped"], s["gaps"], s["received"]) == (0, 0, 3)
    finally:
        sub.close()


def test_the_queue_bound_in_bytes_is_the_documented_one() -> None:
    """libzmq queues at most RCVHWM messages of at most MAXMSGSIZE bytes a part: 256 x 2 MiB,
    as docs/FANOUT.md says (the old default was 20,000 messages: 24 GiB of valid messages)."""
    assert DEFAULT_RCVHWM * DEFAULT_MAX_MESSAGE_BYTES == 512 << 20
    assert DEFAULT_MAX_MESSAGE_BYTES > MAX_MESSAGE_BYTES
    docs = (Path(__file__).parents[1] / "docs" / "FANOUT.md").read_text()
    assert "256 x 2 MiB = 512 MiB" in docs
    cli = build_parser().parse_args(["subscribe"])  # the command's defaults are the library's
    assert (cli.hwm, cli.max_message_bytes) == (DEFAULT_RCVHWM, DEFAULT_MAX_MESSAGE_BYTES)
    for cls in (Subscription, BlockingSubscription):
        sub = cls("tcp://127.0.0.1:9")
        try:
            sock = sub._core.sock
            assert sock.getsockopt(zmq.RCVHWM) == DEFAULT_RCVHWM
            assert sock.getsockopt(zmq.MAXMSGSIZE) == DEFAULT_MAX_MESSAGE_BYTES
            s = sub.stats()
            assert (s["rcvhwm"], s["max_message_bytes"]) == (256, 2 << 20)
        finally:
            sub.close()
        sub = cls("tcp://127.0.0.1:9", hwm=10, max_message_bytes=3 << 20)
        try:
            assert sub._core.sock.getsockopt(zmq.RCVHWM) == 10
            assert sub._core.sock.getsockopt(zmq.MAXMSGSIZE) == 3 << 20
        finally:
            sub.close()
        with pytest.raises(ValueError, match="max_message_bytes"):
            cls("tcp://127.0.0.1:9", max_message_bytes=MAX_MESSAGE_BYTES - 1)


def _kernel_tcp_buffer_max() -> int:
    """The most the kernel may buffer on one loopback connection (both ends' autotuning caps)."""
    try:
        rmem = int(Path("/proc/sys/net/ipv4/tcp_rmem").read_text().split()[2])
        wmem = int(Path("/proc/sys/net/ipv4/tcp_wmem").read_text().split()[2])
    except (OSError, ValueError, IndexError):
        pytest.skip("no Linux TCP buffer limits to bound the kernel's share with")
    return rmem + wmem


def test_a_paused_subscriber_holds_a_bounded_backlog_and_counts_the_rest() -> None:
    """A subscriber that reads nothing while a publisher floods large messages: what it can be
    made to hold is bounded (its RCVHWM, not the old 20,000 messages), and what the publisher
    then drops is counted exactly."""
    sndhwm = 4
    sock, url = open_xpub(sndhwm)
    per_message = 64

    def flood_message(k: int) -> list[bytes]:
        first = k * per_message
        return [topic(0), pack(frames(range(first, first + per_message)), pub=1, seq=first)]

    payload_bytes = len(flood_message(0)[1])
    kernel_messages = _kernel_tcp_buffer_max() // payload_bytes + 1
    # libzmq's queues (each end's HWM, a message in each engine), then the kernel's buffers
    bound = DEFAULT_RCVHWM + 1 + sndhwm + 1 + kernel_messages
    sub = subscribe_blocking(url)
    try:
        wait_subscribed(sock)
        # Without dropping, the publisher sends until nothing more fits anywhere: a send that
        # finds no room within 2 s means the paused subscriber's side is full (a slower
        # machine only stops it earlier, under the bound all the same).
        sock.setsockopt(zmq.XPUB_NODROP, 1)
        sock.setsockopt(zmq.SNDTIMEO, 2000)
        held = 0
        with pytest.raises(zmq.Again):
            while held <= bound + 100:
                sock.send_multipart(flood_message(held))
                held += 1
        assert held <= bound
        # now the publisher drops (as a PUB does at its high-water mark), and the subscriber
        # must count those frames
        sock.setsockopt(zmq.XPUB_NODROP, 0)
        for k in range(held, held + 100):
            sock.send_multipart(flood_message(k))
        sent = held + 100
        # the subscriber reads again: first every message the publisher held back (so its
        # queue is free again), then a last one the publisher may not drop marks the end
        received = []
        while sub.stats()["messages"] < held:
            received.append(sub.read(100_000, timeout=20)["frame"])
        last = sent * per_message
        sock.setsockopt(zmq.XPUB_NODROP, 1)
        sock.setsockopt(zmq.SNDTIMEO, 20_000)
        sock.send_multipart(message([last], seq=last))
        while received[-1][-1] != last:
            received.append(sub.read(100_000, timeout=20)["frame"])
        got = np.concatenate(received)
        s = sub.stats()
    finally:
        sub.close()
        sock.close(0)
    flood_messages = s["messages"] - 1
    assert held <= flood_messages <= held + 100
    assert len(got) == flood_messages * per_message + 1
    assert s["dropped"] == s["gaps"] == (sent - flood_messages) * per_message > 0
    assert np.all(np.diff(got) > 0)


def test_a_forged_sequence_through_a_socket_is_a_restart_not_a_loss(xpub) -> None:
    sock, url = xpub
    sub = subscribe_blocking(url)
    try:
        wait_subscribed(sock)
        sock.send_multipart(message([1, 2], seq=0))
        sock.send_multipart(message([3], seq=1 << 62))  # forged: 4.6e18 "dropped" before
        sock.send_multipart(message([4], seq=(1 << 62) + 1 + 5))  # 5 really missing
        sock.send_multipart(message([5], seq=(1 << 62) + 7 + RESTART_JUMP + 1))  # too far
        got = []
        while len(got) < 5:
            got.extend(sub.read(10, timeout=10)["frame"].tolist())
        s = sub.stats()
    finally:
        sub.close()
    assert got == [1, 2, 3, 4, 5]
    assert s["dropped"] == 5
    assert s["gaps"] == 0


@pytest.mark.parametrize("form", FORMS)
async def test_a_read_decodes_a_bounded_number_of_frames_ahead(form: str) -> None:
    """Frames decoded and not yet handed out are part of the bound: a drain stops at
    DRAIN_FRAMES (or at what the read asked for), not after 512 messages of 256 frames."""
    ctx = zmq.Context.instance()
    if form == "async":  # inproc needs one context: the async subscriber's
        ctx = zmq.Context.shadow(zmq.asyncio.Context.instance().underlying)
    sock = ctx.socket(zmq.XPUB)
    sock.setsockopt(zmq.XPUB_VERBOSE, 1)
    url = f"inproc://drain-budget-{form}"
    sock.bind(url)  # inproc: a message sent is in the subscriber's queue when send returns
    sub = FORMS[form](url)
    try:
        wait_subscribed(sock)
        for k in range(40):
            sock.send_multipart(message(range(k * 256, (k + 1) * 256), seq=k * 256))
        got = await read_n(sub, 10)
        assert got["frame"].tolist() == list(range(10))
        assert sub.stats()["buffered"] <= DRAIN_FRAMES + 255 - 10
        rest = await read_n(sub, 40 * 256 - 10)
        assert rest["frame"].tolist() == list(range(10, 40 * 256))
        assert sub.stats()["dropped"] == 0
    finally:
        sub.close()
        sock.close(0)
