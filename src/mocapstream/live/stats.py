"""Counters the receiver keeps: frame-number accounting, latency windows, malformed packets.

Frame-number accounting (``FrameNumbers``) lives in ``mocapstream.framenumbers``, shared with the
ZeroMQ subscriber's ``GapCounter`` so both count gaps, duplicates, reorders and restarts by one
rule; it is re-exported here.

Everything here is plain Python / numpy state with no clocks or sockets, so it is tested on its
own. The receiver calls these on its hot path only for the unusual case (a frame number that is
not the previous one plus one, a packet that fails to decode).
"""

from __future__ import annotations

import logging

import numpy as np

from ..framenumbers import FRAME_NUMBER_MODULUS, FrameNumbers

log = logging.getLogger("mocapstream.live")

class LatencyWindow:
    """The last ``size`` receive-to-delivery latencies (ns), for p50 / p99 on demand."""

    __slots__ = ("buf", "count", "size")

    def __init__(self, size: int = 8192) -> None:
        self.size = int(size)
        self.buf = np.zeros(self.size, dtype=np.int64)
        self.count = 0

    def add_one(self, latency_ns: int) -> None:
        """One latency: a 1-frame read (the common case at live rates) skips the array path."""
        self.buf[self.count % self.size] = latency_ns
        self.count += 1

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


class NoteCounter:
    """Things worth saying about good frames (not malformed ones), by kind: the first of a kind
    is logged and its message kept (``messages``, which the live view shows once), all counted.
    """

    __slots__ = ("kinds", "logger", "messages")

    def __init__(self, logger: logging.Logger = log) -> None:
        self.kinds: dict[str, int] = {}
        self.messages: dict[str, str] = {}
        self.logger = logger

    def add(self, kind: str, message: str, count: int = 1) -> None:
        n = self.kinds.get(kind, 0)
        self.kinds[kind] = n + count
        if n == 0:
            self.messages[kind] = message
            self.logger.warning("note (%s): %s", kind, message)

    def as_dict(self) -> dict:
        return dict(self.kinds)


__all__ = ["FRAME_NUMBER_MODULUS", "FrameNumbers", "LatencyWindow", "MalformedCounter",
           "NoteCounter"]
