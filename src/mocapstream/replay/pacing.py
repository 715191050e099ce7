"""Pacing against an absolute schedule, and the send-jitter statistics that prove it.

Frame ``i`` is due at ``t0 + i / (rate * speed)``: each deadline comes from the start time, never
from the previous send, so late wake-ups do not accumulate into drift. Waiting uses
``time.sleep`` in a dedicated thread (``clock_nanosleep`` underneath, tens of microseconds of
overshoot), because the event loop's timers round to whole milliseconds.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

#: Lateness histogram: 1 us bins up to this many us; anything later lands in the last bin (its
#: exact value still reaches ``max``). 128 KiB of counters, whatever the run length.
HIST_US = 16_384

#: A wait longer than this goes through the stop event (interruptible); the rest is a plain sleep.
_COARSE_S = 0.002


class Schedule:
    """Deadlines (``time.perf_counter_ns`` clock) for frame ``i`` at ``rate_hz * speed``."""

    def __init__(self, rate_hz: float, speed: float = 1.0, *, t0_ns: int | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate must be positive, got {rate_hz!r}")
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed!r}")
        self.rate_hz = float(rate_hz)
        self.speed = float(speed)
        self.period_ns = 1e9 / (self.rate_hz * self.speed)
        self.t0_ns = time.perf_counter_ns() if t0_ns is None else int(t0_ns)

    def deadline_ns(self, i: int) -> int:
        return self.t0_ns + round(i * self.period_ns)

    def offset_s(self, i: int) -> float:
        """Seconds from the start at which frame ``i`` is due."""
        return i * self.period_ns / 1e9


def choose_rate(sources: Sequence[Any], fps: float | None,
                default_hz: float) -> tuple[float, str, list[str]]:
    """The rate every performer goes out at, whence (``rate_origin``), and notes for the user:
    ``fps`` if given, else the first capture that states one (a note if others differ), else
    ``default_hz`` (a note). ``sources``: objects with ``rate_hz`` and ``rate_origin``."""
    if fps is not None:
        return float(fps), "option", []
    known = [s for s in sources if s.rate_hz]
    if not known:
        return float(default_hz), "default", [
            f"the capture does not say its rate; sending at {default_hz:g} Hz (set one with fps=)"
        ]
    rate, origin = float(known[0].rate_hz), known[0].rate_origin
    others = {round(s.rate_hz, 3) for s in known[1:]} - {round(rate, 3)}
    notes = [f"captures have different rates; all go out at {rate:g} Hz"] if others else []
    return rate, origin, notes


def wait_until(deadline_ns: int, stop: threading.Event | None = None) -> int:
    """Block until ``deadline_ns`` (perf_counter clock); returns the time actually reached.

    Never returns early. Long waits go through ``stop.wait`` so that a stop request ends them
    (then the return value is before the deadline: check ``stop``).
    """
    now = time.perf_counter_ns()
    while now < deadline_ns:
        remaining = (deadline_ns - now) / 1e9
        if stop is not None and remaining > _COARSE_S:
            if stop.wait(remaining - _COARSE_S / 2):
                return time.perf_counter_ns()
        else:
            time.sleep(remaining)
        now = time.perf_counter_ns()
    return now


class JitterStats:
    """Send lateness against the schedule (actual - due), in bounded memory.

    Percentiles come from a 1 us histogram, so they are exact to the microsecond up to
    ``HIST_US``; ``max`` and the last value (the drift at the end) are exact.
    """

    def __init__(self) -> None:
        self.hist = np.zeros(HIST_US, dtype=np.int64)
        self.count = 0
        self.max_ns = 0
        self.last_ns = 0
        self.sum_ns = 0
        # least-squares trend of lateness over the frame index (drift shows as a slope)
        self._si = self._sii = self._sl = self._sil = 0.0

    def add(self, late_ns: int) -> None:
        late_ns = max(0, late_ns)
        i = float(self.count)
        self._si += i
        self._sii += i * i
        self._sl += late_ns
        self._sil += i * late_ns
        us = late_ns // 1000
        self.hist[us if us < HIST_US else HIST_US - 1] += 1
        self.count += 1
        self.sum_ns += late_ns
        self.last_ns = late_ns
        if late_ns > self.max_ns:
            self.max_ns = late_ns

    def trend_ns_per_frame(self) -> float | None:
        """Slope of lateness against frame index: 0 for an absolute schedule, the per-frame
        overshoot for a sleep-after-send loop."""
        n = self.count
        den = n * self._sii - self._si * self._si
        if n < 3 or den == 0:
            return None
        return (n * self._sil - self._si * self._sl) / den

    def percentile_us(self, q: float) -> float | None:
        if self.count == 0:
            return None
        rank = max(1, int(np.ceil(self.count * q / 100.0)))
        return float(np.searchsorted(np.cumsum(self.hist), rank))

    def as_dict(self) -> dict:
        """Percentiles, max and mean in us; ``drift_us`` is the last frame's lateness."""
        if self.count == 0:
            return {"count": 0, "p50_us": None, "p99_us": None, "max_us": None,
                    "mean_us": None, "drift_us": None}
        return {
            "count": self.count,
            "p50_us": self.percentile_us(50),
            "p99_us": self.percentile_us(99),
            "max_us": round(self.max_ns / 1000, 1),
            "mean_us": round(self.sum_ns / self.count / 1000, 1),
            "drift_us": round(self.last_ns / 1000, 1),
        }


__all__ = ["HIST_US", "JitterStats", "Schedule", "choose_rate", "wait_until"]
