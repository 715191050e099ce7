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
