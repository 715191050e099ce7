"""Loss accounting for a subscriber (sans-IO): ZeroMQ drops silently at a high-water mark, so the
only way a user learns about loss is by counting.

Two independent counts per avatar:

- ``gaps``: frames missing by the sender's frame numbers (whatever lost them: the network before
  the receiver, or ZeroMQ);
- ``dropped``: frames the publisher sent on this topic that never arrived (from the publisher's
  per-topic sequence, so it is ZeroMQ's loss only).

A frame number that jumps far backwards (or a new publisher id) is a restart, not a gap of four
billion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: A backwards step of at most this many frames is reordering/duplication; more is a restart.
REORDER_WINDOW = 64


@dataclass
class AvatarCounts:
    name: str = ""
    received: int = 0
    messages: int = 0
    gaps: int = 0
    dropped: int = 0
    duplicates: int = 0
    reordered: int = 0
    restarts: int = 0
    last_frame: int | None = None
    _pub: int | None = field(default=None, repr=False)
    _next_seq: int | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "received": self.received,
            "messages": self.messages,
            "gaps": self.gaps,
            "dropped": self.dropped,
            "duplicates": self.duplicates,
            "reordered": self.reordered,
            "restarts": self.restarts,
            "last_frame": self.last_frame,
        }


class GapCounter:
    """Feed it every message's frames in arrival order; ``as_dict()`` is JSON-able."""

    def __init__(self) -> None:
        self.avatars: dict[int, AvatarCounts] = {}
        self.malformed: dict[str, int] = {}

    def count_malformed(self, kind: str) -> None:
        self.malformed[kind] = self.malformed.get(kind, 0) + 1

    def feed(
        self, avatar: int, frames: np.ndarray, *, name: str = "", pub: int = 0, seq: int = -1
    ) -> None:
        c = self.avatars.get(avatar)
        if c is None:
            c = self.avatars[avatar] = AvatarCounts()
        if name:
            c.name = name
        n = len(frames)
        c.messages += 1
        c.received += n
        if seq >= 0:
            if c._pub != pub or c._next_seq is None or seq < c._next_seq:
                c._pub = pub  # first message, or another publisher / a restarted one
            else:
                c.dropped += seq - c._next_seq
            c._next_seq = seq + n
        if n == 0:
            return
        numbers = frames["frame"].tolist()
        first = numbers[0]
        last = c.last_frame
        if last is None or first == last + 1:
            if n == 1 or numbers == list(range(first, first + n)):  # the usual case
                c.last_frame = numbers[-1]
                return
        for f in numbers:
            self._step(c, f)

    @staticmethod
    def _step(c: AvatarCounts, f: int) -> None:
        last = c.last_frame
        if last is None or f == last + 1:
            c.last_frame = f
        elif f > last + 1:
            c.gaps += f - last - 1
            c.last_frame = f
        elif f == last:
            c.duplicates += 1
        elif last - f <= REORDER_WINDOW:
            c.reordered += 1
        else:
            c.restarts += 1
            c.last_frame = f

    def totals(self) -> dict:
        keys = ("received", "messages", "gaps", "dropped", "duplicates", "reordered", "restarts")
        out = {k: sum(getattr(c, k) for c in self.avatars.values()) for k in keys}
        out["malformed"] = sum(self.malformed.values())
        return out

    def as_dict(self) -> dict:
        return {
            **self.totals(),
            "malformed_by_kind": dict(self.malformed),
            "avatars": {str(a): c.as_dict() for a, c in sorted(self.avatars.items())},
        }


__all__ = ["REORDER_WINDOW", "AvatarCounts", "GapCounter"]
