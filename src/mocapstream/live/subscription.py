"""Subscriptions: a reader's own cursor into each stream's ring, with a named drop policy.

Policies (what happens when the reader is slower than the stream):

- ``latest``: every read returns only the newest frame (per avatar); the frames in between are
  counted as ``skipped``.
- ``ring``: every frame while the reader keeps up. A reader that falls a full ring behind jumps to
  the oldest frame still held; the frames it missed are counted (``overruns`` events,
  ``overrun_frames`` frames).
- ``block``: every frame. Frames about to leave the ring are copied into the reader's own bounded
  spill; a reader that falls further behind than ring + spill loses the oldest spilled frames and
  its next read raises :class:`SubscriberOverrun` saying how many (it can then read on).

The receiver never waits for a reader: a slow reader only costs its own frames.
"""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import MocapstreamError
from .ring import FrameRing

if TYPE_CHECKING:
    from .receiver import Receiver
    from .stream import Stream

POLICIES = ("latest", "ring", "block")


def _first(item: tuple) -> Any:
    return item[0]


class SubscriberOverrun(MocapstreamError):
    """A ``block`` subscriber fell further behind than ring plus spill and lost frames."""

    def __init__(self, lost: int, *, avatar: int, first: int, last: int, behind_limit: int) -> None:
        self.lost = lost
        self.avatar = avatar
        self.first_seq = first
        self.last_seq = last
        super().__init__(
            f"block subscriber lost {lost} frame{'s' if lost != 1 else ''} of avatar {avatar} "
            f"(stream sequence {first}..{last}): it fell more than {behind_limit} frames "
            f"(ring + spill) behind; reading on continues with the oldest frame still kept"
        )


class Cursor:
    """One subscription's position in one stream."""

    __slots__ = (
        "delivered",
        "lost",
        "lost_first",
        "lost_last",
        "lost_pending",
        "overrun_frames",
        "overruns",
        "policy",
        "pos",
        "skipped",
        "spill",
        "spill_capacity",
        "stream",
    )

    def __init__(self, stream: Stream, policy: str, spill_capacity: int, *, start: int) -> None:
        self.stream = stream
        self.policy = policy
        self.pos = start
        self.spill_capacity = spill_capacity
        self.spill: FrameRing | None = None  # allocated the first time it is needed
        self.delivered = 0
        self.skipped = 0
        self.overruns = 0
        self.overrun_frames = 0
        self.lost = 0
        self.lost_pending = 0
        self.lost_first = -1
        self.lost_last = -1

    def pending(self) -> int:
        return self.stream.ring.end - self.pos

    def spill_one(self, seq: int, record: np.void | np.ndarray) -> None:
        """``seq`` is leaving the ring; keep it if this reader has not read it yet."""
        if seq < self.pos:
            return
        spill = self.spill
        if spill is None:
            spill = self.spill = FrameRing(self.spill_capacity, self.stream.ring.buf.dtype)
        if len(spill) == 0:
            spill.reset_to(seq)
        evicted = spill.push(record)
        if evicted >= 0:
            if self.lost_pending == 0:
                self.lost_first = evicted
            self.lost_last = evicted
            self.lost_pending += 1
            self.lost += 1
            self.pos = spill.start

    def take(self, n: int, segments: list) -> int:
        """Claim up to ``n`` frames for this reader: appends ``(ring, start, stop, stream)``
        ranges to ``segments`` (copied out by the caller right away); returns the count."""
        ring = self.stream.ring
        end = ring.end
        if self.policy == "latest":
            if end <= self.pos:
                return 0
            self.skipped += end - self.pos - 1
            self.pos = end
            self.delivered += 1
            segments.append((ring, end - 1, end, self.stream))
            return 1
        if self.policy == "block":
            return self._take_block(n, segments)
        if self.pos < ring.start:  # ring policy, a full ring behind
            self.overruns += 1
            self.overrun_frames += ring.start - self.pos
            self.pos = ring.start
        if end <= self.pos:
            return 0
        stop = min(end, self.pos + n)
        segments.append((ring, self.pos, stop, self.stream))
        k = stop - self.pos
        self.pos = stop
        self.delivered += k
        return k

    def raise_overrun(self) -> None:
        if self.lost_pending:
            exc = SubscriberOverrun(
                self.lost_pending,
                avatar=self.stream.avatar,
                first=self.lost_first,
                last=self.lost_last,
                behind_limit=self.stream.ring.capacity + self.spill_capacity,
            )
            self.lost_pending = 0
            raise exc

    def _take_block(self, n: int, segments: list) -> int:
        self.raise_overrun()
        ring = self.stream.ring
        start = self.pos
        spill = self.spill
        if spill is not None and len(spill) and self.pos < spill.end:
            stop = min(spill.end, self.pos + n)
            segments.append((spill, self.pos, stop, self.stream))
            n -= stop - self.pos
            self.pos = stop
            spill.drop_until(stop)  # the slots stay intact until the next frame is spilled
        if n > 0 and ring.end > self.pos:
            first = max(self.pos, ring.start)
            stop = min(ring.end, first + n)
            segments.append((ring, first, stop, self.stream))
            self.pos = stop
        k = self.pos - start
        self.delivered += k
        return k

    def stats(self) -> dict:
        spill = self.spill
        return {
            "policy": self.policy,
            "pending": max(0, self.pending()),
            "delivered": self.delivered,
            "skipped": self.skipped,
            "overruns": self.overruns,
            "overrun_frames": self.overrun_frames,
            "lost": self.lost,
            "spilled": 0 if spill is None else len(spill),
        }


class Subscription:
    """A reader of one avatar's stream (or of all of them, ``avatar=None``).

    ``async for frame in sub`` yields single records (numpy structured scalars);
    ``await sub.read(n)`` returns an array of 1..n frames (an empty array once the receiver is
    closed). Closing the subscription (or leaving ``async with``) detaches it.
    """

    def __init__(
        self, receiver: Receiver, policy: str, avatar: int | None, *, spill: int, batch: int = 256
    ) -> None:
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r}; choose one of {', '.join(POLICIES)}")
        self._rx = receiver
        self._dtype = receiver.dtype
        self._empty = np.empty(0, dtype=receiver.dtype)
        self._empty.flags.writeable = False
        self.policy = policy
        self.avatar = avatar
        self._spill = int(spill)
        self._batch_size = int(batch)
        self._cursors: list[Cursor] = []
        self._waiter: asyncio.Future | None = None
        self._closed = False
        self._iter_buf: np.ndarray | None = None
        self._iter_pos = 0
        self._next = 0  # round-robin start among streams

    # -- wiring (called by the receiver) -------------------------------------------------------
    def attach(self, stream: Stream, *, from_start: bool = False) -> None:
        """Read ``stream`` too (the receiver calls this for a new avatar), from now on or from
        the oldest frame it holds."""
        start = stream.ring.start if from_start else stream.ring.end
        cursor = Cursor(stream, self.policy, self._spill, start=start)
        self._cursors.append(cursor)
        stream.cursors.append(cursor)
        if self.policy == "block":
            stream.block.append(cursor)
        if self.avatar is not None:
            stream.waiters.add(self)

    def wake(self) -> None:
        """New frames arrived (the receiver calls this once per flush): a waiting ``read``
        returns."""
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    # -- reading -------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def available(self) -> int:
        """Frames this reader could read now (for ``latest``: streams with a newer frame)."""
        if self.policy == "latest":
            return sum(1 for c in self._cursors if c.pending() > 0)
        return sum(max(0, c.pending()) + (len(c.spill) if c.spill else 0) for c in self._cursors)

    def read_nowait(self, n: int = 1024) -> np.ndarray:
        """0..n frames without waiting. Raises :class:`SubscriberOverrun` (block policy only).

        With ``avatar=None`` the frames of several avatars come in arrival order.
        """
        cursors = self._cursors
        if self.policy == "block":
            for cursor in cursors:  # before claiming anything, so nothing claimed is dropped
                cursor.raise_overrun()
        segments: list = []
        count = len(cursors)
        if count == 1:  # one avatar: the common case, kept short
            total = cursors[0].take(int(n), segments)
        else:
            remaining = int(n)
            total = 0
            for k in range(count):
                if remaining <= 0:
                    break
                cursor = cursors[(self._next + k) % count]
                if cursor.pos >= cursor.stream.ring.end:
                    # nothing newer (a spill only holds frames below ring.start, so none there
                    # either; block overruns were raised above): take() would return 0
                    continue
                got = cursor.take(remaining, segments)
                remaining -= got
                total += got
            if count > 1:
                self._next = (self._next + 1) % count
        if not total:
            return self._empty
        if len(segments) == 1:  # one range of one stream (nearly every read at live rates)
            ring, start, stop, stream = segments[0]
            if total == 1:  # one frame: a copy of its opaque record (one memcpy), viewed back
                i = start % ring.size
                out = ring.vbuf[i : i + 1].copy().view(self._dtype)
                stream.latency.add_one(time.monotonic_ns() - out["recv_mono_ns"].item(0))
                return out
            out = np.empty(total, dtype=self._dtype)
            ring.copy_into(start, stop, out)
            stream.latency.add(time.monotonic_ns() - out["recv_mono_ns"])
            return out
        if total == len(segments):  # one frame from each of several streams (performers at
            # live rates): order by receive stamp in Python, copy each opaque record once
            order = sorted(
                ((ring.stamps.item(start % ring.size), ring, start % ring.size, stream)
                 for ring, start, _, stream in segments),
                key=_first,
            )
            out = np.empty(total, dtype=self._dtype)
            vout = out.view(segments[0][0].void)
            now = time.monotonic_ns()
            for pos, (stamp, ring, i, stream) in enumerate(order):
                vout[pos : pos + 1] = ring.vbuf[i : i + 1]
                stream.latency.add_one(now - stamp)
            return out
        out = np.empty(total, dtype=self._dtype)
        vout = out.view(segments[0][0].void)  # one view for all the ranges
        pos = 0
        for ring, start, stop, _ in segments:
            ring.copy_void(start, stop, vout[pos : pos + stop - start])
            pos += stop - start
        now = time.monotonic_ns()
        stamps = out["recv_mono_ns"]
        latency = now - stamps
        pos = 0
        for _, start, stop, stream in segments:
            if stop - start == 1:
                stream.latency.add_one(int(latency[pos]))
            else:
                stream.latency.add(latency[pos : pos + stop - start])
            pos += stop - start
        if (stamps[1:] < stamps[:-1]).any():
            out = out[np.argsort(stamps, kind="stable")]
        return out

    async def read(self, n: int = 1024, timeout: float | None = None) -> np.ndarray:
        """Wait for at least one frame, return 1..n. Empty array: the receiver (or this) closed.

        Raises ``TimeoutError`` when ``timeout`` seconds pass with nothing new.
        """
        out = self.read_nowait(n)
        if len(out) or self._closed:
            return out
        loop = asyncio.get_running_loop()
        deadline = None if timeout is None else loop.time() + timeout
        while True:
            self._waiter = loop.create_future()
            try:
                if deadline is None:
                    await self._waiter
                else:
                    left = deadline - loop.time()
                    if left <= 0:
                        raise TimeoutError(f"no frame within {timeout} s")
                    try:
                        await asyncio.wait_for(self._waiter, left)
                    except asyncio.TimeoutError:
                        raise TimeoutError(f"no frame within {timeout} s") from None
            finally:
                self._waiter = None
            out = self.read_nowait(n)
            if len(out) or self._closed:
                return out

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> np.void:
        buf = self._iter_buf
        if buf is not None and self._iter_pos < len(buf):
            frame = buf[self._iter_pos]
            self._iter_pos += 1
            return frame
        self._iter_buf = None
        buf = await self.read(1 if self.policy == "latest" else self._batch_size)
        if len(buf) == 0:
            raise StopAsyncIteration
        self._iter_buf, self._iter_pos = buf, 1
        return buf[0]

    # -- lifetime ------------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for cursor in self._cursors:
            stream = cursor.stream
            if cursor in stream.cursors:
                stream.cursors.remove(cursor)
            if cursor in stream.block:
                stream.block.remove(cursor)
            stream.waiters.discard(self)
        self._rx._detach(self)
        self.wake()

    async def __aenter__(self) -> Subscription:
        return self

    async def __aexit__(self, *exc: Any) -> None:
        self.close()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def stats(self) -> dict:
        keys = ("delivered", "skipped", "overruns", "overrun_frames", "lost")
        per = [c.stats() for c in self._cursors]
        out: dict = {"policy": self.policy, "avatar": self.avatar}
        for key in keys:
            out[key] = sum(p[key] for p in per)
        return out


__all__ = ["POLICIES", "Cursor", "SubscriberOverrun", "Subscription"]
