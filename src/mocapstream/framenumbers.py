"""Frame-number accounting from the sender's frame numbers (sans-IO): gaps, duplicates,
reordering and sender restarts.

One rule for every consumer: the receiver (per stream, ``live.stats`` re-exports this) and the
ZeroMQ subscriber (per avatar, ``zmq.gaps.GapCounter``) count the same way, so a take's counts
agree whichever side looks at them. The restart rule: a number more than ``REORDER_WINDOW`` (32)
frames behind the newest, or more than ``RESTART_JUMP`` (1,000,000) ahead of it, is the sender
starting over (Axis Studio restarting a take, a replay looping), not a gap of billions or a late
frame. 32 frames is 133 ms at 240 Hz, longer than any reordering a LAN or ZeroMQ produces;
1,000,000 frames is over an hour at 240 Hz.
"""

from __future__ import annotations

#: Frame numbers on the Calc / BVH wire are u32: they wrap here.
FRAME_NUMBER_MODULUS = 1 << 32
#: A number at most this many frames behind the newest is late (reordered) or a duplicate.
REORDER_WINDOW = 32
#: A jump forward by more than this many frames is a restart, not a gap.
RESTART_JUMP = 1_000_000

_FIRST = -(1 << 62)  # "no frame seen yet"


class FrameNumbers:
    """Gap, duplicate, reorder and restart accounting from the sender's frame numbers.

    Rules (``window`` frames, default ``REORDER_WINDOW`` = 32; ``restart_jump`` frames, default
    ``RESTART_JUMP`` = 1,000,000), with differences taken modulo 2**32:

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

    def __init__(
        self, *, window: int = REORDER_WINDOW, restart_jump: int = RESTART_JUMP
    ) -> None:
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

    def note_many(self, numbers: list[int]) -> None:
        """Account numbers in arrival order; the same counts as ``note`` on each, but a batch that
        continues the last number contiguously costs one comparison of lists."""
        if not numbers:
            return
        first, n = numbers[0], len(numbers)
        if (
            first >= 0
            and (first == self.last + 1 or self.last == _FIRST)
            and numbers[-1] - first == n - 1
            and (n <= 2 or numbers == list(range(first, first + n)))
        ):
            self.last = numbers[-1]
            return
        for f in numbers:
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

    @property
    def last_frame(self) -> int | None:
        """The newest frame number since the last restart; None before the first."""
        return None if self.last == _FIRST else self.last

    def as_dict(self) -> dict:
        return {
            "numbered": self.numbered,
            "last_frame": self.last_frame,
            "gaps": self.gaps,
            "gap_events": self.gap_events,
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "restarts": self.restarts,
        }


__all__ = ["FRAME_NUMBER_MODULUS", "REORDER_WINDOW", "RESTART_JUMP", "FrameNumbers"]
