"""Where a long job is, on stderr: a line redrawn in place on a terminal, or a plain line every
few seconds on anything else (a log file, a pipe, systemd's journal).

``ProgressLine`` decides when to draw and writes through a ``LineWriter`` (``background``), so
that the event loop of ``record`` or ``replay`` never waits for a stderr nobody reads: a line
the output cannot take now is dropped, never a frame. ``Progress`` is ``convert``'s bar on it.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import IO

from .line_writer import FINAL_TIMEOUT_S, LineWriter

#: Shortest time between two redraws on a terminal.
TTY_REFRESH_S = 0.25
#: Time between two plain lines off a terminal (``--progress-interval``).
DEFAULT_INTERVAL_S = 5.0

_REDRAW = "\r\x1b[K"


class ProgressLine:
    """Draws texts on ``stream``: in place (``\\r``, at most every ``refresh_s``) when ``tty``,
    else a plain line every ``interval`` s (None or 0: nothing off a terminal)."""

    def __init__(
        self,
        stream: IO[str],
        *,
        tty: bool | None = None,
        interval: float | None = DEFAULT_INTERVAL_S,
        refresh_s: float = TTY_REFRESH_S,
        background: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream
        self.tty = bool(stream.isatty()) if tty is None else tty
        self.interval = interval or None
        self.refresh_s = refresh_s
        self.enabled = self.tty or self.interval is not None
        self._clock = clock
        self._writer = LineWriter(stream) if background and self.enabled else None
        self._last = clock() if not self.tty else None  # off a TTY: the first line comes later
        self._drawn = False

    def due(self, now: float | None = None) -> bool:
        if not self.enabled:
            return False
        now = self._clock() if now is None else now
        if self._last is None:
            return True
        return now - self._last >= (self.refresh_s if self.tty else self.interval or 0.0)

    def update(self, text: Callable[[], str]) -> bool:
        """Draw ``text()`` if a draw is due (``text`` is called only then); True if drawn."""
        now = self._clock()
        if not self.due(now):
            return False
        self.show(text(), now)
        return True

    def show(self, text: str, now: float | None = None) -> None:
        """Draw ``text`` now."""
        if not self.enabled:
            return
        self._last = self._clock() if now is None else now
        self._write(_REDRAW + text if self.tty else text + "\n")
        self._drawn = True

    def _write(self, text: str) -> None:
        if self._writer is not None:
            self._writer.write(text)
        else:
            self.stream.write(text)
            self.stream.flush()

    def close(self, text: str | None = None, *, timeout: float = FINAL_TIMEOUT_S) -> None:
        """Draw ``text`` (if given) as the last state, end the line on a terminal, and wait (at
        most ``timeout`` s) until everything queued is written: what follows (the summary)
        comes after it."""
        if text is not None:
            self.show(text)
        end = "\n" if self.tty and self._drawn else ""
        if self._writer is not None:
            self._writer.close(end or None, timeout=timeout)
        elif end:
            self._write(end)
        self.enabled = False


class RateMeter:
    """Frames per second over the last ``window`` s (a steady figure at 4 redraws a second)."""

    def __init__(self, window: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.window = window
        self._clock = clock
        self._samples: deque[tuple[float, int]] = deque()

    def add(self, count: int, now: float | None = None) -> float | None:
        """Record the running ``count``; the rate since the oldest sample in the window (None
        until two samples are at least 0.1 s apart)."""
        now = self._clock() if now is None else now
        self._samples.append((now, count))
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.window:
            self._samples.popleft()
        t0, c0 = self._samples[0]
        return (count - c0) / (now - t0) if now - t0 >= 0.1 else None


def duration_text(seconds: float | None) -> str:
    """``42.0 s``, ``12:05`` or ``1:02:03``; ``-`` when unknown."""
    if seconds is None:
        return "-"
    if seconds < 60:
        return f"{seconds:.1f} s"
    s = round(seconds)
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """``convert``'s progress bar: frames done (of ``total`` when known) and their rate, redrawn
    in place at most 10 times a second (``--progress`` draws it on a pipe too)."""

    def __init__(self, total: int | None, stream: IO[str], enabled: bool, unit: str = "frames"):
        self.total = total
        self.stream = stream
        self.enabled = enabled
        self.unit = unit
        self.done = 0
        self.started = time.monotonic()
        self._line = ProgressLine(stream, tty=True, refresh_s=0.1, background=False)

    def update(self, n: int) -> None:
        self.done += n
        if self.enabled:
            self._line.update(self._text)

    def _text(self) -> str:
        rate = self.done / max(time.monotonic() - self.started, 1e-9)
        text = f"{self.done:,} {self.unit} {rate:,.0f}/s"
        if self.total:
            frac = min(self.done / self.total, 1.0)
            width = 30
            fill = int(frac * width)
            text = f"[{'#' * fill}{'.' * (width - fill)}] {100 * frac:3.0f}% {text}"
        return text

    def close(self) -> None:
        if self.enabled:
            if self.total and self.done < self.total:
                self.total = self.done  # the estimate was high: end at 100 %
            self._line.close(self._text())


__all__ = [
    "DEFAULT_INTERVAL_S",
    "TTY_REFRESH_S",
    "Progress",
    "ProgressLine",
    "RateMeter",
    "duration_text",
]
