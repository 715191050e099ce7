"""Receive frame records published by ``mocapstream publish`` / ``Publisher`` in another process.

``async for frame in subscribe(url)`` yields single ``FRAME_DTYPE`` records (as the in-process
receiver does); ``await sub.read(n)`` returns a batch array. ``subscribe_blocking(url)`` is the
same for code without an event loop. Every subscription counts loss (``stats()``): ZeroMQ drops
silently when a high-water mark fills.

The async form awaits ``poll()`` and then drains the socket with NOBLOCK receives on a plain
shadow socket: 87k-124k msg/s here, against 34k-50k for awaiting every ``recv()``.

Memory is bounded in bytes, not only in messages: libzmq queues at most ``hwm`` messages
(ZMQ_RCVHWM, default ``DEFAULT_RCVHWM`` = 256) of at most ``max_message_bytes`` a part
(ZMQ_MAXMSGSIZE, default ``DEFAULT_MAX_MESSAGE_BYTES`` = 2 MiB), so a subscriber that stops
reading holds at most 256 x 2 MiB = 512 MiB in libzmq's queue (two-part messages, the shape a
publisher sends), plus the kernel's TCP receive buffer, plus at most ``max(n, DRAIN_FRAMES)``
+ 255 decoded frames of its own. The backlog beyond that waits in the publisher's queue (its
SNDHWM), where ZeroMQ drops and the subscriber counts (``dropped``, ``gaps``).

A message larger than an envelope can be (``MAX_MESSAGE_BYTES``) but within
``max_message_bytes`` is received, counted as malformed ``oversized`` and skipped. On a larger
one libzmq closes the connection without reading it and would never reconnect (the
subscription went silent): a monitor socket sees every lost connection, and the subscriber
connects again at once (``reconnects`` in stats; frames lost meanwhile show as ``dropped``).

CURVE (``curve_secret=`` this client's secret key file, ``curve_server_key=`` the publisher's
public key file; ``security.py``): a publisher that refuses the handshake (an unlisted key, no
key, the wrong server key) sends nothing; the subscription counts each refused attempt
(``refused`` in stats) and logs the first, saying why. libzmq itself tries again about every
100-150 ms, for ever, when the server key is wrong; a subscriber without keys is refused once
or a few times and then left. After a ZAP refusal (an unlisted key, an address) libzmq never
tries again: the subscription connects again itself while it is read, ``REFUSED_RETRY_S``
after the refusal, doubling up to ``REFUSED_RETRY_MAX_S`` (``refused_retries``; not counted
as ``reconnects``), so a key listed later lets it in; the backoff starts over once a
handshake succeeds.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from collections import deque
from collections.abc import Iterable

import numpy as np
import zmq
import zmq.asyncio
from zmq.utils.monitor import parse_monitor_message

from ..record import FRAME_DTYPE
from .envelope import (
    MAX_MESSAGE_BYTES,
    TOPIC_PREFIX,
    EnvelopeVersionError,
    MalformedEnvelope,
    topic,
    unpack,
)
from .gaps import GapCounter
from .publisher import DEFAULT_URL
from .security import apply_client

log = logging.getLogger(__name__)

#: Messages taken off the socket per drain before yielding to the caller.
DRAIN_BATCH = 512
#: A drain stops once this many frames (or as many as a read asked for) are decoded and waiting.
DRAIN_FRAMES = 4096
#: ZMQ_RCVHWM of a subscriber (messages): with DEFAULT_MAX_MESSAGE_BYTES, libzmq's queue holds at
#: most 512 MiB. It costs no slack: a full queue stops libzmq reading the connection, and the
#: backlog waits in the kernel's buffers and the publisher's 20,000-message queue.
DEFAULT_RCVHWM = 256
#: ZMQ_MAXMSGSIZE of a subscriber (bytes a message part): above the largest valid envelope
#: (MAX_MESSAGE_BYTES, 1.24 MiB), so a message somewhat too large is received and counted.
DEFAULT_MAX_MESSAGE_BYTES = 2 << 20
#: Monitor events of a handshake the publisher refused (or that failed on our side).
_REFUSED = (
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_AUTH
)
_MONITORED = zmq.EVENT_DISCONNECTED | zmq.EVENT_HANDSHAKE_SUCCEEDED | _REFUSED
#: A lost connection this soon after a refused handshake is that handshake's end: not
#: reconnected by hand (libzmq retries a failed handshake itself, but not a ZAP refusal).
REFUSED_QUIET_S = 1.0
#: A ZAP refusal (key or address not allowed) is final for libzmq: the subscriber connects
#: again itself this long after one, doubling up to ``REFUSED_RETRY_MAX_S``, while it is read,
#: so a key listed later lets it in without a restart (each try is one refusal at the publisher).
REFUSED_RETRY_S = 1.0
REFUSED_RETRY_MAX_S = 30.0


class _Core:
    """Socket options, subscriptions, decoding and counting shared by both forms."""

    def __init__(
        self,
        sock: zmq.Socket,
        monitor: zmq.Socket,
        url: str,
        avatars: Iterable[int] | None,
        hwm: int,
        max_message_bytes: int,
        curve: tuple[object, object] = (None, None),
    ):
        if hwm < 1:
            raise ValueError(f"hwm must be at least 1 message, got {hwm}")
        if max_message_bytes < MAX_MESSAGE_BYTES:
            raise ValueError(
                f"max_message_bytes must be at least {MAX_MESSAGE_BYTES} (the largest valid "
                f"message), got {max_message_bytes}"
            )
        self.url = url
        self.avatars = None if avatars is None else frozenset(int(a) for a in avatars)
        self.counter = GapCounter()
        self.sock = sock
        self.monitor = monitor  # DISCONNECTED events of ``sock`` (set up before connecting)
        self.hwm = int(hwm)
        self.max_message_bytes = int(max_message_bytes)
        self.reconnects = 0
        self.refused = 0
        self.refused_retries = 0
        self._refused_at = -1.0
        self._retry_at: float | None = None  # when to connect again after a ZAP refusal
        self._retry_s = REFUSED_RETRY_S
        self.curve = apply_client(sock, *curve)  # type: ignore[arg-type]
        sock.setsockopt(zmq.RCVHWM, self.hwm)
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
        sock.setsockopt(zmq.LINGER, 0)
        if "[" in url:
            sock.setsockopt(zmq.IPV6, 1)
        sock.connect(url)
        if self.avatars is None:
            sock.setsockopt(zmq.SUBSCRIBE, TOPIC_PREFIX)
        else:
            for a in sorted(self.avatars):
                sock.setsockopt(zmq.SUBSCRIBE, topic(a))
        self._pending: deque[np.ndarray] = deque()
        self._buffered = 0
        self._logged: set[str] = set()
        self.error: BaseException | None = None
        self.started = time.monotonic()

    def handle(self, parts: list[bytes]) -> None:
        try:
            if len(parts) != 2:
                raise MalformedEnvelope("bad-parts", f"message has {len(parts)} parts, not 2")
            env = unpack(parts[1])
            if parts[0] != topic(env.avatar):
                raise MalformedEnvelope("topic-mismatch", "topic does not match the avatar")
        except MalformedEnvelope as exc:
            self.counter.count_malformed(exc.kind)
            if exc.kind not in self._logged:
                self._logged.add(exc.kind)
                log.warning("malformed ZeroMQ message from %s (%s): %s", self.url, exc.kind, exc)
            return
        except EnvelopeVersionError as exc:
            # stop here; frames that arrived before it are still delivered, then this is raised
            self.error = exc
            return
        if self.avatars is not None and env.avatar not in self.avatars:
            return
        self.counter.feed(env.avatar, env.frames, name=env.name, pub=env.pub, seq=env.seq)
        self._pending.append(env.frames)
        self._buffered += len(env.frames)

    def drain(self, limit: int = DRAIN_BATCH, frames: int = DRAIN_FRAMES) -> int:
        """Take up to ``limit`` waiting messages without blocking, stopping once ``frames``
        frames wait decoded (so what a drain holds stays bounded); returns how many."""
        recv = self.sock.recv_multipart
        n = 0
        while n < limit and self.error is None and self._buffered < frames:
            try:
                parts = recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            n += 1
            self.handle(parts)
        return n

    def check_connection(self) -> None:
        """Connect again if libzmq lost the connection: after a message part over
        MAXMSGSIZE it closes it for good, and the subscription would wait forever."""
        lost = 0
        while True:
            try:
                event = self.monitor.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            kind = parse_monitor_message(event)["event"]
            if kind == zmq.EVENT_DISCONNECTED:
                lost += 1
            elif kind == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self._retry_at, self._retry_s = None, REFUSED_RETRY_S  # in: backoff over
            elif kind & _REFUSED:
                self._count_refusal(kind)
                if kind == zmq.EVENT_HANDSHAKE_FAILED_AUTH and self._retry_at is None:
                    self._retry_at = time.monotonic() + self._retry_s
                    self._retry_s = min(self._retry_s * 2, REFUSED_RETRY_MAX_S)
        if not lost:
            return
        if time.monotonic() - self._refused_at < REFUSED_QUIET_S:
            return  # the end of a refused handshake: libzmq retries (or not) by itself
        self.reconnects += 1
        if self.reconnects == 1:
            log.warning(
                "ZeroMQ connection to %s lost (a restarted publisher, or a message over "
                "max_message_bytes=%d); connecting again; further reconnects are counted in stats",
                self.url,
                self.max_message_bytes,
            )
        self._connect_again()

    def _connect_again(self) -> None:
        with contextlib.suppress(zmq.ZMQError):  # the endpoint may be gone already
            self.sock.disconnect(self.url)
        self.sock.connect(self.url)

    def retry_in(self) -> float | None:
        """Seconds until connecting again after a ZAP refusal (None: none pending)."""
        if self._retry_at is None:
            return None
        return max(0.0, self._retry_at - time.monotonic())

    def retry_if_due(self) -> None:
        if self._retry_at is None or time.monotonic() < self._retry_at:
            return
        self._retry_at = None
        self.refused_retries += 1
        self._connect_again()

    def _count_refusal(self, kind: int) -> None:
        self.refused += 1
        self._refused_at = time.monotonic()
        if self.refused > 1:
            return
        if kind == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
            who = ("its CURVE key is not in the publisher's allow directory, or its address is "
                   "not allowed" if self.curve else "its address is not allowed")
            why = (f"{who}; it connects again {REFUSED_RETRY_S:g} s later, then less often, up "
                   f"to every {REFUSED_RETRY_MAX_S:g} s, so it gets in once allowed")
        elif self.curve:
            why = ("the publisher's key is not the server key given, or the publisher has no "
                   "CURVE; libzmq tries again by itself")
        else:
            why = ("the publisher needs CURVE keys: give this subscriber curve_secret and "
                   "curve_server_key (--curve-secret, --curve-server-key)")
        log.warning("ZeroMQ publisher at %s refused this subscriber's handshake: %s; nothing "
                    "arrives until it accepts; further refusals are counted in stats",
                    self.url, why)

    def close(self) -> None:
        """Stop the monitor; the sockets are closed by their owner, through the very objects
        it made: the async form hands this core shadows, and closing a handle through a shadow
        leaves the owner's object open on freed memory, which pyzmq closes again when it is
        collected, by then often another socket's (libzmq reuses the address at once)."""
        with contextlib.suppress(zmq.ZMQError):
            self.sock.disable_monitor()

    def take(self, n: int) -> np.ndarray:
        """Up to ``n`` buffered frames as one array (empty when none)."""
        if not self._pending:
            return np.empty(0, dtype=FRAME_DTYPE)
        first = self._pending[0]
        if len(first) >= n or len(self._pending) == 1:
            if len(first) > n:
                self._pending[0] = first[n:]
                out = first[:n]
            else:
                self._pending.popleft()
                out = first
            self._buffered -= len(out)
            return out
        parts, have = [], 0
        while self._pending and have < n:
            a = self._pending.popleft()
            if have + len(a) > n:
                self._pending.appendleft(a[n - have :])
                a = a[: n - have]
            parts.append(a)
            have += len(a)
        self._buffered -= have
        return np.concatenate(parts)

    def next_frame(self) -> np.void | None:
        while self._pending:
            a = self._pending[0]
            if len(a) == 0:
                self._pending.popleft()
                continue
            rec = a[0]
            if len(a) == 1:
                self._pending.popleft()
            else:
                self._pending[0] = a[1:]
            self._buffered -= 1
            return rec
        return None

    def stats(self) -> dict:
        out = self.counter.as_dict()
        out["url"] = self.url
        out["buffered"] = self._buffered
        out["reconnects"] = self.reconnects
        out["refused"] = self.refused
        out["refused_retries"] = self.refused_retries
        out["rcvhwm"] = self.hwm
        out["max_message_bytes"] = self.max_message_bytes
        out["elapsed_s"] = round(time.monotonic() - self.started, 3)
        return out


def _poll_wait(deadline: float | None, retry_in: float | None) -> int | bool | None:
    """Milliseconds to poll (None: until something comes), or False when the deadline passed;
    a pending retry after a refusal cuts the wait short."""
    left = None
    if deadline is not None:
        left = deadline - time.monotonic()
        if left <= 0:
            return False
    if retry_in is not None:
        left = retry_in if left is None else min(left, retry_in)
    return None if left is None else int(left * 1000) + 1


class Subscription:
    """Async subscription: ``async for frame in sub``, ``await sub.read(n)``, ``sub.stats()``.

    Raises ``EnvelopeVersionError`` (and stops) on a message in an unknown envelope version.
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        avatars: Iterable[int] | None = None,
        *,
        hwm: int = DEFAULT_RCVHWM,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        context: zmq.asyncio.Context | None = None,
        curve_secret: str | os.PathLike[str] | None = None,
        curve_server_key: str | os.PathLike[str] | None = None,
    ) -> None:
        self._asock = (context or zmq.asyncio.Context.instance()).socket(zmq.SUB)
        self._amon = self._asock.get_monitor_socket(_MONITORED)
        self._poller = zmq.asyncio.Poller()
        self._poller.register(self._asock, zmq.POLLIN)
        self._poller.register(self._amon, zmq.POLLIN)
        try:
            self._core = _Core(
                zmq.Socket.shadow(self._asock.underlying),
                zmq.Socket.shadow(self._amon.underlying),
                url,
                avatars,
                hwm,
                max_message_bytes,
                (curve_secret, curve_server_key),
            )
        except BaseException:
            self._amon.close(0)
            self._asock.close(0)
            raise
        self._closed = False
        self._waiting: asyncio.Future | None = None  # the poll a read awaits; close() ends it

    async def _fill(self, timeout: float | None) -> bool:
        core = self._core
        if core._buffered:
            return True
        deadline = None if timeout is None else time.monotonic() + timeout
        while not core._buffered:
            if core.error is not None:
                raise core.error
            if self._closed:
                raise StopAsyncIteration
            if core.drain():
                continue
            wait = _poll_wait(deadline, core.retry_in())
            if wait is False:
                return False
            await self._poll(wait)
            core.check_connection()
            core.retry_if_due()
        return True

    async def _poll(self, wait: int | None) -> None:
        """Wait for the sockets, or for ``close()``: it completes this wait itself, before
        closing the sockets (whose poll zmq.asyncio would cancel), so a close from elsewhere
        ends a read as closed, and a CancelledError that reaches the caller is always a real
        cancellation of its task."""
        self._waiting = waiting = self._poller.poll(wait)
        try:
            await waiting
        finally:
            self._waiting = None
        if self._closed:  # closed while this task waited: its sockets are gone
            raise StopAsyncIteration

    async def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        """Wait for at least one frame and return 1..n (as the in-process ``Subscription``).

        ``TimeoutError`` when ``timeout`` s pass with nothing; an empty array once closed.
        """
        if self._closed:
            return np.empty(0, dtype=FRAME_DTYPE)
        try:
            filled = await self._fill(timeout)
        except StopAsyncIteration:
            return np.empty(0, dtype=FRAME_DTYPE)
        except zmq.ZMQError:
            if self._closed:  # closed under a socket call
                return np.empty(0, dtype=FRAME_DTYPE)
            raise
        if not filled:
            raise TimeoutError(f"no frame from {self._core.url} within {timeout} s")
        if self._core._buffered < n:
            self._core.drain(frames=n)
        return self._core.take(n)

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> np.void:
        rec = self._core.next_frame()
        if rec is not None:
            return rec
        try:
            await self._fill(None)
        except zmq.ZMQError:
            if self._closed:  # closed under a socket call
                raise StopAsyncIteration from None
            raise
        rec = self._core.next_frame()
        if rec is None:
            raise StopAsyncIteration
        return rec

    def stats(self) -> dict:
        return self._core.stats()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            waiting = self._waiting
            if waiting is not None and not waiting.done():
                waiting.set_result([])  # a waiting read ends as closed, not cancelled
            self._core.close()
            self._amon.close(0)
            self._asock.close(0)

    async def __aenter__(self) -> Subscription:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


class BlockingSubscription:
    """The same without an event loop: ``for frame in sub``, ``sub.read(n, timeout)``."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        avatars: Iterable[int] | None = None,
        *,
        hwm: int = DEFAULT_RCVHWM,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        context: zmq.Context | None = None,
        curve_secret: str | os.PathLike[str] | None = None,
        curve_server_key: str | os.PathLike[str] | None = None,
    ) -> None:
        sock = (context or zmq.Context.instance()).socket(zmq.SUB)
        monitor = sock.get_monitor_socket(_MONITORED)
        try:
            self._core = _Core(sock, monitor, url, avatars, hwm, max_message_bytes,
                               (curve_secret, curve_server_key))
        except BaseException:
            monitor.close(0)
            sock.close(0)
            raise
        self._poller = zmq.Poller()
        self._poller.register(sock, zmq.POLLIN)
        self._poller.register(monitor, zmq.POLLIN)
        self._closed = False

    def _fill(self, timeout: float | None) -> bool:
        core = self._core
        deadline = None if timeout is None else time.monotonic() + timeout
        while not core._buffered:
            if core.error is not None:
                raise core.error
            if core.drain():
                continue
            wait = _poll_wait(deadline, core.retry_in())
            if wait is False:
                return False
            self._poller.poll(wait)
            core.check_connection()
            core.retry_if_due()
        return True

    def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        """1..n frames, waiting up to ``timeout`` s for the first (else ``TimeoutError``)."""
        if self._closed:
            return np.empty(0, dtype=FRAME_DTYPE)
        if not self._fill(timeout):
            raise TimeoutError(f"no frame from {self._core.url} within {timeout} s")
        if self._core._buffered < n:
            self._core.drain(frames=n)
        return self._core.take(n)

    def __iter__(self) -> BlockingSubscription:
        return self

    def __next__(self) -> np.void:
        rec = self._core.next_frame()
        if rec is None:
            if self._closed:
                raise StopIteration
            self._fill(None)
            rec = self._core.next_frame()
        return rec

    def stats(self) -> dict:
        return self._core.stats()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._core.close()
            self._core.monitor.close(0)
            self._core.sock.close(0)

    def __enter__(self) -> BlockingSubscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def subscribe(
    url: str = DEFAULT_URL, avatars: Iterable[int] | None = None, **kwargs: object
) -> Subscription:
    """``async for frame in subscribe(url)``; ``avatars`` picks avatar indices (None: all)."""
    return Subscription(url, avatars, **kwargs)  # type: ignore[arg-type]


def subscribe_blocking(
    url: str = DEFAULT_URL, avatars: Iterable[int] | None = None, **kwargs: object
) -> BlockingSubscription:
    """``for frame in subscribe_blocking(url)``, for code without an event loop."""
    return BlockingSubscription(url, avatars, **kwargs)  # type: ignore[arg-type]


__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "DEFAULT_RCVHWM",
    "BlockingSubscription",
    "Subscription",
    "subscribe",
    "subscribe_blocking",
]
