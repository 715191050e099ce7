"""Counters the receiver keeps: frame-number accounting, latency windows, malformed packets.

Everything here is plain Python / numpy state with no clocks or sockets, so it is tested on its
own. The receiver calls these on its hot path only for the unusual case (a frame number that is
not the previous one plus one, a packet that fails to decode).
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger("mocapstream.live")

#: Frame numbers on the Calc / BVH wire are u32: they wrap here.
FRAME_NUMBER_MODULUS = 1 << 32

_FIRST = -(1 << 62)  # "no frame seen yet"


class FrameNumbers:
    """Gap, duplicate, reorder and restart accounting from the sender's frame numbers.

    Rules (``window`` frames, default 32; ``restart_jump`` frames, default 1,000,000):

    - ``n + 1`` after ``n`` (also ``0`` after ``2**32 - 1``): in order.
    - a jump forward by ``d <= restart_jump``: ``d - 1`` frames missing (``gaps``), one
      ``gap_events``. Missing numbers within ``window`` of the newest are remembered.
    - a number up to ``window`` behind the newest: ``reordered`` if it was missing (and it no
      longer counts as a gap), else ``duplicates``. The same number again: ``duplicates``.
    - further back than ``window``, or forward by more than ``restart_jump``: the sender restarted
      (``restarts``); numbering continues from there and no gap is counted.
    - a negative number (a format without frame numbers, e.g. legacy BVH): nothing is counted and
      ``numbered`` becomes False.
    """

    __slots__ = (
        "duplicates",
        "gap_events",
        "gaps",
        "last",
        "missing",
        "numbered",
        "reordered",
        "restart_jump",
        "restarts",
        "window",
    )

    def __init__(self, *, window: int = 32, restart_jump: int = 1_000_000) -> None:
        self.window = int(window)
        self.restart_jump = int(restart_jump)
        self.last = _FIRST  # newest frame number since the last restart
        self.gaps = 0
        self.gap_events = 0
        self.duplicates = 0
        self.reordered = 0
        self.restarts = 0
        self.numbered = True
        self.missing: set[int] = set()

    def note(self, f: int) -> None:
        """Account one frame number (the receiver inlines the in-order test before calling)."""
        if f == self.last + 1:
            self.last = f
        else:
            self.irregular(f)

    def irregular(self, f: int) -> None:
        last = self.last
        if f < 0:
            self.numbered = False
            return
        if last == _FIRST:
            self.last = f
            return
        d = f - last
        half = FRAME_NUMBER_MODULUS // 2
        if d <= -half:  # wrapped forward past 2**32 - 1
            d += FRAME_NUMBER_MODULUS
        elif d >= half:  # a late frame from before a wrap
            d -= FRAME_NUMBER_MODULUS
        if d == 1:
            self.last = f
        elif d == 0:
            self.duplicates += 1
        elif 0 < d <= self.restart_jump:
            self.gaps += d - 1
            self.gap_events += 1
            if d - 1 <= self.window:
                self.missing.update((last + k) % FRAME_NUMBER_MODULUS for k in range(1, d))
            self.last = f
            if len(self.missing) > 4 * self.window:
                self._prune()
        elif -self.window <= d < 0:
            if f in self.missing:
                self.missing.discard(f)
                self.gaps -= 1
                self.reordered += 1
            else:
                self.duplicates += 1
        else:
            self.restarts += 1
            self.last = f
            self.missing.clear()

    def _prune(self) -> None:
        last, w, m = self.last, self.window, FRAME_NUMBER_MODULUS
        self.missing = {x for x in self.missing if (last - x) % m <= w}

    def as_dict(self) -> dict:
        return {
            "numbered": self.numbered,
            "last_frame": None if self.last == _FIRST else self.last,
            "gaps": self.gaps,
            "gap_events": self.gap_events,
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "restarts": self.restarts,
        }


class LatencyWindow:
    """The last ``size`` receive-to-delivery latencies (ns), for p50 / p99 on demand."""

    __slots__ = ("buf", "count", "size")

    def __init__(self, size: int = 8192) -> None:
        self.size = int(size)
        self.buf = np.zeros(self.size, dtype=np.int64)
        self.count = 0

    def add(self, latencies_ns: np.ndarray) -> None:
        k = len(latencies_ns)
        if k == 1:
            self.buf[self.count % self.size] = latencies_ns[0]
            self.count += 1
            return
        if k == 0:
            return
        size = self.size
        if k >= size:
            self.buf[:] = latencies_ns[-size:]
        else:
            i = self.count % size
            first = min(k, size - i)
            self.buf[i : i + first] = latencies_ns[:first]
            if first < k:
                self.buf[: k - first] = latencies_ns[first:]
        self.count += k

    def summary(self) -> dict:
        n = min(self.count, self.size)
        if n == 0:
            return {"samples": 0, "p50_us": None, "p99_us": None, "max_us": None}
        window = self.buf[:n]
        p50, p99 = np.percentile(window, [50, 99])
        return {
            "samples": int(self.count),
            "p50_us": round(float(p50) / 1e3, 1),
            "p99_us": round(float(p99) / 1e3, 1),
            "max_us": round(float(window.max()) / 1e3, 1),
        }


class MalformedCounter:
    """Malformed packets by ``DecodeError.kind``: the first of a kind is logged, all counted."""

    __slots__ = ("kinds", "logger", "where")

    def __init__(self, where: str = "", logger: logging.Logger = log) -> None:
        self.kinds: dict[str, int] = {}
        self.logger = logger
        self.where = where

    def add(self, kind: str, message: str = "", count: int = 1) -> None:
        n = self.kinds.get(kind, 0)
        self.kinds[kind] = n + count
        if n == 0:
            self.logger.warning(
                "malformed packet (%s)%s: %s; further %r packets are counted in stats, not logged",
                kind,
                f" on {self.where}" if self.where else "",
                message or "no detail",
                kind,
            )

    @property
    def total(self) -> int:
        return sum(self.kinds.values())

    def as_dict(self) -> dict:
        return dict(self.kinds)


__all__ = ["FRAME_NUMBER_MODULUS", "FrameNumbers", "LatencyWindow", "MalformedCounter"]
