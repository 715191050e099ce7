"""One performer's stream inside a receiver: its ring, its counters, its readers."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from ..framenumbers import REORDER_WINDOW, RESTART_JUMP
from ..record import LOST_UNKNOWN
from ..skeleton import N_SEGMENTS
from .ring import FrameRing
from .stats import FrameNumbers, LatencyWindow

if TYPE_CHECKING:
    from .subscription import Cursor, Subscription

log = logging.getLogger("mocapstream.live")


class Stream:
    """Frames of one avatar index. The receiver hands it decoded batches (``append``); cursors
    of subscriptions read. Only this class writes its ring and its frame-number accounting."""

    def __init__(
        self,
        avatar: int,
        dtype: np.dtype,
        capacity: int,
        *,
        reorder_window: int = REORDER_WINDOW,
        restart_jump: int = RESTART_JUMP,
        scratch: int = 1,
    ) -> None:
        self.avatar = int(avatar)
        self.name = ""
        self.name_raw = b""  # the name field as the wire carried it (Calc: 32 bytes)
        self.renames = 0  # times the wire's name changed after the first one
        # True once a frame came without a frame index (legacy BVH, BVH string): the stream
        # numbers its frames 0, 1, 2, ... by arrival (its position in the stream)
        self.by_arrival = False
        self.announced = True  # False: preallocated, not seen or asked for yet (hidden in stats)
        self.ring = FrameRing(capacity, dtype, scratch=scratch)
        self.numbers = FrameNumbers(window=reorder_window, restart_jump=restart_jump)
        # read-only views: receive stamps (rate_hz) and frame numbers (arrival numbering)
        buf = self.ring.buf
        self.mono = buf["recv_mono_ns"]
        self.frame_field = buf["frame"]
        self.has_lost = "lost" in (dtype.names or ())
        self.lost_mark = 0  # Lost tallied for frames before this sequence number
        self.lost_counts = np.zeros(N_SEGMENTS, dtype=np.int64)
        self.lost_known = np.zeros(N_SEGMENTS, dtype=np.int64)
        self.latency = LatencyWindow()
        self.cursors: list[Cursor] = []
        self.block: list[Cursor] = []  # cursors that need evicted frames spilled
        self.waiters: set[Subscription] = set()
        self.batch_start = 0  # first sequence number not yet seen by flush()
        # flush mid-batch before a burst could overwrite frames flush() has not accounted
        self.flush_every = max(1, capacity // 2)

    @property
    def frames(self) -> int:
        return self.ring.end

    def rename(self, name: str, raw: bytes = b"") -> None:
        """The wire's avatar name for this stream (called when it differs from ``name_raw``):
        the newest is kept, and a change after the first name is logged once per change."""
        self.name_raw = raw
        if name == self.name:
            return
        if self.name:
            self.renames += 1
            log.info("avatar %d is now named %r (was %r)", self.avatar, name, self.name)
        self.name = name

    def reserve(self, m: int) -> np.ndarray | None:
        """Scratch slots for ``m`` frames to be decoded in place and then passed to ``append``
        (no copy); None when they are not contiguous (see ``FrameRing.reserve``)."""
        return self.ring.reserve(m)

    def append(self, records: np.ndarray, numbers: list[int] | None = None) -> bool:
        """The one way frames enter a stream: a decoded batch of this avatar's frames.

        ``records`` are this stream's dtype or its opaque records (receive stamps set; the
        array ``reserve`` lent, decoded in place, is committed without a copy), in arrival
        order; ``numbers`` their frame numbers as a list when the caller has them already
        (else read from the records). A negative number (a wire without frame indices)
        becomes the frame's position in the stream. Writes the ring (spilling what ``block``
        readers still need from frames that leave it) and accounts the frame numbers. Returns
        True when so many frames wait for ``flush`` that the receiver should flush now, before
        a burst overwrites frames the flush has not accounted.
        """
        ring = self.ring
        m = len(records)
        step = ring.scratch
        if m > step:
            for a in range(0, m, step):
                part = None if numbers is None else numbers[a : a + step]
                self.append(records[a : a + step], part)
            return ring.end - self.batch_start >= self.flush_every
        if m == 0:
            return False
        if numbers is None:
            numbers = records["frame"].tolist()
        seq = ring.end
        first, stop = ring.write(records)
        if self.block and stop > first:
            vbuf, size = ring.vbuf, ring.size
            for s in range(first, stop):
                record = vbuf[s % size]
                for cursor in self.block:
                    cursor.spill_one(s, record)
        if min(numbers) < 0:  # no frame index on this wire: numbered by arrival
            self.by_arrival = True
            field, size = self.frame_field, ring.size
            for k, f in enumerate(numbers):
                if f < 0:
                    field[(seq + k) % size] = seq + k
        self.numbers.note_many(numbers)
        return ring.end - self.batch_start >= self.flush_every

    def count_lost(self) -> None:
        """Tally Lost of committed frames not yet counted (the codec path)."""
        ring = self.ring
        end = ring.end
        if self.lost_mark >= end:
            return
        if self.has_lost:
            for part in ring.views(max(self.lost_mark, ring.start), end):
                lost = part["lost"]
                self.lost_counts += (lost == 1).sum(axis=0)
                self.lost_known += (lost != LOST_UNKNOWN).sum(axis=0)
        self.lost_mark = end

    def flush(self) -> tuple[int, int]:
        """End of a receive batch: per-segment Lost tallies. Returns how many frames arrived
        since the last flush and the sequence number of the first of them still held."""
        end = self.ring.end
        new = end - self.batch_start
        if not new:
            return 0, end
        start = max(self.batch_start, self.ring.start)
        if end - self.lost_mark >= self.flush_every:  # tally Lost in large, cheap chunks
            self.count_lost()
        self.batch_start = end
        return new, start

    def lost_rates(self) -> list[float | None] | None:
        known = self.lost_known
        if not self.has_lost or not known.any():
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            rates = self.lost_counts / known
        pairs = zip(rates, known, strict=True)
        return [None if k == 0 else round(float(r), 6) for r, k in pairs]

    def rate_hz(self, now_ns: int, window_ns: int = 1_000_000_000) -> float:
        """Frames per second over the last second, from the receive stamps the ring holds.

        Measured over the span of the frames received in the window (so a stream that started
        0.3 s ago already reads its true rate); 0 once nothing arrived for a whole window.
        """
        ring = self.ring
        if len(ring) < 2:
            return 0.0
        idx = np.arange(ring.start, ring.end) % ring.size
        times = self.mono[idx]
        recent = times[times >= now_ns - window_ns]
        if len(recent) < 2:
            return 0.0
        span = int(recent[-1] - recent[0])
        if span <= 0:
            return 0.0
        return round((len(recent) - 1) * 1e9 / span, 2)

    def stats(self, now_ns: int) -> dict:
        self.count_lost()
        rates = self.lost_rates()
        known = [r for r in rates if r is not None] if rates else []
        subs = [c.stats() for c in self.cursors]
        return {
            "avatar": self.avatar,
            "name": self.name,
            "frames": self.frames,
            "rate_hz": self.rate_hz(now_ns),
            "frame_numbers": "arrival" if self.by_arrival else "sender",
            **self.numbers.as_dict(),
            "lost_pct": round(100.0 * sum(known) / len(known), 3) if known else None,
            "lost_rate": rates,
            "latency": self.latency.summary(),
            "capacity": self.ring.capacity,
            "held": len(self.ring),
            "subscribers": subs,
            "overruns": sum(s["overruns"] for s in subs),
            "overrun_frames": sum(s["overrun_frames"] for s in subs),
            "skipped": sum(s["skipped"] for s in subs),
            "block_lost": sum(s["lost"] for s in subs),
        }


__all__ = ["Stream"]
