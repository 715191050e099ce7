"""Our receive stamps on LSL's clock.

A record's ``recv_mono_ns`` is ``time.monotonic_ns()`` when its packet was read. liblsl's
``local_clock()`` is ``std::chrono::steady_clock`` in seconds, which on Linux (libstdc++) is
``clock_gettime(CLOCK_MONOTONIC)``: the same clock as Python's ``time.monotonic_ns()``. So the
mapping is exact, with no offset: ``lsl_time = recv_mono_ns / 1e9`` (float64; at a few days of
uptime the rounding is below a nanosecond).

That identity is checked once when an outlet starts (``ClockMap.measure``): ``local_clock()`` is
read between two ``monotonic_ns()`` reads. If it lies between them the clocks are one
(offset 0). If not (another platform or C++ library), the offset in the middle of the bracket is
measured once, kept for the run, and said (``same_clock`` False, ``offset_s``); it is then good
to the bracket's width (``uncertainty_s``, a few microseconds).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClockMap:
    """``lsl_time = recv_mono_ns / 1e9 + offset_s``."""

    offset_s: float = 0.0
    same_clock: bool = True
    uncertainty_s: float = 0.0

    @classmethod
    def measure(cls, local_clock: Callable[[], float], tries: int = 5) -> ClockMap:
        """Bracket ``local_clock()`` between two ``time.monotonic_ns()`` reads (the tightest of
        ``tries``)."""
        best: tuple[int, float, int] | None = None
        for _ in range(tries):
            a = time.monotonic_ns()
            t = local_clock()
            b = time.monotonic_ns()
            if best is None or b - a < best[2] - best[0]:
                best = (a, t, b)
        assert best is not None
        a, t, b = best
        if a / 1e9 <= t <= b / 1e9:
            return cls(0.0, True, (b - a) / 1e9)
        return cls(t - (a + b) / 2e9, False, (b - a) / 2e9)

    def to_lsl(self, recv_mono_ns: np.ndarray) -> np.ndarray:
        """LSL time stamps (float64 seconds) of receive stamps."""
        stamps = np.asarray(recv_mono_ns, np.int64) / 1e9
        if self.offset_s:
            stamps += self.offset_s
        return stamps

    def to_mono_ns(self, lsl_time: np.ndarray) -> np.ndarray:
        """Receive stamps (``time.monotonic_ns()``) of LSL time stamps on this machine's clock."""
        return np.rint((np.asarray(lsl_time, np.float64) - self.offset_s) * 1e9).astype(np.int64)

    def as_dict(self) -> dict:
        return {"same_clock": self.same_clock, "offset_s": self.offset_s,
                "uncertainty_s": self.uncertainty_s}


__all__ = ["ClockMap"]


class RemoteClock:
    """Another machine's receive stamps (a ZeroMQ publisher's ``recv_mono_ns``) on this clock.

    The two monotonic clocks differ by an unknown offset; what a frame's stamp must keep is its
    spacing from the others (the receive times of the machine that received it). So each batch
    read here anchors the offset: ``read_ns - newest remote stamp`` is the offset plus the delay
    on the way, and the smallest one seen is kept (the least delayed). A change of more than
    ``jump_s`` upwards means the remote clock restarted (another publisher): anchored anew.
    Stamps never go back (a lower anchor cannot reorder frames already stamped) and never past
    the read time; a frame without a remote stamp gets the read time.
    """

    def __init__(self, jump_s: float = 1.0) -> None:
        self.jump_ns = int(jump_s * 1e9)
        self.offset_ns: int | None = None
        self.anchors = 0  # times the offset was set anew after a jump (and the first)
        self._last_ns = 0

    def map(self, remote_ns: np.ndarray, read_ns: int) -> np.ndarray:
        """This machine's ``monotonic_ns`` stamps of a batch read at ``read_ns``."""
        remote = np.asarray(remote_ns, np.int64)
        known = remote > 0
        if known.any():
            candidate = int(read_ns) - int(remote[known].max())
            if self.offset_ns is None or candidate - self.offset_ns > self.jump_ns:
                self.offset_ns = candidate
                self.anchors += 1
            elif candidate < self.offset_ns:
                self.offset_ns = candidate
        offset = 0 if self.offset_ns is None else self.offset_ns
        out = np.where(known, remote + offset, int(read_ns))
        out = np.minimum(np.maximum.accumulate(np.maximum(out, self._last_ns)), int(read_ns))
        if len(out):
            self._last_ns = int(out[-1])
        return out
