"""One performer's stream inside a receiver: its ring, its counters, its readers."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..record import LOST_UNKNOWN
from ..skeleton import N_SEGMENTS
from .ring import FrameRing
from .stats import FrameNumbers, LatencyWindow

if TYPE_CHECKING:
    from .subscription import Cursor, Subscription


class Stream:
    """Frames of one avatar index. The receiver writes; cursors of subscriptions read."""

    def __init__(
        self,
        avatar: int,
        dtype: np.dtype,
        capacity: int,
        *,
        reorder_window: int = 32,
        restart_jump: int = 1_000_000,
    ) -> None:
        self.avatar = int(avatar)
        self.name = ""
        self.ring = FrameRing(capacity, dtype)
        self.numbers = FrameNumbers(window=reorder_window, restart_jump=restart_jump)
        # field views over the whole ring: per-frame timestamp writes are one item assignment
        self.mono = self.ring.buf["recv_mono_ns"]
        self.wall = self.ring.buf["recv_wall_ns"]
        self.has_lost = "lost" in (dtype.names or ())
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

    def commit(self) -> None:
        """The scratch slot holds a decoded frame: publish it, spill what block readers need."""
        evicted = self.ring.commit()
        if evicted >= 0 and self.block:
            record = self.ring.buf[evicted % self.ring.size]
            for cursor in self.block:
                cursor.spill_one(evicted, record)

    def flush(self) -> bool:
        """End of a receive batch: per-segment Lost tallies. True if frames arrived since last."""
        ring = self.ring
        end = ring.end
        if end == self.batch_start:
            return False
        if self.has_lost:
            for part in ring.views(max(self.batch_start, ring.start), end):
                lost = part["lost"]
                self.lost_counts += (lost == 1).sum(axis=0)
                self.lost_known += (lost != LOST_UNKNOWN).sum(axis=0)
        self.batch_start = end
        return True

    def lost_rates(self) -> list[float | None] | None:
        if not self.has_lost or not self.lost_known.any():
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            rates = self.lost_counts / self.lost_known
        pairs = zip(rates, self.lost_known, strict=True)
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
        rates = self.lost_rates()
        known = [r for r in rates if r is not None] if rates else []
        subs = [c.stats() for c in self.cursors]
        return {
            "avatar": self.avatar,
            "name": self.name,
            "frames": self.frames,
            "rate_hz": self.rate_hz(now_ns),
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
