"""Receive frame records published by ``mocapstream publish`` / ``Publisher`` in another process.

``async for frame in subscribe(url)`` yields single ``FRAME_DTYPE`` records (as the in-process
receiver does); ``await sub.read(n)`` returns a batch array. ``subscribe_blocking(url)`` is the
same for code without an event loop. Every subscription counts loss (``stats()``): ZeroMQ drops
silently when a high-water mark fills.

The async form awaits ``poll()`` and then drains the socket with NOBLOCK receives on a plain
shadow socket: 87k-124k msg/s here, against 34k-50k for awaiting every ``recv()``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Iterable

import numpy as np
import zmq
import zmq.asyncio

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
from .publisher import DEFAULT_HWM, DEFAULT_URL

log = logging.getLogger(__name__)

#: Messages taken off the socket per drain before yielding to the caller.
DRAIN_BATCH = 512


class _Core:
    """Socket options, subscriptions, decoding and counting shared by both forms."""

    def __init__(self, sock: zmq.Socket, url: str, avatars: Iterable[int] | None, hwm: int):
        self.url = url
        self.avatars = None if avatars is None else frozenset(int(a) for a in avatars)
        self.counter = GapCounter()
        self.sock = sock
        sock.setsockopt(zmq.RCVHWM, hwm)
        sock.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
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

    def drain(self, limit: int = DRAIN_BATCH) -> int:
        """Take up to ``limit`` waiting messages without blocking; returns how many."""
        recv = self.sock.recv_multipart
        n = 0
        while n < limit and self.error is None:
            try:
                parts = recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            n += 1
            self.handle(parts)
        return n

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
        out["elapsed_s"] = round(time.monotonic() - self.started, 3)
        return out


class Subscription:
    """Async subscription: ``async for frame in sub``, ``await sub.read(n)``, ``sub.stats()``.

    Raises ``EnvelopeVersionError`` (and stops) on a message in an unknown envelope version.
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        avatars: Iterable[int] | None = None,
        *,
        hwm: int = DEFAULT_HWM,
        context: zmq.asyncio.Context | None = None,
    ) -> None:
        self._asock = (context or zmq.asyncio.Context.instance()).socket(zmq.SUB)
        self._core = _Core(zmq.Socket.shadow(self._asock.underlying), url, avatars, hwm)
        self._closed = False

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
            if deadline is None:
                await self._asock.poll(None, zmq.POLLIN)
            else:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                await self._asock.poll(int(left * 1000) + 1, zmq.POLLIN)
        return True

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
        if not filled:
            raise TimeoutError(f"no frame from {self._core.url} within {timeout} s")
        if self._core._buffered < n:
            self._core.drain()
        return self._core.take(n)

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> np.void:
        rec = self._core.next_frame()
        if rec is not None:
            return rec
        try:
            await self._fill(None)
        except (zmq.ZMQError, asyncio.CancelledError):
            if self._closed:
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
        hwm: int = DEFAULT_HWM,
        context: zmq.Context | None = None,
    ) -> None:
        sock = (context or zmq.Context.instance()).socket(zmq.SUB)
        self._core = _Core(sock, url, avatars, hwm)
        self._closed = False

    def _fill(self, timeout: float | None) -> bool:
        core = self._core
        deadline = None if timeout is None else time.monotonic() + timeout
        while not core._buffered:
            if core.error is not None:
                raise core.error
            if core.drain():
                continue
            if deadline is None:
                core.sock.poll(None, zmq.POLLIN)
            else:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                core.sock.poll(int(left * 1000) + 1, zmq.POLLIN)
        return True

    def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        """1..n frames, waiting up to ``timeout`` s for the first (else ``TimeoutError``)."""
        if self._closed:
            return np.empty(0, dtype=FRAME_DTYPE)
        if not self._fill(timeout):
            raise TimeoutError(f"no frame from {self._core.url} within {timeout} s")
        if self._core._buffered < n:
            self._core.drain()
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
    "BlockingSubscription",
    "Subscription",
    "subscribe",
    "subscribe_blocking",
]
