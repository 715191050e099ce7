"""Frame-number accounting from the sender's frame numbers (sans-IO): gaps, duplicates,
reordering and sender restarts.

One rule for every consumer: the receiver (per stream, ``live.stats`` re-exports this) and the
ZeroMQ subscriber (per avatar, ``zmq.gaps.GapCounter``) count the same way, so a take's counts
agree whichever side looks at them. The restart rule: a number more than ``REORDER_WINDOW`` (32)
frames behind the newest, or more than ``RESTART_JUMP`` (1,000,000) ahead of it, is the sender
starting over (Axis Studio restarting a take, a replay looping), not a gap of billions or a late
frame. 32 frames is 133 ms at 240 Hz, longer than any reordering a LAN or ZeroMQ produces;
1,000,000 frames is over an hour at 240 Hz. A sender that starts over less than 32 frames after
its last start (numbers going back to 0 or another number already seen) is told from a duplicate
by the number that follows: a restart goes on from the number it went back to, a duplicate does
not. The full rule is in docs/RECEIVER.md ("Frame-number accounting").
"""

from __future__ import annotations

import numpy as np

#: Frame numbers on the Calc / BVH wire are u32: they wrap here.
FRAME_NUMBER_MODULUS = 1 << 32
#: A number at most this many frames behind the newest is late (reordered) or a duplicate.
REORDER_WINDOW = 32
#: A jump forward by more than this many frames is a restart, not a gap.
RESTART_JUMP = 1_000_000

_FIRST = -(1 << 62)  # "no frame seen yet"
# ``last`` while an old number waits for the next one to say whether it was a restart: no frame
# number n makes ``n == last + 1`` true, so the receiver's inlined in-order test calls
# ``irregular`` for the next number, which settles it.
_PENDING = -(1 << 61)


class FrameNumbers:
    """Gap, duplicate, reorder and restart accounting from the sender's frame numbers.

    Rules (``window`` frames, default ``REORDER_WINDOW`` = 32; ``restart_jump`` frames, default
    ``RESTART_JUMP`` = 1,000,000), with differences taken modulo 2**32:

    - ``n + 1`` after ``n`` (also ``0`` after ``2**32 - 1``): in order.
    - a jump forward by ``d <= restart_jump``: ``d - 1`` frames missing (``gaps``), one
      ``gap_events``. The missing numbers within ``window`` of the newest are remembered, however
      long the gap (the last ``window`` numbers of a longer burst).
    - the newest number again: ``duplicates``.
    - a number 1 to ``window`` behind the newest: ``reordered`` if it was missing (and it no
      longer counts as a gap), else (seen already) ``duplicates`` -- unless the next number is
      this one + 1 and was not missing too: then the sender went back at most ``window`` frames
      and goes on from there, a restart (``restarts``; a missing number it went back to stays a
      gap). Until that next number arrives it counts as reordered or duplicate.
    - further back than ``window``, or forward by more than ``restart_jump``: the sender restarted
      (``restarts``); numbering continues from there and no gap is counted.
    - a negative number (a format without frame numbers, e.g. legacy BVH): nothing is counted and
      ``numbered`` becomes False.
    """

    __slots__ = (
        "_candidate",
        "_late",
        "_newest",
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
        self._candidate: int | None = None  # an old number that may be a restart
        self._late = False  # whether it was a missing one (counted as reordered until then)
        self._newest = _FIRST  # the newest number while ``last`` is _PENDING

    def note(self, f: int) -> None:
        """Account one frame number (a batch of them: ``note_many``)."""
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

    def note_run(self, first: int, n: int) -> None:
        """Account ``first, first + 1, ..., first + n - 1`` (a ZeroMQ message's sequence numbers)
        without building them: the same counts as ``note_many`` on the list."""
        if n <= 0:
            return
        if first >= 0 and (first == self.last + 1 or self.last == _FIRST):
            self.last = first + n - 1
            return
        self.note(first)  # irregular; a restart may be pending until the next number
        if n == 1:
            return
        self.note(first + 1)
        if n > 2:
            if self.last == first + 1:
                self.last = first + n - 1
            else:  # pragma: no cover - a negative run (no numbers) counts nothing either way
                self.note_many(list(range(first + 2, first + n)))

    def irregular(self, f: int) -> None:
        """Account a number that is not ``last + 1`` (or any number while a restart is pending)."""
        if f < 0:
            self.numbered = False
            return
        cand = self._candidate
        if cand is not None:
            self._candidate = None
            self.last = self._newest
            if f == (cand + 1) % FRAME_NUMBER_MODULUS and not (self._late and f in self.missing):
                # the sender went back to ``cand`` and goes on from there: a restart
                if self._late:  # not a late frame after all: the old one stays missing
                    self.reordered -= 1
                    self.gaps += 1
                else:
                    self.duplicates -= 1
                self.restarts += 1
                self.missing.clear()
                self.last = f
                return
        last = self.last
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
            m = FRAME_NUMBER_MODULUS
            self.missing.update((f - k) % m for k in range(1, min(d, self.window + 1)))
            self.last = f
            if len(self.missing) > 4 * self.window:
                self._prune()
        elif -self.window <= d < 0:
            # a late frame if it was missing, else a duplicate; either way a restart if the next
            # number is f + 1 (and that one was not missing too: then both were late)
            self._late = f in self.missing
            if self._late:
                self.missing.discard(f)
                self.gaps -= 1
                self.reordered += 1
            else:
                self.duplicates += 1
            self._candidate = f
            self._newest = last
            self.last = _PENDING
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
        last = self._newest if self._candidate is not None else self.last
        return None if last == _FIRST else last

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


class OrderNumbers:
    """Frame numbers by order for records that have none (a negative ``frame``: a wire without
    a frame index, recorded before the receiver numbered such frames by arrival): each becomes
    its position in its avatar's stream, 0, 1, 2, ... -- the number the receiver gives a frame
    of such a stream today. Feed every batch of a capture in order; other records are kept."""

    __slots__ = ("seen",)

    def __init__(self) -> None:
        self.seen: dict[int, int] = {}  # records seen per avatar

    def fill(self, frames: np.ndarray) -> np.ndarray:
        """``frames``, or a copy with its negative frame numbers replaced by positions."""
        n = len(frames)
        if n == 0:
            return frames
        avatar = frames["avatar"]
        first = int(avatar[0])
        single = bool((avatar == first).all())
        neg = frames["frame"] < 0
        if not neg.any():
            if single:
                self.seen[first] = self.seen.get(first, 0) + n
            else:
                for a, c in zip(*np.unique(avatar, return_counts=True), strict=True):
                    self.seen[int(a)] = self.seen.get(int(a), 0) + int(c)
            return frames
        out = frames.copy()
        field = out["frame"]
        for a in [first] if single else np.unique(avatar).tolist():
            idx = np.arange(n) if single else np.flatnonzero(avatar == a)
            base = self.seen.get(a, 0)
            pos = np.arange(base, base + len(idx), dtype=np.int64)
            sel = neg[idx]
            field[idx[sel]] = pos[sel]
            self.seen[a] = base + len(idx)
        return out


__all__ = ["FRAME_NUMBER_MODULUS", "REORDER_WINDOW", "RESTART_JUMP", "FrameNumbers",
           "OrderNumbers"]
